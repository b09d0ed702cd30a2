"""Facts of the LeRobotDataset layouts (v2.1 and v3.0) and the feature names GeoMoLa uses in them.

LeRobot v3.0: `meta/info.json` (features, fps, path templates), `meta/stats.json`,
`meta/tasks.parquet` (index: task text, column task_index), `meta/episodes/chunk-C/file-F.parquet`
(one row per episode: length, tasks, where its frames and video segments lie), frames in
`data/chunk-C/file-F.parquet`, one mp4 per camera and file in `videos/KEY/chunk-C/file-F.mp4`
holding several episodes one after the other. v2.1 keeps one parquet and one mp4 per episode
(`data/chunk-C/episode_E.parquet`, `videos/chunk-C/KEY/episode_E.mp4`) and JSON-lines metadata
(`meta/episodes.jsonl`, `meta/tasks.jsonl`). Feature names must not contain '/'.

GeoMoLa's own features keep the whole dataset contract, so an export converts back exactly:
`observation.images.CAM` (video), `observation.pointmap.CAM` (H, W, 3 float32 world xyz, NaN
invalid), `observation.intrinsics.CAM` / `observation.extrinsics.CAM` (per frame, OpenCV,
camera-to-world), `observation.state` (n_arms x [xyz, quat xyzw, gripper] flattened),
`observation.gripper_raw`, `observation.joints`, `observation.extras.NAME`, and `action` (the
next frame's state; the last frame repeats its own). info.json's `geomola` key holds the
manifest's layout; the episodes table's `geomola/record` column each episode's record.
"""

from __future__ import annotations

import json
from pathlib import Path

from geomola.errors import InputError

CODEBASE_VERSION = "v3.0"
CHUNKS_SIZE = 1000
INFO_PATH = "meta/info.json"
STATS_PATH = "meta/stats.json"
TASKS_PATH = "meta/tasks.parquet"
EPISODES_DIR = "meta/episodes"
CHUNK_FILE = "chunk-{chunk_index:03d}/file-{file_index:03d}"
DATA_PATH = "data/" + CHUNK_FILE + ".parquet"
VIDEO_PATH = "videos/{video_key}/" + CHUNK_FILE + ".mp4"
EPISODES_PATH = EPISODES_DIR + "/" + CHUNK_FILE + ".parquet"
LEGACY_EPISODES = "meta/episodes.jsonl"
LEGACY_TASKS = "meta/tasks.jsonl"

INDEX_FEATURES = {
    "timestamp": {"dtype": "float32", "shape": [1], "names": None},
    "frame_index": {"dtype": "int64", "shape": [1], "names": None},
    "episode_index": {"dtype": "int64", "shape": [1], "names": None},
    "index": {"dtype": "int64", "shape": [1], "names": None},
    "task_index": {"dtype": "int64", "shape": [1], "names": None},
}

IMAGES = "observation.images."
POINTMAP = "observation.pointmap."
INTRINSICS = "observation.intrinsics."
EXTRINSICS = "observation.extrinsics."
STATE = "observation.state"
GRIPPER_RAW = "observation.gripper_raw"
JOINTS = "observation.joints"
EXTRAS = "observation.extras."
ACTION = "action"
RECORD_COLUMN = "geomola/record"
LANG_COLUMN = "geomola/lang_embedding"


def chunk_file(file_index: int) -> dict[str, int]:
    """The {chunk_index, file_index} of the n-th file of a kind (CHUNKS_SIZE files per chunk)."""
    return {"chunk_index": file_index // CHUNKS_SIZE, "file_index": file_index % CHUNKS_SIZE}


def state_names(n_arms: int) -> list[str]:
    """Names of the entries of `observation.state` and `action`."""
    return [f"arm{a}.{k}" for a in range(n_arms) for k in ("x", "y", "z", "qx", "qy", "qz", "qw", "gripper")]


def read_info(root: Path) -> dict:
    """meta/info.json of a LeRobot dataset, checked for the keys every reader needs."""
    path = Path(root) / INFO_PATH
    if not path.is_file():
        raise InputError(root, f"not a LeRobot dataset: {INFO_PATH} is missing")
    try:
        info = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise InputError(path, f"is not readable JSON ({exc})") from None
    for key in ("codebase_version", "fps", "features", "data_path"):
        if key not in info:
            raise InputError(path, f"lacks the key {key!r}")
    version = str(info["codebase_version"])
    if not version.startswith(("v2.", "v3.")):
        raise InputError(path, f"codebase_version {version!r} is not supported (v2.x and v3.x are)")
    return info
