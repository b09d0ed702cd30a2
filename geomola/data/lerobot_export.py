"""`geomola export lerobot OUT DEST`: a converted dataset as a LeRobotDataset v3.0 folder.

Frames go to parquet files, each camera's RGB to mp4 files (lossless by default), and every
array of the dataset contract that LeRobot has no slot for (pointmaps, per-frame intrinsics and
extrinsics, raw gripper values, extras, episode records) to GeoMoLa features and columns named in
`lerobot_format`, so `geomola convert lerobot DEST OUT2` gives the same arrays back. The folder
is written under a temporary name and renamed into place when complete.
"""

from __future__ import annotations

import json
import os
import shutil
import uuid
from collections.abc import Callable
from pathlib import Path

import numpy as np

from geomola.data import lerobot_format as lf
from geomola.data.arrow_columns import arrow, arrow_column
from geomola.data.dataset import Dataset, open_dataset
from geomola.data.video import Mp4Writer, codec_info
from geomola.errors import ConfigError, InputError

ROW_GROUP_FRAMES = 8  # frames per parquet row group: a reader decoding a few frames decompresses few others
BLOCK_FRAMES = 32  # frames read from the store and written at once: memory stays flat however long an episode


class _Stats:
    """Running min, max, mean and std of one feature over frames (per entry, or per channel)."""

    def __init__(self, per_channel: bool = False):
        self.per_channel = per_channel
        self.n = self.s = self.s2 = self.lo = self.hi = None

    def add(self, values: np.ndarray) -> None:
        x = np.asarray(values, np.float64)
        if self.per_channel:  # images and pointmaps: one value per channel, finite entries only
            x = x.reshape(-1, x.shape[-1])
        finite = np.isfinite(x)
        z = np.where(finite, x, 0.0)
        n, s, s2 = finite.sum(0), z.sum(0), (z * z).sum(0)
        lo, hi = np.where(finite, x, np.inf).min(0), np.where(finite, x, -np.inf).max(0)
        if self.n is None:
            self.n, self.s, self.s2, self.lo, self.hi = n, s, s2, lo, hi
        else:
            self.n, self.s, self.s2 = self.n + n, self.s + s, self.s2 + s2
            self.lo, self.hi = np.minimum(self.lo, lo), np.maximum(self.hi, hi)

    def result(self, scale: float = 1.0, image: bool = False) -> dict:
        n = np.maximum(self.n, 1)
        mean = self.s / n
        std = np.sqrt(np.maximum(self.s2 / n - mean**2, 0.0))
        shape = (-1, 1, 1) if image else np.shape(mean)
        out = {
            k: (np.asarray(v) * scale).reshape(shape).tolist()
            for k, v in (("min", self.lo), ("max", self.hi), ("mean", mean), ("std", std))
        }
        out["count"] = [int(np.max(self.n))]
        return out


def _features(ds: Dataset, codec: str) -> dict:
    """The info.json features of an export of `ds`."""
    m = ds.manifest
    name, pix_fmt = codec_info(codec)
    feats: dict = {}
    for cam in m.cameras:
        feats[lf.IMAGES + cam.name] = {
            "dtype": "video",
            "shape": [cam.height, cam.width, 3],
            "names": ["height", "width", "channels"],
            "info": {
                "video.height": cam.height,
                "video.width": cam.width,
                "video.codec": name,
                "video.pix_fmt": pix_fmt,
                "video.is_depth_map": False,
                "video.fps": m.fps,
                "video.channels": 3,
                "has_audio": False,
            },
        }
        if cam.has_depth:
            feats[lf.POINTMAP + cam.name] = {
                "dtype": "float32",
                "shape": [cam.height, cam.width, 3],
                "names": ["height", "width", "xyz"],
            }
        feats[lf.INTRINSICS + cam.name] = {"dtype": "float32", "shape": [3, 3], "names": None}
        feats[lf.EXTRINSICS + cam.name] = {"dtype": "float32", "shape": [4, 4], "names": None}
    names = lf.state_names(m.n_arms)
    feats[lf.STATE] = {"dtype": "float32", "shape": [len(names)], "names": names}
    feats[lf.GRIPPER_RAW] = {"dtype": "float32", "shape": [m.n_arms], "names": [f"arm{a}" for a in range(m.n_arms)]}
    if m.joint_dim:
        feats[lf.JOINTS] = {"dtype": "float32", "shape": [m.joint_dim], "names": None}
    for extra, shape in m.extras.items():
        feats[lf.EXTRAS + extra] = {"dtype": "float32", "shape": list(shape), "names": None}
    feats[lf.ACTION] = {"dtype": "float32", "shape": [len(names)], "names": names}
    feats.update(lf.INDEX_FEATURES)
    return feats


def _episode_task(ds: Dataset, index: int) -> str:
    """LeRobot's task of an episode: its first instruction, else its task name."""
    rec = ds.episodes[index]
    return rec.instructions[0] if rec.instructions else rec.task


def export_lerobot(
    out: str | Path,
    dest: str | Path,
    codec: str = "lossless",
    episodes_per_file: int = 100,
    progress: Callable[[int], None] | None = None,
) -> dict:
    """Write the dataset at `out` as a LeRobotDataset v3.0 at `dest` (which must not exist); returns info.json."""
    pa, pq, pd = arrow()
    codec_info(codec)
    if episodes_per_file < 1:
        raise ConfigError(f"--episodes-per-file must be at least 1, got {episodes_per_file}")
    ds = open_dataset(out)
    dest = Path(dest)
    if dest.exists():
        raise InputError(dest, "already exists; choose a new folder for the LeRobot dataset")
    tmp = dest.with_name(f"{dest.name}.tmp-{uuid.uuid4().hex[:8]}")
    tmp.mkdir(parents=True)
    try:
        info = _write(ds, tmp, codec, episodes_per_file, progress or (lambda n: None), pa, pq, pd)
        os.replace(tmp, dest)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return info


def _write(ds: Dataset, root: Path, codec: str, per_file: int, progress, pa, pq, pd) -> dict:
    """Write every file of the export into `root`."""
    m = ds.manifest
    feats = _features(ds, codec)
    tasks = list(dict.fromkeys(_episode_task(ds, i) for i in range(len(ds))))
    task_index = {t: i for i, t in enumerate(tasks)}
    stats = {k: _Stats(per_channel=k.startswith((lf.IMAGES, lf.POINTMAP))) for k, f in feats.items()}
    episodes_rows: list[dict] = []
    global_index = 0
    n_files = (len(ds) + per_file - 1) // per_file
    for f in range(n_files):
        where = lf.chunk_file(f)
        data_path = root / lf.DATA_PATH.format(**where)
        data_path.parent.mkdir(parents=True, exist_ok=True)
        videos = {}
        for cam in m.cameras:
            path = root / lf.VIDEO_PATH.format(video_key=lf.IMAGES + cam.name, **where)
            path.parent.mkdir(parents=True, exist_ok=True)
            videos[cam.name] = Mp4Writer(path, m.fps, (cam.height, cam.width), codec)
        writer, file_frames = None, 0
        try:
            for e in range(f * per_file, min(len(ds), (f + 1) * per_file)):
                ep = ds.episode(e)
                task = _episode_task(ds, e)
                state = ep.get("ee_state").reshape(ep.length, -1).astype(np.float32)
                for lo in range(0, ep.length, BLOCK_FRAMES):
                    frames = slice(lo, min(ep.length, lo + BLOCK_FRAMES))
                    columns, rgb = _block_columns(ds, ep, frames, state, global_index, task_index[task])
                    for key, values in columns.items():
                        if key in stats:
                            stats[key].add(values)
                    table = pa.table({k: arrow_column(v) for k, v in columns.items()})
                    writer = writer or pq.ParquetWriter(data_path, table.schema)
                    writer.write_table(table, row_group_size=ROW_GROUP_FRAMES)
                    for cam, images in rgb.items():
                        stats[lf.IMAGES + cam].add(images)
                        videos[cam].write(images)
                row = {
                    "episode_index": e,
                    "tasks": [task],
                    "length": ep.length,
                    "data/chunk_index": where["chunk_index"],
                    "data/file_index": where["file_index"],
                    "dataset_from_index": global_index,
                    "dataset_to_index": global_index + ep.length,
                }
                for cam in m.cameras:
                    key = lf.IMAGES + cam.name
                    row.update(
                        {
                            f"videos/{key}/chunk_index": where["chunk_index"],
                            f"videos/{key}/file_index": where["file_index"],
                            f"videos/{key}/from_timestamp": file_frames / m.fps,
                            f"videos/{key}/to_timestamp": (file_frames + ep.length) / m.fps,
                        }
                    )
                row.update(
                    {
                        "meta/episodes/chunk_index": 0,
                        "meta/episodes/file_index": 0,
                        lf.RECORD_COLUMN: json.dumps(_record(ep)),
                        lf.LANG_COLUMN: None
                        if ep.lang_embedding is None
                        else np.asarray(ep.lang_embedding, np.float32).tolist(),
                    }
                )
                episodes_rows.append(row)
                global_index += ep.length
                file_frames += ep.length
                progress(1)
        finally:
            if writer is not None:
                writer.close()
            for video in videos.values():
                video.close()
    _write_episodes(root, episodes_rows, pa, pq)
    tasks_path = root / lf.TASKS_PATH
    pd.DataFrame({"task_index": list(range(len(tasks)))}, index=pd.Index(tasks, name="task")).to_parquet(tasks_path)
    out_stats = {}
    for key, st in stats.items():
        if st.n is None:
            continue
        image = key.startswith(lf.IMAGES)
        out_stats[key] = st.result(scale=1 / 255 if image else 1.0, image=image)
    (root / lf.STATS_PATH).write_text(json.dumps(out_stats))
    info = {
        "codebase_version": lf.CODEBASE_VERSION,
        "robot_type": m.source,
        "total_episodes": len(ds),
        "total_frames": global_index,
        "total_tasks": len(tasks),
        "chunks_size": lf.CHUNKS_SIZE,
        "data_files_size_in_mb": 100,
        "video_files_size_in_mb": 200,
        "fps": m.fps,
        "splits": {"train": f"0:{len(ds)}"},
        "data_path": lf.DATA_PATH,
        "video_path": lf.VIDEO_PATH,
        "features": feats,
        "geomola": {
            "format": 1,
            "manifest": m.model_dump(
                mode="json",
                include={
                    "source",
                    "created_by",
                    "conventions",
                    "fps",
                    "n_arms",
                    "joint_dim",
                    "cameras",
                    "keypose_method",
                    "conversion",
                    "extras",
                    "schema_version",
                },
            ),
            "action": "the next frame's observation.state (the last frame repeats its own)",
        },
    }
    (root / lf.INFO_PATH).write_text(json.dumps(info, indent=1))
    return info


def _record(ep) -> dict:
    """The episode record fields that LeRobot has no column for."""
    rec = ep.record
    return {
        "task": rec.task,
        "instructions": rec.instructions,
        "variation": rec.variation,
        "keyposes": rec.keyposes,
        "source_path": rec.source_path,
        "extra": rec.extra,
    }


def _block_columns(
    ds: Dataset, ep, frames: slice, state: np.ndarray, start: int, task: int
) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    """The parquet columns of frames `frames` of one episode, and their RGB per camera (for the videos).

    `state` is the whole episode's (T, n_arms * 8) state: a frame's action is the next frame's state.
    """
    m = ds.manifest
    lo, hi = frames.start, frames.stop
    cols: dict[str, np.ndarray] = {}
    rgb = {}
    for cam in m.cameras:
        rgb[cam.name] = ep.rgb(cam.name, frames)
        if cam.has_depth:
            cols[lf.POINTMAP + cam.name] = ep.pointmap(cam.name, frames).astype(np.float32)
        cols[lf.INTRINSICS + cam.name] = ep.intrinsics(cam.name, frames).astype(np.float32)
        cols[lf.EXTRINSICS + cam.name] = ep.extrinsics(cam.name, frames).astype(np.float32)
    cols[lf.STATE] = state[lo:hi]
    cols[lf.GRIPPER_RAW] = ep.get("gripper_raw", frames).astype(np.float32)
    if m.joint_dim:
        cols[lf.JOINTS] = ep.get("joints", frames).astype(np.float32)
    for extra in m.extras:
        cols[lf.EXTRAS + extra] = ep.get(f"extras/{extra}", frames).astype(np.float32)
    cols[lf.ACTION] = state[np.minimum(np.arange(lo, hi) + 1, len(state) - 1)]
    t = np.arange(lo, hi)
    cols["timestamp"] = (t / m.fps).astype(np.float32)
    cols["frame_index"] = t.astype(np.int64)
    cols["episode_index"] = np.full(hi - lo, ep.index, np.int64)
    cols["index"] = (start + t).astype(np.int64)
    cols["task_index"] = np.full(hi - lo, task, np.int64)
    return cols, rgb


def _write_episodes(root: Path, rows: list[dict], pa, pq) -> None:
    """meta/episodes/chunk-000/file-000.parquet: one row per episode."""
    path = root / lf.EPISODES_PATH.format(chunk_index=0, file_index=0)
    path.parent.mkdir(parents=True, exist_ok=True)
    columns = {k: [r[k] for r in rows] for k in rows[0]}
    arrays = {}
    for k, v in columns.items():
        if k == lf.LANG_COLUMN:
            arrays[k] = pa.array(v, type=pa.list_(pa.float32()))
        elif k == "tasks":
            arrays[k] = pa.array(v, type=pa.list_(pa.string()))
        else:
            arrays[k] = pa.array(v)
    pq.write_table(pa.table(arrays), path)
