"""Progress for long loops: a rich bar on a terminal, a plain periodic log line otherwise."""

from __future__ import annotations

import sys
import time
from collections.abc import Iterable, Iterator
from typing import Any, TextIO, TypeVar

T = TypeVar("T")


def _fmt(value: Any) -> str:
    """Compact text of a logged value."""
    if isinstance(value, float):
        return f"{value:.4g}"
    return str(value)


def format_fields(fields: dict[str, Any]) -> str:
    """'key=value key=value' with floats to 4 significant digits."""
    return " ".join(f"{k}={_fmt(v)}" for k, v in fields.items())


class Progress:
    """Progress of `total` units: rich bar when `stream` is a TTY and enabled, else plain lines at `log()`.

    Use as a context manager; `advance(n)` moves the bar, `log(fields)` shows the latest metrics
    (on the bar, or as a printed line when not on a terminal). Disabled (e.g. on non-main DDP
    ranks) it prints nothing.
    """

    def __init__(
        self,
        total: int | None,
        description: str = "",
        enabled: bool = True,
        stream: TextIO | None = None,
        start: int = 0,
    ):
        self.total, self.description, self.enabled = total, description, enabled
        self.stream = stream or sys.stdout
        self.tty = enabled and bool(getattr(self.stream, "isatty", lambda: False)())
        self.completed = start
        self._bar = None
        self._task = None
        self._t0 = time.monotonic()

    def __enter__(self) -> Progress:
        if self.tty:
            from rich.console import Console
            from rich.progress import BarColumn, MofNCompleteColumn, TextColumn, TimeElapsedColumn, TimeRemainingColumn
            from rich.progress import Progress as RichProgress

            self._bar = RichProgress(
                TextColumn("{task.description}"),
                BarColumn(),
                MofNCompleteColumn(),
                TimeElapsedColumn(),
                TimeRemainingColumn(),
                TextColumn("{task.fields[info]}"),
                console=Console(file=self.stream),
            )
            self._bar.__enter__()
            self._task = self._bar.add_task(self.description, total=self.total, completed=self.completed, info="")
        return self

    def __exit__(self, *exc: object) -> None:
        if self._bar is not None:
            self._bar.__exit__(*exc)
            self._bar = None

    def advance(self, n: int = 1) -> None:
        """Count `n` more units done."""
        self.completed += n
        if self._bar is not None:
            self._bar.update(self._task, advance=n)

    def log(self, fields: dict[str, Any]) -> None:
        """Show `fields`: on the bar (TTY) or as one plain line with the position (otherwise)."""
        if not self.enabled:
            return
        text = format_fields(fields)
        if self._bar is not None:
            self._bar.update(self._task, info=text)
        else:
            of = f"/{self.total}" if self.total else ""
            elapsed = time.monotonic() - self._t0
            print(
                f"{self.description} {self.completed}{of} [{elapsed:.0f}s] {text}".strip(), file=self.stream, flush=True
            )


def track(
    iterable: Iterable[T],
    total: int | None = None,
    description: str = "",
    enabled: bool = True,
    log_every: int = 0,
    stream: TextIO | None = None,
) -> Iterator[T]:
    """Iterate with progress: a bar on a terminal; elsewhere a plain line every `log_every` items (0: at the end)."""
    if total is None and hasattr(iterable, "__len__"):
        total = len(iterable)  # type: ignore[arg-type]
    with Progress(total, description, enabled, stream) as bar:
        for item in iterable:
            yield item
            bar.advance()
            if not bar.tty and log_every and bar.completed % log_every == 0:
                bar.log({})
        if not bar.tty and not (log_every and bar.completed % log_every == 0):
            bar.log({})
