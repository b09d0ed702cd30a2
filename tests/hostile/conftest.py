"""Helpers and fixtures of the hostile-input suite: run the real `geomola` entry point and read its one-line
error; a small converted dataset and a webdataset export of it to tamper with.

Files are grouped by what a hostile input achieved before the fix: test_code_* (code executed from a file),
test_lost_* (data lost), test_traceback_* (a raw traceback instead of one clear line), test_silent_* (a
silently wrong result); test_wds_*, test_store_checksums and test_policy_act_inputs mix the kinds and name
each case's kind in its docstring or comment.
"""

from __future__ import annotations

import shutil
import sys
from pathlib import Path

import pytest

import geomola


def run_cli(args: list[str], capsys: pytest.CaptureFixture) -> tuple[int, str]:
    """Run `geomola ARGS` through its console entry point; (exit code, stderr). A traceback fails the test."""
    from geomola.cli.app import main

    old = sys.argv
    sys.argv = ["geomola", *[str(a) for a in args]]
    try:
        main()
        code = 0
    except SystemExit as exc:
        code = int(exc.code or 0)
    finally:
        sys.argv = old
    return code, capsys.readouterr().err


def one_line_error(code: int, err: str) -> str:
    """The error line of a failed command, checking that it failed with exactly one line."""
    lines = [line for line in err.splitlines() if line.strip()]
    assert code == 1, err
    assert len(lines) == 1 and lines[0].startswith("error: "), err
    return lines[0]


def tree(folder: Path) -> dict[str, bytes]:
    """Every file under `folder` with its bytes (to show a folder was not touched)."""
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


REPO = Path(__file__).resolve().parents[2]

# A conversion in a child process that stops after `pause_after` frames: it writes READY, waits for GO
# (or dies with os._exit(137) when GO is "kill"), then goes on. argv: raw out pause_after workdir overwrite
PAUSED_CONVERSION = """
import os, sys, time
from pathlib import Path
from geomola.data import store
from geomola.pipelines.driver import ConvertOptions, convert
from geomola.pipelines.rlbench import RLBenchSource
raw, out, pause_after, work, overwrite = Path(sys.argv[1]), Path(sys.argv[2]), int(sys.argv[3]), Path(sys.argv[4]), sys.argv[5] == "1"
original, count = store.ShardWriter._append, [0]
def paused_append(self, frame):
    count[0] += 1
    if count[0] == pause_after:
        (work / "READY").write_text("")
        deadline = time.time() + 120
        while not (work / "GO").exists() and time.time() < deadline:
            time.sleep(0.05)
        if (work / "GO").read_text() == "kill":
            os._exit(137)
    original(self, frame)
store.ShardWriter._append = paused_append
convert(RLBenchSource(), raw, out, ConvertOptions(show_progress=False, episodes_per_shard=1, overwrite=overwrite))
"""


class PausedConversion:
    """A real conversion in a child process, held mid-run until released (or killed)."""

    def __init__(self, raw: Path, out: Path, work: Path, pause_after: int = 3, overwrite: bool = False):
        import subprocess
        import time

        work.mkdir(parents=True, exist_ok=True)
        self.work = work
        self.proc = subprocess.Popen(
            [
                sys.executable,
                "-c",
                PAUSED_CONVERSION,
                str(raw),
                str(out),
                str(pause_after),
                str(work),
                "1" if overwrite else "0",
            ],
            cwd=REPO,
        )
        deadline = time.time() + 120
        while not (work / "READY").exists():
            assert self.proc.poll() is None, "the paused conversion ended before it paused"
            assert time.time() < deadline, "the paused conversion never paused"
            time.sleep(0.05)

    def release(self, how: str = "go") -> int:
        """Let it go on ("go") or die as if killed ("kill"); its exit code."""
        (self.work / "GO").write_text(how)
        return self.proc.wait(timeout=120)


def rlbench_task(root: Path, n_episodes: int = 2, seed: int = 0) -> Path:
    """A tiny RLBench task folder (6 frames of 8x8 per episode, all five cameras recorded)."""
    from tests.fixtures.rlbench_writer import write_rlbench_task

    task = write_rlbench_task(root, n_episodes=n_episodes, n_frames=6, size=8)
    return task


@pytest.fixture(scope="session")
def small_dataset(tmp_path_factory) -> Path:
    """A valid two-camera converted dataset (3 episodes of 8 frames, 16x16, 2 shards), written once per session."""
    from tests.fixtures.synthetic import write_synthetic_dataset

    return write_synthetic_dataset(
        tmp_path_factory.mktemp("hostile") / "ds", n_episodes=3, length=8, cameras=("front", "wrist"), size=(16, 16)
    )


@pytest.fixture
def dataset_copy(small_dataset, tmp_path) -> Path:
    """A private copy of `small_dataset` a test may corrupt."""
    return Path(shutil.copytree(small_dataset, tmp_path / "ds"))


@pytest.fixture(scope="session")
def small_export(small_dataset, tmp_path_factory) -> Path:
    """The frame-window sampler of `small_dataset` exported as train (episodes 0, 1) and val (2), 4 samples a shard."""
    pytest.importorskip("webdataset")
    from geomola.data.wds_codec import encode_sample
    from geomola.data.wds_export import entry_bytes, export_training_samples
    from geomola.data.windows import FrameWindowDataset

    ds = geomola.open_dataset(small_dataset)
    train = FrameWindowDataset(ds, episodes=[0, 1], window=2, cameras=["front"])
    val = FrameWindowDataset(ds, episodes=[2], window=2, cameras=["front"])
    out = tmp_path_factory.mktemp("hostile") / "wds"
    export_training_samples(
        ds, out, "pretrain", {"train": train, "val": val}, 4 * entry_bytes(encode_sample(train[0])) + 2 * 10240
    )
    return out


@pytest.fixture
def export_copy(small_export, tmp_path) -> Path:
    """A private copy of `small_export` a test may tamper with."""
    return Path(shutil.copytree(small_export, tmp_path / "wds"))
