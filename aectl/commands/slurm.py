"""`aectl slurm`: write (and optionally submit) a Slurm job array of aectl workers."""

from __future__ import annotations

import os
import shlex
import sys
from pathlib import Path
from typing import Annotated, Optional

import typer

from aectl.commands.common import DbOption, UserError, user_errors


def slurm(
    sweep: Annotated[Optional[str], typer.Option(
        "--sweep", help="run only this sweep's jobs (default: any job in the queue)")] = None,
    array: Annotated[int, typer.Option("--array", help="array tasks: workers started side by side")] = 1,
    time: Annotated[str, typer.Option(
        "--time", help="time limit of each task (HH:MM:SS or D-HH:MM:SS); the worker stops a few minutes "
                       "before it")] = "03:00:00",
    account: Annotated[Optional[str], typer.Option(
        "--account",
        help="allocation to charge, e.g. def-someprof (default: sbatch's, or $SBATCH_ACCOUNT)")] = None,
    cpus_per_task: Annotated[int, typer.Option("--cpus-per-task", help="cores of each task")] = 1,
    mem_per_cpu: Annotated[str, typer.Option("--mem-per-cpu", help="memory per core, e.g. 2G")] = "2G",
    procs_per_task: Annotated[Optional[int], typer.Option(
        "--procs-per-task", help="worker processes per task (default: --cpus-per-task)")] = None,
    job_name: Annotated[Optional[str], typer.Option(
        "--job-name", help="Slurm job name (default: aectl-SWEEP)")] = None,
    setup: Annotated[Optional[list[str]], typer.Option(
        "--setup",
        help="a shell line run before the worker, e.g. 'module load python/3.11' (repeatable)")] = None,
    sbatch_option: Annotated[Optional[list[str]], typer.Option(
        "--sbatch-option", help="one more #SBATCH directive, e.g. --partition=cpu (repeatable)")] = None,
    out: Annotated[Optional[Path], typer.Option(
        "--out",
        help="write the script to this file (default: print it, or pipe it to sbatch with --submit)")] = None,
    submit: Annotated[bool, typer.Option(
        "--submit", help="submit the array with sbatch and print its job id")] = False,
    device: Annotated[str, typer.Option(
        "--device", metavar="DEVICE",
        help="the workers' --device (cpu, cuda or cuda:N); with a GPU each task asks for one "
             "(--gpus-per-task=1) unless an --sbatch-option asks in the cluster's own way "
             "(--gres=gpu:...)")] = "cpu",
    db: DbOption = None,
) -> None:
    """Write an sbatch job-array script whose tasks run `aectl worker` until the queue is empty.

    Each task execs the worker with --max-time a few minutes short of --time, and Slurm sends it SIGTERM
    120 s before the limit (and on pre-emption or scancel): the worker then puts its unfinished job back in
    the queue and exits 0, so resubmitting the same script picks up where it stopped. Use PostgreSQL for
    arrays spread over several nodes; SQLite is safe on one node only.

    Example: aectl slurm --sweep bimodal-ae --array 20 --account def-someprof --db
    postgresql+psycopg://me@dbhost/aectl --submit
    """
    from aectl import slurm as slurm_script
    from aectl.db import resolve_url
    from aectl.outputs import output_problem

    with user_errors():
        problem = output_problem(out) if out is not None else None
        if problem:
            raise UserError(f"--out: {problem}")
        url = resolve_url(db)
        options = slurm_script.ArrayOptions(
            db_url=url, sweep=sweep, array=array, time=time, account=account, cpus_per_task=cpus_per_task,
            mem_per_cpu=mem_per_cpu, procs_per_task=procs_per_task, job_name=job_name,
            setup=tuple(setup or ()), sbatch_options=tuple(sbatch_option or ()), device=device)
        try:
            options.validate()
        except slurm_script.SlurmError as error:
            raise UserError(str(error)) from None
        if sweep:
            _check_sweep(url, sweep)
        invocation = "aectl " + shlex.join(sys.argv[1:]) if sys.argv[1:2] == ["slurm"] else "aectl slurm"
        script = slurm_script.render_script(options, invocation)
        warning = slurm_script.sqlite_warning(options)
        if warning:
            print(f"aectl: warning: {warning}", file=sys.stderr)
        if _has_password(url):
            print("aectl: warning: the script holds the database password; prefer ~/.pgpass "
                  "(a URL without the password) on shared clusters", file=sys.stderr)
        if out is not None:
            out.write_text(script)
            out.chmod(0o755)
            print(f"aectl: wrote {out}", file=sys.stderr)
        if not submit:
            if out is None:
                sys.stdout.write(script)
            return
        try:
            job_id = slurm_script.submit(script, str(out) if out is not None else None)
        except slurm_script.SlurmError as error:
            raise UserError(str(error)) from None
    print(job_id)
    print(f"aectl: submitted array job {job_id}: {array} task(s); output in "
          f"{os.getcwd()}/{options.output.replace('%A', job_id).replace('%a', '*')}", file=sys.stderr)


def _check_sweep(url: str, name: str) -> None:
    """Refuse a sweep the database does not hold, before anything reaches the cluster."""
    from sqlalchemy import select

    from aectl.db import Sweep, check_schema, make_engine

    engine = make_engine(url, read_only=True)
    try:
        check_schema(engine)
        with engine.connect() as conn:
            found = conn.execute(select(Sweep.id).where(Sweep.name == name)).first()
    finally:
        engine.dispose()
    if found is None:
        raise UserError(f"no sweep named {name!r} in the database; create it with `aectl sweep create`")


def _has_password(url: str) -> bool:
    from sqlalchemy.engine import make_url

    try:
        return bool(make_url(url).password)
    except Exception:
        return False


def register(app: typer.Typer) -> None:
    app.command("slurm")(slurm)
