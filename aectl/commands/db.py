"""`aectl db init|upgrade`: the one place (with `sweep create`) where the schema is made or changed."""

from __future__ import annotations

import typer

from aectl.commands.common import DbOption, user_errors
from aectl.db import resolve_url

db_app = typer.Typer(help="Create or upgrade the database schema.\n\n"
                          "Example: aectl db init --db postgresql+psycopg://user@host/aectl",
                     no_args_is_help=True)


@db_app.command("init")
def init(db: DbOption = None) -> None:
    """Create the tables if they are missing (an existing aectl database is left as it is).

    Run it once before starting workers on many machines, so that none of them finds no schema.

    Example: aectl db init --db sqlite:///study.db
    """
    from aectl.console import display_url
    from aectl.db import SCHEMA_VERSION, init_schema, make_engine, resolve_url

    with user_errors():
        init_schema(make_engine(db))
    print(f"database ready at {display_url(resolve_url(db))} (schema {SCHEMA_VERSION})")


@db_app.command("upgrade")
def upgrade(db: DbOption = None) -> None:
    """Bring a database made by an older aectl to this aectl's schema, in place and in one
    transaction; running it again changes nothing, and a database made by a newer aectl is refused.

    Stop the workers first; start them again (with this aectl) once it has run.

    Example: aectl db upgrade --db sqlite:///study.db
    """
    from aectl.console import display_url
    from aectl.migrations import upgrade as upgrade_schema
    from aectl.queue import open_queue

    with user_errors():
        engine = open_queue(db, check=False)  # a missing SQLite file is an error, not a new database
        done = upgrade_schema(engine)
        engine.dispose()
    where = display_url(resolve_url(db))
    if not done.changed:
        print(f"database at {where} is at schema {done.to_version}; nothing to upgrade")
        return
    added = [f"table {name}" for name in done.tables] + [f"column {name}" for name in done.columns]
    print(f"database at {where} upgraded from schema {done.from_version} to {done.to_version}"
          + (f": added {', '.join(added)}" if added else ""))


def register(app: typer.Typer) -> None:
    app.add_typer(db_app, name="db")
