"""`geomola view`: one episode as a rerun recording (.rrd), written to a file, no display needed.

Per frame, on the timelines `frame` (sequence) and `time` (seconds at the dataset's fps): every
camera's coloured points under world/points/CAM, each camera as a posed pinhole with its RGB image
under world/cameras/CAM/image, the end-effector of each arm (world/ee/armA/current, coloured by
gripper: green open, red closed) and its gripper value (gripper/armA). Static: the whole path of each
arm with its keyposes marked and the instruction. Optional: a policy's predicted next keyposes
beside the true ones (world/ee/armA/predicted, .../target, prediction_error_mm/armA) and the
motion-latent code tuple per frame (latents/codes, latents/position_J). Needs the `viz` extra (rerun-sdk).
"""

from __future__ import annotations

import shutil
import subprocess
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from geomola.data.dataset import Dataset, Episode
from geomola.errors import ConfigError, InputError
from geomola.eval.scene_points import PointFilter, camera_views, depth_cameras, ee_positions, scene_points

OPEN_COLOUR, CLOSED_COLOUR = (40, 200, 60), (220, 40, 40)
PATH_COLOUR, KEYPOSE_COLOUR = (250, 200, 20), (255, 120, 0)
PREDICTED_COLOUR, TARGET_COLOUR = (60, 140, 255), (255, 255, 255)


@dataclass(frozen=True)
class KeyposePrediction:
    """A policy's trajectory predicted at `frame` towards the next keypose `target_frame`.

    positions (h, n_arms, 3) metres and gripper (h, n_arms) open-probability, as `Policy.act`
    returns them; `true_positions` (n_arms, 3) is the end-effector at `target_frame`.
    """

    frame: int
    target_frame: int
    positions: np.ndarray
    gripper: np.ndarray
    true_positions: np.ndarray

    @property
    def error_mm(self) -> np.ndarray:
        """Distance (n_arms,) in mm of the predicted final position to the true next keypose."""
        return np.linalg.norm(self.positions[-1] - self.true_positions, axis=-1) * 1000.0


def _rerun() -> Any:
    """The rerun module, or a clear error naming the extra that installs it."""
    try:
        import rerun
    except ImportError as exc:
        raise ConfigError(f"rerun-sdk is needed to write .rrd recordings ({exc}): pip install 'geomola[viz]'") from None
    return rerun


def query_frames(episode: Episode) -> list[tuple[int, int]]:
    """(frame, next keypose) pairs where a keypose policy is asked: the start and every keypose but the last."""
    keys = sorted({int(k) for k in episode.keyposes})
    pairs, frame = [], 0
    for k in keys:
        if k > frame:
            pairs.append((frame, k))
            frame = k
    return pairs


def dataset_observation(episode: Episode, frame: int, cameras: Sequence[str]) -> dict[str, Any]:
    """The observation `Policy.act` reads, taken from a stored frame: views, ee_state, instruction."""
    obs: dict[str, Any] = {
        f"{cam}/{field}": episode.get(f"{cam}/{field}", frame) for cam in cameras for field in ("rgb", "pointmap")
    }
    obs["ee_state"] = episode.get("ee_state", frame)
    obs["instruction"] = episode.instructions[0] if episode.instructions else ""
    if episode.lang_embedding is not None:
        obs["lang_embedding"] = episode.lang_embedding
    return obs


def predict_keyposes(policy: Any, episode: Episode) -> list[KeyposePrediction]:
    """Run a trained policy (`geomola.Policy`) at each query frame of `episode`, keypose history in order."""
    policy.reset()
    pose = ee_positions(episode)
    out = []
    for frame, target in query_frames(episode):
        act = policy.act(dataset_observation(episode, frame, policy.cameras))
        out.append(
            KeyposePrediction(
                frame,
                target,
                np.asarray(act["position"], np.float64),
                np.asarray(act["gripper"], np.float64),
                pose[target],
            )
        )
    return out


def _set_frame(rec: Any, rr: Any, frame: int, fps: float) -> None:
    """Point both timelines at `frame`."""
    rec.set_time("frame", sequence=int(frame))
    rec.set_time("time", duration=float(frame) / fps)


def _log_static(rec: Any, rr: Any, episode: Episode) -> None:
    """World axes, the instruction, and each arm's whole path with its keyposes."""
    rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
    text = f"task: {episode.task}\n\n" + "\n".join(f"- {i}" for i in episode.instructions)
    rec.log("instruction", rr.TextDocument(text, media_type=rr.MediaType.MARKDOWN), static=True)
    pose = ee_positions(episode)
    keys = [int(k) for k in episode.keyposes]
    for arm in range(pose.shape[1]):
        rec.log(
            f"world/ee/arm{arm}/path", rr.LineStrips3D([pose[:, arm]], colors=[PATH_COLOUR], radii=0.002), static=True
        )
        if keys:
            rec.log(
                f"world/ee/arm{arm}/keyposes",
                rr.Points3D(
                    pose[keys, arm],
                    colors=[KEYPOSE_COLOUR],
                    radii=0.01,
                    labels=[f"key {i}: t={k}" for i, k in enumerate(keys)],
                ),
                static=True,
            )


def _log_frame(
    rec: Any,
    rr: Any,
    episode: Episode,
    frame: int,
    cams: Sequence[str],
    max_points: int | None,
    point_filter: PointFilter | None,
) -> None:
    """Points, posed pinholes and images, end-effector and gripper of one frame."""
    for view in camera_views(episode, frame):
        path = f"world/cameras/{view.name}"
        rec.log(path, rr.Transform3D(translation=view.c2w[:3, 3], mat3x3=view.c2w[:3, :3]))
        rec.log(
            f"{path}/image",
            rr.Pinhole(
                image_from_camera=view.K,
                resolution=[view.width, view.height],
                camera_xyz=rr.ViewCoordinates.RDF,
                image_plane_distance=0.1,
            ),
        )
        rec.log(f"{path}/image", rr.Image(episode.rgb(view.name, frame)))
    for cam in cams:
        xyz, rgb = scene_points(episode, frame, [cam], max_points, point_filter)
        rec.log(f"world/points/{cam}", rr.Points3D(xyz, colors=rgb, radii=0.003))
    pose = episode.get("ee_pose", frame)
    grip = episode.get("gripper", frame).reshape(-1)
    for arm in range(pose.shape[0]):
        colour = OPEN_COLOUR if grip[arm] >= 0.5 else CLOSED_COLOUR
        rec.log(f"world/ee/arm{arm}/current", rr.Points3D(pose[arm : arm + 1, :3], colors=[colour], radii=0.015))
        rec.log(f"gripper/arm{arm}", rr.Scalars(float(grip[arm])))


def _log_prediction(rec: Any, rr: Any, p: KeyposePrediction) -> None:
    """A predicted trajectory, its final keypose and the true one, and the distance between them."""
    err = p.error_mm
    for arm in range(p.positions.shape[1]):
        rec.log(
            f"world/ee/arm{arm}/predicted",
            rr.LineStrips3D(
                [p.positions[:, arm]], colors=[PREDICTED_COLOUR], radii=0.003, labels=[f"predicted at t={p.frame}"]
            ),
        )
        rec.log(
            f"world/ee/arm{arm}/predicted_keypose",
            rr.Points3D(p.positions[-1:, arm], colors=[PREDICTED_COLOUR], radii=0.012),
        )
        rec.log(
            f"world/ee/arm{arm}/target",
            rr.Points3D(
                p.true_positions[arm : arm + 1],
                colors=[TARGET_COLOUR],
                radii=0.012,
                labels=[f"true key t={p.target_frame}"],
            ),
        )
        rec.log(f"prediction_error_mm/arm{arm}", rr.Scalars(float(err[arm])))


def _log_codes(rec: Any, rr: Any, codes: np.ndarray) -> None:
    """The code tuple of one frame: as text and one scalar per position."""
    rec.log("latents/codes", rr.TextLog("[" + ",".join(str(int(c)) for c in codes) + "]"))
    for j, c in enumerate(codes):
        rec.log(f"latents/position_{j}", rr.Scalars(float(c)))


def recorded_frames(episode: Episode, every: int = 1, predictions: Sequence[KeyposePrediction] = ()) -> list[int]:
    """The frames a recording logs: every k-th one, plus every keypose and every prediction frame."""
    return sorted(
        set(range(0, episode.length, every)) | {int(k) for k in episode.keyposes} | {p.frame for p in predictions}
    )


def write_recording(
    ds: Dataset,
    episode: int,
    out: str | Path,
    *,
    cameras: Sequence[str] | None = None,
    max_points: int | None = None,
    every: int = 1,
    point_filter: PointFilter | None = None,
    predictions: Sequence[KeyposePrediction] = (),
    codes: np.ndarray | None = None,
    progress: Any = None,
) -> Path:
    """Write the recording of `episode` to `out` (.rrd), atomically; returns its path.

    max_points: at most this many points per camera and frame (uniform subsample); every: log every
    k-th frame only (keyposes and prediction frames are always kept); codes: (length, n_s) per frame.
    """
    rr = _rerun()
    if every < 1:
        raise ConfigError(f"--every must be >= 1, got {every}")
    ep = ds.episode(episode)
    cams = depth_cameras(ep, cameras)
    if codes is not None and len(codes) != ep.length:
        raise InputError(None, f"codes for {len(codes)} frames given for episode {episode} of {ep.length} frames")
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.tmp")
    rec = rr.RecordingStream("geomola", recording_id=f"{ds.path.name}-episode-{episode}")
    rec.save(tmp)
    try:
        rr.set_log_time_enabled(False, recording=rec)
        _log_static(rec, rr, ep)
        by_frame = {p.frame: p for p in predictions}
        fps = float(ds.manifest.fps)
        for t in recorded_frames(ep, every, predictions):
            _set_frame(rec, rr, t, fps)
            _log_frame(rec, rr, ep, t, cams, max_points, point_filter)
            if t in by_frame:
                _log_prediction(rec, rr, by_frame[t])
            if codes is not None:
                _log_codes(rec, rr, codes[t])
            if progress is not None:
                progress(1)
        rec.flush()
    except BaseException:  # no half-written recording left behind, whatever stopped it
        rec.disconnect()
        tmp.unlink(missing_ok=True)
        raise
    rec.disconnect()
    tmp.replace(out)
    return out


def spawn_viewer(path: str | Path) -> subprocess.Popen:
    """Open the recording in the rerun viewer (installed with rerun-sdk as the `rerun` command)."""
    exe = shutil.which("rerun")
    if exe is None:
        raise ConfigError(
            "no rerun viewer found on PATH (it comes with rerun-sdk: pip install 'geomola[viz]'); "
            f"open {path} on a machine that has one"
        )
    return subprocess.Popen([exe, str(path)])


def recording_contents(path: str | Path) -> dict[str, dict[str, Any]]:
    """What an .rrd holds, read back with rerun's chunk API: per entity path, its frames and columns.

    Returns {entity: {"static": bool, "frames": sorted frame numbers, "columns": {name: [values...]}}},
    values in row order (for the tests and for a person checking a recording without a viewer).
    """
    _rerun()
    from rerun.chunk import RrdReader

    path = Path(path)
    if not path.is_file():
        raise InputError(path, "no such recording")
    out: dict[str, dict[str, Any]] = {}
    for chunk in RrdReader(path).store().stream().to_chunks():
        if chunk.entity_path.startswith("/__"):
            continue
        batch = chunk.to_record_batch()
        entry = out.setdefault(chunk.entity_path.lstrip("/"), {"static": chunk.is_static, "frames": [], "columns": {}})
        names = [n for n in batch.schema.names if n not in ("rerun.controls.RowId", "log_time", "time", "frame")]
        if "frame" in batch.schema.names:
            entry["frames"] += [int(v) for v in batch.column("frame").to_pylist()]
        for name in names:
            entry["columns"].setdefault(name, []).extend(batch.column(name).to_pylist())
    return out
