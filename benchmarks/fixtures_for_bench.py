"""Raw inputs for benchmarks/convert.py: fixture recordings of CALVIN and ALOHA at realistic sizes."""

from __future__ import annotations

import tempfile
from pathlib import Path

import cv2
import h5py
import numpy as np

from geomola.data.stage_times import stage
from tests.fixtures.aloha_writer import write_aloha_dataset
from tests.fixtures.calvin_writer import write_calvin_split
from tests.fixtures.rlbench_writer import write_rlbench_task

CALVIN_KEYS = (
    "rgb_static",
    "depth_static",
    "rgb_gripper",
    "depth_gripper",
    "robot_obs",
    "scene_obs",
    "actions",
    "rel_actions",
)


def calvin_bench(n_episodes: int = 4, episode_len: int = 40):
    """CALVIN split at native sizes (200x200 static, 84x84 gripper) and the bare np.load floor."""
    from geomola.pipelines.calvin import CalvinSource

    raw = Path(tempfile.mkdtemp(prefix="bench-calvin-")) / "training"
    write_calvin_split(raw, n_episodes=n_episodes, episode_len=episode_len)
    files = sorted(raw.glob("episode_*.npz"))

    def bare() -> int:
        for path in files:
            with stage("read"), np.load(path) as z:
                for k in CALVIN_KEYS:
                    z[k]
        return len(files)

    return CalvinSource(), raw, bare


def aloha_bench(n_episodes: int = 4, T: int = 50, size=(240, 320)):
    """ALOHA files with JPEG-compressed RGB and float depth, and the bare HDF5 read + JPEG decode floor."""
    from geomola.pipelines.aloha import AlohaSource

    raw = Path(tempfile.mkdtemp(prefix="bench-aloha-")) / "transfer_cube"
    write_aloha_dataset(raw, n_episodes=n_episodes, T=T, size=size, compressed=True, depth="cam_depth")
    files = sorted(raw.glob("episode_*.hdf5"))

    def bare() -> int:
        frames = 0
        for path in files:
            with stage("read"):
                f = h5py.File(path, "r")
            with f:
                obs = f["observations"]
                with stage("read"):
                    obs["qpos"][:], obs["qvel"][:], f["action"][:]
                images, depth = obs["images"]["top"], obs["images"]["top_depth"]
                for t in range(images.shape[0]):
                    with stage("read"):
                        jpeg, _ = images[t], depth[t]
                    with stage("decode"):
                        cv2.imdecode(jpeg, cv2.IMREAD_COLOR)
                frames += images.shape[0]
        return frames

    return AlohaSource(), raw, bare


def rss_source(name: str, raw: Path, n_episodes: int, write: bool):
    """The source object and raw folder of an `n_episodes` fixture of `name`; `write` makes the fixture."""
    if name == "rlbench":
        from geomola.pipelines.rlbench import RLBenchSource

        if write:
            write_rlbench_task(raw, n_episodes=n_episodes, n_frames=20, size=64)
        return RLBenchSource(), raw / "open_drawer"
    if name == "calvin":
        from geomola.pipelines.calvin import CalvinSource

        if write:
            write_calvin_split(raw / "training", n_episodes=n_episodes, episode_len=20)
        return CalvinSource(), raw / "training"
    if name == "aloha":
        from geomola.pipelines.aloha import AlohaSource

        if write:
            write_aloha_dataset(raw, n_episodes=n_episodes, T=20, size=(120, 160), compressed=True)
        return AlohaSource(), raw
    raise ValueError(name)
