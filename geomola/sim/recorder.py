"""Record scripted ALOHA sim episodes as ALOHA HDF5 files, with a calibration and an instruction map.

Output folder:
- `episode_N.hdf5`, N = 0, 1, ... over the written episodes (failures are skipped unless
  keep_failures, so N counts written files, not attempts; the seed is in the attributes);
- `calibration.json`: an `AlohaCalibration` of the recorded camera (world frame: MuJoCo's);
- `instructions.json`: {"episode_N.hdf5": instruction}, one instruction per task.

Each episode file (FORMATS.md, ALOHA joint layout; T frames):
- attrs: `sim` True, `reward` final reward (0-4), `max_reward` best reward of the episode,
  `success` (max_reward == 4, gym-aloha's and ACT's criterion), `seed`, `task`, `fps`, `camera`;
- `/action` (T, 14) float32: absolute joint targets: the 12 arm joints of the state the arm
  reaches at the next recorded frame, and the two grippers' commanded normalised openings;
- `/observations/qpos`, `/observations/qvel` (T, 14) float32: the state before action[t];
- `/observations/images/CAM` (T, H, W, 3) uint8 RGB;
- `/observations/images/CAM_depth` (T, H, W) float32 metres along the optical axis, 0 = no surface;
- `/observations/ee_pose` (T, 2, 7) float32: arm (0 left, 1 right) x [x, y, z, qx, qy, qz, qw]
  of each arm's tool frame in the MuJoCo world: the frame the mocap target is welded to
  (gripper_link advanced ~13.5 cm along the gripper, between the fingers), so that commanding
  the mocap to an ee_pose holds the arm there.

Time: the physics runs at 50 Hz control steps; at `fps` < 50 one frame is recorded every
50 // fps control steps (fps 25: every second step), so a transfer-cube episode of 540 control
steps gives 270 frames at 25 fps. Images are gzip-compressed per frame (lossless, transparent to readers).
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import h5py
import numpy as np

from geomola.errors import ConfigError
from geomola.sim.aloha_env import DT, AlohaSimEnv, task_spec
from geomola.sim.calibration import AlohaCalibration, CameraCalibration
from geomola.sim.scripted import scripted_policy
from geomola.sim.stages import SUCCESS_REWARD, stage_counts, success_rate

CONTROL_HZ = round(1.0 / DT)  # 50


def frame_stride(fps: int) -> int:
    """Control steps per recorded frame; fps must divide the 50 Hz control rate."""
    if fps <= 0 or CONTROL_HZ % fps:
        divisors = [d for d in range(1, CONTROL_HZ + 1) if CONTROL_HZ % d == 0]
        raise ConfigError(f"--fps: must divide the {CONTROL_HZ} Hz control rate, one of {divisors}; got {fps}")
    return CONTROL_HZ // fps


@dataclass
class Episode:
    """One recorded episode in memory: per-frame arrays and the rewards of every control step."""

    seed: int
    qpos: np.ndarray
    qvel: np.ndarray
    action: np.ndarray
    ee_pose: np.ndarray
    rgb: np.ndarray
    depth: np.ndarray
    rewards: np.ndarray  # per control step

    @property
    def final_reward(self) -> int:
        """Reward after the last control step."""
        return int(self.rewards[-1])

    @property
    def max_reward(self) -> int:
        """Best reward reached during the episode."""
        return int(self.rewards.max())

    @property
    def success(self) -> bool:
        """The task was solved at some step (reward 4)."""
        return self.max_reward >= SUCCESS_REWARD


def run_episode(env: AlohaSimEnv, seed: int, stride: int) -> Episode:
    """Reset to `seed`, run the scripted policy, record every `stride`-th control step."""
    env.reset(seed)
    policy = scripted_policy(env)
    n_steps = policy.episode_steps
    if n_steps % stride:
        raise ConfigError(f"episode of {n_steps} control steps is not a whole number of frames of {stride} steps")
    qpos, qvel, ee, rgb, depth, grip = [], [], [], [], [], []
    rewards = np.zeros(n_steps, dtype=np.int64)
    for t in range(n_steps):
        if t % stride == 0:
            qpos.append(env.qpos())
            qvel.append(env.qvel())
            ee.append(env.ee_pose())
            im, d = env.render()
            rgb.append(im)
            depth.append(d)
        target = policy.act(t)
        rewards[t] = env.step(target)
        if t % stride == stride - 1:
            grip.append(env.gripper_command.copy())
    qpos_a = np.asarray(qpos)
    reached = np.concatenate([qpos_a[1:], env.qpos()[None]], axis=0)  # state at the next frame
    action = reached.copy()
    action[:, [6, 13]] = np.asarray(grip)
    f32 = lambda a: np.asarray(a, dtype=np.float32)  # noqa: E731
    return Episode(
        seed=seed,
        qpos=f32(qpos_a),
        qvel=f32(qvel),
        action=f32(action),
        ee_pose=f32(ee),
        rgb=np.asarray(rgb, dtype=np.uint8),
        depth=f32(depth),
        rewards=rewards,
    )


def write_episode(path: Path, ep: Episode, *, task: str, camera: str, fps: int) -> None:
    """Write one episode as an ALOHA HDF5 file, atomically (temporary name, then renamed)."""
    tmp = path.with_name(path.name + ".tmp")
    T, H, W, _ = ep.rgb.shape
    with h5py.File(tmp, "w") as f:
        f.attrs.update(
            sim=True,
            reward=ep.final_reward,
            max_reward=ep.max_reward,
            success=ep.success,
            seed=ep.seed,
            task=task,
            fps=fps,
            camera=camera,
        )
        f.create_dataset("action", data=ep.action)
        obs = f.create_group("observations")
        obs.create_dataset("qpos", data=ep.qpos)
        obs.create_dataset("qvel", data=ep.qvel)
        obs.create_dataset("ee_pose", data=ep.ee_pose)
        img = obs.create_group("images")
        img.create_dataset(camera, data=ep.rgb, chunks=(1, H, W, 3), compression="gzip", compression_opts=1)
        img.create_dataset(
            f"{camera}_depth", data=ep.depth, chunks=(1, H, W), compression="gzip", compression_opts=1, shuffle=True
        )
    os.replace(tmp, path)


def camera_calibration(env: AlohaSimEnv) -> AlohaCalibration:
    """The calibration of the env's camera at its render size (MuJoCo world frame, depth in metres)."""
    K = env.intrinsics()
    cam = CameraCalibration(
        fx=float(K[0, 0]),
        fy=float(K[1, 1]),
        cx=float(K[0, 2]),
        cy=float(K[1, 2]),
        width=env.width,
        height=env.height,
        c2w=env.camera_to_world().tolist(),
        depth_scale=1.0,
    )
    return AlohaCalibration(world_frame="mujoco_world", cameras={env.camera: cam})


@dataclass
class EpisodeResult:
    """What happened to one attempted episode."""

    seed: int
    success: bool
    final_reward: int
    max_reward: int
    seconds: float
    path: Path | None  # None when a failure was left out


@dataclass
class RecordSummary:
    """The outcome of a recording run."""

    out: Path
    task: str
    results: list[EpisodeResult] = field(default_factory=list)
    seconds: float = 0.0

    @property
    def success_rate(self) -> float:
        """Fraction of attempted episodes that reached reward 4."""
        return success_rate(r.max_reward for r in self.results)

    @property
    def stages(self) -> dict[int, int]:
        """How many attempts reached each best reward stage 0-4."""
        return stage_counts(r.max_reward for r in self.results)

    @property
    def written(self) -> list[Path]:
        """Episode files written."""
        return [r.path for r in self.results if r.path is not None]


def record(
    out: Path,
    task: str = "transfer-cube",
    episodes: int = 10,
    seed: int = 0,
    camera: str = "top",
    height: int = 240,
    width: int = 320,
    fps: int = 25,
    keep_failures: bool = False,
    on_episode: Callable[[EpisodeResult], None] | None = None,
) -> RecordSummary:
    """Record `episodes` scripted attempts with seeds seed, seed+1, ... into `out` (see module doc)."""
    spec = task_spec(task)
    stride = frame_stride(fps)
    if episodes <= 0:
        raise ConfigError(f"--episodes: must be positive, got {episodes}")
    out = Path(out)
    if out.exists() and any(out.glob("episode_*.hdf5")):
        raise ConfigError(f"{out}: already holds episode_*.hdf5 files; choose an empty folder")
    summary = RecordSummary(out=out, task=task)
    t_start = time.perf_counter()
    instructions: dict[str, str] = {}
    with AlohaSimEnv(task, camera=camera, height=height, width=width) as env:
        if not env.camera_is_static():
            raise ConfigError(
                f"--camera {camera}: this camera moves with an arm; the calibration file holds one pose "
                "per camera, so record a static camera (top, angle, left_pillar, right_pillar)"
            )
        out.mkdir(parents=True, exist_ok=True)
        camera_calibration(env).save(out / "calibration.json")
        for i in range(episodes):
            t0 = time.perf_counter()
            ep = run_episode(env, seed + i, stride)
            path = None
            if ep.success or keep_failures:
                path = out / f"episode_{len(instructions)}.hdf5"
                write_episode(path, ep, task=task, camera=camera, fps=fps)
                instructions[path.name] = spec.instruction
            result = EpisodeResult(
                seed=seed + i,
                success=ep.success,
                final_reward=ep.final_reward,
                max_reward=ep.max_reward,
                seconds=time.perf_counter() - t0,
                path=path,
            )
            summary.results.append(result)
            if on_episode is not None:
                on_episode(result)
    tmp = out / "instructions.json.tmp"
    tmp.write_text(json.dumps(instructions, indent=2))
    os.replace(tmp, out / "instructions.json")
    summary.seconds = time.perf_counter() - t_start
    return summary
