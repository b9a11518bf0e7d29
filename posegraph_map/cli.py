"""The ``posegraph-map`` command line.

Only this module turns exceptions into exit codes: an ``InputError`` (bad user input)
becomes a one-line message on stderr and exit status 2.
"""

from __future__ import annotations

import importlib
import logging
import pkgutil
import sys

import typer

from posegraph_map import commands
from posegraph_map.errors import InputError, RotationError

app = typer.Typer(
    name="posegraph-map",
    help=(
        "Turn a robot arm's RGB-D wall scan into an accurate 3D map.\n\n"
        "Examples:\n\n"
        "  posegraph-map demo                          # simulate the 'paper' wall and map it\n\n"
        "  posegraph-map simulate paper /tmp/paper     # write a scan session with truth/\n\n"
        "  posegraph-map validate /tmp/paper           # check a session against the spec\n\n"
        "  posegraph-map run /tmp/paper --out /tmp/map # refine, fuse, record\n\n"
        "  posegraph-map calibrate /tmp/paper --out hand_eye.yaml\n\n"
        "  posegraph-map detect-qr photo.png --json"
    ),
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)


def _register_commands() -> None:
    for info in sorted(pkgutil.iter_modules(commands.__path__), key=lambda m: m.name):
        module = importlib.import_module(f"{commands.__name__}.{info.name}")
        register = getattr(module, "register", None)
        if callable(register):
            register(app)


_register_commands()

ABORTED = 130  # exit status after Ctrl-C (128 + SIGINT), as shells report it


@app.callback()
def _main(
    verbose: bool = typer.Option(False, "--verbose", "-v", help="Log debug messages."),
) -> None:
    logging.basicConfig(level=logging.DEBUG if verbose else logging.WARNING, format="%(levelname)s %(name)s: %(message)s")


def main(argv: list[str] | None = None) -> int:
    """Console-script entry point; returns the exit status."""
    try:
        status = app(args=argv, standalone_mode=False)
    except KeyboardInterrupt:  # Ctrl-C outside a command's body (typer turns one inside it into exit 130)
        status = ABORTED
    except (InputError, RotationError) as err:
        typer.echo(f"error: {err}", err=True)
        return 2
    except typer.Exit as exit_:
        return int(exit_.exit_code or 0)
    except typer.Abort:
        typer.echo("aborted", err=True)
        return ABORTED
    except Exception as err:
        # Usage errors (typer bundles its own copy of click's exceptions) carry their exit code.
        if callable(getattr(err, "show", None)) and isinstance(getattr(err, "exit_code", None), int):
            err.show()
            return err.exit_code
        raise
    # without standalone mode typer *returns* an exit code: a command's typer.Exit(n), or 130 for Ctrl-C
    if status == ABORTED:
        typer.echo("aborted", err=True)
    return status if isinstance(status, int) and not isinstance(status, bool) else 0


if __name__ == "__main__":
    sys.exit(main())
