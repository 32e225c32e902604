"""What every command shares: the --db option and turning user errors into one clear line."""

from __future__ import annotations

import sys
from contextlib import contextmanager
from typing import Annotated, NoReturn, Optional

import typer

from aectl.db import DatabaseError

DbOption = Annotated[Optional[str], typer.Option(
    "--db", envvar="AECTL_DB", show_envvar=True,
    help="SQLAlchemy database URL (default: sqlite:///aectl.db in the working directory).")]


def _canonical(value, known):
    """``value`` as the name in ``known()`` it means, ignoring case (bimodal -> Bimodal); a name
    that matches none, or several, stays as typed, for the command to report."""
    if not value:
        return value
    if isinstance(value, (list, tuple)):
        return [_canonical(one, known) for one in value]
    names = list(known())
    if value in names:
        return value
    matches = [name for name in names if name.lower() == value.lower()]
    return matches[0] if len(matches) == 1 else value


def env_name(value):
    """An --env option's callback: the environment's short name in its own spelling."""
    from envs.factory import ENVIRONMENTS

    return _canonical(value, lambda: ENVIRONMENTS)


def agent_name(value):
    """An --agent option's callback: the agent's key in its own spelling."""
    from agents.registry import agent_keys

    return _canonical(value, agent_keys)


class UserError(ValueError):
    """Anything a user got wrong that a command detects itself."""


def fail(message: str, code: int = 2) -> NoReturn:
    print(f"aectl: error: {message}", file=sys.stderr)
    raise typer.Exit(code)


@contextmanager
def user_errors():
    """Turn every error a user can cause into one line on stderr and exit status 2."""
    try:
        yield
    except (UserError, DatabaseError) as error:
        fail(str(error))
    except Exception as error:
        if isinstance(error, (typer.Exit, typer.Abort)):
            raise
        from aectl.outages import explain, is_transient

        if is_transient(error):  # a lock held past the busy timeout, a server that is down
            fail(explain(error))
        # Imported here, not at the top: aectl.config pulls in the agents and torch (about a second),
        # which commands that only read the database never need.
        from aectl.config import USER_ERRORS

        if isinstance(error, USER_ERRORS):
            fail(str(error))
        raise


def register(app: typer.Typer) -> None:  # this module adds no commands
    return None
