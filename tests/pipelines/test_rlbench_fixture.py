"""The RLBench converter on fixture demos written exactly as RLBench writes them."""

from __future__ import annotations

import json
import pickle
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

import geomola
from geomola.errors import InputError
from geomola.pipelines.driver import ConvertOptions, convert
from geomola.pipelines.rlbench import RLBenchSource
from tests.fixtures.rlbench_writer import FAR, NEAR, write_rlbench_episode, write_rlbench_task

REPO = Path(__file__).resolve().parents[2]


def _convert(raw, out, **kw):
    src_kw = {k: kw.pop(k) for k in ("cameras", "image_size") if k in kw}
    return convert(RLBenchSource(**src_kw), raw, out, ConvertOptions(show_progress=False, **kw))


@pytest.mark.parametrize("layout", ["peract", "upstream"])
def test_both_layouts_convert(tmp_path, layout):
    task = write_rlbench_task(tmp_path / "raw", layout=layout, n_episodes=2, n_variations=2, n_frames=6, size=16)
    m = _convert(task, tmp_path / "out", cameras=["front", "wrist"])
    ds = geomola.open_dataset(tmp_path / "out")
    n_expected = 2 if layout == "peract" else 4
    assert m.num_episodes == n_expected and len(ds) == n_expected
    rec = ds.episodes[-1]
    if layout == "peract":
        assert rec.variation == 1 and rec.instructions == ["open the drawer", "pull the drawer open"]
        assert "ignore_collisions" in m.extras
    else:
        assert rec.variation == 1 and rec.instructions == ["variation 1 instruction", "variation 1 paraphrase"]
        assert "ignore_collisions" not in m.extras
    ep = ds.episode(0)
    # The fixture's table plane z = 0.75 comes back from both cameras after the negative-focal conversion.
    for cam in ("front", "wrist"):
        pm = ep.pointmap(cam, 0)
        table = pm[np.isfinite(pm[..., 2])]
        assert table.size and np.allclose(table[:, 2], 0.75, atol=2e-3)
    assert ep.keyposes[-1] == 5 and 3 in ep.keyposes  # gripper closes at frame 3


def test_folder_of_tasks_and_image_size(tmp_path):
    write_rlbench_task(tmp_path / "raw", task="a_task", n_episodes=1, n_frames=4, size=16)
    write_rlbench_task(tmp_path / "raw", task="b_task", n_episodes=1, n_frames=4, size=16)
    _convert(tmp_path / "raw", tmp_path / "out", image_size=(8, 12))
    ds = geomola.open_dataset(tmp_path / "out")
    assert [r.task for r in ds.episodes] == ["a_task", "b_task"]
    assert ds.episode(0).rgb("front").shape == (4, 8, 12, 3)
    K = ds.episode(0).intrinsics("front", 0)
    assert K[0, 0] == pytest.approx(16 / 2 / np.tan(np.deg2rad(20)) * 12 / 16, rel=1e-5)
    pm = ds.episode(0).pointmap("front", 0)
    assert np.allclose(pm[np.isfinite(pm[..., 2])][:, 2], 0.75, atol=2e-3)


def _assert_fails_cleanly(raw, out, match):
    with pytest.raises(InputError, match=match) as info:
        _convert(raw, out)
    assert not out.exists(), "a failed conversion must leave nothing behind"
    return info.value


def test_missing_low_dim_pickle(tmp_path):
    task = write_rlbench_task(tmp_path / "raw", n_episodes=2, n_frames=4, size=8)
    bad = task / "all_variations/episodes/episode1/low_dim_obs.pkl"
    bad.unlink()
    err = _assert_fails_cleanly(task, tmp_path / "out", "file is missing")
    assert err.path == str(bad)


def test_truncated_png(tmp_path):
    task = write_rlbench_task(tmp_path / "raw", n_episodes=1, n_frames=4, size=8)
    png = task / "all_variations/episodes/episode0/front_rgb/2.png"
    png.write_bytes(png.read_bytes()[:30])
    err = _assert_fails_cleanly(task, tmp_path / "out", "cannot be decoded")
    assert err.path == str(png)


def test_fewer_pngs_than_observations(tmp_path):
    task = write_rlbench_task(tmp_path / "raw", n_episodes=1, n_frames=4, size=8)
    (task / "all_variations/episodes/episode0/front_depth/3.png").unlink()
    _assert_fails_cleanly(task, tmp_path / "out", "has 3 PNGs but low_dim_obs.pkl has 4 observations")


def test_pickle_with_foreign_global_is_refused_not_run(tmp_path):
    task = write_rlbench_task(tmp_path / "raw", n_episodes=1, n_frames=4, size=8)
    marker = tmp_path / "pwned"

    class Evil:
        def __reduce__(self):
            return (Path.touch, (marker,))

    (task / "all_variations/episodes/episode0/low_dim_obs.pkl").write_bytes(pickle.dumps(Evil(), protocol=4))
    _assert_fails_cleanly(task, tmp_path / "out", "refused global pathlib")
    assert not marker.exists()


def test_empty_raw_folder(tmp_path):
    (tmp_path / "raw").mkdir()
    _assert_fails_cleanly(tmp_path / "raw", tmp_path / "out", "no RLBench task found")


def test_skip_mode_converts_the_rest_and_records_why(tmp_path):
    task = write_rlbench_task(tmp_path / "raw", n_episodes=3, n_frames=5, size=8)
    (task / "all_variations/episodes/episode1/front_rgb/4.png").write_bytes(b"\x89PNG broken")
    m = _convert(task, tmp_path / "out", on_error="skip", episodes_per_shard=2)
    assert m.num_episodes == 2 and m.num_frames == 10
    assert len(m.skipped) == 1 and m.skipped[0].path.endswith("episode1") and "cannot be decoded" in m.skipped[0].reason
    ds = geomola.open_dataset(tmp_path / "out")
    assert [Path(r.source_path).name for r in ds.episodes] == ["episode0", "episode2"]
    # the rolled-back episode left no frames behind: episode2's data is its own
    direct = tmp_path / "direct"
    write_rlbench_episode(direct / "t/all_variations/episodes/episode0", n_frames=5, size=8, seed=2, variation=0)
    _convert(direct / "t", tmp_path / "out2")
    np.testing.assert_array_equal(
        ds.episode(1).rgb("front"), geomola.open_dataset(tmp_path / "out2").episode(0).rgb("front")
    )


def test_existing_output_needs_overwrite(tmp_path):
    task = write_rlbench_task(tmp_path / "raw", n_episodes=1, n_frames=4, size=8)
    _convert(task, tmp_path / "out")
    with pytest.raises(InputError, match="--overwrite"):
        _convert(task, tmp_path / "out")
    _convert(task, tmp_path / "out", overwrite=True)
    assert geomola.open_dataset(tmp_path / "out").num_frames == 4


KILLER = textwrap.dedent(
    """
    import os, sys
    from pathlib import Path
    from geomola.data import store
    from geomola.pipelines.driver import ConvertOptions, convert
    from geomola.pipelines.rlbench import RLBenchSource
    original, count = store.ShardWriter._append, [0]
    def dying_append(self, frame):
        count[0] += 1
        if count[0] > int(sys.argv[3]):
            os._exit(137)  # as if killed: no cleanup runs
        original(self, frame)
    store.ShardWriter._append = dying_append
    convert(RLBenchSource(cameras=["front", "wrist"]), Path(sys.argv[1]), Path(sys.argv[2]),
            ConvertOptions(show_progress=False, episodes_per_shard=2, jobs=int(sys.argv[4])))
    """
)


@pytest.mark.parametrize("jobs", [1, 2])
def test_killed_conversion_resumes_to_the_same_dataset(tmp_path, jobs):
    task = write_rlbench_task(tmp_path / "raw", n_episodes=5, n_frames=6, size=12)
    killed = subprocess.run(
        [sys.executable, "-c", KILLER, str(task), str(tmp_path / "resumed"), "17", str(jobs)], cwd=REPO
    )
    assert killed.returncode == 137
    assert not (tmp_path / "resumed" / "manifest.json").exists()
    assert (tmp_path / "resumed" / "shards" / "shard-00000.zarr").exists()  # first shard finished before the kill
    _convert(task, tmp_path / "resumed", cameras=["front", "wrist"], episodes_per_shard=2, jobs=jobs)
    _convert(task, tmp_path / "straight", cameras=["front", "wrist"], episodes_per_shard=2)
    a, b = geomola.open_dataset(tmp_path / "resumed"), geomola.open_dataset(tmp_path / "straight")
    ma = json.loads((tmp_path / "resumed/manifest.json").read_text())
    mb = json.loads((tmp_path / "straight/manifest.json").read_text())
    assert ma == mb
    assert sorted(p.name for p in (tmp_path / "resumed/shards").iterdir()) == sorted(
        p.name for p in (tmp_path / "straight/shards").iterdir()
    )
    for i in range(len(b)):
        for name in ("front/rgb", "front/pointmap", "wrist/extrinsics", "ee_pose", "joints"):
            np.testing.assert_array_equal(a.episode(i)[name], b.episode(i)[name])


def test_near_far_scaling_of_fixture_depth():
    assert NEAR < FAR
