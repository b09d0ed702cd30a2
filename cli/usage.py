"""Usage mistakes, whichever click typer runs on: typer 0.2x vendors it as `typer._click`, older typer uses `click`.

The console script catches these to print click's usage line and one error line, then exit 2.
"""

from __future__ import annotations

import importlib
from typing import NoReturn

import typer


def _click_base(name: str) -> type[Exception]:
    """The class called NAME in the ancestry of typer.BadParameter, i.e. in typer's own click."""
    for cls in typer.BadParameter.__mro__:
        if cls.__name__ == name:
            return cls
    raise RuntimeError(f"typer.BadParameter has no {name} ancestor: unsupported typer {typer.__version__}")


ClickException: type[Exception] = _click_base("ClickException")
UsageError: type[Exception] = _click_base("UsageError")
_click_globals = importlib.import_module(ClickException.__module__.rsplit(".", 1)[0] + ".globals")


def bad_value(message: str, option: str) -> NoReturn:
    """Refuse an option value that parsed as text but means nothing, as click refuses a wrong type (exit 2)."""
    raise typer.BadParameter(message, ctx=_click_globals.get_current_context(silent=True), param_hint=f"'{option}'")


def usage_mistake(message: str) -> NoReturn:
    """Refuse a combination of options that click cannot check by itself (exit 2, with the usage line)."""
    raise UsageError(message, ctx=_click_globals.get_current_context(silent=True))
