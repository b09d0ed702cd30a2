"""Recorded demos' own keyposes, replayed through the rollout's execution: an upper bound for a
keypose policy in the sim (slow: records and converts 6 demos)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

pytestmark = [pytest.mark.sim, pytest.mark.slow]
FIRST_SEED = 100_000


def test_replayed_keyposes_hand_the_cube_over_in_every_demo(tmp_path, gl_ok):
    import geomola
    from geomola.pipelines.aloha import AlohaSource
    from geomola.pipelines.driver import ConvertOptions, convert
    from geomola.sim.aloha_env import AlohaSimEnv
    from geomola.sim.recorder import record
    from geomola.sim.rollout import Execution, execute

    raw = tmp_path / "raw" / "transfer-cube"
    # seeds 100000, 100003 and 100004 put the cube near the middle of the table (x < 4.5 cm), where the
    # straight keypose line from the grasp to the meeting point once passed under the left fingers
    record(raw, task="transfer-cube", episodes=6, seed=FIRST_SEED, height=64, width=64, fps=25)
    convert(AlohaSource(), raw, tmp_path / "data", ConvertOptions(show_progress=False))
    ds = geomola.open_dataset(tmp_path / "data")
    env = AlohaSimEnv("transfer-cube", camera="top", height=64, width=64)
    best = []
    try:
        for i, rec in enumerate(ds.episodes):
            states = ds.episode(i)["ee_state"].astype(np.float64)
            env.reset(FIRST_SEED + int(Path(rec.source_path).stem.split("_")[1]))  # episode_i: seed FIRST_SEED + i
            current, rewards = env.mocap_target(), [0]

            def keep(reward: int) -> bool:
                rewards.append(reward)
                return False  # replay every keypose

            for k in rec.keyposes:
                current = execute(env, current, states[k][None], Execution(), keep)
            best.append(max(rewards))
    finally:
        env.close()
    print(f"replayed keyposes, best stages: {best}")  # pytest -s shows it
    # measured 4, 4, 4, 4, 4, 4 since the demos rest where the lifted cube turns to the meeting
    # point; before, 2, 4, 4, 2, 2, 4 on these seeds (14 of 20 handed over on seeds 100000-100019)
    assert best == [4] * len(best), best
