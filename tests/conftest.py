"""Shared test fixtures: the real sample data location, small converted datasets, a pretended machine (CPUs, load)."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

os.environ.setdefault("OMP_NUM_THREADS", "2")
if int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1")) > 1:
    # several pytest-xdist workers share the cores: one thread each, and OpenMP threads that sleep
    # rather than spin while they wait (spinning beside another job makes torch 5-10x slower)
    os.environ["OMP_NUM_THREADS"] = "1"
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = REPO.parent / "shared" / "data"
RLBENCH_SAMPLE = SHARED_DATA / "rlbench" / "open_drawer"
CALVIN_FRAME = SHARED_DATA / "calvin" / "frames" / "episode_0358482.npz"


def pytest_collection_modifyitems(config, items) -> None:
    """The longest tests first (`slow(minutes=...)`, then other slow ones): pytest-xdist hands tests out
    one at a time (`--maxschedchunk=1` in pyproject.toml), so the long trainings start on different
    workers instead of one after another at the end."""

    def expected_minutes(item) -> float:
        mark = item.get_closest_marker("slow")
        return 0.0 if mark is None else float(mark.kwargs.get("minutes", 0.5))

    ranked = sorted(items, key=expected_minutes, reverse=True)
    slow = [i for i in ranked if expected_minutes(i) > 0]
    quick = ranked[len(slow) :]
    # xdist keeps two tests queued per worker: a quick one after each slow one keeps the next slow test
    # off the worker that is busy with the previous one
    order = [t for k, s in enumerate(slow) for t in ([s, quick[k]] if k < len(quick) else [s])]
    items[:] = order + quick[len(slow) :]


def require(path: Path) -> Path:
    """Skip the calling test with a reason when a real sample is absent."""
    if not path.exists():
        pytest.skip(f"real sample {path} is absent (it lives in ../shared/data, outside the repository)")
    return path


@pytest.fixture(scope="session")
def rlbench_sample() -> Path:
    """The three real open_drawer demos (PerAct layout)."""
    return require(RLBENCH_SAMPLE)


@pytest.fixture(scope="session")
def rlbench_converted(tmp_path_factory, rlbench_sample) -> Path:
    """The real RLBench sample converted once per session with default options."""
    from geomola.pipelines.driver import ConvertOptions, convert
    from geomola.pipelines.rlbench import RLBenchSource

    out = tmp_path_factory.mktemp("rlbench") / "open_drawer"
    convert(RLBenchSource(), rlbench_sample, out, ConvertOptions(show_progress=False))
    return out


@pytest.fixture(scope="session")
def synthetic_dataset(tmp_path_factory) -> Path:
    """A tiny synthetic dataset written through the real driver."""
    from tests.fixtures.synthetic import write_synthetic_dataset

    return write_synthetic_dataset(tmp_path_factory.mktemp("synthetic") / "ds")


@pytest.fixture
def torch_threads():
    """Put torch's thread count back after the test."""
    import torch

    before = torch.get_num_threads()
    yield
    torch.set_num_threads(before)


@pytest.fixture
def machine(monkeypatch):
    """make(cpus, load, affinity=None, ranks=None): pretend a machine of CPUS CPUs at 1-minute load LOAD, of which
    this process may use AFFINITY (default all), with RANKS torchrun ranks on it, and no OMP_NUM_THREADS."""

    def make(cpus: int, load: float, affinity: int | None = None, ranks: int | None = None) -> None:
        monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
        monkeypatch.delenv("LOCAL_WORLD_SIZE", raising=False)
        if ranks is not None:
            monkeypatch.setenv("LOCAL_WORLD_SIZE", str(ranks))
        monkeypatch.setattr(os, "cpu_count", lambda: cpus)
        monkeypatch.setattr(os, "sched_getaffinity", lambda pid: set(range(affinity or cpus)))
        monkeypatch.setattr(os, "getloadavg", lambda: (load, load, load))

    return make
