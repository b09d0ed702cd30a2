"""Recorded demos' own keyposes, replayed through the rollout's execution: an upper bound for a
keypose policy in the sim (slow: records and converts 6 demos)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

pytestmark = [pytest.mark.sim, pytest.mark.slow]


def test_replayed_keyposes_lift_the_cube_in_most_demos(tmp_path, gl_ok):
    import geomola
    from geomola.pipelines.aloha import AlohaSource
    from geomola.pipelines.driver import ConvertOptions, convert
    from geomola.sim.aloha_env import AlohaSimEnv
    from geomola.sim.recorder import record
    from geomola.sim.rollout import Execution, plan_targets

    raw = tmp_path / "raw" / "transfer-cube"
    record(raw, task="transfer-cube", episodes=6, seed=0, height=64, width=64, fps=25)
    convert(AlohaSource(), raw, tmp_path / "data", ConvertOptions(show_progress=False))
    ds = geomola.open_dataset(tmp_path / "data")
    env = AlohaSimEnv("transfer-cube", camera="top", height=64, width=64)
    best = []
    try:
        for i, rec in enumerate(ds.episodes):
            states = ds.episode(i)["ee_state"].astype(np.float64)
            env.reset(int(Path(rec.source_path).stem.split("_")[1]))
            current, reached = env.mocap_target(), 0
            for k in rec.keyposes:
                for target in plan_targets(current, states[k][None], Execution()):
                    reached = max(reached, env.step(target))
                    current = target
            best.append(reached)
    finally:
        env.close()
    # measured best stages 1, 1, 4, 2, 1, 1: every replay reaches the cube, one hands it over; the
    # execution that closed the gripper while descending gave 0, 2, 2, 2, 0, 0 (never a hand-over)
    assert min(best) >= 1 and max(best) == 4, best
