"""The views on real run folders: `view --policy` with a trained policy, and on a pretraining run
`pretrain --eval` (future PNGs), `plot` (one PNG per stage) and `view --latents` (codes per frame)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

import geomola
from geomola.cli.app import app

torch.set_num_threads(1)


def test_view_with_a_trained_policy(synthetic_dataset, tmp_path):
    pytest.importorskip("rerun", reason="rerun-sdk (the viz extra) is not installed")
    from geomola.eval.rerun_view import query_frames, recording_contents

    run = tmp_path / "policy"
    res = CliRunner().invoke(
        app,
        [
            "train-policy",
            "--data",
            str(synthetic_dataset),
            "--out",
            str(run),
            "--no-latents",
            "--preset",
            "tiny",
            "--set",
            "train.steps=2",
            "--set",
            "train.log_every=1",
        ],
    )
    assert res.exit_code == 0, res.output
    rrd = tmp_path / "p.rrd"
    res = CliRunner().invoke(
        app, ["view", str(synthetic_dataset), "--episode", "1", "--policy", str(run), "--every", "4", "--rrd", str(rrd)]
    )
    assert res.exit_code == 0, res.output
    ep = geomola.open_dataset(synthetic_dataset).episode(1)
    queries = query_frames(ep)
    assert res.output.count("predicted keypose off by") == len(queries)
    rec = recording_contents(rrd)
    assert sorted(rec["prediction_error_mm/arm0"]["frames"]) == [f for f, _ in queries]
    targets = dict(
        zip(rec["world/ee/arm0/target"]["frames"], rec["world/ee/arm0/target"]["columns"]["Points3D:positions"])
    )
    for frame, key in queries:
        np.testing.assert_allclose(np.array(targets[frame])[0], ep.get("ee_pose", key)[0, :3], atol=1e-6)


@pytest.mark.slow
def test_pretrain_run_futures_curves_and_codes(synthetic_dataset, tmp_path):
    from PIL import Image

    from tests.train.test_pretrain import SMALL

    run = tmp_path / "pt"
    args = ["pretrain", "--data", str(synthetic_dataset), "--out", str(run)]
    for k, v in {**SMALL, "train.steps": 4, "train.log_every": 1}.items():
        args += ["--set", f"{k}={json.dumps(v)}"]
    res = CliRunner().invoke(app, args)
    assert res.exit_code == 0, res.output

    res = CliRunner().invoke(app, ["pretrain", "--eval", str(run)])
    assert res.exit_code == 0, res.output
    pngs = sorted((run / "latents" / "futures").glob("*.png"))
    assert 1 <= len(pngs) <= 4 and f"predicted futures: {len(pngs)} PNGs" in res.output
    img = np.asarray(Image.open(pngs[0]).convert("RGB"))
    assert img.shape[1] == round((1.7 * 3 * 2 + 0.4) * 100) and img.std() > 10  # w = 2: 6 frame columns

    res = CliRunner().invoke(app, ["plot", str(run)])
    assert res.exit_code == 0, res.output
    assert sorted(p.name for p in (run / "plots").glob("*.png")) == ["latents.png", "vae_pointmap.png", "vae_rgb.png"]
    from geomola.eval.curves import curves_figure
    from geomola.runs.metrics_log import read_metrics_file

    fig = curves_figure(read_metrics_file(run / "latents" / "metrics.jsonl"), "x")
    titles = {ax.get_title() for ax in fig.axes if ax.get_visible()}
    assert {"losses", "codebook perplexity", "codebook utilisation", "dead codes"} <= titles

    pytest.importorskip("rerun", reason="rerun-sdk (the viz extra) is not installed")
    from geomola.eval.rerun_view import recording_contents
    from geomola.runs.codes import assignments
    from geomola.runs.latent_run import load_run

    rrd = tmp_path / "codes.rrd"
    res = CliRunner().invoke(
        app, ["view", str(synthetic_dataset), "--episode", "0", "--latents", str(run), "--rrd", str(rrd)]
    )
    assert res.exit_code == 0, res.output
    codes = assignments(load_run(run), geomola.open_dataset(synthetic_dataset), [0], show_progress=False)[0][0]
    logged = recording_contents(rrd)["latents/codes"]
    by_frame = dict(zip(logged["frames"], logged["columns"]["TextLog:text"]))
    assert by_frame == {t: ["[" + ",".join(map(str, c)) + "]"] for t, c in enumerate(codes)}
