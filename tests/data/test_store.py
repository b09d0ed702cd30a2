"""The shard store: round trips, random access, rollback, and the zarr v3 files it writes."""

from __future__ import annotations

import numpy as np
import pytest
import zarr

from geomola.data.frames import CameraFrame, EpisodeMeta, Frame
from geomola.data.store import FrameEncoder, ShardReader, ShardWriter
from geomola.errors import InputError
from geomola.schemas.models import CameraSpec

CAMS = [CameraSpec(name="front", height=4, width=5), CameraSpec(name="rgbonly", height=3, width=3, has_depth=False)]


def _frame(t: int) -> Frame:
    rgb = np.full((4, 5, 3), t, np.uint8)
    pm = np.full((4, 5, 3), 0.5 * t, np.float32)
    pm[0, 0] = np.nan
    cams = {
        "front": CameraFrame(rgb=rgb, intrinsics=np.eye(3), extrinsics=np.eye(4), pointmap=pm),
        "rgbonly": CameraFrame(rgb=np.full((3, 3, 3), 200 - t, np.uint8), intrinsics=np.eye(3), extrinsics=np.eye(4)),
    }
    return Frame(
        cameras=cams,
        ee_pose=np.array([[t, 0, 0, 0, 0, 0, 1.0]]),
        gripper=np.array([1.0]),
        gripper_raw=np.array([0.04]),
        joints=np.arange(7.0) + t,
        extras={"flag": np.array([t % 2])},
    )


def _writer(path, block=4):
    enc = FrameEncoder(CAMS, n_arms=1, joint_dim=7, extras={"flag": (1,)})
    return ShardWriter(path, 0, enc, block=block), enc


def _encoded(enc, frames, source="src"):
    return [enc.encode(_frame(t), source, t) for t in frames]


def test_round_trip_and_random_access(tmp_path):
    writer, enc = _writer(tmp_path / "s.zarr")
    writer.add_episode(EpisodeMeta(source_path="a", task="t", length=6, keyposes=[2, 5]), _encoded(enc, range(6)))
    writer.add_episode(EpisodeMeta(source_path="b", task="t", length=3), _encoded(enc, range(10, 13)))
    meta = writer.close()
    assert meta.num_frames == 9 and [r.frame_start for r in meta.episodes] == [0, 6]
    reader = ShardReader(tmp_path / "s.zarr")
    rgb = reader.read("cameras/front/rgb", slice(None))
    assert rgb.shape == (9, 4, 5, 3) and list(rgb[:, 0, 0, 0]) == [0, 1, 2, 3, 4, 5, 10, 11, 12]
    assert reader.read("cameras/front/pointmap", [7])[0, 1, 1, 0] == pytest.approx(5.5)
    assert np.isnan(reader.read("cameras/front/pointmap", 3)[0, 0, 0])
    assert reader.read("cameras/rgbonly/rgb", np.array([2, 8]))[:, 0, 0, 0].tolist() == [198, 188]
    assert not reader.has("cameras/rgbonly/pointmap")
    # plain zarr opens the same arrays: the files are standard zarr v3 shards
    arr = zarr.open_array(str(tmp_path / "s.zarr" / "cameras" / "front" / "rgb"), mode="r")
    assert arr.shards == (4, 4, 5, 3) and arr.chunks == (1, 4, 5, 3)
    np.testing.assert_array_equal(arr[:], rgb)


def test_rollback_into_a_written_block(tmp_path):
    writer, enc = _writer(tmp_path / "s.zarr", block=4)
    writer.add_episode(EpisodeMeta(source_path="a", task="t", length=3), _encoded(enc, range(3)))
    mark = writer.mark()

    def failing():
        yield from _encoded(enc, range(50, 56))  # crosses two block boundaries
        raise InputError("bad", "broken frame")

    with pytest.raises(InputError):
        writer.add_episode(EpisodeMeta(source_path="bad", task="t", length=7), failing())
    writer.rollback(mark)
    writer.add_episode(EpisodeMeta(source_path="c", task="t", length=5), _encoded(enc, range(20, 25)))
    meta = writer.close()
    assert [r.source_path for r in meta.episodes] == ["a", "c"] and meta.num_frames == 8
    reader = ShardReader(tmp_path / "s.zarr")
    assert reader.read("cameras/front/rgb", slice(None))[:, 0, 0, 0].tolist() == [0, 1, 2, 20, 21, 22, 23, 24]
    assert reader.read("joints", slice(None))[:, 0].tolist() == [0, 1, 2, 20, 21, 22, 23, 24]


def test_wrong_shape_names_source_and_frame():
    enc = FrameEncoder(CAMS, n_arms=1, joint_dim=7, extras={"flag": (1,)})
    frame = _frame(0)
    frame.cameras["front"].rgb = np.zeros((4, 6, 3), np.uint8)
    with pytest.raises(InputError, match=r"ep/7.*frame 3: cameras/front/rgb has shape \(4, 6, 3\)"):
        enc.encode(frame, "ep/7", 3)


def test_temporary_name_until_closed(tmp_path):
    writer, enc = _writer(tmp_path / "s.zarr")
    writer.add_episode(EpisodeMeta(source_path="a", task="t", length=5), _encoded(enc, range(5)))
    assert not (tmp_path / "s.zarr").exists() and writer.tmp_path.exists()
    writer.abort()
    assert not writer.tmp_path.exists()
