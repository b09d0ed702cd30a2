"""Stage timing of conversions: exclusive nesting, nothing recorded when off, worker times merged."""

from __future__ import annotations

import pickle
import time

import pytest

from geomola.data import stage_times
from geomola.data.stage_times import StageTimes, recording, stage
from geomola.pipelines.aloha import AlohaSource
from geomola.pipelines.driver import ConvertOptions, convert
from tests.fixtures.aloha_writer import write_aloha_dataset


def test_nested_stage_is_taken_out_of_the_outer_one():
    times = StageTimes()
    with recording(times):
        with stage("read"):
            time.sleep(0.02)
            with stage("decode"):
                time.sleep(0.05)
        with stage("decode"):
            time.sleep(0.01)
    assert times.calls == {"read": 1, "decode": 2}
    assert 0.015 < times.seconds["read"] < 0.045  # 20 ms of its own, not the 70 ms it spans
    assert 0.055 < times.seconds["decode"] < 0.1
    assert times.total() == pytest.approx(times.seconds["read"] + times.seconds["decode"])


def test_nothing_is_recorded_without_an_active_accumulator():
    assert stage_times.active() is None
    first, second = stage("read"), stage("write")
    assert first is second  # one shared no-op context
    with first:
        pass
    times = StageTimes()
    with recording(times):
        assert stage_times.active() is times
        with recording(None):
            with stage("read"):
                pass
    assert stage_times.active() is None and times.seconds == {}


def test_merge_and_pickle_keep_the_totals():
    worker = StageTimes()
    worker.add("compress", 0.25, calls=4)
    worker = pickle.loads(pickle.dumps(worker))
    parent = StageTimes()
    parent.add("write", 0.5)
    parent.merge(worker, prefix="workers/")
    parent.merge(worker, prefix="workers/")
    assert parent.seconds == {"write": 0.5, "workers/compress": 0.5}
    assert parent.calls == {"write": 1, "workers/compress": 8}


@pytest.mark.parametrize("jobs", [1, 2])
def test_a_conversion_reports_its_stages(tmp_path, jobs):
    raw = tmp_path / "raw" / "task"
    write_aloha_dataset(raw, n_episodes=2, T=10, size=(24, 32), compressed=True, depth="cam_depth")
    times = StageTimes()
    convert(AlohaSource(), raw, tmp_path / "out", ConvertOptions(jobs=jobs, show_progress=False, times=times))
    prefix = "" if jobs == 1 else "workers/"
    for name in ("decode", "backproject", "half", "compress", "statistics"):
        assert times.calls[prefix + name] >= 20, name  # every frame passes each stage
    assert times.calls[prefix + "read"] >= 4  # the file's frames are read a chunk at a time
    for name in ("write", "keyposes", "statistics"):
        assert times.calls[name] >= 1
    if jobs == 2:
        assert times.calls["interprocess"] >= 2 and times.calls["workers/interprocess"] >= 2
        assert "decode" not in times.calls  # the parent decodes nothing
        assert times.calls["keyposes"] == 1  # the parent opens only the first episode (for the layout)
        assert times.calls["workers/keyposes"] == 1  # and the workers only the other: none is opened twice
    untimed = tmp_path / "untimed"
    convert(AlohaSource(), raw, untimed, ConvertOptions(jobs=jobs, show_progress=False))
    assert stage_times.active() is None
