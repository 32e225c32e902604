"""`aectl sweep create|list|show|retry`: turn sweep files into queued jobs and look at them."""

from __future__ import annotations

import datetime
from typing import Annotated, Optional

import typer

from aectl.commands.common import DbOption, UserError, user_errors

sweep_app = typer.Typer(
    help="Create sweeps from presets or sweep files, and inspect them.\n\n"
         "Example: aectl sweep create bimodal-ae --runs 3 --train-steps 150",
    no_args_is_help=True)


@sweep_app.command("create")
def create(
    source: Annotated[str, typer.Argument(metavar="PRESET_OR_FILE",
                                          help="a preset name (see `aectl sweep list --presets`) or a sweep "
                                               ".toml file")],
    runs: Annotated[Optional[int], typer.Option(
        "--runs", help="runs (seeds 0..N-1) for every experiment")] = None,
    train_steps: Annotated[Optional[int], typer.Option(
        "--train-steps", help="training steps of every run (new configs)")] = None,
    grid_stride: Annotated[Optional[int], typer.Option(
        "--grid-stride", metavar="K",
        help="keep every K-th value of each swept list (2: the powers of ten of a 1-5 grid)")] = None,
    name: Annotated[Optional[str], typer.Option(
        "--name", help="sweep name in the database (default: the file's name)")] = None,
    diagnostics_every: Annotated[Optional[int], typer.Option(
        "--diagnostics-every", metavar="N",
        help="record every run's training diagnostics (losses, mean Q, ...) every N steps "
             "(new configs)")] = None,
    group_width: Annotated[Optional[int], typer.Option(
        "--group-width", metavar="W",
        help="train the runs in stacked groups of W (default 8, the build's width: docs/queue.md#groups); "
             "0 trains every run alone (other configs: a run's numbers depend on the engine)")] = None,
    dry_run: Annotated[bool, typer.Option(
        "--dry-run", help="show what would be created and what it would cost; write nothing")] = False,
    job_limit: Annotated[Optional[int], typer.Option(
        "--job-limit", metavar="N",
        help="refuse a sweep of more than N jobs (settings x runs), counted before it is expanded (default "
             "1,000,000)")] = None,
    estimate: EstimateOption = True,
    procs: ProcsOption = 2,
    db: DbOption = None,
) -> None:
    """Expand a sweep into configurations and queue one job per (configuration, seed).

    Creating the same sweep again adds nothing; more grid values or runs add only the new jobs. --runs,
    --train-steps and --grid-stride make a reduced scale, recorded with the sweep and printed on every
    report made from it.

    Example: aectl sweep create bimodal-ae --runs 2 --train-steps 100 --grid-stride 2 --name bimodal-ae-smoke
    """
    from aectl import sweeps
    from aectl.console import Ticker, display_url, print_table
    from aectl.costs import hours_text
    from aectl.db import DatabaseError, make_engine, resolve_url

    with user_errors():
        if job_limit is not None and job_limit < 1:
            raise UserError(f"--job-limit must be at least 1, got {job_limit}")
        spec = sweeps.load_sweep(source)
        with Ticker(f"building the configurations of {spec.name}") as ticker:
            plan = sweeps.plan_sweep(spec, runs=runs, train_steps=train_steps, grid_stride=grid_stride,
                                     name=name, diagnostics_every=diagnostics_every, group_width=group_width,
                                     job_limit=sweeps.DEFAULT_JOB_LIMIT if job_limit is None else job_limit,
                                     progress=ticker)
        groups = plan.groups()
        if dry_run:
            cost = _estimates([plan])[0] if estimate else None
            print_table(["label", "agent", "env", "configs", "runs", "jobs",
                         *(["core time"] if cost else [])],
                        [[g["label"], g["agent"], g["env"], g["configs"], g["runs"], g["jobs"],
                          *([hours_text(cost.by_group[(g["label"], g["agent"], g["env"])])] if cost else [])]
                         for g in groups],
                        title=f"sweep {plan.name} (dry run, nothing written)")
            if cost:
                print(f"estimated on this machine: {hours_text(cost.core_seconds)} of one core, "
                      f"{hours_text(cost.wall_seconds(procs))} with --procs {procs} on free cores")
            try:
                summary = sweeps.preview_sweep(_reader(db), plan)
                print(f"would add {summary.new_jobs} of {summary.jobs} jobs and {summary.new_configs} of "
                      f"{summary.configs} configs to {display_url(resolve_url(db))}")
            except DatabaseError as error:
                print(f"{len(plan.configs)} configs, {len(plan.job_keys())} jobs; not compared with the "
                      f"database: {error}")
            return
        summary = sweeps.create_sweep(make_engine(db), plan)
    changed = summary.new_jobs or summary.new_members
    verb = "created" if summary.created else "updated" if changed else "unchanged"
    print(f"sweep {summary.name} {verb}: {summary.configs} configs ({summary.new_configs} new), "
          f"{summary.jobs} jobs ({summary.new_jobs} new) in {display_url(resolve_url(db))}")


def _reader(db):
    from aectl.queue import open_queue

    return open_queue(db, read_only=True)


ProcsOption = Annotated[int, typer.Option(
    "--procs", min=1, help="worker processes the wall-time estimate assumes")]
EstimateOption = Annotated[bool, typer.Option("--estimate/--no-estimate",
                                              help="estimate the cost from short runs timed on this machine")]


def _estimates(plans: list) -> list:
    """Each plan's estimate from this machine's cached timings, timing the kinds not yet cached
    (and saying so, once) and writing the cache back once."""
    import sys

    from aectl import costs
    from aectl.console import Ticker

    cache = costs.CostCache()
    untimed = cache.untimed(config for plan in plans for config in plan.configs.values())
    try:
        if untimed:
            print(f"timing short runs of the {len(untimed)} kinds of run not yet measured on this machine "
                  f"(cached in {cache.path}) ...", file=sys.stderr)
            with Ticker("kinds of run timed", quiet_s=0.0) as ticker:
                for done, config in enumerate(untimed, 1):
                    cache.get(config)
                    ticker(done, len(untimed))
        if cache.busy:
            print(f"warning: {cache.busy} of this machine's cached timings were made while it was busy "
                  f"(load average above {costs.BUSY_LOAD_PER_CORE:g} per core), so the estimates may run "
                  "high; they are timed again when the machine is quieter", file=sys.stderr)
        return [costs.estimate(plan, cache) for plan in plans]
    finally:
        cache.save()


@sweep_app.command("list")
def list_(
    presets: Annotated[bool, typer.Option("--presets", help="list the built-in presets instead")] = False,
    estimate: EstimateOption = True,
    procs: ProcsOption = 2,
    db: DbOption = None,
) -> None:
    """List the sweeps in the database (or, with --presets, the presets that come with aectl, with their size
    and estimated cost on this machine).

    Example: aectl sweep list --presets --procs 2
    """
    from aectl import sweeps
    from aectl.console import Ticker, print_table
    from aectl.costs import hours_text

    with user_errors():
        if presets:
            names = sweeps.preset_names()
            plans = []
            with Ticker("presets read") as ticker:
                for name in names:
                    plans.append(sweeps.plan_sweep(sweeps.load_sweep(name)))
                    ticker(len(plans), len(names))
            estimates = _estimates(plans) if estimate else [None] * len(plans)
            rows = []
            for name, plan, found in zip(names, plans, estimates):
                cost = [hours_text(found.core_seconds),
                        hours_text(found.wall_seconds(procs))] if found else []
                rows.append([name, len(plan.spec.experiments), len(plan.configs), len(plan.job_keys()),
                             *cost, plan.spec.description])
            cost_headers = ["core time", f"wall time ({procs} procs)"] if estimate else []
            print_table(["preset", "experiments", "configs", "jobs", *cost_headers, "description"], rows)
            return
        rows = [[s["name"], s["configs"], s["jobs"], s["pending"], s["running"], s["done"], s["failed"],
                 s["diverged"], s["description"]] for s in sweeps.list_sweeps(_reader(db))]
    if not rows:
        print("no sweeps yet; create one with `aectl sweep create PRESET_OR_FILE`")
        return
    print_table(["sweep", "configs", "jobs", "pending", "running", "done", "failed", "diverged",
                 "description"], rows)


@sweep_app.command("show")
def show(
    name: Annotated[str, typer.Argument(help="the sweep's name in the database")],
    db: DbOption = None,
) -> None:
    """Show a sweep: where it came from, its size, and job counts per variant and environment.

    Example: aectl sweep show bimodal-ae
    """
    from aectl import sweeps
    from aectl.console import print_table

    with user_errors():
        detail = sweeps.show_sweep(_reader(db), name)
    created = datetime.datetime.fromtimestamp(detail["created_at"]).isoformat(sep=" ", timespec="seconds")
    scale = ", ".join(f"{k}={v}" for k, v in detail["scale"].items()) or "as defined"
    print(f"sweep:       {detail['name']}")
    print(f"description: {detail['description']}")
    print(f"source:      {detail['source']}")
    print(f"created:     {created}")
    print(f"scale:       {scale}")
    print(f"agents:      {', '.join(detail['agents'])}")
    print(f"envs:        {', '.join(detail['envs'])}")
    print(f"size:        {detail['configs']} configs, {detail['jobs']} jobs")
    print(f"jobs:        {detail['pending']} pending, {detail['running']} running, {detail['done']} done, "
          f"{detail['failed']} failed, {detail['diverged']} diverged")
    print_table(["label", "agent", "env", "configs", "runs", "jobs", "pending", "running", "done", "failed",
                 "diverged", "swept"],
                [[g["label"], g["agent"], g["env"], g["configs"], g["runs"], g["jobs"], g["pending"],
                  g["running"], g["done"], g["failed"], g["diverged"],
                  ", ".join(f"{k} ({n})" for k, n in g["swept"].items()) or "-"] for g in detail["groups"]])


@sweep_app.command("retry")
def retry(
    name: Annotated[str, typer.Argument(help="the sweep whose failed jobs run again")],
    db: DbOption = None,
) -> None:
    """Put a sweep's failed jobs back in the queue with a fresh attempt count.

    Example: aectl sweep retry bimodal-ae && aectl worker --sweep bimodal-ae
    """
    from aectl import queue, sweeps

    with user_errors():
        engine = queue.open_queue(db)
        with engine.connect() as conn:
            sweeps.get_sweep(conn, name)
        count = queue.requeue_failed(engine, name)
    print(f"{count} failed jobs of {name} back to pending")


def register(app: typer.Typer) -> None:
    app.add_typer(sweep_app, name="sweep")
