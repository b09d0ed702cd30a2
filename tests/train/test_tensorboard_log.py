"""`--log tensorboard`: the trainer mirrors every metric of metrics.jsonl into TensorBoard event files as it trains."""

from __future__ import annotations

import pytest

from geomola.runs.metrics_log import read_metrics_file, record_scalars


def test_train_policy_logs_the_same_scalars_to_tensorboard(synthetic_dataset, tmp_path):
    pytest.importorskip("tensorboard", reason="the viz extra brings tensorboard")
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
    from typer.testing import CliRunner

    from geomola.cli.app import app

    out = tmp_path / "policy"
    args = ["train-policy", "--data", str(synthetic_dataset), "--out", str(out), "--no-latents", "--steps", "4"]
    args += ["--set", "train.log_every=2", "--log", "tensorboard"]
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 0, result.output
    expected = {}
    for record in read_metrics_file(out / "metrics.jsonl"):
        for split, key, step, value in record_scalars(record):
            expected.setdefault(f"{split}/{key}", []).append((step, value))
    assert "train/loss" in expected and [s for s, _ in expected["train/loss"]] == [2, 4]
    acc = EventAccumulator(str(out / "tensorboard"))
    acc.Reload()
    assert set(acc.Tags()["scalars"]) == set(expected)
    for tag, points in expected.items():
        logged = [(e.step, e.value) for e in acc.Scalars(tag)]
        assert [s for s, _ in logged] == [s for s, _ in points], tag
        assert [v for _, v in logged] == pytest.approx([v for _, v in points], rel=1e-6), tag  # float32 events


def test_record_scalars_skip_flags_text_and_records_without_a_step():
    record = {"split": "val", "step": 3, "loss": 0.5, "ok": True, "note": "x", "lr": float("nan"), "epoch": 1}
    assert list(record_scalars(record)) == [("val", "loss", 3, 0.5)]
    assert list(record_scalars({"loss": 1.0})) == []
