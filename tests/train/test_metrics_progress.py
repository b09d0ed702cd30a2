"""metrics.jsonl writing/reading and the progress helper's terminal and plain modes."""

from __future__ import annotations

import io
import math

import pytest
import torch

from geomola.errors import InputError
from geomola.runs.progress import Progress, format_fields, track
from geomola.train.metrics import MetricsWriter, read_metrics, truncate_metrics


def test_metrics_round_trip_torn_line_and_truncate(tmp_path):
    with MetricsWriter(tmp_path) as w:
        w.write({"step": 1, "loss": torch.tensor(0.5), "bad": math.nan})
        w.write({"step": 2, "loss": 0.25})
        w.write({"step": 3, "loss": 0.125})
    assert read_metrics(tmp_path) == [
        {"step": 1, "loss": 0.5, "bad": None},
        {"step": 2, "loss": 0.25},
        {"step": 3, "loss": 0.125},
    ]
    with open(tmp_path / "metrics.jsonl", "a") as f:
        f.write('{"step": 4, "lo')  # a crash mid-line
    assert [r["step"] for r in read_metrics(tmp_path)] == [1, 2, 3]
    truncate_metrics(tmp_path, 2)
    assert [r["step"] for r in read_metrics(tmp_path / "metrics.jsonl")] == [1, 2]
    assert read_metrics(tmp_path / "nothing") == []


def test_corrupt_middle_line_is_an_error(tmp_path):
    (tmp_path / "metrics.jsonl").write_text('{"step": 1}\nnot json\n{"step": 2}\n')
    with pytest.raises(InputError, match="line 2"):
        read_metrics(tmp_path)


class _Tty(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_plain_lines_when_not_a_terminal():
    out = io.StringIO()
    with Progress(10, "train", stream=out) as bar:
        bar.advance(3)
        bar.log({"loss": 0.123456, "step": 3})
    assert out.getvalue().startswith("train 3/10 [") and out.getvalue().endswith("loss=0.1235 step=3\n")
    assert format_fields({"a": 1e-5, "b": "x"}) == "a=1e-05 b=x"


def test_disabled_is_silent_and_tty_draws_a_bar():
    quiet = io.StringIO()
    assert list(track(range(4), description="x", enabled=False, stream=quiet)) == [0, 1, 2, 3]
    assert quiet.getvalue() == ""
    tty = _Tty()
    with Progress(5, "bar", stream=tty) as bar:
        bar.advance(5)
        bar.log({"loss": 1.0})
    assert "bar" in tty.getvalue() and "5/5" in tty.getvalue() and "loss=1" in tty.getvalue()


def test_track_plain_logs_every_n():
    out = io.StringIO()
    assert sum(track(range(6), description="conv", log_every=2, stream=out)) == 15
    lines = out.getvalue().splitlines()
    assert [ln.split()[1] for ln in lines] == ["2/6", "4/6", "6/6"]
    once = io.StringIO()
    list(track(range(3), description="conv", stream=once))
    assert once.getvalue().startswith("conv 3/3")
