"""The worker: claim a job, run it, record it, repeat, in one or many processes.

    loop (one per process):
        reclaim expired leases; claim a job, and the pending jobs that differ from it only in how
        they evaluate (sample vs mean action): one training serves them all, each with its result
        run it (aectl.runner.run_together) while a heartbeat thread renews the leases; the run
        resumes from the job's checkpoint if it has one, and saves one every --checkpoint-every seconds
        finished (diverged or not)   -> queue.finish: result, curve and 'done' in one transaction;
                                        then the checkpoint file is removed
        the run raised               -> queue.fail_job with the traceback, checkpoint removed;
                                        go on with the next job
        a signal / --max-time came   -> the run saves a checkpoint and stops at the next step;
                                        queue.release (the file stays for whoever claims it next)
        the lease was lost           -> drop the run (someone else owns the job and its checkpoint)

Every database call above goes through one ``Outages`` per process (aectl.outages): while the
database is unreachable or locked the call is retried with growing pauses, for up to
--db-outage-limit seconds (default 600), and training goes on meanwhile; a claim that lapsed in the
outage is fenced as any other (finish and heartbeat find the job is no longer theirs).

Signals: the first SIGTERM or SIGINT asks every process to stop at its next step and release its job,
then exit 0; a second one exits at once (the job's lease then expires and another worker reclaims it).
With ``procs > 1`` the parent spawns the processes, shows progress read from the database, and
relays a stop request through a shared event, so a process that receives the signal itself as well
(Ctrl-C reaches the whole process group, Slurm signals every process of a job) still counts one.
"""

from __future__ import annotations

import dataclasses
import json
import multiprocessing
import multiprocessing.connection
import os
import secrets
import signal
import socket
import sys
import threading
import time
import traceback
from typing import Callable, cast

from sqlalchemy.exc import SQLAlchemyError

from aectl import queue
from aectl.checkpoint import DEFAULT_INTERVAL_S, CheckpointStore
from aectl.db import DatabaseError
from aectl.devices import describe_device
from aectl.outages import DEFAULT_LIMIT_S, GaveUp, Outages
from aectl.progress import Progress, ProgressReader, eta_text, running_summary

SLURM_VARIABLES = ("SLURM_JOB_ID", "SLURM_ARRAY_JOB_ID", "SLURM_ARRAY_TASK_ID")
# A running job's step in the database (what `aectl status` shows) is at most this old; with the
# default 300 s lease, a beat every third of the lease alone would leave it 100 s behind.
HEARTBEAT_MAX_S = 15.0


@dataclasses.dataclass(frozen=True)
class WorkerOptions:
    url: str | None = None
    sweep: str | None = None
    max_jobs: int | None = None        # jobs claimed, over all processes
    max_time: float | None = None      # seconds; at the deadline a running job is released
    wait: bool = False                 # poll for new work instead of exiting when the queue is empty
    lease_s: float = queue.DEFAULT_LEASE_S
    max_attempts: int = queue.DEFAULT_MAX_ATTEMPTS
    poll_s: float = 5.0                # how often --wait looks for new work
    checkpoint_every_s: float | None = DEFAULT_INTERVAL_S  # 0 or None: no checkpoints at all
    share_training: bool = True        # claim a job's evaluation variants with it and train once
    outage_limit_s: float = DEFAULT_LIMIT_S  # how long to retry an unreachable or locked database
    device: str = "cpu"                # where the group engine computes (aectl/devices.py)


OUTCOMES = ("done", "failed", "released", "lost")


class Tally:
    """How many jobs ended in each outcome, summed over processes (a shared array when given one)."""

    def __init__(self, shared=None):
        if shared is None:
            shared = multiprocessing.get_context("spawn").Array("i", len(OUTCOMES))
        self.counts = shared

    def add(self, outcome: str) -> None:
        with self.counts.get_lock():
            self.counts[OUTCOMES.index(outcome)] += 1

    def as_dict(self) -> dict[str, int]:
        return dict(zip(OUTCOMES, self.counts[:]))


def default_procs() -> int:
    """The cores this process may use (a Slurm allocation's, not the whole node's)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:
        return os.cpu_count() or 1


def new_worker_id() -> str:
    # Unique per process and start, so a released claim's (worker, attempt) is never reused.
    return f"{socket.gethostname()}:{os.getpid()}:{secrets.token_hex(3)}"


_VERSIONS: dict | None = None


def provenance(worker_id: str, job: queue.ClaimedJob, resumed_at: list[int] | None = None,
               trained_with: list[int] | None = None, group_with: list[int] | None = None,
               device: str = "cpu") -> dict:
    """Where and with what a result was produced: versions, host, process, Slurm ids, the steps
    the run was resumed from (empty for a run in one piece), the jobs whose results came from
    the same training (empty for a run of its own), the jobs of the other runs of its group
    (the group engine; empty for a run trained alone) and the device its model computed on."""
    global _VERSIONS
    if _VERSIONS is None:
        import platform
        from importlib import metadata

        import aectl

        # The processor too: floating-point kernels, hence a run's last bits, differ between kinds.
        _VERSIONS = {"aectl": aectl.__version__, "python": platform.python_version(), "cpu": _cpu_model()}
        for package in ("torch", "numpy", "gymnasium", "mujoco"):
            try:
                _VERSIONS[package] = metadata.version(package)
            except metadata.PackageNotFoundError:
                _VERSIONS[package] = None
    slurm = {name.lower(): os.environ[name] for name in SLURM_VARIABLES if os.environ.get(name)}
    return {**_VERSIONS, "hostname": socket.gethostname(), "pid": os.getpid(), "worker": worker_id,
            "attempt": job.attempts, "resumed_at": list(resumed_at or []),
            "trained_with": list(trained_with or []), "group_with": list(group_with or []),
            "device": describe_device(device), **slurm}


def _cpu_model() -> str:
    """The processor's model name (Linux's /proc/cpuinfo), or what Python knows of it elsewhere."""
    import platform

    try:
        with open("/proc/cpuinfo") as info:
            for line in info:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


# -- stopping ------------------------------------------------------------------------------------
class StopRequest:
    """Set by the first signal (or by the parent through ``shared``); a second signal exits at once."""

    def __init__(self, shared=None):
        self.local = threading.Event()
        self.shared = shared
        self.reason = ""

    def __call__(self) -> bool:
        return self.local.is_set() or (self.shared is not None and self.shared.is_set())

    def set(self, reason: str) -> None:
        self.reason = self.reason or reason
        self.local.set()

    def install(self, on_second: Callable[[], None] | None = None) -> Callable[[], None]:
        """Handle SIGTERM and SIGINT; returns a function that puts the previous handlers back."""
        previous = {sig: signal.getsignal(sig) for sig in (signal.SIGTERM, signal.SIGINT)}

        def handler(signum, _frame):
            name = signal.Signals(signum).name
            if self.local.is_set():
                if on_second:
                    on_second()
                print(f"aectl worker: second {name}, exiting now without releasing the job "
                      "(its lease will expire and another worker will reclaim it)", file=sys.stderr)
                os._exit(128 + signum)
            self.set(name)

        for sig in previous:
            signal.signal(sig, handler)

        def restore() -> None:
            for sig, old in previous.items():
                signal.signal(sig, old)

        return restore


class JobSlots:
    """At most ``limit`` claims in all (None: no limit); shared between processes when given a Value."""

    def __init__(self, limit: int | None, counter=None):
        self.limit = limit
        self.counter = counter if counter is not None else multiprocessing.get_context("spawn").Value("i", 0)

    def take(self) -> bool:
        if self.limit is None:
            return True
        with self.counter.get_lock():
            if self.counter.value >= self.limit:
                return False
            self.counter.value += 1
            return True

    def give_back(self) -> None:
        if self.limit is not None:
            with self.counter.get_lock():
                self.counter.value -= 1


# -- running one job -----------------------------------------------------------------------------
class Heartbeat(threading.Thread):
    """Renews the leases of the jobs one run serves, and records the step the run reported
    (``report``), every third of the lease and at least every HEARTBEAT_MAX_S; sets ``lost`` when
    the first of the jobs (the one the run trains as) is no longer ours."""

    def __init__(self, engine, jobs: list[queue.ClaimedJob], lease_s: float, db: Outages):
        super().__init__(daemon=True, name=f"heartbeat-{jobs[0].id}")
        self.engine, self.jobs, self.lease_s, self.db = engine, jobs, lease_s, db
        self.lost = threading.Event()
        self.done = threading.Event()
        self.gave_up: DatabaseError | None = None  # the outage outlasted --db-outage-limit
        # Each job's run's last step, written by the run's thread (the runs of a group are each at
        # their own step).
        self.steps: dict[int, int] = {}

    def report(self, step: int, _total: int) -> None:
        """The runner's on_progress for a run that serves every job: called after every training
        step, so it only stores numbers."""
        for job in self.jobs:
            self.steps[job.id] = step

    def reporter(self, jobs: list[queue.ClaimedJob]) -> Callable[[int, int], None]:
        """The on_progress of the run (a member of a group) that serves ``jobs``."""
        ids = [job.id for job in jobs]

        def report(step: int, _total: int) -> None:
            for job_id in ids:
                self.steps[job_id] = step
        return report

    def run(self) -> None:
        while not self.done.wait(max(min(self.lease_s / 3.0, HEARTBEAT_MAX_S), 0.05)):
            for job in self.jobs:
                try:
                    # A variant that is no longer ours is fenced out when its result is written.
                    if (not self.db.call("heartbeat", queue.heartbeat, self.engine, job, self.lease_s,
                                         self.steps.get(job.id), unless=self.done.is_set)
                            and job is self.jobs[0]):
                        self.lost.set()
                        return
                except GaveUp:  # the run ended while the database was away
                    return
                except DatabaseError as error:  # stop the run; the worker exits with this error
                    self.gave_up = error
                    self.lost.set()
                    return
                except Exception as error:  # a database hiccup: try again at the next beat
                    print(f"aectl worker: heartbeat for job {job.id} failed: {error}", file=sys.stderr)

    def stop(self) -> None:
        self.done.set()
        self.join()


def config_of(job: queue.ClaimedJob):
    """The exact stored configuration (defaults are not re-filled: the code may have changed since)."""
    from aectl.config import RunConfig

    config = RunConfig(**json.loads(job.spec))
    if config.config_id != job.config_id:
        raise ValueError(f"stored config does not match its id {job.config_id}")
    return config


class WorkerCheckpoint:
    """A job's checkpoint as the worker hands it to the runner: a save that fails is logged, not fatal.

    A full disk or a vanished directory must not fail the job: the run goes on, and if it is then
    stopped it is released without a new checkpoint (the next claimer resumes from the last good
    one, or from step 0).
    """

    def __init__(self, inner, log: Callable[[str], None], where: str):
        self.inner, self.log, self.where = inner, log, where
        self.last_save_failed = False

    def load(self) -> dict | None:
        return self.inner.load()

    def due(self) -> bool:
        return self.inner.due()

    def save(self, state: dict) -> None:
        try:
            self.inner.save(state)
            self.last_save_failed = False
        except Exception as error:
            self.last_save_failed = True
            self.inner.last_save = self.inner.clock()  # retry at the next interval, not every step
            self.log(f"{self.where}: could not save its checkpoint ({type(error).__name__}: {error})")


def describe(job: queue.ClaimedJob) -> str:
    """How the worker's log names a claim."""
    return f"job {job.id} (config {job.config_id}, seed {job.seed}, attempt {job.attempts})"


def run_job(engine, members: list[list[queue.ClaimedJob]], worker_id: str, options: WorkerOptions,
            should_stop: Callable[[], bool], log: Callable[[str], None],
            store: CheckpointStore | None = None, db: Outages | None = None) -> list[str]:
    """Run claimed jobs to their outcomes: 'done', 'failed', 'released' or 'lost', one per job.

    ``members`` is one run's jobs, or several runs' trained as one group (``claim_group``). A run's
    jobs are one job, or one job and its evaluation variants (``claim_variants``): one training
    serves them all (aectl.runner.run_together), and each gets its own result. With a ``store``
    (and --checkpoint-every not 0) each run resumes from its first job's checkpoint and saves one
    periodically and when stopped. The file is removed once the jobs are done or failed under this
    claim; released jobs keep it; a lost job's file belongs to the new owner. The first job's lease
    stands for the group's: when it is lost, the group stops and the others are released. Database
    calls go through ``db`` (retried through an outage).
    """
    from aectl.group_runner import GroupRun
    from aectl.runner import RunInterrupted, run_together

    db = db or Outages(options.outage_limit_s, _outage_line)
    jobs = [job for member in members for job in member]
    first = jobs[0]
    heartbeat = Heartbeat(engine, jobs, options.lease_s, db)
    heartbeat.start()
    where = describe(first)
    if len(jobs) > 1:
        joined = "in a group" if len(members) > 1 else "with"
        where += f" {joined} {', '.join(f'job {job.id}' for job in jobs[1:])}"
    checkpoints: list = [None] * len(members)
    if store is not None and options.checkpoint_every_s:
        # may_save: once the lease is lost, another worker may be writing this job's file.
        checkpoints = [WorkerCheckpoint(store.job(member[0].id, every_s=options.checkpoint_every_s,
                                                  may_save=lambda: not heartbeat.lost.is_set()), log, where)
                       for member in members]

    def stop() -> bool:
        return should_stop() or heartbeat.lost.is_set()

    try:
        configs = [[config_of(job) for job in member] for member in members]
        if len(members) == 1:
            results = [run_together(configs[0], first.seed, checkpoint=checkpoints[0],
                                    on_progress=heartbeat.report, should_stop=stop, device=options.device)]
        else:  # each run resumes from its own checkpoint, or starts, beside the others
            states = [c.load() if c is not None else None for c in checkpoints]
            with GroupRun([(c, member[0].seed) for c, member in zip(configs, members)],
                          states=states, device=options.device) as group:
                for run, member in zip(group.runs, members):
                    run.on_progress = heartbeat.reporter(member)
                results = group.train(stop, checkpoints)
    except RunInterrupted as stopped:
        heartbeat.stop()
        if heartbeat.gave_up is not None:
            raise heartbeat.gave_up
        if heartbeat.lost.is_set():
            for job in jobs[1:]:
                db.call("release", queue.release, engine, job)
            log(f"{where}: lease lost, run dropped")
            return ["lost"] + ["released"] * (len(jobs) - 1)
        for job in jobs:
            db.call("release", queue.release, engine, job)
        saved = (checkpoints[0] is not None and stopped.saved
                 and not any(c.last_save_failed for c in checkpoints))
        log(f"{where}: released ({stopped}{'; checkpoint saved' if saved else ''})")
        return ["released"] * len(jobs)
    except Exception as error:
        heartbeat.stop()
        message = f"{type(error).__name__}: {error}"
        outcomes = []
        for job in jobs:
            failed = (db.call("fail", queue.fail_job, engine, job, message, traceback.format_exc())
                      or db.call("fail", queue.ended_by, engine, job, "failed"))
            if failed and store is not None:
                store.remove(job.id)
            outcomes.append("failed")
        log(f"{where}: FAILED {message}")
        return outcomes
    heartbeat.stop()
    # A run outside the group engine (a protocol without a group width) trains on the host.
    device = options.device if configs[0][0].protocol.get("group_width") else "cpu"
    outcomes = []
    for member, member_configs, member_results in zip(members, configs, results):
        group_with = [other[0].id for other in members if other is not member]
        for job, config, result in zip(member, member_configs, member_results):
            outcomes.append(record(engine, job, config, result, worker_id, log, store,
                                   trained_with=[other.id for other in member if other is not job],
                                   group_with=group_with, db=db, device=device))
    return outcomes


def record(engine, job: queue.ClaimedJob, config, result, worker_id: str, log: Callable[[str], None],
           store: CheckpointStore | None, trained_with: list[int], db: Outages,
           group_with: list[int] | None = None, device: str = "cpu") -> str:
    """Write one finished job's result ('done'), or report that its claim was lost ('lost')."""
    where = describe(job)
    resumed_at = getattr(result, "resumed_at", [])
    if not (db.call("finish", queue.finish, engine, job, result,
                    provenance(worker_id, job, resumed_at, trained_with, group_with, device))
            or db.call("finish", queue.ended_by, engine, job, "done")):
        log(f"{where}: finished but its lease was lost; result discarded")
        return "lost"
    if store is not None:
        store.remove(job.id)
    label = f"{config.agent} on {config.env}"
    state = "diverged" if result.diverged else f"score {result.score:.4g}"
    resumed = f", resumed from step {', '.join(map(str, resumed_at))}" if resumed_at else ""
    shared = f", trained with job {', '.join(map(str, trained_with))}" if trained_with else ""
    grouped = f", in a group with job {', '.join(map(str, group_with))}" if group_with else ""
    log(f"{where}: done, {label}, {state}, {result.wall_time:.1f} s{resumed}{shared}{grouped}")
    return "done"


def claim_with_variants(engine, job: queue.ClaimedJob, options: WorkerOptions,
                        slots: "JobSlots", db: Outages) -> list[queue.ClaimedJob]:
    """``job`` and the pending jobs that differ from it only in how they evaluate, which one
    training serves (none with --no-shared-training, or beyond --max-jobs)."""
    if not options.share_training:
        return [job]
    try:
        variants = config_of(job).evaluation_variants()
    except Exception:  # a config this code cannot read: run_job records the failure
        return [job]
    claimed = db.call("claim", queue.claim_variants, engine, job,
                      [variant.config_id for variant in variants], options.lease_s, options.sweep)
    jobs = [job]
    for variant in claimed:
        if slots.take():
            jobs.append(variant)
        else:
            db.call("release", queue.release, engine, variant)
    return jobs


def claim_group(engine, first: list[queue.ClaimedJob], options: WorkerOptions, slots: "JobSlots",
                db: Outages) -> list[list[queue.ClaimedJob]]:
    """``first`` (a run's jobs) and, when its protocol names a ``group_width``, the pending runs of
    the same kind (aectl.group_runner.group_kind), up to the width, each with its evaluation
    variants: one group trains them all, each run resuming from its own checkpoint or starting
    from step 0 (a run's numbers do not depend on the group, nor on its neighbours' steps)."""
    from aectl.group_runner import group_kind, kind_of_spec

    members = [first]
    try:
        config = config_of(first[0])
        width = config.protocol.get("group_width", 0)
        if not width:
            return members
        kind = group_kind(config)
        same_kind = [config_id for config_id, spec in
                     db.call("claim", queue.pending_configs, engine, options.sweep).items()
                     if kind_of_spec(spec) == kind]
    except Exception:  # a config this code cannot read: run_job records the failure
        return members
    held = [job.id for job in first]
    while len(members) < width and slots.take():
        job = db.call("claim", queue.claim_another, engine, first[0], same_kind, options.lease_s,
                      options.sweep, held)
        if job is None:
            slots.give_back()
            break
        held.append(job.id)
        member = claim_with_variants(engine, job, options, slots, db)
        held += [variant.id for variant in member[1:]]
        members.append(member)
    return members


def work_loop(options: WorkerOptions, stop: StopRequest, slots: JobSlots, tally: Tally,
              log: Callable[[str], None]) -> None:
    """Claim and run jobs until the queue is empty (or forever with --wait), a stop, or a limit."""
    engine = queue.open_queue(options.url)
    worker_id = new_worker_id()
    store = CheckpointStore.for_database(options.url)  # once per process
    store.remove_stale_temporaries()  # left by workers killed mid-save
    deadline = time.monotonic() + options.max_time if options.max_time else None
    past_deadline = (lambda: time.monotonic() >= deadline) if deadline else (lambda: False)

    def should_stop():
        return stop() or past_deadline()

    db = Outages(options.outage_limit_s, _outage_line)
    try:
        while not should_stop():
            if not slots.take():
                break
            try:  # nothing is held yet: a stop during an outage need not wait for the database
                db.call("reclaim", queue.reclaim_expired, engine, options.max_attempts, unless=should_stop)
                job = db.call("claim", queue.claim, engine, worker_id, options.lease_s, options.sweep,
                              unless=should_stop)
            except GaveUp:
                slots.give_back()
                break
            if job is None:
                slots.give_back()
                if not options.wait:
                    break
                _sleep_unless(should_stop, options.poll_s)
                continue
            members = claim_group(engine, claim_with_variants(engine, job, options, slots, db), options,
                                  slots, db)
            for outcome in run_job(engine, members, worker_id, options, should_stop, log, store, db):
                tally.add(outcome)
    except SQLAlchemyError as error:  # not an outage (those are retried): say what failed, in one line
        raise DatabaseError(f"worker lost the database: {str(error).splitlines()[0]}") from None
    finally:
        engine.dispose()


def _sleep_unless(should_stop: Callable[[], bool], seconds: float) -> None:
    end = time.monotonic() + seconds
    while not should_stop() and time.monotonic() < end:
        time.sleep(min(0.2, max(end - time.monotonic(), 0)))


# -- processes -----------------------------------------------------------------------------------
def _quiet(_line: str) -> None:
    return None


def _print_line(line: str) -> None:
    print(f"[{os.getpid()}] {line}", flush=True)


def _outage_line(line: str) -> None:
    """Outages are reported even under a progress bar: a worker waiting on the database looks stuck."""
    print(f"aectl worker: [{os.getpid()}] {line}", file=sys.stderr, flush=True)


def _child_main(options: WorkerOptions, shared_stop, counter, shared_tally, verbose: bool) -> None:
    """One spawned worker process: one torch thread, its own signal handling, one loop."""
    stop = StopRequest(shared_stop)
    stop.install()
    import torch

    torch.set_num_threads(1)
    try:
        work_loop(options, stop, JobSlots(options.max_jobs, counter), Tally(shared_tally),
                  _print_line if verbose else _quiet)
    except DatabaseError as error:
        print(f"aectl: error: {error}", file=sys.stderr)
        sys.exit(2)


@dataclasses.dataclass
class WorkSummary:
    outcomes: dict[str, int]   # this run's jobs: done, failed, released, lost
    counts: dict[str, int]     # the queue afterwards, by state
    seconds: float
    exit_code: int


def run_workers(options: WorkerOptions, procs: int = 1, *, progress: bool | None = None,
                out=None) -> WorkSummary:
    """Run ``procs`` worker loops (this process alone when 1) and show progress until they end."""
    out = out or sys.stdout
    engine = queue.open_queue(options.url)  # fail fast, in one line, before spawning anything
    if options.sweep is not None and not queue.sweep_exists(engine, options.sweep):
        raise DatabaseError(f"no sweep named {options.sweep!r} in this database")
    progress = out.isatty() if progress is None else progress
    started = time.monotonic()
    monitor = Monitor(engine, options.sweep, out, rich=progress, procs=procs)
    exit_code = 0
    tally = Tally()
    if procs <= 1:
        stop = StopRequest()
        restore_signals = stop.install()
        import torch

        torch.set_num_threads(1)
        monitor.start()
        try:
            work_loop(options, stop, JobSlots(options.max_jobs), tally,
                      _quiet if progress else _print_line)
        finally:
            monitor.stop()
            restore_signals()
    else:
        exit_code = _run_processes(options, procs, monitor, tally, verbose=not progress)
    # The workers may have ended in an outage that is not over yet.
    after = Outages(options.outage_limit_s, _outage_line).call("status", queue.state_counts, engine,
                                                               options.sweep)
    engine.dispose()
    return WorkSummary(tally.as_dict(), after, time.monotonic() - started, exit_code)


def _run_processes(options: WorkerOptions, procs: int, monitor: "Monitor", tally: Tally,
                   verbose: bool) -> int:
    context = multiprocessing.get_context("spawn")
    shared_stop = context.Event()
    counter = context.Value("i", 0)
    args = (options, shared_stop, counter, tally.counts, verbose)
    children = [context.Process(target=_child_main, args=args, name=f"aectl-worker-{i}")
                for i in range(procs)]
    stop = StopRequest(shared_stop)

    def kill_children() -> None:
        for child in children:
            if child.is_alive():
                child.kill()

    # Relay the first signal through the shared event; a second one kills everything at once.
    restore_signals = stop.install(on_second=kill_children)
    for child in children:
        child.start()
    monitor.pids = [cast(int, child.pid) for child in children]   # started: each has a pid
    monitor.start()
    try:
        while running := [child.sentinel for child in children if child.is_alive()]:
            if stop.local.is_set() and not shared_stop.is_set():
                shared_stop.set()
            multiprocessing.connection.wait(running, timeout=0.2)
        for child in children:
            child.join()
    finally:
        monitor.stop()
        restore_signals()
    codes = [child.exitcode for child in children]
    bad = [code for code in codes if code != 0]
    if bad:
        print(f"aectl: error: {len(bad)} of {procs} worker processes failed (exit codes "
              f"{', '.join(map(str, bad))})", file=sys.stderr)
        return 1
    return 0


# -- progress ------------------------------------------------------------------------------------
class Monitor(threading.Thread):
    """Shows jobs done / running / failed, the steps of this worker's running jobs and the ETA
    (aectl/progress.py), read from the database.

    On a terminal: a rich progress bar. Otherwise: a plain line every ``plain_every`` seconds.
    ``pids``: this worker's processes, whose running jobs the line shows.
    """

    def __init__(self, engine, sweep: str | None, out, rich: bool, procs: int = 1,
                 every: float = 1.0, plain_every: float = 60.0):
        super().__init__(daemon=True, name="progress")
        self.engine, self.out, self.rich, self.procs = engine, out, rich, procs
        self.every, self.plain_every = every, plain_every
        self.reader = ProgressReader(engine, sweep)
        self.pids: list[int] = [os.getpid()]
        self.finished = threading.Event()
        self.last: Progress | None = None

    def read(self) -> Progress | None:
        """Progress now, or the last read while the database is unreachable (None before any)."""
        host = socket.gethostname()
        try:
            self.last = self.reader.read(self.procs, [f"{host}:{pid}:" for pid in self.pids])
        except SQLAlchemyError:  # the workers report the outage; the display waits it out
            pass
        return self.last

    def line(self, now: Progress) -> str:
        counts = now.counts
        steps = f" ({running_summary(now.running)})" if now.running else ""
        return (f"progress: {counts['done']}/{sum(counts.values())} done, "
                f"{counts['running']} running{steps}, "
                f"{counts['failed']} failed, {counts['pending']} pending, ETA {eta_text(now)}")

    def run(self) -> None:
        try:
            if self.rich:
                self._run_rich()
            else:
                while not self.finished.wait(self.plain_every):
                    now = self.read()
                    if now is not None:
                        print(self.line(now), file=self.out, flush=True)
        except Exception as error:  # progress must never take a worker down
            print(f"aectl worker: progress display stopped: {error}", file=sys.stderr)

    def _run_rich(self) -> None:
        from rich.console import Console
        from rich.progress import (
            BarColumn,
            MofNCompleteColumn,
            Progress as ProgressBar,
            TextColumn,
            TimeElapsedColumn,
        )

        columns = [TextColumn("[bold]jobs"), BarColumn(bar_width=20), MofNCompleteColumn(),
                   TimeElapsedColumn(),
                   TextColumn("ETA {task.fields[eta]}  failed {task.fields[failed]}  "
                              "running {task.fields[running]}{task.fields[steps]}")]
        with ProgressBar(*columns, console=Console(file=self.out), transient=False) as bar:
            task = bar.add_task("jobs", total=None, running=0, failed=0, eta="unknown", steps="")

            def show() -> None:
                now = self.read()
                if now is None:
                    return
                bar.update(task, total=sum(now.counts.values()),
                           completed=now.counts["done"] + now.counts["failed"], running=now.counts["running"],
                           failed=now.counts["failed"], eta=eta_text(now),
                           steps=f" ({running_summary(now.running, limit=2)})" if now.running else "")

            show()
            while not self.finished.wait(self.every):
                show()
            show()

    def stop(self) -> None:
        self.finished.set()
        if self.is_alive():
            self.join(timeout=5)
