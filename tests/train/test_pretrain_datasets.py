"""Pretraining on several converted datasets (issue 15 item 3): every window of each served, the held-out
split per dataset, the scene box over all of them, mismatches refused, repeated --data, end to end."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml

import geomola
from geomola.data.sampling import split_episodes
from geomola.data.union import DatasetUnion, open_datasets
from geomola.data.windows import FrameWindowDataset, normalize_points
from geomola.errors import ConfigError
from geomola.runs.config import load_config
from geomola.runs.samples import fill_pretrain_from_dataset, pretrain_sets, pretrain_split, run_split

if str(Path(__file__).resolve().parents[2]) not in sys.path:
    sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
from tests.fixtures.synthetic import write_synthetic_dataset  # noqa: E402
from tests.train.test_pretrain import SMALL  # noqa: E402

torch.set_num_threads(1)
LENGTHS = {"a": (3, 8), "b": (2, 6)}  # episodes, frames per episode


@pytest.fixture(scope="module")
def two(tmp_path_factory) -> list[Path]:
    """Dataset a (3 episodes of 8 frames, 32 x 32) and b (2 of 6, 24 x 24, other scenes)."""
    root = tmp_path_factory.mktemp("two")
    a = write_synthetic_dataset(root / "a", n_episodes=3, length=8, size=(32, 32), seed=0)
    b = write_synthetic_dataset(root / "b", n_episodes=2, length=6, size=(24, 24), seed=7)
    return [a, b]


def _cfg(**values):
    return load_config("pretrain/tiny", None, {"model.image_size": [32, 32], "model.window": 2, **values})


def test_every_window_of_both_datasets_is_served(two):
    union = open_datasets(two)
    assert isinstance(union, DatasetUnion) and len(union) == 5
    cfg = fill_pretrain_from_dataset(_cfg(**{"data.val_episodes": 0}), union)
    train, val = pretrain_sets(cfg, union)
    assert val is None and len(train) == 3 * 8 + 2 * 6
    seen = [(*union.locate(int(item["episode"])), int(item["frame"])) for item in (train[i] for i in range(len(train)))]
    want = [(k, e, t) for k, (n, length) in enumerate(LENGTHS.values()) for e in range(n) for t in range(length)]
    assert sorted(seen) == want  # each (dataset, episode, frame) exactly once
    # a window of b through the union is b's own window, resized to the model's size, normalised by the union box
    m = cfg.latent_config()
    b = geomola.open_dataset(two[1])
    box, stride = (m.bounds_lo, m.bounds_hi), cfg.options.stride
    own = FrameWindowDataset(b, [1], window=2, cameras=list(m.cameras), image_size=(32, 32), bounds=box, stride=stride)[
        4
    ]
    item = train[3 * 8 + 6 + 4]
    assert (int(item["episode"]), int(item["frame"])) == (3 + 1, 4)
    for key in ("rgb_past", "pointmap_future", "valid_past", "ee_state_future"):
        torch.testing.assert_close(item[key], own[key])
    assert item["rgb_past"].shape == (2, 1, 3, 32, 32)


def test_the_held_out_split_is_taken_in_each_dataset(two):
    union = open_datasets(two)
    for val_episodes in (1, 0.5):
        cfg = _cfg(**{"data.val_episodes": val_episodes, "data.val_seed": 3})
        train, val = pretrain_split(cfg, union)
        (ta, va), (tb, vb) = split_episodes(3, val_episodes, 3), split_episodes(2, val_episodes, 3)
        assert train == [*ta, *(3 + e for e in tb)] and val == [*va, *(3 + e for e in vb)]
        assert len(va) >= 1 and len(vb) >= 1  # both datasets hold episodes out
    with pytest.raises(ConfigError, match=rf"{two[1]}: cannot hold out 2 of 2 episodes"):
        pretrain_split(_cfg(**{"data.val_episodes": 2}), union)  # a count is taken from each dataset
    single = geomola.open_dataset(two[0])
    cfg = _cfg(**{"data.val_episodes": 1})
    assert pretrain_split(cfg, single) == run_split(cfg, 3)  # one dataset: the split it always had


def test_the_scene_box_spans_both_datasets(two):
    union = open_datasets(two)
    parts = [geomola.open_dataset(p) for p in two]
    samples = np.concatenate(
        [p.shard(i).read_part("scene_sample", slice(None)) for p in parts for i in range(len(p.manifest.shards))]
    )
    samples = samples[np.isfinite(samples).all(1)].astype(np.float64)
    lo, hi = np.quantile(samples, [0.01, 0.99], axis=0)  # the conversion's quantiles, over both datasets' samples
    m = fill_pretrain_from_dataset(_cfg(), union).latent_config()
    np.testing.assert_allclose(m.bounds_lo, lo, rtol=0, atol=1e-6)
    np.testing.assert_allclose(m.bounds_hi, hi, rtol=0, atol=1e-6)
    assert not np.allclose(m.bounds_lo, parts[0].statistics.scene_bounds.lo)  # b's scenes widen a's box
    # the windows normalise by that box
    item = pretrain_sets(fill_pretrain_from_dataset(_cfg(**{"data.val_episodes": 0}), union), union)[0][3 * 8 + 2]
    raw = parts[1].read_frames(0, [2], ["front/pointmap"])["front/pointmap"][0]  # b's episode 0, frame 2, 24 x 24
    valid = np.isfinite(raw).all(-1)
    b_only = FrameWindowDataset(parts[1], [0], window=2, cameras=["front"], image_size=(24, 24), bounds=(lo, hi))
    got = b_only[2]["pointmap_past"][-1, 0].permute(1, 2, 0).numpy()
    np.testing.assert_allclose(got[valid], normalize_points(raw[valid], lo, hi), atol=1e-5)
    assert item["pointmap_past"].shape[-2:] == (32, 32)


def test_datasets_that_differ_are_refused_by_name(two, tmp_path):
    wrist = write_synthetic_dataset(tmp_path / "wrist", n_episodes=2, length=4, cameras=("wrist",))
    with pytest.raises(ConfigError, match=rf"{wrist}: no camera \['front'\]"):
        fill_pretrain_from_dataset(_cfg(), open_datasets([two[0], wrist]))
    arms = write_synthetic_dataset(tmp_path / "arms", n_episodes=2, length=4, n_arms=2)
    with pytest.raises(ConfigError, match=rf"{arms}: 2 arm\(s\), {two[0]} has 1"):
        fill_pretrain_from_dataset(_cfg(), open_datasets([two[0], arms]))
    with pytest.raises(ConfigError, match="given twice"):
        open_datasets([two[0], two[1], two[0]])


def test_pretrain_accepts_repeated_data(two, tmp_path, monkeypatch):
    from typer.testing import CliRunner

    import geomola.train.pretrain as pretrain
    from geomola.cli.app import app

    seen = {}
    monkeypatch.setattr(pretrain, "run_pretrain", lambda cfg, data, out, **kw: seen.setdefault("data", data))
    args = ["pretrain", "--data", str(two[0]), "--data", str(two[1]), "--out", str(tmp_path / "run")]
    res = CliRunner().invoke(app, args)
    assert res.exit_code == 0, res.output
    assert seen["data"] == [str(two[0]), str(two[1])]


def test_pretrain_end_to_end_on_two_datasets(two, tmp_path):
    from geomola.train.pretrain import evaluate_pretrain, run_pretrain

    out = tmp_path / "run"
    values = {**SMALL, "options.cache_latents": True, "data.val_episodes": 1}
    lines: list[str] = []
    report = run_pretrain(load_config("pretrain/tiny", None, values), two, out, log=lines.append)
    saved = yaml.safe_load((out / "config.yaml").read_text())["data"]
    assert saved["path"] == str(two[0].resolve()) and saved["more_paths"] == [str(two[1].resolve())]
    assert "pretraining on 2 datasets, 5 episodes:" in lines
    assert f"  {two[1]}: 2 episodes, 1 held out" in lines
    cache = json.loads((out / "latent_cache" / "index.json").read_text())
    assert cache["frames"] == 3 * 8 + 2 * 6  # every frame of both datasets encoded once
    assert np.isfinite(report["latents"]["val"]["pm_l1_mm"]) and "psnr" in report["vae"]["rgb"]["val"]
    # --eval reopens both datasets from the run folder alone
    again = evaluate_pretrain(out, log=lambda s: None, write=False)
    assert set(again["train"]) == set(report["latents"]["train"])


def test_codes_of_another_dataset_use_the_pretraining_box(two, tmp_path, monkeypatch):
    """A policy dataset other than the pretraining one (its own, narrower box): training encodes its
    frames from the same encoder input as `Policy.act` builds for an observation, normalised by the
    pretraining run's scene box."""
    from geomola.eval.policy_api import latent_window_batch
    from geomola.runs import codes as rc
    from geomola.runs.latent_run import load_run
    from tests.fixtures.tiny_models import tiny_pretrain_folder

    a, b = (geomola.open_dataset(p) for p in two)
    run = load_run(tiny_pretrain_folder(a, tmp_path / "pt"), device="cpu")
    assert not np.allclose(run.cfg.bounds_lo, b.statistics.scene_bounds.lo)
    seen = []

    def record(batch):
        seen.append(batch["pointmap_past"][:, -1])
        return torch.zeros(len(batch["instruction"]), run.positions, dtype=torch.long)

    monkeypatch.setattr(run.model, "encode_codes", record)
    rc.encode_frames(run, b, [1], show_progress=False)
    fed = torch.cat(seen)  # (6 frames, cameras, 3, H, W)
    for frame in (0, 4):
        obs = b.read_frames(1, frame, ["front/rgb", "front/pointmap"])
        want = latent_window_batch(obs, run.cfg)["pointmap_past"][0, -1]
        torch.testing.assert_close(fed[frame], want)
    codes, _, encoded = rc.assignments(run, b, [1], show_progress=False)
    assert encoded == 6 and codes[1].shape == (6, run.positions)
    with np.load(rc.cache_path(run, b)) as f:  # the cache records the box its codes were encoded by
        assert json.loads(str(f["meta"]))["pointmap_bounds"] == [*run.cfg.bounds_lo, *run.cfg.bounds_hi]
