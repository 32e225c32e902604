"""`aectl export`: finished runs, evaluation curves and episodes as CSV or Parquet files."""

from __future__ import annotations

import sys
from typing import Annotated, Optional

import typer

from aectl.commands.common import DbOption, UserError, env_name, user_errors


def export_command(
    out: Annotated[str, typer.Argument(metavar="DIR", help="Directory to write runs, evaluations and episodes into.")],
    db: DbOption = None,
    sweep: Annotated[Optional[str], typer.Option("--sweep", help="Only this sweep (default: every sweep).")] = None,
    env: Annotated[Optional[str], typer.Option("--env", callback=env_name, help="Only this environment.")] = None,
    label: Annotated[Optional[list[str]], typer.Option("--label", help="Only this variant; repeat for several.")] = None,
    fmt: Annotated[str, typer.Option("--format", metavar="csv|parquet", help="csv or parquet.")] = "csv",
    table: Annotated[Optional[list[str]], typer.Option(
        "--table", metavar="runs|evaluations|episodes", help="Only this table: runs, evaluations or episodes; repeat for several (default: all).")] = None,
) -> None:
    """Write finished runs as flat tables: DIR/runs, DIR/evaluations and DIR/episodes (.csv or .parquet).

    runs: one row per finished run and sweep membership, with its summary and every hyperparameter as a column. evaluations: one row per evaluation point. episodes: one row per training episode (return, length). The database is only read.

    Example: aectl export results --sweep bimodal-ae --format parquet
    """
    with user_errors():
        from aectl.reports import ReportError, Selection, reading
        from aectl.reports.export import TABLES, export

        try:
            with reading(db) as engine:
                export(engine, out, fmt, Selection(sweep, env, tuple(label or ())), table or TABLES,
                       on_table=lambda name, path, rows: print(f"wrote {path} ({rows} rows)", file=sys.stderr))
        except ReportError as error:
            raise UserError(str(error)) from None


def register(app: typer.Typer) -> None:
    app.command("export")(export_command)
