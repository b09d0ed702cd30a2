"""benchmarks/pointmap_vae.py: its flag parsing, the printed row, and a run on the synthetic dataset
that trains both VAEs for a few steps, reports the held-out split and reuses a finished run."""

from __future__ import annotations

import json

import pytest

from benchmarks import pointmap_vae as bench


def test_pairs_and_variants_parse_and_bad_ones_name_the_flag():
    assert bench.parse_pairs(["aloha=/d/a", " rlb = /d/r "], "--data") == {"aloha": "/d/a", "rlb": "/d/r"}
    with pytest.raises(ValueError, match="--heldout: expected NAME=VALUE, got 'aloha'"):
        bench.parse_pairs(["aloha"], "--heldout")
    name, over = bench.parse_variant("wide model.vae.block_out_channels=[32,64,128] vae_train.steps=10")
    assert name == "wide" and over == {"model.vae.block_out_channels": [32, 64, 128], "vae_train.steps": 10}
    with pytest.raises(ValueError, match="a name first"):
        bench.parse_variant("vae_train.steps=10")


def test_a_row_shows_both_splits_and_the_goal_verdict():
    r = {"pointmap": {"train": {"median_mm": 4.04, "p90_mm": 20.0, "mean_mm": 8.0},
                      "val": {"median_mm": 12.5, "p90_mm": 40.0, "mean_mm": 15.0}}, "seconds": 61.2}  # fmt: skip
    cols = bench.row("aloha", "tiny", r).split()
    assert cols[:2] == ["aloha", "tiny"] and cols[2:7] == ["4.0", "/", "20.0", "/", "8.0"]
    assert cols[7:12] == ["12.5", "/", "40.0", "/", "15.0"] and cols[12:] == ["61", "above"]
    del r["pointmap"]["val"]
    assert bench.row("aloha", "tiny", r).split()[7:] == ["-", "61", "-"]  # no held-out split: no verdict


@pytest.mark.slow
def test_a_few_steps_on_the_synthetic_dataset_report_the_held_out_split(synthetic_dataset, tmp_path, capsys):
    argv = ["--data", f"synth={synthetic_dataset}", "--heldout", "synth=1", "--work", str(tmp_path),
            "--variant", "short vae_train.steps=4 options.rgb_vae_steps=2 vae_train.batch_size=2"]  # fmt: skip
    assert bench.main(argv) == 0
    saved = json.loads((tmp_path / "pointmap_vae.json").read_text())
    (run,) = saved["runs"]
    assert run["variant"] == "short" and run["overrides"]["vae_train.steps"] == 4
    assert set(run["pointmap"]) == {"train", "val"} and run["pointmap"]["val"]["median_mm"] > 0
    assert run["seconds"] > 0 and saved["goal_mm"] == 10.0
    out = capsys.readouterr().out
    assert "synth" in out and "short" in out
    bench.main(argv)  # finished: reused, not trained again
    assert json.loads((tmp_path / "pointmap_vae.json").read_text())["runs"][0]["seconds"] == run["seconds"]


def test_a_folder_that_is_not_a_dataset_is_a_usage_mistake(tmp_path):
    with pytest.raises(SystemExit) as exc:
        bench.main(["--data", f"x={tmp_path}"])
    assert exc.value.code == 2
