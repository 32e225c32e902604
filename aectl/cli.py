"""The `aectl` command line: it parses, calls and prints; the work happens elsewhere.

Each command group lives in ``aectl/commands/<group>.py`` and exposes ``register(app)``.
"""

from __future__ import annotations

import importlib
import pkgutil
import sys

import typer
from typer.exceptions import TyperException

app = typer.Typer(
    name="aectl",
    help="Reproducible experiment manager for reinforcement-learning studies.\n\n"
         "Example: aectl sweep create bimodal-ae && aectl worker && aectl best-params",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)


def _register_commands() -> None:
    import aectl.commands

    for module in sorted(pkgutil.iter_modules(aectl.commands.__path__), key=lambda m: m.name):
        importlib.import_module(f"aectl.commands.{module.name}").register(app)


def main() -> None:
    _register_commands()
    try:
        code = app(standalone_mode=False)
    except TyperException as error:
        # One line, as every other user error: a wrong option or value (a usage error carries the
        # command it was given to), and where the help is.
        message = " ".join(error.format_message().split())
        if message:  # empty: a group called without a command, whose help has just been printed
            context = getattr(error, "ctx", None)
            hint = f" (see `{context.command_path} --help`)" if context is not None else ""
            print(f"aectl: error: {message}{hint}", file=sys.stderr)
        sys.exit(error.exit_code)
    except typer.Abort:  # Ctrl-C at a prompt or before a command took over the signal
        print("aectl: aborted", file=sys.stderr)
        sys.exit(130)
    sys.exit(code if isinstance(code, int) else 0)
