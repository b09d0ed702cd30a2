"""Closed-loop rollouts of a policy in the ALOHA sim: observe, `policy.act`, execute, repeat.

One episode: reset the env to a seed (object poses unseen in training when the seeds differ from
the recorder's), then until success (reward 4) or the step limit:

1. render the camera and build the observation a dataset frame holds (`observe`): RGB, the
   world-frame pointmap back-projected from depth with the camera's calibration (NaN where
   nothing was hit), intrinsics, camera-to-world extrinsics, the end-effector state (2, 8) =
   xyz, quaternion xyzw, gripper command 1 open / 0 closed, and the task's instruction;
2. `policy.act(observation)` returns the next keypose (2, 8) or a trajectory (H, 2, 8) to it
   (an array, or a dict of position / rotation / gripper, see `as_targets`);
3. the prediction is turned into 50 Hz mocap targets (`plan_targets`): linear in position,
   slerp in orientation, from the target being commanded now, then the gripper at the reached
   pose, with enough control steps per segment to respect a speed limit (`Execution`), and held
   at the end for at least
   `Execution.min_steps` steps so that the grippers finish closing;
4. the targets are stepped through the physics, recording the reward of every step, and the last
   one is held until the measured tools have arrived at the predicted positions (`execute`).

The episode's figure is its best reward stage (0-4, gym-aloha's stages); success is stage 4.
"""

from __future__ import annotations

import json
import math
import os
import time
from collections.abc import Callable, Mapping
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from geomola.errors import ConfigError, InputError
from geomola.geometry import RayCache
from geomola.geometry.rotations import quat_angle_xyzw, quat_normalize, quat_slerp_xyzw
from geomola.pipelines.aloha import GRIPPER_OPEN_COMMAND
from geomola.sim.aloha_env import AlohaSimEnv, task_spec
from geomola.sim.stages import STAGES, SUCCESS_REWARD, stage_counts, success_rate, wilson_interval

DEFAULT_SEED = 100_000  # far from the recorder's seeds 0, 1, ... so rollouts see unseen object poses
DEFAULT_MAX_STEPS = 600  # 12 s of 50 Hz control; a scripted transfer-cube demo takes 540 steps
VIDEO_FORMATS = ("mp4", "gif")


class ClosedLoopPolicy(Protocol):
    """What a rollout needs of a policy: `act(observation)` (and optionally `reset()` per episode)."""

    def act(self, observation: dict[str, Any]) -> Any:
        """The next keypose (A, 8) or a trajectory (H, A, 8) for this observation."""


@dataclass(frozen=True)
class Execution:
    """How a prediction becomes 50 Hz mocap targets: speed limits, a minimum hold, gripper commands.

    The measured tool pose follows its mocap target with a lag (a time constant of about 40
    control steps: 3-5 cm behind at the end of a fast move), while a prediction is a measured pose
    (the dataset's ee_state, recorded at rest at keyposes): after the plan the last target is held
    until every arm is within `settle_tolerance_m` of the predicted position, for at most
    `settle_max_steps` steps (`settled`). Correcting the command by the error instead overshoots
    with that lag.

    `gripper_threshold`: a predicted gripper above it is commanded fully open (1), else closed (0);
    None passes the prediction through. The dataset's gripper is ALOHA's commanded gripper made
    binary (open when the command is above 0.5, see the ALOHA converter), so the prediction is a
    probability of "open" and 0.5 splits it.
    """

    max_step_m: float = 0.005  # metres per control step (25 cm/s)
    max_step_deg: float = 2.0  # degrees per control step
    max_step_gripper: float = 0.05  # normalised opening per control step (20 steps open -> closed)
    min_steps: int = 15  # at least this many control steps per act() (a hold after short moves)
    gripper_threshold: float | None = 0.5
    settle_max_steps: int = 40  # hold the last target up to this long for the arm to arrive (0: no wait)
    settle_tolerance_m: float = 0.01  # ... until every arm's measured position is this close to it

    def __post_init__(self) -> None:
        """Positive limits only."""
        if min(self.max_step_m, self.max_step_deg, self.max_step_gripper) <= 0 or self.min_steps < 1:
            raise ConfigError(f"Execution: limits must be positive and min_steps >= 1, got {self}")
        if self.settle_max_steps < 0 or self.settle_tolerance_m <= 0:
            raise ConfigError(f"Execution: settle_max_steps >= 0 and a positive settle_tolerance_m, got {self}")
        if self.gripper_threshold is not None and not 0.0 < self.gripper_threshold < 1.0:
            raise ConfigError(f"Execution: gripper_threshold must be in (0, 1) or None, got {self.gripper_threshold}")

    def commands(self, targets: np.ndarray) -> np.ndarray:
        """Predicted targets (..., 8) with the gripper turned into a command (see the class doc)."""
        if self.gripper_threshold is None:
            return targets
        out = np.array(targets, dtype=np.float64, copy=True)
        out[..., 7] = (out[..., 7] > self.gripper_threshold).astype(np.float64)
        return out


# ---------------------------------------------------------------------- observation
def observe(env: AlohaSimEnv, instruction: str, rays: RayCache | None = None) -> dict[str, Any]:
    """The observation of the env now, shaped like one frame of a converted dataset.

    Keys: `rgb` {cam: (H, W, 3) uint8}, `pointmap` {cam: (H, W, 3) float32 world metres, NaN
    invalid}, `intrinsics` {cam: (3, 3) float32 OpenCV}, `extrinsics` {cam: (4, 4) float32
    camera-to-world}, `ee_state` (2, 8) float32, `ee_pose` (2, 7), `gripper` (2,), `joints` (14,),
    `instruction` str, `step` int (control steps since reset).
    """
    rgb, depth = env.render()
    K = env.intrinsics().astype(np.float32)
    c2w = env.camera_to_world().astype(np.float32)
    pointmap = (rays or RayCache()).backproject(depth, K, c2w)  # 0 depth (nothing hit) -> NaN
    state = env.ee_state().astype(np.float32)
    # as the converter stores the gripper: the command in effect, open when above 0.5 (the
    # measured opening stays in env.ee_state)
    state[:, 7] = (np.asarray(env.gripper_command) > GRIPPER_OPEN_COMMAND).astype(np.float32)
    cam = env.camera
    return {
        "rgb": {cam: rgb},
        "pointmap": {cam: pointmap},
        "intrinsics": {cam: K},
        "extrinsics": {cam: c2w},
        "ee_state": state,
        "ee_pose": state[:, :7].copy(),
        "gripper": state[:, 7].copy(),
        "joints": env.qpos().astype(np.float32),
        "instruction": instruction,
        "step": int(env.steps),
    }


# ---------------------------------------------------------------------- predictions -> targets
def _numpy(x: Any) -> np.ndarray:
    """A float64 array of a numpy array, a torch tensor or a nested list."""
    if hasattr(x, "detach"):
        x = x.detach().cpu().numpy()
    return np.asarray(x, dtype=np.float64)


def as_targets(prediction: Any, n_arms: int = 2) -> np.ndarray:
    """(H, n_arms, 8) targets of a policy's output: an (A, 8) keypose, an (H, A, 8) trajectory, or a
    dict with `position` (..., A, 3), `rotation` (..., A, 4 xyzw) and `gripper` (..., A); a leading
    batch axis of size 1 is dropped. Non-finite values or other shapes are an InputError."""
    if isinstance(prediction, Mapping):
        missing = [k for k in ("position", "rotation", "gripper") if k not in prediction]
        if missing:
            raise InputError(None, f"policy output lacks {missing}; expected position, rotation (xyzw), gripper")
        pos, rot, grip = (_numpy(prediction[k]) for k in ("position", "rotation", "gripper"))
        arr = np.concatenate([pos, rot, grip[..., None]], axis=-1)
    else:
        arr = _numpy(prediction)
    while arr.ndim > 3 and arr.shape[0] == 1:
        arr = arr[0]
    if arr.ndim == 2:
        arr = arr[None]
    if arr.ndim != 3 or arr.shape[1:] != (n_arms, 8):
        raise InputError(
            None,
            f"policy output of shape {arr.shape}: expected ({n_arms}, 8) or (H, {n_arms}, 8) "
            "= arm x (xyz, quaternion xyzw, gripper)",
        )
    if not np.isfinite(arr).all():
        raise InputError(None, "policy output holds NaN or infinite values")
    arr = arr.copy()
    arr[..., 3:7] = np.asarray(quat_normalize(arr[..., 3:7]))
    arr[..., 7] = np.clip(arr[..., 7], 0.0, 1.0)
    return arr


def segment_steps(a: np.ndarray, b: np.ndarray, execution: Execution) -> int:
    """Control steps to move from targets a to b (A, 8) within the speed limits (at least 1)."""
    dist = float(np.linalg.norm(b[:, :3] - a[:, :3], axis=-1).max())
    angle = float(np.rad2deg(np.asarray(quat_angle_xyzw(a[:, 3:7], b[:, 3:7]))).max())
    grip = float(np.abs(b[:, 7] - a[:, 7]).max())
    need = max(dist / execution.max_step_m, angle / execution.max_step_deg, grip / execution.max_step_gripper)
    return max(1, math.ceil(need - 1e-9))


def interpolate(a: np.ndarray, b: np.ndarray, n: int) -> np.ndarray:
    """(n, A, 8) targets strictly after a, ending at b: linear xyz and gripper, slerp orientation."""
    s = np.arange(1, n + 1, dtype=np.float64) / n
    out = np.empty((n,) + a.shape)
    out[..., :3] = (1 - s)[:, None, None] * a[None, :, :3] + s[:, None, None] * b[None, :, :3]
    out[..., 7] = (1 - s)[:, None] * a[None, :, 7] + s[:, None] * b[None, :, 7]
    for arm in range(a.shape[0]):
        out[:, arm, 3:7] = np.asarray(
            quat_slerp_xyzw(np.broadcast_to(a[arm, 3:7], (n, 4)), np.broadcast_to(b[arm, 3:7], (n, 4)), s)
        )
    return out


def plan_targets(current: np.ndarray, waypoints: np.ndarray, execution: Execution = Execution()) -> np.ndarray:
    """(N, A, 8) control-step targets through `waypoints` (H, A, 8) from the `current` targets (A, 8),
    padded by holding the last waypoint up to `execution.min_steps` steps.

    Each waypoint is reached with the gripper as commanded before, and its gripper command follows
    at the reached pose: a keypose's gripper is the command right after it (the converter's
    definition), so closing while descending onto the cube would land the fingers on its top."""
    pieces, prev = [], np.asarray(current, dtype=np.float64)
    for wp in waypoints:
        moved = np.array(wp, dtype=np.float64, copy=True)
        moved[:, 7] = prev[:, 7]  # move with the gripper as it is, then open or close it there
        for a, b in ((prev, moved), (moved, wp)):
            if not np.allclose(a, b, atol=1e-9):  # e.g. a trajectory that starts where the arm is now
                pieces.append(interpolate(a, b, segment_steps(a, b, execution)))
        prev = wp
    plan = np.concatenate(pieces) if pieces else np.empty((0,) + prev.shape)
    if len(plan) < execution.min_steps:
        plan = np.concatenate([plan, np.repeat(prev[None], execution.min_steps - len(plan), axis=0)])
    return plan


def settled(goal: np.ndarray, measured: np.ndarray, execution: Execution = Execution()) -> bool:
    """Whether every arm's measured position (A, >=3) is within `execution.settle_tolerance_m` of the goal's."""
    error = np.asarray(goal, np.float64)[:, :3] - np.asarray(measured, np.float64)[:, :3]
    return float(np.linalg.norm(error, axis=-1).max()) < execution.settle_tolerance_m


def execute(
    env: AlohaSimEnv,
    current: np.ndarray,
    predicted: np.ndarray,
    execution: Execution,
    after_step: Callable[[int], bool],
) -> np.ndarray:
    """Step the physics through `plan_targets(current, predicted)`, then hold the last target until
    the arms have arrived (see Execution); `after_step(reward)` is called after every control step
    and returns True to stop. Returns the command in effect at the end (the start of the next plan)."""
    for target in plan_targets(current, predicted, execution):
        current = target
        if after_step(env.step(target)):
            return current
    for _ in range(execution.settle_max_steps):
        if settled(predicted[-1], env.ee_state(), execution) or after_step(env.step(current)):
            break
    return current


# ---------------------------------------------------------------------- trained policies
def load_policy(
    path: str | Path, device: str | None = "cpu", sampler: str | None = None, steps: int | None = None, seed: int = 0
) -> Any:
    """`geomola.Policy.load` of a `geomola train-policy` run folder (on the CPU by default)."""
    from geomola.eval.policy_api import Policy

    return Policy.load(path, device=device, sampler=sampler, steps=steps, seed=seed)


def policy_env_settings(policy: Any) -> dict[str, Any]:
    """Camera and render size the policy was trained on: its first camera, at the size the training
    dataset recorded it (the intrinsics then match); the recorder's defaults when that is unknown."""
    settings: dict[str, Any] = {"camera": "top", "height": 240, "width": 320}
    cameras = list(getattr(policy, "cameras", None) or [])
    if len(cameras) > 1:
        raise ConfigError(f"the policy reads cameras {cameras}; the ALOHA sim rollout renders one")
    if cameras:
        settings["camera"] = cameras[0]
    data = getattr(getattr(getattr(policy, "cfg", None), "data", None), "path", None)
    if data and Path(data).is_dir():
        from geomola.data.dataset import open_dataset

        spec = {c.name: c for c in open_dataset(data).manifest.cameras}.get(settings["camera"])
        if spec is not None:
            settings["height"], settings["width"] = int(spec.height), int(spec.width)
    return settings


# ---------------------------------------------------------------------- episodes
@dataclass
class EpisodeOutcome:
    """What one closed-loop episode reached."""

    seed: int
    max_reward: int
    final_reward: int
    steps: int
    policy_calls: int
    seconds: float
    video: str | None = None

    @property
    def success(self) -> bool:
        """Reward 4 was reached."""
        return self.max_reward >= SUCCESS_REWARD


@dataclass
class RolloutSummary:
    """Outcomes of a rollout run and their figures."""

    task: str
    policy: str
    max_steps: int
    episodes: list[EpisodeOutcome] = field(default_factory=list)
    seconds: float = 0.0

    @property
    def success_rate(self) -> float:
        """Fraction of episodes that reached reward 4."""
        return success_rate(e.max_reward for e in self.episodes)

    @property
    def successes(self) -> int:
        """Number of episodes that reached reward 4."""
        return sum(e.success for e in self.episodes)

    @property
    def stages(self) -> dict[int, int]:
        """Episodes per best reward stage 0-4."""
        return stage_counts(e.max_reward for e in self.episodes)

    def success_interval(self, z: float = 1.96) -> tuple[float, float]:
        """Wilson interval of the success rate (95 % by default)."""
        return wilson_interval(self.successes, len(self.episodes), z)

    def at_least(self, stage: int) -> float:
        """Fraction of episodes whose best stage is at least `stage` (2 = lifted by the right arm)."""
        return sum(e.max_reward >= stage for e in self.episodes) / max(1, len(self.episodes))

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready figures and per-episode outcomes."""
        n = len(self.episodes)
        return {
            "task": self.task,
            "policy": self.policy,
            "episodes": n,
            "max_steps": self.max_steps,
            "success_rate": self.success_rate,
            "successes": self.successes,
            "success_wilson_95": list(self.success_interval()),
            "stages": {str(k): v for k, v in self.stages.items()},
            "stage_at_least": {str(k): self.at_least(k) for k in STAGES[1:]},
            "mean_max_reward": float(np.mean([e.max_reward for e in self.episodes])) if n else 0.0,
            "seconds": self.seconds,
            "per_episode": [{**asdict(e), "success": e.success} for e in self.episodes],
        }

    def save(self, path: str | Path) -> Path:
        """Write `to_dict` as JSON atomically."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.name}.tmp")
        tmp.write_text(json.dumps(self.to_dict(), indent=2))
        os.replace(tmp, path)
        return path


def write_video(path: Path, frames: list[np.ndarray], fps: int) -> Path:
    """Write RGB frames as an MP4 (imageio-ffmpeg) or a GIF, chosen by the suffix, atomically."""
    import imageio.v2 as imageio

    fmt = path.suffix.lstrip(".").lower()
    if fmt not in VIDEO_FORMATS:
        raise ConfigError(f"{path}: video format must be one of {VIDEO_FORMATS}")
    if fmt == "mp4":
        try:
            import imageio_ffmpeg  # noqa: F401
        except ImportError:
            raise ConfigError(
                f"{path}: MP4 needs imageio-ffmpeg (pip install imageio-ffmpeg); or use --video-format gif"
            ) from None
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".tmp-{path.name}")
    if fmt == "gif":
        imageio.mimsave(tmp, frames, format="GIF", duration=1000.0 / fps, loop=0)
    else:
        imageio.mimsave(tmp, frames, format="FFMPEG", fps=fps, macro_block_size=1)
    os.replace(tmp, path)
    return path


def run_episode(
    env: AlohaSimEnv,
    policy: ClosedLoopPolicy,
    seed: int,
    instruction: str | None = None,
    max_steps: int = DEFAULT_MAX_STEPS,
    execution: Execution = Execution(),
    video: Path | None = None,
    video_fps: int = 25,
) -> EpisodeOutcome:
    """One closed-loop episode from `seed` until reward 4 or `max_steps` control steps (module doc)."""
    t0 = time.perf_counter()
    instruction = env.spec.instruction if instruction is None else instruction
    env.reset(seed)
    if hasattr(policy, "reset"):
        policy.reset()
    rays, frames = RayCache(), []
    stride = max(1, round(50 / video_fps))
    current = env.mocap_target()
    best = final = calls = 0

    def after_step(reward: int) -> bool:
        nonlocal best, final
        final, best = reward, max(best, reward)
        if video is not None and env.steps % stride == 0:
            frames.append(env.render()[0])
        return best >= SUCCESS_REWARD or env.steps >= max_steps

    while env.steps < max_steps and best < SUCCESS_REWARD:
        obs = observe(env, instruction, rays)
        if video is not None and not frames:
            frames.append(obs["rgb"][env.camera])
        predicted = execution.commands(as_targets(policy.act(obs), n_arms=current.shape[0]))
        calls += 1
        current = execute(env, current, predicted, execution, after_step)
    path = None
    if video is not None:
        path = str(write_video(video, frames, video_fps))
    return EpisodeOutcome(
        seed=seed,
        max_reward=int(best),
        final_reward=int(final),
        steps=int(env.steps),
        policy_calls=calls,
        seconds=time.perf_counter() - t0,
        video=path,
    )


def rollout(
    policy: ClosedLoopPolicy,
    task: str = "transfer-cube",
    episodes: int = 10,
    seed: int = DEFAULT_SEED,
    camera: str = "top",
    height: int = 240,
    width: int = 320,
    max_steps: int = DEFAULT_MAX_STEPS,
    execution: Execution = Execution(),
    video_dir: str | Path | None = None,
    video_format: str = "mp4",
    instruction: str | None = None,
    policy_name: str = "policy",
    on_episode: Callable[[EpisodeOutcome], None] | None = None,
    env: AlohaSimEnv | None = None,
) -> RolloutSummary:
    """Roll `policy` out on `episodes` episodes with seeds seed, seed+1, ...; optional video per episode.

    `env`: an open AlohaSimEnv of `task` to reuse (its camera and size win); default: one made here.
    """
    task_spec(task)
    if episodes <= 0:
        raise ConfigError(f"--episodes: must be positive, got {episodes}")
    if max_steps <= 0:
        raise ConfigError(f"--max-steps: must be positive, got {max_steps}")
    if video_format not in VIDEO_FORMATS:
        raise ConfigError(f"--video-format: one of {VIDEO_FORMATS}, got {video_format!r}")
    summary = RolloutSummary(task=task, policy=policy_name, max_steps=max_steps)
    t0 = time.perf_counter()
    own = env is None
    if env is None:
        env = AlohaSimEnv(task, camera=camera, height=height, width=width)
    elif env.spec.name != task:
        raise ConfigError(f"rollout: env runs {env.spec.name!r}, asked for task {task!r}")
    try:
        for i in range(episodes):
            video = None if video_dir is None else Path(video_dir) / f"episode_{i:03d}_seed{seed + i}.{video_format}"
            outcome = run_episode(env, policy, seed + i, instruction, max_steps, execution, video)
            summary.episodes.append(outcome)
            if on_episode is not None:
                on_episode(outcome)
    finally:
        if own:
            env.close()
    summary.seconds = time.perf_counter() - t0
    return summary
