"""`geomola pretrain`: presets and overrides, dataset-filled model fields, latent cache, end to end."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

import geomola
from geomola.data.windows import collate_windows
from geomola.errors import ConfigError, InputError
from geomola.models.vae import PointmapNormalizer
from geomola.runs.config import load_config
from geomola.runs.latent_run import load_latent_model, load_vaes
from geomola.runs.pretrain_config import PretrainConfig
from geomola.runs.samples import fill_pretrain_from_dataset as fill_from_dataset
from geomola.runs.samples import frame_windows
from geomola.train.pretrain import CachedLatentWindows, CurrentFrames, build_latent_cache

if str(Path(__file__).resolve().parents[2]) not in sys.path:
    sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
from tests.fixtures.synthetic import write_synthetic_dataset  # noqa: E402

torch.set_num_threads(1)
SMALL = {  # a model small enough for seconds-long CPU tests
    "model.image_size": [32, 32],
    "model.window": 2,
    "model.vae.block_out_channels": [8, 16],
    "model.vae.norm_num_groups": 4,
    "model.vae.mid_block_attention": False,
    "model.encoder.hidden": 32,
    "model.encoder.depth": 1,
    "model.encoder.heads": 2,
    "model.diffusion.hidden": 32,
    "model.diffusion.depth": 1,
    "model.diffusion.heads": 2,
    "model.diffusion.latent_patch": 4,
    "model.diffusion.inference_steps": 2,
    "model.text.dim": 16,
    "model.text.heads": 2,
    "vae_train.steps": 2,
    "vae_train.batch_size": 4,
    "options.rgb_vae_steps": 2,
    "train.steps": 2,
    "train.batch_size": 4,
    "options.eval_windows": 4,
    "options.eval_batch": 4,
    "options.calib_frames": 8,
}


@pytest.fixture(scope="module")
def ds(tmp_path_factory):
    root = tmp_path_factory.mktemp("pt") / "ds"
    return geomola.open_dataset(write_synthetic_dataset(root, n_episodes=3, length=8, size=(32, 32)))


def test_presets_and_overrides():
    for name in ("tiny", "rlbench", "calvin", "aloha"):
        cfg = load_config(f"pretrain/{name}")
        assert isinstance(cfg, PretrainConfig) and cfg.latent_config().codebook.num_codes == 64
    assert load_config("pretrain/rlbench").optim.lr == 1e-4
    assert load_config("pretrain/calvin").optim.weight_decay == 5e-3
    cfg = load_config("pretrain/tiny", None, {"model.codebook.num_codes": 16, "model.branches": ["rgb"]})
    m = cfg.latent_config()
    assert m.codebook.num_codes == 16 and m.branches == ("rgb",)
    with pytest.raises(ConfigError, match="nope"):
        load_config("pretrain/tiny", None, {"model.encoder.nope": 1})
    with pytest.raises(ConfigError):
        load_config("pretrain/tiny", None, {"model.branches": ["depth"]})


def test_window_options_are_settings():
    cfg = load_config("pretrain/aloha", None, {"options.stride": 5, "options.future": "keypose"})
    assert (cfg.options.stride, cfg.options.future) == (5, "keypose")
    assert load_config("pretrain/aloha").options.future == "stride"
    with pytest.raises(ConfigError, match="future"):
        load_config("pretrain/tiny", None, {"options.future": "keyframe"})
    with pytest.raises(ConfigError, match="stride"):
        load_config("pretrain/tiny", None, {"options.stride": 0})


def test_cached_latents_follow_the_window_frames(ds):
    """CachedLatentWindows picks the cached latents of the frames the window dataset serves (keypose futures too)."""
    cfg = fill_from_dataset(load_config("pretrain/tiny"), ds)
    m = cfg.latent_config()
    starts = {e: 8 * e for e in range(3)}
    cache = {"pointmap": np.arange(24, dtype=np.float32).reshape(24, 1, 1, 1, 1)}  # latent = global frame index
    windows = frame_windows(ds, [1, 2], m, 2, stride=3, future="keypose")
    assert list(ds.episodes[2].keyposes) == [3, 6, 7]  # the fixture's keyposes at length 8
    item = CachedLatentWindows(windows, cache, starts)[8 + 3]  # episode 2, t = 3
    past, future, _, real = windows.frame_indices(2, 3)
    assert past.tolist() == [0, 3] and future.tolist() == [5, 6] and real.all()
    assert item["latent_pointmap_past"].flatten().tolist() == [16 + f for f in past]
    assert item["latent_pointmap_future"].flatten().tolist() == [16 + f for f in future]


@pytest.mark.parametrize("pointmap_input", ["range", "xyz"])
def test_the_vaes_see_each_windows_current_frame_as_coded(ds, pointmap_input):
    """CurrentFrames gives the last past frame of every window and view: xyz as the windows normalise it,
    range as each point's distance from its camera, and the points those inputs decode back to."""
    cfg = fill_from_dataset(load_config("pretrain/tiny", None, {"model.pointmap_input": pointmap_input}), ds)
    m = cfg.latent_config()
    windows = frame_windows(ds, [0, 1], m, 2)
    batch = collate_windows([windows[i] for i in (0, 3, 9)])
    current = CurrentFrames(m)
    x, valid = current.inputs(batch, "pointmap")
    v = batch["valid_past"][:, -1].flatten(0, 1)
    assert x.shape == (3, 3, 64, 64) and torch.equal(valid, v)
    view = current.view(batch)  # the current frame only, standing in for the future too
    assert view.metres.shape[2] == 2 and torch.equal(view.rgb[:, :, 0], view.rgb[:, :, 1])
    truth = current.truth(view)
    stored = PointmapNormalizer(m.bounds_lo, m.bounds_hi).denormalize(batch["pointmap_past"][:, -1].movedim(-3, -1))
    torch.testing.assert_close(truth.metres[v[:, 0]], stored.flatten(0, 1)[v[:, 0]])
    if pointmap_input == "xyz":
        torch.testing.assert_close(x * v, batch["pointmap_past"][:, -1].flatten(0, 1), atol=1e-6, rtol=0)
    else:  # the windows' unclipped range, scaled by the run's range box, on all three channels
        r = batch["range_past"][:, -1].flatten(0, 1)
        expect = (2 * (r - m.range_lo) / (m.range_hi - m.range_lo) - 1).clamp(-1, 1) * v
        torch.testing.assert_close(x, expect.expand(-1, 3, -1, -1), atol=1e-6, rtol=0)
        assert truth.rays.shape == (3, 64, 64, 3) and truth.origin.shape == (3, 3)
    back = current.coding.decode(x, truth)  # an exact VAE gives back the frame's points inside the range box
    inside = v[:, 0] & (x[:, 0].abs() < 1) if pointmap_input == "range" else v[:, 0]
    assert inside.float().mean() > 0.9
    assert float((back - truth.metres)[inside].norm(dim=-1).max()) < 1e-3  # float16 storage: under a millimetre
    rgb, none = current.inputs(batch, "rgb")
    assert none is None and torch.equal(rgb, batch["rgb_past"][:, -1].flatten(0, 1))


def test_model_fields_come_from_the_dataset(ds):
    cfg = fill_from_dataset(load_config("pretrain/tiny"), ds)
    m = cfg.latent_config()
    assert m.cameras == (ds.camera_names[0],)
    b = ds.statistics.scene_bounds
    assert m.bounds_lo == pytest.approx(b.lo) and m.bounds_hi == pytest.approx(b.hi)
    assert m.text.kind == "builtin" and set(m.text.vocab) >= set(ds.episodes[0].instructions[0].lower().split())
    with pytest.raises(ConfigError, match="no camera"):
        fill_from_dataset(load_config("pretrain/tiny", None, {"model.cameras": ["nowhere"]}), ds)


@pytest.mark.slow
# tiny's and the paper's pointmap VAE input, each also with the low-pass grid in the latent
@pytest.mark.parametrize("pointmap_input, lowpass", [("range", False), ("xyz", False), ("range", True), ("xyz", True)])
def test_pretrain_end_to_end_with_cached_latents(ds, tmp_path, pointmap_input, lowpass):
    from typer.testing import CliRunner

    from geomola.cli.app import app

    out = tmp_path / "run"
    args = ["pretrain", "--data", str(ds.path), "--out", str(out), "--cache-latents"]
    args += [
        "--set",
        f"model.pointmap_input={pointmap_input}",
        "--set",
        f"model.pointmap_lowpass={json.dumps(lowpass)}",
    ]
    for k, v in SMALL.items():
        args += ["--set", f"{k}={json.dumps(v)}"]
    res = CliRunner().invoke(app, args)
    assert res.exit_code == 0, res.output
    vae = json.loads((out / "vae" / "metrics.json").read_text())
    assert {"median_mm", "p90_mm"} <= set(vae["pointmap"]["train"]) and "psnr" in vae["rgb"]["val"]
    ev = json.loads((out / "latents" / "eval.json").read_text())
    for key in (
        "chamfer_mm",
        "copy_last_chamfer_mm",
        "pm_l1_mm",
        "copy_last_pm_l1_mm",
        "rgb_psnr",
        "copy_last_rgb_psnr",
    ):
        assert np.isfinite(ev["train"][key])
    records = [json.loads(line) for line in (out / "latents" / "metrics.jsonl").read_text().splitlines()]
    train = [r for r in records if r["split"] == "train"]
    assert {"loss_pointmap", "loss_rgb", "loss_vq", "perplexity", "utilisation", "dead_codes"} <= set(train[-1])

    # the cache holds exactly what the frozen VAEs give, frame by frame
    cfg = load_config(None, out / "config.yaml")
    m = cfg.latent_config()
    assert m.pointmap_input == pointmap_input and m.pointmap_lowpass == lowpass
    from geomola.models.latent_model import LatentModel

    model = LatentModel.from_config(m, load_vaes(out, m)).eval()
    cache, starts = build_latent_cache(model, ds, out)
    grid_channels = {"range": 1, "xyz": 3}[pointmap_input] if lowpass else 0  # one per input channel kind
    assert cache["pointmap"].shape[2] == m.vae.latent_channels + grid_channels
    cached = CachedLatentWindows(frame_windows(ds, [1], m, m.window, 1), cache, starts)
    item = cached[3]
    wb = model.window_batch({k: (v[None] if isinstance(v, torch.Tensor) else [v]) for k, v in item.items()})
    fresh = model.latents(wb, "pointmap")[0, 0]  # (2w, C, h, w)
    got = torch.cat([item["latent_pointmap_past"], item["latent_pointmap_future"]])[:, 0]
    torch.testing.assert_close(got, fresh, atol=2e-2, rtol=2e-2)  # float16 storage

    # training windows read only the current frame's pixels: the loss is the same as on the whole window,
    # and what needs the true window refuses them
    def batch_of(windows):
        return collate_windows([windows[i] for i in (0, 3, 5)])

    windows = frame_windows(ds, [1], m, m.window, 1)
    whole, current = (
        batch_of(CachedLatentWindows(windows, cache, starts)),
        batch_of(CachedLatentWindows(windows, cache, starts, current_only=True)),
    )
    assert torch.equal(current["rgb_future"][:, -1], whole["rgb_past"][:, -1])  # the current frame, repeated
    losses = []
    for b in (whole, current):
        torch.manual_seed(5)
        losses.append(model.loss(b)[0])
    torch.testing.assert_close(losses[0], losses[1], atol=0, rtol=0)
    with pytest.raises(InputError, match="current frame"):
        model.evaluate_future(current, steps=1)

    # an existing run is not overwritten without --resume
    again = CliRunner().invoke(app, args)
    assert again.exit_code != 0

    # --eval RUN evaluates the finished run again from its folder alone (no other flag)
    (out / "latents" / "eval.json").unlink()
    res = CliRunner().invoke(app, ["pretrain", "--eval", str(out)])
    assert res.exit_code == 0, res.output
    assert "copy-last" in res.output
    again_ev = json.loads((out / "latents" / "eval.json").read_text())
    assert set(again_ev["train"]) == set(ev["train"])

    # the trained model comes back from the run folder alone
    from geomola.runs.checkpoint import read_weights

    loaded = load_latent_model(out)
    saved = read_weights(out / "latents" / "checkpoints" / "step-000002" / "model.safetensors")["latent_model"]
    for k, v in loaded.state_dict().items():
        assert torch.equal(v, saved[k]), k


@pytest.mark.slow
def test_ablation_reuses_the_vaes_of_an_earlier_run(ds, tmp_path):
    from typer.testing import CliRunner

    from geomola.cli.app import app

    base = tmp_path / "base"
    common = []
    for k, v in SMALL.items():
        common += ["--set", f"{k}={json.dumps(v)}"]
    res = CliRunner().invoke(app, ["pretrain", "--data", str(ds.path), "--out", str(base), "--stage", "vae", *common])
    assert res.exit_code == 0, res.output
    abl = tmp_path / "no_rgb"
    res = CliRunner().invoke(
        app,
        [
            "pretrain",
            "--data",
            str(ds.path),
            "--out",
            str(abl),
            "--stage",
            "latents",
            "--vae-run",
            str(base),
            "--branches",
            "pointmap",
            *common,
        ],
    )
    assert res.exit_code == 0, res.output
    model = load_latent_model(abl)
    assert list(model.branches) == ["pointmap"] and list(model.vaes) == ["pointmap"]
    ev = json.loads((abl / "latents" / "eval.json").read_text())
    assert "rgb_psnr" not in ev["train"] and "pm_l1_mm" in ev["train"]
