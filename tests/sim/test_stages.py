"""Reward-stage figures shared by the recorder and the rollouts."""

import pytest

from geomola.sim.stages import STAGES, stage_counts, success_rate, wilson_interval


def test_stage_figures_of_known_episodes():
    best = [0, 4, 2, 4, 1, 2]
    assert success_rate(best) == 2 / 6
    assert stage_counts(best) == {0: 1, 1: 1, 2: 2, 3: 0, 4: 2}
    assert STAGES == (0, 1, 2, 3, 4)


def test_no_episodes_is_zero_not_an_error():
    assert success_rate([]) == 0.0 and stage_counts(iter(())) == {k: 0 for k in STAGES}


def test_wilson_interval_known_values():
    # 40 of 50: p = 0.8, Wilson 95 % = (0.6696, 0.8876) (hand-computed from the closed form)
    lo, hi = wilson_interval(40, 50)
    assert lo == pytest.approx(0.6696, abs=1e-4) and hi == pytest.approx(0.8876, abs=1e-4)
    lo, hi = wilson_interval(0, 50)  # not empty at zero successes: (0, z^2 / (n + z^2))
    assert lo == 0.0 and hi == pytest.approx(1.96**2 / (50 + 1.96**2), abs=1e-9)
    assert wilson_interval(0, 0) == (0.0, 1.0)
    with pytest.raises(ValueError, match="outside"):
        wilson_interval(6, 5)
