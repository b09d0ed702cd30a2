"""Reward-stage figures shared by the recorder and the rollouts."""

from geomola.sim.stages import STAGES, stage_counts, success_rate


def test_stage_figures_of_known_episodes():
    best = [0, 4, 2, 4, 1, 2]
    assert success_rate(best) == 2 / 6
    assert stage_counts(best) == {0: 1, 1: 1, 2: 2, 3: 0, 4: 2}
    assert STAGES == (0, 1, 2, 3, 4)


def test_no_episodes_is_zero_not_an_error():
    assert success_rate([]) == 0.0 and stage_counts(iter(())) == {k: 0 for k in STAGES}
