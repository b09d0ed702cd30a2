"""`convert --store depth`: depth kept with the cameras, pointmaps derived on read.

Known answers: the derived pointmap against the float32 back-projection of the source's own depth,
within the float16 rounding of the stored depth (z 2^-11 along each ray); the resized store
against a hand back-projection of what it stores; a third of the pointmap bytes; the same scene
statistics; and the refusals (a point-cloud source, a resume with the other choice).
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from typer.testing import CliRunner

import geomola
from geomola.cli.app import app
from geomola.data.summary import folder_size
from geomola.data.validate import validate_dataset
from geomola.errors import InputError
from geomola.geometry import backproject_np
from geomola.pipelines.aloha import AlohaSource
from geomola.pipelines.calvin import CalvinSource
from geomola.pipelines.driver import PLAN_NAME, ConvertOptions, _plan, convert
from geomola.pipelines.rlbench import RLBenchSource
from tests.fixtures.aloha_writer import write_aloha_dataset
from tests.fixtures.calvin_writer import write_calvin_split
from tests.fixtures.synthetic import SyntheticSource

F16_RELATIVE = 2.0**-11  # float16 rounding: at most half of its 2^-10 spacing, relative


def _convert(source, raw, out, **kw):
    convert(source, raw, out, ConvertOptions(show_progress=False, **kw))
    return geomola.open_dataset(out)


@pytest.fixture(scope="module")
def rlbench_depth(rlbench_sample, tmp_path_factory):
    return _convert(RLBenchSource(), rlbench_sample, tmp_path_factory.mktemp("rlb") / "depth", store="depth")


def _float32_truth(source, raw, episode: int, frames: list[int]) -> dict[int, np.ndarray]:
    """The source's own points at float32 (before any float16 storage), by frame."""
    item = source.discover(raw)[episode]
    opened = source.open_episode(item)
    decoded = source.decode_frames(opened.context, frames)
    return {t: f.cameras[next(iter(f.cameras))] for t, f in zip(frames, decoded)}


def test_real_rlbench_derived_pointmap_within_float16_depth_rounding(rlbench_depth, rlbench_sample):
    ep = rlbench_depth.episode(0)
    for t, cf in _float32_truth(RLBenchSource(), rlbench_sample, 0, [0, 60, ep.length - 1]).items():
        truth = cf.world_points().astype(np.float64)
        derived = ep.pointmap("front", t).astype(np.float64)
        assert derived.dtype == np.float64 and derived.shape == truth.shape == (128, 128, 3)
        assert np.array_equal(np.isnan(derived[..., 0]), np.isnan(truth[..., 0]))  # the same pixels have no point
        ok = np.isfinite(truth[..., 0])
        ray_length = np.linalg.norm((truth - cf.extrinsics[:3, 3]) / cf.depth[..., None], axis=-1)
        bound = cf.depth * F16_RELATIVE * ray_length * 1.001 + 2e-6  # + float32 arithmetic
        err = np.linalg.norm(derived - truth, axis=-1)
        assert np.all(err[ok] <= bound[ok]), float((err - bound)[ok].max())
        assert np.median(err[ok]) < 5e-4  # half a millimetre on the table and drawer


def test_real_rlbench_depth_store_is_a_third_of_the_pointmap_bytes(rlbench_depth, rlbench_converted):
    depth = folder_size(rlbench_depth.path / "shards" / "shard-00000.zarr" / "cameras" / "front" / "depth")
    pointmap = folder_size(rlbench_converted / "shards" / "shard-00000.zarr" / "cameras" / "front" / "pointmap")
    assert depth < 0.45 * pointmap  # 1 float16 channel against 3 (compressed: depth compresses a little less)
    assert not (rlbench_depth.path / "shards" / "shard-00000.zarr" / "cameras" / "front" / "pointmap").exists()
    assert rlbench_depth.manifest.cameras[0].geometry == "depth"
    assert rlbench_depth.manifest.conversion["store"] == "depth"


def test_real_rlbench_statistics_agree_between_the_two_stores(rlbench_depth, rlbench_converted):
    a = rlbench_depth.statistics.scene_bounds
    b = geomola.open_dataset(rlbench_converted).statistics.scene_bounds
    assert np.allclose(a.lo, b.lo, atol=3e-3) and np.allclose(a.hi, b.hi, atol=3e-3)
    assert (
        rlbench_depth.statistics.scene_points_sampled
        == geomola.open_dataset(rlbench_converted).statistics.scene_points_sampled
    )


def test_real_rlbench_depth_store_validates_and_reads_depth(rlbench_depth, rlbench_converted):
    assert validate_dataset(rlbench_depth.path) == []
    ep = rlbench_depth.episode(1)
    depth = ep.get("front/depth", [3, 1])
    assert depth.shape == (2, 128, 128) and depth.dtype == np.float32
    assert np.allclose(
        ep.pointmap("front", [3, 1]), np.stack([ep.pointmap("front", 3), ep.pointmap("front", 1)]), equal_nan=True
    )
    with pytest.raises(KeyError, match="stores pointmap"):
        geomola.open_dataset(rlbench_converted).episode(0).get("front/depth")


def test_resized_depth_store_is_the_back_projection_of_what_it_stores(tmp_path):
    raw = tmp_path / "raw" / "transfer_cube"
    write_aloha_dataset(raw, n_episodes=1, T=4, size=(24, 32))
    ds = _convert(AlohaSource(image_size=(12, 16)), raw, tmp_path / "ds", store="depth")
    ep = ds.episode(0)
    depth, K, c2w = ep.get("top/depth", 2), ep.intrinsics("top", 2), ep.extrinsics("top", 2)
    assert depth.shape == (12, 16) and np.isclose(
        K[0, 0], 0.5 * _convert(AlohaSource(), raw, tmp_path / "full").episode(0).intrinsics("top", 2)[0, 0]
    )
    expected = backproject_np(depth, K, c2w)
    assert np.allclose(ep.pointmap("top", 2), expected, atol=1e-5, equal_nan=True)
    v, u = 7, 11  # one pixel by hand: d R K^-1 (u, v, 1) + t
    ray = np.linalg.solve(K.astype(np.float64), [u, v, 1.0])
    assert np.allclose(ep.pointmap("top", 2)[v, u], depth[v, u] * c2w[:3, :3] @ ray + c2w[:3, 3], atol=1e-5)


def test_moving_camera_uses_each_frames_extrinsics(tmp_path):
    split = write_calvin_split(tmp_path / "training", n_episodes=1, episode_len=6, static_size=20, gripper_size=12)
    ds = _convert(CalvinSource(), split.path, tmp_path / "ds", store="depth")
    ref = _convert(CalvinSource(), split.path, tmp_path / "ref")
    ep, ref_ep = ds.episode(0), ref.episode(0)
    E = ep.extrinsics("gripper")
    assert not np.allclose(E[0], E[-1])  # the gripper camera moves
    derived, stored = ep.pointmap("gripper"), ref_ep.pointmap("gripper")
    ok = np.isfinite(stored[..., 0])
    assert np.array_equal(ok, np.isfinite(derived[..., 0]))
    assert np.abs(derived - stored)[ok].max() < 2e-3  # two float16 roundings apart


def test_point_cloud_source_cannot_store_depth(tmp_path):
    source = SyntheticSource(2, 4, ("front",), (8, 8), 1, 0)  # hands pointmaps, as 3D Diffuser Actor's .dat
    (tmp_path / "raw").mkdir()
    for on_error in ("fail", "skip"):
        with pytest.raises(InputError, match=r"point cloud without depth; store pointmaps \(--store pointmap\)"):
            convert(
                source,
                tmp_path / "raw",
                tmp_path / "ds",
                ConvertOptions(show_progress=False, store="depth", on_error=on_error),
            )
        assert not (tmp_path / "ds").exists()


def test_store_is_part_of_the_plan_so_a_resume_keeps_it(tmp_path):
    """A killed depth conversion (plan written, shards done, no manifest) resumes with --store depth only."""
    raw = tmp_path / "raw" / "transfer_cube"
    write_aloha_dataset(raw, n_episodes=3, T=3)
    opts = dict(store="depth", episodes_per_shard=1)
    _convert(AlohaSource(), raw, tmp_path / "ds", **opts)
    shard = tmp_path / "ds" / "shards" / "shard-00000.zarr"
    written = shard.stat().st_mtime_ns
    source = AlohaSource()
    killed = _plan(source, source.discover(raw), ConvertOptions(show_progress=False, **opts))  # as convert plans
    (tmp_path / "ds" / "manifest.json").unlink()
    (tmp_path / "ds" / PLAN_NAME).write_text(json.dumps(killed))
    with pytest.raises(InputError, match="an unfinished conversion with other inputs or options"):
        _convert(AlohaSource(), raw, tmp_path / "ds", episodes_per_shard=1)  # pointmaps: another plan
    ds = _convert(AlohaSource(), raw, tmp_path / "ds", **opts)
    assert ds.manifest.cameras[0].geometry == "depth" and len(ds) == 3
    assert shard.stat().st_mtime_ns == written  # resumed: the completed shard was kept, not written again


def test_cli_store_depth_and_info(tmp_path):
    raw = tmp_path / "raw" / "transfer_cube"
    write_aloha_dataset(raw, n_episodes=1, T=3)
    runner = CliRunner()
    r = runner.invoke(app, ["convert", "aloha", str(raw), str(tmp_path / "ds"), "--store", "depth", "-q"])
    assert r.exit_code == 0, r.output
    r = runner.invoke(app, ["info", str(tmp_path / "ds")])
    assert r.exit_code == 0 and "top 24x32 (depth)" in r.output, r.output
    r = runner.invoke(app, ["info", str(tmp_path / "ds"), "--json"])
    assert json.loads(r.output)["cameras"][0]["geometry"] == "depth"
    r = runner.invoke(app, ["convert", "aloha", str(raw), str(tmp_path / "bad"), "--store", "xyz"])
    assert r.exit_code == 2 and not (tmp_path / "bad").exists()
