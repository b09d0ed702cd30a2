"""Errors the toolkit raises for bad input: each names the file and the problem."""

from __future__ import annotations

from pathlib import Path


class GeomolaError(Exception):
    """Base class of every user-facing error; the CLI prints it and exits 1."""


class InputError(GeomolaError):
    """A raw or converted input is missing, truncated, malformed or inconsistent."""

    def __init__(self, path: str | Path | None, problem: str):
        self.path = None if path is None else str(path)
        self.problem = problem
        super().__init__(f"{self.path}: {problem}" if self.path else problem)

    def __reduce__(self):
        """Pickle with both fields so the error survives the trip back from a worker process."""
        return (type(self), (self.path, self.problem))


class ConfigError(GeomolaError):
    """A configuration value or flag combination is invalid."""
