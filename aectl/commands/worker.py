"""`aectl worker`: run queued jobs in one or many processes until the queue is empty."""

from __future__ import annotations

from typing import Annotated, Optional

import typer

from aectl.commands.common import DbOption, UserError, check_seconds, user_errors

MOST_LEASE_S = 7 * 24 * 3600.0


def worker(
    procs: Annotated[Optional[int], typer.Option(
        "--procs", "-j", help="worker processes (default: the cores available)")] = None,
    sweep: Annotated[Optional[str], typer.Option("--sweep", help="only run jobs of this sweep")] = None,
    max_jobs: Annotated[Optional[int], typer.Option(
        "--max-jobs", help="stop after claiming this many jobs in all")] = None,
    max_time: Annotated[Optional[float], typer.Option(
        "--max-time", metavar="SECONDS",
        help="stop after this long; a job still running is released")] = None,
    wait: Annotated[bool, typer.Option(
        "--wait", help="keep polling for new jobs instead of exiting when the queue is empty")] = False,
    lease: Annotated[float, typer.Option(
        "--lease", metavar="SECONDS",
        help="lease length; a job whose worker stops renewing it is reclaimed after this")] = 300.0,
    max_attempts: Annotated[int, typer.Option(
        "--max-attempts", help="a job whose lease expired this many times is failed")] = 3,
    checkpoint_every: Annotated[float, typer.Option(
        "--checkpoint-every", metavar="SECONDS",
        help="save a running job's state this often (and when stopped), so it resumes instead of starting "
             "over; 0: no checkpoints")] = 600.0,
    shared_training: Annotated[bool, typer.Option(
        "--shared-training/--no-shared-training",
        help="train once for jobs that differ only in how they evaluate (sample vs mean action), each "
             "getting its own result")] = True,
    db_outage_limit: Annotated[float, typer.Option(
        "--db-outage-limit", metavar="SECONDS",
        help="while the database is unreachable or locked, retry for up to this long (training goes on "
             "meanwhile), then exit 2; 0: exit at the first failure")] = 600.0,
    device: Annotated[str, typer.Option(
        "--device", metavar="DEVICE",
        help="cpu, cuda or cuda:N: where the group engine computes; on a GPU a run's numbers are "
             "reproducible on the same kind of GPU with the same group width (its provenance names "
             "the device)")] = "cpu",
    db: DbOption = None,
) -> None:
    """Claim jobs from the queue, run them, and record their results.

    SIGTERM or Ctrl-C: stop at the next step, save a checkpoint, put the job back, exit 0.

    A second signal exits at once. Whoever claims the job next resumes it from its checkpoint.

    Many workers on many machines can share one PostgreSQL database. A database restart is waited
    out (--db-outage-limit): the worker logs when the outage starts and ends, and goes on.

    On a GPU (--device cuda) give the sweep a wider group (its protocol's group_width, say 256):
    one process then trains hundreds of runs at once.

    Example: aectl worker --procs 4 --sweep bimodal-ae --max-time 3500
    """
    from aectl.devices import resolve_device
    from aectl.worker import WorkerOptions, default_procs, run_workers

    with user_errors():
        for option, value in (("--procs", procs), ("--max-jobs", max_jobs), ("--max-attempts", max_attempts)):
            if value is not None and value < 1:
                raise UserError(f"{option} must be at least 1, got {value}")
        check_seconds("--max-time", max_time)
        check_seconds("--lease", lease)
        check_seconds("--checkpoint-every", checkpoint_every, zero_means="no checkpoints")
        check_seconds("--db-outage-limit", db_outage_limit, zero_means="no retries")
        try:
            resolve_device(device)
        except ValueError as error:
            raise UserError(str(error)) from None
        if lease > MOST_LEASE_S:
            raise UserError(f"--lease must be at most {MOST_LEASE_S:.0f} s (a week): a killed worker's job "
                            f"waits that long to be reclaimed; got {lease}")
        options = WorkerOptions(url=db, sweep=sweep, max_jobs=max_jobs, max_time=max_time, wait=wait,
                                lease_s=lease, max_attempts=max_attempts,
                                checkpoint_every_s=checkpoint_every or None,
                                share_training=shared_training, outage_limit_s=db_outage_limit,
                                device=device)
        summary = run_workers(options, procs or default_procs())
    outcome = summary.outcomes
    counts = summary.counts
    print(f"worker: {outcome['done']} done, {outcome['failed']} failed, {outcome['released']} released "
          f"in {summary.seconds:.1f} s; queue{' of ' + sweep if sweep else ''}: {counts['pending']} pending, "
          f"{counts['running']} running, {counts['done']} done, {counts['failed']} failed")
    if summary.exit_code:
        raise typer.Exit(summary.exit_code)


def register(app: typer.Typer) -> None:
    app.command("worker")(worker)
