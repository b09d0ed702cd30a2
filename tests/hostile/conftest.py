"""Helpers of the hostile-input suite: run the real `geomola` entry point and read its one-line error.

Files are grouped by what a hostile input achieved before the fix: test_code_* (code executed
from a file), test_lost_* (data lost), test_traceback_* (a raw traceback instead of one clear
line), test_silent_* (a silently wrong result).
"""

from __future__ import annotations

import sys
from pathlib import Path

import pytest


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
