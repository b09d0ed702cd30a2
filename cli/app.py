"""The `geomola` command: one Typer app, one module per command group, each thin."""

from __future__ import annotations

import sys

import typer
import typer.main
from rich.markup import escape

from geomola.cli.console import err_console
from geomola.cli.options import prefer_passive_wait
from geomola.cli.usage import ClickException, UsageError
from geomola.errors import GeomolaError

app = typer.Typer(
    name="geomola",
    help="GeoMoLa: convert robot demos to pointmap videos, learn motion latents, train the 3D diffusion policy.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)


def _register() -> None:
    """Attach every command group; imports stay inside the commands so start-up is fast."""
    from geomola.cli import convert, inspect_dataset

    app.add_typer(convert.app, name="convert")
    inspect_dataset.register(app)
    for module_name in (
        "pretrain",
        "train_policy",
        "evaluate",
        "inspect_codes",
        "record",
        "rollout",
        "demo",
        "export",
        "view",
        "plot",
    ):
        try:
            module = __import__(f"geomola.cli.{module_name}", fromlist=["register"])
        except ModuleNotFoundError as exc:
            if exc.name != f"geomola.cli.{module_name}":
                raise
            continue
        if hasattr(module, "register"):
            module.register(app)


_register()


def main(args: list[str] | None = None) -> None:
    """Console-script entry point.

    Usage mistakes print click's usage line and one error line and exit 2; user-facing errors print one
    clear line and exit 1. Exceptions are matched against the click that typer itself runs on, which
    typer 0.2x vendors as `typer._click`, so the plain `click` package's classes would never match.
    OpenMP's passive wait policy is asked for first, before any command imports torch.
    """
    prefer_passive_wait()
    try:
        code = app(args=args, standalone_mode=False)  # click returns the code of a typer.Exit here
        if isinstance(code, int) and code:
            sys.exit(code)
    except GeomolaError as exc:
        err_console.print(f"[bold red]error:[/] {escape(str(exc))}", highlight=False)  # brackets in the text stay text
        sys.exit(1)
    except OSError as exc:  # the file system refused (permissions, disk full): say which file, no traceback
        where = f"{exc.filename}: " if exc.filename else ""
        err_console.print(f"[bold red]error:[/] {where}{exc.strerror or exc}", highlight=False)
        sys.exit(1)
    except typer.Exit as exc:
        sys.exit(exc.exit_code)
    except typer.Abort:
        err_console.print("aborted")
        sys.exit(130)
    except ClickException as exc:
        if isinstance(exc, UsageError) and exc.ctx is None:  # a few parser errors lose their context
            exc.ctx = _deepest_context(sys.argv[1:] if args is None else args)
        exc.show()
        sys.exit(exc.exit_code)


def _deepest_context(args: list[str]) -> typer.Context:
    """A bare context of the deepest (sub)command named in ARGS, so a usage error can print its usage line."""
    command = typer.main.get_command(app)
    ctx = command.make_context(_program_name(), [], resilient_parsing=True)
    for word in args:
        child = getattr(command, "commands", {}).get(word)
        if child is None:
            break
        command, ctx = child, child.make_context(word, [], parent=ctx, resilient_parsing=True)
    return ctx


def _program_name() -> str:
    """`geomola`, or `python -m geomola.cli.app` when run as a module (as click names it)."""
    return "python -m geomola.cli.app" if sys.argv[0].endswith(".py") else "geomola"


if __name__ == "__main__":
    main()
