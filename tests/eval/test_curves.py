"""Training curves: series and panels from a known metrics.jsonl, the PNG's size, TensorBoard read back."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from geomola.errors import InputError
from geomola.eval import curves
from geomola.runs.metrics_log import read_metrics_file

RECORDS = [
    {
        "split": "train",
        "step": 10,
        "epoch": 0,
        "loss": 4.0,
        "loss_pointmap": 3.0,
        "loss_rgb": 0.5,
        "loss_vq": 0.5,
        "lr": 1e-3,
        "perplexity": 6.0,
        "utilisation": 0.75,
        "dead_codes": 2,
        "samples_per_s": 50.0,
    },
    {
        "split": "train",
        "step": 20,
        "epoch": 0,
        "loss": 2.0,
        "loss_pointmap": 1.5,
        "loss_rgb": 0.25,
        "loss_vq": 0.25,
        "lr": 5e-4,
        "perplexity": 3.0,
        "utilisation": 0.5,
        "dead_codes": 4,
        "samples_per_s": 55.0,
    },
    {
        "split": "val",
        "step": 20,
        "epoch": 0,
        "loss_pointmap": 1.7,
        "chamfer_mm": 12.5,
        "copy_last_chamfer_mm": 9.0,
        "rgb_psnr": 21.0,
        "grad_norm": None,
    },
]


def _write(folder: Path, records=RECORDS, tail: str = "") -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in records) + tail)
    return folder


def test_series_groups_and_skips_nulls():
    s = curves.series(RECORDS)
    assert s[("train", "loss_pointmap")] == ([10, 20], [3.0, 1.5])
    assert s[("val", "loss_pointmap")] == ([20], [1.7])
    assert s[("train", "dead_codes")] == ([10, 20], [2.0, 4.0])
    assert ("val", "grad_norm") not in s and ("train", "epoch") not in s
    assert curves._panel_of("loss_vq") == "losses" and curves._panel_of("run_perplexity") == "codebook perplexity"
    assert curves._panel_of("copy_last_chamfer_mm") == "future pointmap error"


def test_figure_draws_exactly_the_logged_values():
    fig = curves.curves_figure(RECORDS, "t")
    panels = {ax.get_title(): ax for ax in fig.axes if ax.get_visible()}
    assert list(panels) == [
        "losses",
        "learning rate",
        "codebook perplexity",
        "codebook utilisation",
        "dead codes",
        "future pointmap error",
        "future RGB",
        "throughput",
    ]
    lines = {ln.get_label(): ln for ln in panels["losses"].get_lines()}
    assert set(lines) == {"loss", "loss_pointmap", "loss_rgb", "loss_vq", "loss_pointmap (val)"}
    np.testing.assert_array_equal(lines["loss_rgb"].get_ydata(), [0.5, 0.25])
    np.testing.assert_array_equal(lines["loss_rgb"].get_xdata(), [10, 20])
    assert lines["loss_pointmap (val)"].get_linestyle() == "--"
    assert panels["losses"].get_yscale() == "log"
    dead = panels["dead codes"].get_lines()[0]
    np.testing.assert_array_equal(dead.get_ydata(), [2, 4])


def test_plot_run_writes_one_png_per_metrics_file(tmp_path):
    from PIL import Image

    run = tmp_path / "run"
    _write(run / "latents")
    _write(run / "vae_rgb", [{"split": "train", "step": s, "loss": 1.0 / s, "lr": 1e-3} for s in (1, 2, 3)])
    pngs = curves.plot_run(run)
    assert [p.name for p in pngs] == ["latents.png", "vae_rgb.png"] and all(p.parent == run / "plots" for p in pngs)
    big = np.asarray(Image.open(pngs[0]).convert("RGB"))
    fig = curves.curves_figure(read_metrics_file(run / "latents" / "metrics.jsonl"), "x")
    w, h = fig.get_size_inches() * 110
    assert big.shape[:2] == (round(h), round(w))  # 3 columns x 3 rows of panels at 110 dpi
    assert big.std() > 10  # not a blank canvas
    small = np.asarray(Image.open(pngs[1]).convert("RGB"))
    assert small.shape[1] < big.shape[1]  # 2 panels: losses, learning rate


def test_torn_and_bad_lines(tmp_path):
    run = _write(tmp_path / "torn", tail='{"split": "train", "st')
    assert len(read_metrics_file(run / "metrics.jsonl")) == 3  # a crash mid-line: the last line is skipped
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "metrics.jsonl").write_text('{"step": 1, "loss": 1}\nnot json\n{"step": 2, "loss": 0.5}\n')
    with pytest.raises(InputError, match=r"bad/metrics.jsonl: line 2 is not JSON"):
        curves.plot_run(bad)
    with pytest.raises(InputError, match="holds no metrics.jsonl"):
        (tmp_path / "no_metrics").mkdir()
        curves.plot_run(tmp_path / "no_metrics")
    empty = tmp_path / "empty"
    _write(empty, [{"split": "train", "note": "x"}])
    with pytest.raises(InputError, match="no numeric metrics"):
        curves.plot_run(empty)


def test_plot_cli_and_tensorboard(tmp_path):
    from geomola.cli.app import main

    run = _write(tmp_path / "policy")

    def cli(args):
        try:
            main(args)
        except SystemExit as exc:
            return exc.code or 0
        return 0

    assert cli(["plot", str(run), "--out", str(tmp_path / "png")]) == 0
    assert (tmp_path / "png" / "policy.png").is_file()
    assert cli(["plot", str(tmp_path / "nowhere")]) == 1
    assert cli(["plot", str(run), "--log", "wandb"]) == 2

    pytest.importorskip("tensorboard", reason="tensorboard (the viz extra) is not installed")
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    assert cli(["plot", str(run), "--log", "tensorboard"]) == 0
    assert cli(["plot", str(run), "--log", "tensorboard"]) == 0  # again: rewritten, not appended
    acc = EventAccumulator(str(run / "tensorboard"))
    acc.Reload()
    assert {"train/loss_vq", "val/chamfer_mm", "train/dead_codes"} <= set(acc.Tags()["scalars"])
    got = [(e.step, e.value) for e in acc.Scalars("train/perplexity")]
    assert got == [(10, 6.0), (20, 3.0)]
    assert [(e.step, e.value) for e in acc.Scalars("val/chamfer_mm")] == [(20, 12.5)]
