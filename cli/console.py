"""The consoles every command prints through: messages never wrap mid-line (greppable logs)."""

from __future__ import annotations

from rich.console import Console

console = Console(soft_wrap=True, highlight=False)
err_console = Console(stderr=True, soft_wrap=True, highlight=False)
