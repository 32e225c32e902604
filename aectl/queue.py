"""The job queue: claim, heartbeat, finish, fail, release, reclaim. It knows the database, not agents.

A job moves  pending -> running -> done | failed,  and back to pending when its lease expires
(a worker died), its worker releases it (a signal asked the worker to stop) or a user retries it.

    claim      one statement takes the oldest pending job, counts an attempt and stamps a lease:
                   UPDATE jobs SET state='running', ... WHERE id = (SELECT id ... LIMIT 1) RETURNING ...
               SQLite runs it inside BEGIN IMMEDIATE (the write lock is held from the start, so two
               processes can never pick the same row); PostgreSQL locks the chosen row with
               FOR UPDATE SKIP LOCKED, so concurrent claimers skip each other's rows instead of waiting.
               claim_variants then takes the pending jobs that one training can serve with it.
    heartbeat  renews the lease and records the run's step; False when the job is no longer ours
    finish     fenced: accepted only while the job is running under the same worker AND attempt that
               claimed it; the result, its evaluation curve, its training diagnostics (if it
               recorded any) and state='done' go in one transaction
    reclaim    expired leases go back to pending, or to failed once max_attempts are used up
    requeue    `aectl retry`: failed or diverged jobs back to pending (a diverged run's result and
               curve and diagnostics are deleted in the same transaction)

Every time that decides ownership comes from the database's clock (``db_now()``), never a worker's.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import time
import typing
from contextlib import contextmanager
from typing import Any, Iterable, Iterator

from sqlalchemy import String, Table, and_, case, cast, exists, func, insert, select, update
from sqlalchemy.engine import Connection, Engine

from aectl.db import (
    JOB_STATES,
    Config,
    DatabaseError,
    Diagnostic,
    Evaluation,
    Job,
    Result,
    Sweep,
    SweepMember,
    begin_immediate,
    check_schema,
    db_now,
    make_engine,
    pack,
    resolve_url,
)

DEFAULT_LEASE_S = 300.0
DEFAULT_MAX_ATTEMPTS = 3
_CLAIM_TRIES = 20

# The models' Core tables (SQLAlchemy types ``__table__`` as a plain FromClause, hence the casts).
jobs = typing.cast(Table, Job.__table__)
result_table = typing.cast(Table, Result.__table__)
evaluation_table = typing.cast(Table, Evaluation.__table__)
diagnostic_table = typing.cast(Table, Diagnostic.__table__)


@dataclasses.dataclass(frozen=True)
class ClaimedJob:
    """A job as one worker holds it: (worker, attempts) is the fencing token of this claim."""

    id: int
    config_id: str
    seed: int
    attempts: int
    worker: str
    spec: str  # the config's canonical JSON


def open_queue(url: str | None = None, *, read_only: bool = False, check: bool = True) -> Engine:
    """An engine on an existing aectl database; never creates a file or a table.

    Workers start many at once: they only check the schema, so none of them races to create it.
    Commands that only read (status, reports) pass ``read_only``; `aectl db upgrade`, which reads
    the version itself, passes ``check=False``.
    """
    url = resolve_url(url)
    if url.startswith("sqlite"):
        path = url.split(":///", 1)[-1].split("?", 1)[0]
        if path and path != ":memory:" and not path.startswith("file:") and not os.path.exists(path):
            raise DatabaseError(f"no aectl database at {path}; create one with `aectl sweep create` "
                                "or point --db / AECTL_DB at yours")
    engine = make_engine(url, read_only=read_only)
    if check:
        check_schema(engine)
    return engine


@contextmanager
def write_transaction(engine: Engine) -> Iterator[Connection]:
    """A write transaction; on SQLite it takes the write lock at BEGIN (no lock upgrade later)."""
    with engine.connect() as conn:
        begin_immediate(conn)
        with conn.begin():
            yield conn


def in_sweep(job_table, sweep: str):
    """SQL condition: the job belongs to the sweep named ``sweep`` (its config and a seed below runs)."""
    return exists().where(SweepMember.config_id == job_table.c.config_id,
                          job_table.c.seed < SweepMember.runs,
                          SweepMember.sweep_id == Sweep.id, Sweep.name == sweep)


# -- claiming ------------------------------------------------------------------------------------
def _claimed_by(worker_id: str, lease_s: float) -> dict:
    """The column values of a claim: running under ``worker_id``, one more attempt, a fresh lease."""
    return {"state": "running", "worker": worker_id, "attempts": jobs.c.attempts + 1,
            "lease_expires": db_now() + float(lease_s), "started_at": db_now(), "finished_at": None,
            "step": None}


def claim(engine: Engine, worker_id: str, lease_s: float = DEFAULT_LEASE_S,
          sweep: str | None = None) -> ClaimedJob | None:
    """Atomically take one pending job (lowest seed first, then oldest) or return None."""
    candidate = jobs.alias("candidate")
    pick = select(candidate.c.id).where(candidate.c.state == "pending")
    if sweep is not None:
        pick = pick.where(in_sweep(candidate, sweep))
    # Lowest seed first: a half-finished sweep already holds run 0 of every setting.
    # SKIP LOCKED is the PostgreSQL half of the dialect switch; SQLite renders no FOR UPDATE and
    # relies on BEGIN IMMEDIATE instead.
    pick = pick.order_by(candidate.c.seed, candidate.c.id).limit(1)
    locked_pick = pick.with_for_update(skip_locked=True)
    statement = (update(jobs).where(jobs.c.id == locked_pick.scalar_subquery(), jobs.c.state == "pending")
                 .values(**_claimed_by(worker_id, lease_s))
                 .returning(jobs.c.id, jobs.c.config_id, jobs.c.seed, jobs.c.attempts))
    # On PostgreSQL a claim can come back empty while pending rows exist: rows other claimers hold
    # are skipped, and a row whose state changed under the lock is dropped rather than replaced
    # (LIMIT with FOR UPDATE). Try again while work is visibly pending, so "None" means "no work".
    for attempt in range(_CLAIM_TRIES):
        with write_transaction(engine) as conn:
            row = conn.execute(statement).first()
            if row is not None:
                spec = conn.execute(select(Config.spec).where(Config.id == row.config_id)).scalar_one()
                return ClaimedJob(row.id, row.config_id, row.seed, row.attempts, worker_id, spec)
            if engine.dialect.name == "sqlite" or conn.execute(pick).first() is None:
                return None
        time.sleep(0.01 * (attempt + 1))
    return None


def claim_variants(engine: Engine, job: ClaimedJob, config_ids: Iterable[str],
                   lease_s: float = DEFAULT_LEASE_S, sweep: str | None = None) -> list[ClaimedJob]:
    """Also take the pending jobs of ``config_ids`` at ``job``'s seed, for ``job``'s worker.

    These are the configurations that differ from ``job``'s only in how they evaluate: one training
    serves them all (aectl.runner.run_together). Each is claimed as ``claim`` claims (an attempt
    counted, a lease, its own fence); jobs not pending (done, or running elsewhere) are left alone,
    so a variant is never run twice at once and a missing one only means a separate run later.
    """
    ids = list(config_ids)
    if not ids:
        return []
    wanted = and_(jobs.c.config_id.in_(ids), jobs.c.seed == job.seed, jobs.c.state == "pending")
    if sweep is not None:
        wanted = and_(wanted, in_sweep(jobs, sweep))
    # The state test is repeated under the row lock, so on PostgreSQL a job another worker claims
    # at the same moment is skipped, not taken twice; SQLite holds the write lock from BEGIN.
    statement = (update(jobs).where(wanted).values(**_claimed_by(job.worker, lease_s))
                 .returning(jobs.c.id, jobs.c.config_id, jobs.c.seed, jobs.c.attempts))
    with write_transaction(engine) as conn:
        rows = sorted(conn.execute(statement).all(), key=lambda row: ids.index(row.config_id))
        specs = dict(conn.execute(select(Config.id, Config.spec)
                                  .where(Config.id.in_([row.config_id for row in rows]))).all())
    return [ClaimedJob(row.id, row.config_id, row.seed, row.attempts, job.worker, specs[row.config_id])
            for row in rows]


def pending_configs(engine: Engine, sweep: str | None = None) -> dict[str, str]:
    """config id -> spec of every configuration with a pending job (in ``sweep``)."""
    pending = select(jobs.c.config_id).where(jobs.c.state == "pending")
    if sweep is not None:
        pending = pending.where(in_sweep(jobs, sweep))
    with engine.connect() as conn:
        rows = conn.execute(select(Config.id, Config.spec).where(Config.id.in_(pending.distinct()))).all()
    return dict(rows)


def claim_another(engine: Engine, job: ClaimedJob, config_ids: Iterable[str],
                  lease_s: float = DEFAULT_LEASE_S, sweep: str | None = None,
                  exclude: Iterable[int] = ()) -> ClaimedJob | None:
    """One more pending job of ``config_ids`` (lowest seed first, none of ``exclude``) for ``job``'s
    worker, to train in one group with it (aectl/group_runner.py), or None.

    Claimed as ``claim`` claims (an attempt counted, a lease, its own fence, rows other claimers
    hold skipped on PostgreSQL); None also when the pick was taken by another worker meanwhile.
    """
    ids = list(config_ids)
    if not ids:
        return None
    candidate = jobs.alias("candidate")
    pick = select(candidate.c.id).where(candidate.c.state == "pending", candidate.c.config_id.in_(ids),
                                        candidate.c.id.not_in(list(exclude)))
    if sweep is not None:
        pick = pick.where(in_sweep(candidate, sweep))
    locked_pick = pick.order_by(candidate.c.seed, candidate.c.id).limit(1).with_for_update(skip_locked=True)
    statement = (update(jobs).where(jobs.c.id == locked_pick.scalar_subquery(), jobs.c.state == "pending")
                 .values(**_claimed_by(job.worker, lease_s))
                 .returning(jobs.c.id, jobs.c.config_id, jobs.c.seed, jobs.c.attempts))
    with write_transaction(engine) as conn:
        row = conn.execute(statement).first()
        if row is None:
            return None
        spec = conn.execute(select(Config.spec).where(Config.id == row.config_id)).scalar_one()
    return ClaimedJob(row.id, row.config_id, row.seed, row.attempts, job.worker, spec)


def reclaim_expired(engine: Engine, max_attempts: int = DEFAULT_MAX_ATTEMPTS) -> tuple[int, int]:
    """Expired running jobs back to pending, or to failed once ``max_attempts`` are used up.

    Returns (requeued, failed). Every worker calls this before claiming, so a crashed worker's job
    is picked up by whoever comes next.
    """
    expired = and_(jobs.c.state == "running", jobs.c.lease_expires < db_now())
    note = ("lease expired: worker " + func.coalesce(jobs.c.worker, "?") + " stopped renewing attempt "
            + cast(jobs.c.attempts, String(32)))
    # Keep the error of an earlier attempt (a traceback, say) after the note about the lease.
    error = case((jobs.c.error.is_(None), note), else_=note + "\n" + jobs.c.error)
    with write_transaction(engine) as conn:
        failed = conn.execute(
            update(jobs).where(expired, jobs.c.attempts >= max_attempts)
            .values(state="failed", error=error, finished_at=db_now(), lease_expires=None)).rowcount
        requeued = conn.execute(
            update(jobs).where(expired, jobs.c.attempts < max_attempts)
            .values(state="pending", error=error, worker=None, lease_expires=None,
                    started_at=None)).rowcount
    return requeued, failed


# -- holding a claim -----------------------------------------------------------------------------
def _held(job: ClaimedJob):
    """The fence: the row is still running under exactly this claim (worker and attempt)."""
    return and_(jobs.c.id == job.id, jobs.c.state == "running", jobs.c.worker == job.worker,
                jobs.c.attempts == job.attempts)


def heartbeat(engine: Engine, job: ClaimedJob, lease_s: float = DEFAULT_LEASE_S,
              step: int | None = None) -> bool:
    """Renew the lease and record the run's training ``step`` (when given); False if the job is
    no longer held by this claim (reclaimed, or finished)."""
    values: dict[str, Any] = {"lease_expires": db_now() + float(lease_s)}
    if step is not None:
        values["step"] = int(step)
    with write_transaction(engine) as conn:
        renewed = conn.execute(update(jobs).where(_held(job)).values(**values)).rowcount
    return renewed == 1


def _number(value: Any) -> float | None:
    value = float(value)
    return value if math.isfinite(value) else None


def finish(engine: Engine, job: ClaimedJob, result: Any, provenance: dict | None = None) -> bool:
    """Record a run's result and mark the job done, in one transaction; False if the claim is stale.

    ``result`` is a RunResult (or anything with its attributes); the queue only reads numbers from it.
    """
    summary = {
        "job_id": job.id,
        "score": _number(result.score),
        "last_half": _number(result.last_half),
        "final": _number(result.final),
        "diverged": bool(result.diverged),
        "num_evals": len(result.eval_means),
        "steps": int(result.steps),
        "wall_time": float(result.wall_time),
        "steps_per_s": float(result.steps_per_s),
        "episode_returns": pack(result.episode_returns, "f8"),
        "episode_lengths": pack(result.episode_lengths, "i4"),
        "provenance": json.dumps(provenance or {}, sort_keys=True),
    }
    curve = [{"job_id": job.id, "idx": i, "step": int(step), "mean": _number(mean), "std": _number(std)}
             for i, (step, mean, std) in enumerate(zip(result.eval_steps, result.eval_means,
                                                       result.eval_stds))]
    diagnostics = [{"job_id": job.id, "step": int(step), "name": str(name), "value": _number(value)}
                   for step, name, value in getattr(result, "diagnostics", ())]
    with write_transaction(engine) as conn:
        marked = conn.execute(update(jobs).where(_held(job))
                              .values(state="done", finished_at=db_now(), lease_expires=None,
                                      error=None)).rowcount
        if marked != 1:
            return False  # leaving the block commits nothing: no row was changed
        conn.execute(insert(result_table), [summary])
        if curve:
            conn.execute(insert(evaluation_table), curve)
        if diagnostics:
            conn.execute(insert(diagnostic_table), diagnostics)
    return True


def ended_by(engine: Engine, job: ClaimedJob, state: str) -> bool:
    """Whether the job is ``state`` ('done' or 'failed') under this claim's worker and attempt.

    A finish or fail_job that the database lost contact with during its COMMIT may have committed:
    retried, it is refused by the fence, and this says the work is there already. Only this claim's
    finish can make a job done under it; 'failed' may also come from a reclaim that used up the
    attempts, which leaves the job failed all the same.
    """
    with engine.connect() as conn:
        return conn.execute(select(jobs.c.id).where(jobs.c.id == job.id, jobs.c.state == state,
                                                    jobs.c.worker == job.worker,
                                                    jobs.c.attempts == job.attempts)).first() is not None


def fail_job(engine: Engine, job: ClaimedJob, error: str, traceback: str | None = None) -> bool:
    """Mark the job failed with its error (and traceback); a failing run is not retried."""
    text = error if not traceback else f"{error}\n{traceback}"
    with write_transaction(engine) as conn:
        marked = conn.execute(update(jobs).where(_held(job))
                              .values(state="failed", error=text, finished_at=db_now(),
                                      lease_expires=None)).rowcount
    return marked == 1


def release(engine: Engine, job: ClaimedJob) -> bool:
    """Give the job back to the queue (a signal stopped the worker); the attempt is not counted."""
    with write_transaction(engine) as conn:
        marked = conn.execute(update(jobs).where(_held(job))
                              .values(state="pending", worker=None, lease_expires=None,
                                      started_at=None, attempts=jobs.c.attempts - 1)).rowcount
    return marked == 1


@dataclasses.dataclass(frozen=True)
class Requeued:
    """What ``requeue`` matched (and, unless it was a dry run, sent back to pending)."""

    failed: int
    diverged: int

    @property
    def total(self) -> int:
        return self.failed + self.diverged


def _selection(sweep: str | None, labels: Iterable[str], agents: Iterable[str], envs: Iterable[str]):
    """SQL conditions on ``jobs`` for the scope of a retry: a sweep, variant labels, agents, envs."""
    labels, agents, envs = list(labels), list(agents), list(envs)
    conditions = []
    if sweep is not None or labels:
        member = exists().where(SweepMember.config_id == jobs.c.config_id, jobs.c.seed < SweepMember.runs)
        if sweep is not None:
            member = member.where(SweepMember.sweep_id == Sweep.id, Sweep.name == sweep)
        if labels:
            member = member.where(SweepMember.label.in_(labels))
        conditions.append(member)
    if agents or envs:
        config = exists().where(Config.id == jobs.c.config_id)
        if agents:
            config = config.where(Config.agent.in_(agents))
        if envs:
            config = config.where(Config.env.in_(envs))
        conditions.append(config)
    return conditions


def requeue(engine: Engine, *, failed: bool = True, diverged: bool = False, sweep: str | None = None,
            labels: Iterable[str] = (), agents: Iterable[str] = (), envs: Iterable[str] = (),
            dry_run: bool = False) -> Requeued:
    """Failed and/or diverged jobs in the scope back to pending with a fresh attempt count.

    A diverged run is a finished job with a result; its result and evaluation rows are deleted in
    the same transaction that makes it pending again (its diagnostics too), so the database never
    holds a pending job with a result, nor a result without its job being done. ``dry_run`` only counts.
    """
    scope = _selection(sweep, labels, agents, envs)
    diverged_result = exists().where(Result.job_id == jobs.c.id, Result.diverged)
    kinds = {"failed": and_(jobs.c.state == "failed", *scope) if failed else None,
             "diverged": and_(jobs.c.state == "done", diverged_result, *scope) if diverged else None}
    if dry_run:
        with engine.connect() as conn:
            counts = {kind: conn.execute(select(func.count()).select_from(jobs).where(condition)).scalar_one()
                      if condition is not None else 0 for kind, condition in kinds.items()}
        return Requeued(**counts)
    counts = {}
    with write_transaction(engine) as conn:
        ids = {}
        for kind, condition in kinds.items():
            # FOR UPDATE: on PostgreSQL a second retry running at once waits instead of double-counting
            # (SQLite holds the write lock since BEGIN IMMEDIATE).
            ids[kind] = ([] if condition is None else
                         list(conn.execute(select(jobs.c.id).where(condition).with_for_update()).scalars()))
        for part in chunks(ids["diverged"]):
            conn.execute(evaluation_table.delete().where(Evaluation.job_id.in_(part)))
            conn.execute(diagnostic_table.delete().where(Diagnostic.job_id.in_(part)))
            conn.execute(result_table.delete().where(Result.job_id.in_(part)))
        for kind, state in (("failed", "failed"), ("diverged", "done")):
            counts[kind] = 0
            for part in chunks(ids[kind]):
                counts[kind] += conn.execute(
                    update(jobs).where(jobs.c.id.in_(part), jobs.c.state == state)
                    .values(state="pending", attempts=0, worker=None, lease_expires=None,
                            started_at=None, finished_at=None)).rowcount
    return Requeued(**counts)


def requeue_failed(engine: Engine, sweep: str | None = None) -> int:
    """Failed jobs (of one sweep, or all) back to pending with a fresh attempt count."""
    return requeue(engine, failed=True, sweep=sweep).failed


# -- counting ------------------------------------------------------------------------------------
def state_counts(engine_or_conn, sweep: str | None = None) -> dict[str, int]:
    """How many jobs are in each state (of one sweep, or of the whole database)."""
    query = select(jobs.c.state, func.count()).group_by(jobs.c.state)
    if sweep is not None:
        query = query.where(in_sweep(jobs, sweep))
    counts = dict.fromkeys(JOB_STATES, 0)
    with _connection(engine_or_conn) as conn:
        counts.update({state: n for state, n in conn.execute(query)})
    return counts


@contextmanager
def _connection(engine_or_conn) -> Iterator[Connection]:
    """Use a Connection as it is, or open (and close) one from an Engine."""
    if isinstance(engine_or_conn, Connection):
        yield engine_or_conn
    else:
        with engine_or_conn.connect() as conn:
            yield conn


def group_counts(engine: Engine, sweep: str | None = None) -> list[dict]:
    """Job counts by state, and diverged runs, per (sweep, label, agent, env); [] for no such sweep.

    A job shared by two labels or two sweeps counts in each (``state_counts`` counts it once).
    """
    groups: dict[tuple, dict] = {}
    key_columns = (Sweep.name, SweepMember.label, Config.agent, Config.env)
    base = (select(*key_columns)
            .select_from(SweepMember).join(Sweep, Sweep.id == SweepMember.sweep_id)
            .join(Config, Config.id == SweepMember.config_id))
    if sweep is not None:
        base = base.where(Sweep.name == sweep)
    with engine.connect() as conn:
        sizes = conn.execute(base.add_columns(func.count(), func.max(SweepMember.runs))
                             .group_by(*key_columns)).all()
        for name, label, agent, env, configs, runs in sizes:
            groups[(name, label, agent, env)] = {
                "sweep": name, "label": label, "agent": agent, "env": env, "configs": configs,
                "runs": runs, "jobs": 0, **dict.fromkeys(JOB_STATES, 0), "diverged": 0}
        diverged = func.sum(case((Result.diverged, 1), else_=0))
        jobs = (base.add_columns(Job.state, func.count(), diverged)
                .join(Job, and_(Job.config_id == SweepMember.config_id, Job.seed < SweepMember.runs))
                .outerjoin(Result, Result.job_id == Job.id)
                .group_by(*key_columns, Job.state))
        for name, label, agent, env, state, count, diverged_runs in conn.execute(jobs):
            group = groups[(name, label, agent, env)]
            group[state] += count
            group["jobs"] += count
            group["diverged"] += int(diverged_runs or 0)
    return sorted(groups.values(), key=lambda g: (g["sweep"], g["env"], g["label"]))


def sweep_exists(engine: Engine, name: str) -> bool:
    with engine.connect() as conn:
        return conn.execute(select(Sweep.id).where(Sweep.name == name)).first() is not None


def chunks(items: list, size: int = 500) -> Iterable[list]:
    """Split long IN (...) lists: SQLite limits the number of bound parameters per statement."""
    for start in range(0, len(items), size):
        yield items[start:start + size]
