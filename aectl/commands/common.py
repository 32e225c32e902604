"""What every command shares: the --db option and turning user errors into one clear line."""

from __future__ import annotations

import math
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


def check_seconds(option: str, value: float | None, zero_means: str | None = None) -> None:
    """A duration option must be a finite number of seconds above 0 (or 0 where ``zero_means`` says
    what 0 does). NaN passes every comparison and infinity overflows a database interval: a lease
    of either is never renewed properly and its job never reclaimed."""
    if value is None:
        return
    if not math.isfinite(value) or value < 0 or (value == 0 and zero_means is None):
        allowed = f"0 ({zero_means}) or positive" if zero_means else "positive"
        raise UserError(f"{option} must be a finite number of seconds, {allowed}; got {value}")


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
    except OSError as error:  # a path that cannot be written or read, a full disk: the user's to fix
        fail(describe_os_error(error))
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


def describe_os_error(error: OSError) -> str:
    """One line for a file-system error: which path, what went wrong, and for a full disk, that."""
    import errno

    where = f" {error.filename!r}" if error.filename is not None else ""
    reason = error.strerror or str(error) or type(error).__name__
    if error.errno in (errno.ENOSPC, errno.EDQUOT):
        return f"the disk is full: cannot write{where} ({reason}); free some space and try again"
    return f"cannot use{where}: {reason}"


def register(app: typer.Typer) -> None:  # this module adds no commands
    return None
