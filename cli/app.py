"""The `geomola` command: one Typer app, one module per command group, each thin."""

from __future__ import annotations

import sys

import typer

from geomola.cli.console import err_console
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
    for module_name in ("pretrain", "train_policy", "evaluate", "inspect_codes", "record", "rollout", "demo", "export"):
        try:
            module = __import__(f"geomola.cli.{module_name}", fromlist=["register"])
        except ModuleNotFoundError as exc:
            if exc.name != f"geomola.cli.{module_name}":
                raise
            continue
        if hasattr(module, "register"):
            module.register(app)


_register()


def main() -> None:
    """Console-script entry point: user-facing errors print one clear line and exit 1."""
    try:
        code = app(standalone_mode=False)  # click returns the code of a typer.Exit here
        if isinstance(code, int) and code:
            sys.exit(code)
    except GeomolaError as exc:
        err_console.print(f"[bold red]error:[/] {exc}", highlight=False)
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
    except Exception as exc:  # click usage errors
        import click

        if isinstance(exc, click.ClickException):
            exc.show()
            sys.exit(exc.exit_code)
        raise


if __name__ == "__main__":
    main()
