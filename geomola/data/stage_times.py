"""Where a conversion's time goes: wall seconds per named stage, recorded only while asked for.

The driver activates a `StageTimes` for a run (`recording`), the stages wrap their work in
`stage(name)`; with nothing active `stage` returns one shared no-op context, so the stages cost a
global lookup when nobody measures. Times are exclusive: a stage nested in another is taken out of
the outer one, so the stages add up to the wall time they cover. benchmarks/convert.py prints them.
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from contextlib import AbstractContextManager, contextmanager, nullcontext

STAGES = (
    "plan",
    "read",
    "decode",
    "backproject",
    "half",
    "compress",
    "encode",
    "write",
    "statistics",
    "keyposes",
    "interprocess",
)
_OFF = nullcontext()


class StageTimes:
    """Accumulated exclusive wall seconds and entries per stage name (plain dicts: picklable, mergeable)."""

    def __init__(self) -> None:
        self.seconds: dict[str, float] = {}
        self.calls: dict[str, int] = {}
        self._inner: list[float] = []  # per open stage: seconds spent in stages nested inside it

    @contextmanager
    def stage(self, name: str) -> Iterator[None]:
        """Time the block as stage `name`, less the stages nested inside it."""
        self._inner.append(0.0)
        start = time.perf_counter()
        try:
            yield
        finally:
            elapsed = time.perf_counter() - start
            inner = self._inner.pop()
            self.add(name, elapsed - inner)
            if self._inner:
                self._inner[-1] += elapsed

    def add(self, name: str, seconds: float, calls: int = 1) -> None:
        """Count `seconds` (and `calls` entries) towards stage `name`."""
        self.seconds[name] = self.seconds.get(name, 0.0) + seconds
        self.calls[name] = self.calls.get(name, 0) + calls

    def merge(self, other: StageTimes, prefix: str = "") -> None:
        """Add another accumulator's totals (a worker process's, its names under `prefix`) to this one."""
        for name, seconds in other.seconds.items():
            self.add(prefix + name, seconds, other.calls.get(name, 0))

    def total(self) -> float:
        """Seconds over every stage."""
        return sum(self.seconds.values())

    def __getstate__(self) -> dict:
        return {"seconds": self.seconds, "calls": self.calls}

    def __setstate__(self, state: dict) -> None:
        self.__init__()
        self.seconds, self.calls = state["seconds"], state["calls"]


_active: StageTimes | None = None


def stage(name: str) -> AbstractContextManager[None]:
    """A context timing its block as stage `name` into the active StageTimes; a shared no-op when none is."""
    return _OFF if _active is None else _active.stage(name)


def active() -> StageTimes | None:
    """The StageTimes being recorded into, or None (then nothing is timed)."""
    return _active


@contextmanager
def recording(times: StageTimes | None) -> Iterator[StageTimes | None]:
    """Make `times` the active accumulator for the block (None: time nothing); the previous one after it."""
    global _active
    previous, _active = _active, times
    try:
        yield times
    finally:
        _active = previous
