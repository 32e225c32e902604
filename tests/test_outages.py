"""Database outages: workers wait them out, commands say so in one line.

- ``Outages`` tells a transient error (server gone, connection refused, SQLite locked) from a real
  one, retries only the first, logs one line when an outage starts and one when it ends, and gives
  up past its limit.
- A worker whose SQLite database stays locked past the busy timeout waits and goes on; a claim
  another worker took over during the wait is fenced (no result recorded); an outage longer than
  --db-outage-limit ends the worker with one line.
- Writing commands (`retry`, `sweep create`, `sweep retry`, `worker --db-outage-limit 0`) under a
  lock held past the busy timeout: one line, exit 2, nothing changed.
- A private PostgreSQL cluster is killed (SIGKILL to the postmaster) and restarted under two
  running workers: both survive, every job is done once, bitwise as a clean run.
"""

from __future__ import annotations

import dataclasses
import socket
import sqlite3
import threading
import time

import pytest
from sqlalchemy import create_engine, func, select, text
from sqlalchemy.exc import IntegrityError, OperationalError

import pg_cluster
from aectl import db, queue
from aectl.db import DatabaseError, Evaluation, Job, Result, make_engine
from aectl.outages import GaveUp, Outages, is_transient
from test_faults import BIMODAL, Worker, _loop, create_sweep, environment, held_jobs


def one_job(tmp_path, name: str = "one.db") -> str:
    url = f"sqlite:///{tmp_path / name}"
    create_sweep(url, tmp_path, BIMODAL.format(runs=1).replace("[1e-4, 1e-3, 1e-2]", "1e-3")
                 .replace("[1e-3, 1e-2, 1e-1, 1.0]", "1e-2"))
    return url


def sqlite_path(url: str) -> str:
    return url.split(":///", 1)[1]


def fake_result():
    from aectl.runner import RunResult

    return RunResult([0, 20], [1.0, 2.0], [0.0, 0.0], [1.0], [1], diverged=False, steps=20, wall_time=0.1)


class LockHolder:
    """Another process's view: a connection that holds SQLite's write lock until ``release()``."""

    def __init__(self, url: str):
        self.conn = sqlite3.connect(sqlite_path(url), isolation_level=None, check_same_thread=False)
        self.conn.execute("BEGIN IMMEDIATE")

    def release(self) -> None:
        self.conn.execute("COMMIT")
        self.conn.close()

    def release_after(self, seconds: float) -> threading.Timer:
        timer = threading.Timer(seconds, self.release)
        timer.start()
        return timer


@pytest.fixture
def short_busy_timeout(monkeypatch):
    """SQLite gives up on a held write lock after 0.1 s instead of a minute."""
    monkeypatch.setattr(db, "SQLITE_BUSY_TIMEOUT_S", 0.1)


def outage_lines(log: str) -> tuple[list[str], list[str]]:
    lines = log.splitlines()
    return ([line for line in lines if "database unreachable (" in line],
            [line for line in lines if "database back after" in line])


# -- telling transient errors apart ---------------------------------------------------------------
def test_transient_errors_are_told_apart_from_errors_in_the_call(tmp_path, short_busy_timeout):
    with socket.socket() as probe:                                   # a port nobody listens on
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    refused = create_engine(f"postgresql+psycopg://postgres@127.0.0.1:{port}/x",
                            connect_args={"connect_timeout": 5})
    with pytest.raises(OperationalError) as caught:
        refused.connect()
    assert is_transient(caught.value)

    url = one_job(tmp_path)
    engine = make_engine(url)
    holder = LockHolder(url)
    with pytest.raises(OperationalError) as caught:
        queue.reclaim_expired(engine)
    holder.release()
    assert "database is locked" in str(caught.value) and is_transient(caught.value)

    with engine.connect() as conn:
        with pytest.raises(OperationalError) as caught:              # also an OperationalError
            conn.execute(text("SELECT * FROM no_such_table"))
        assert not is_transient(caught.value)
        with pytest.raises(IntegrityError) as caught:
            conn.execute(text("INSERT INTO configs (id, agent, env, spec) SELECT id, agent, env, spec FROM "
                              "configs"))
        assert not is_transient(caught.value)
    assert not is_transient(ValueError("database is locked"))
    engine.dispose()


@pytest.mark.postgres
def test_a_failing_statement_on_postgres_is_not_an_outage(pg_url):
    engine = make_engine(pg_url)
    with engine.connect() as conn:
        for statement in ("SELECT 1/0", "SELECT * FROM no_such_table", "SELEC 1"):
            with pytest.raises(Exception) as caught:
                conn.execute(text(statement))
            conn.rollback()
            assert not is_transient(caught.value), statement
    engine.dispose()


# -- the retry loop, on a fake clock ---------------------------------------------------------------
class FakeTime:
    def __init__(self):
        self.now, self.pauses = 1000.0, []

    def clock(self) -> float:
        return self.now

    def pause(self, seconds: float) -> None:
        self.pauses.append(seconds)
        self.now += seconds


def locked() -> OperationalError:
    return OperationalError("BEGIN IMMEDIATE", {}, sqlite3.OperationalError("database is locked"))


def failing(times: int, error=locked):
    calls = []

    def call(value):
        calls.append(value)
        if len(calls) <= times:
            raise error()
        return value
    return call, calls


def test_an_outage_is_retried_with_growing_pauses_and_logged_once_when_it_starts_and_ends():
    fake, lines = FakeTime(), []
    outages = Outages(limit_s=600, log=lines.append, clock=fake.clock, pause=fake.pause)
    call, calls = failing(6)
    assert outages.call("claim", call, "job") == "job"
    assert calls == ["job"] * 7
    assert lines == ["database unreachable (claim: database is locked); retrying for up to 600 s",
                     f"database back after {fake.now - 1000:.1f} s; going on"]
    # The six waits double from 0.5 s up to 10 s (0.5, 1, 2, 4, 8, 10), each give or take 25%, cut
    # into slices of at most 0.2 s so that a stop request is noticed.
    assert 0.75 * 25.5 <= fake.now - 1000 <= 1.25 * 25.5
    assert all(pause <= 0.2 + 1e-9 for pause in fake.pauses)
    # A second outage is a new pair of lines; a call that works at once logs nothing.
    assert outages.call("heartbeat", failing(1)[0], 1) == 1
    assert outages.call("finish", lambda: True) is True
    assert len(lines) == 4 and lines[2].startswith("database unreachable (heartbeat: ")


def test_an_outage_longer_than_the_limit_gives_up_with_one_error():
    fake, lines = FakeTime(), []
    outages = Outages(limit_s=30, log=lines.append, clock=fake.clock, pause=fake.pause)
    call, calls = failing(10 ** 6)
    with pytest.raises(DatabaseError,
                       match=r"unreachable or locked for 30 s \(the limit is 30 s\): database is locked"):
        outages.call("claim", call, 1)
    assert fake.now - 1000 == pytest.approx(30)                     # waited exactly the limit, no longer
    assert len(lines) == 1
    with pytest.raises(DatabaseError):                               # limit 0: no retry at all
        no_retries = Outages(limit_s=0, log=lines.append, clock=fake.clock, pause=fake.pause)
        no_retries.call("claim", failing(1)[0], 1)


def test_errors_that_are_not_outages_are_raised_at_once_and_a_stop_ends_the_wait():
    fake, lines = FakeTime(), []
    outages = Outages(limit_s=600, log=lines.append, clock=fake.clock, pause=fake.pause)

    def duplicate():
        return IntegrityError("INSERT", {}, sqlite3.IntegrityError("UNIQUE constraint failed"))

    call, calls = failing(1, duplicate)
    with pytest.raises(IntegrityError):
        outages.call("finish", call, 1)
    assert calls == [1] and lines == [] and fake.pauses == []
    stop_after = iter([False, False, True])
    with pytest.raises(GaveUp):
        outages.call("claim", failing(10 ** 6)[0], 1, unless=lambda: next(stop_after))
    assert len(fake.pauses) == 2


# -- a worker on SQLite, the write lock held past the busy timeout ---------------------------------
def test_a_worker_waits_out_a_lock_held_past_the_busy_timeout(tmp_path, fake_runs, short_busy_timeout, capfd):
    url = one_job(tmp_path)
    holders = []

    def run_while_another_process_writes(config, seed, **_):
        holders.append(LockHolder(url).release_after(1.5))          # the result is written into the lock
        return fake_result()

    fake_runs(run_while_another_process_writes)
    outcomes, lines = _loop(url)
    holders[0].join()
    assert outcomes == {"done": 1, "failed": 0, "released": 0, "lost": 0}
    started, ended = outage_lines(capfd.readouterr().err)
    assert len(started) == 1 and "(finish: database is locked)" in started[0]
    assert len(ended) == 1
    engine = create_engine(url)
    with engine.connect() as conn:
        assert conn.execute(select(Job.state)).scalars().all() == ["done"]
        assert conn.execute(select(func.count()).select_from(Result)).scalar_one() == 1
    engine.dispose()


def test_a_claim_taken_over_during_the_outage_is_fenced(tmp_path, fake_runs, short_busy_timeout, capfd):
    url = one_job(tmp_path)
    holders = []

    def run_then_lose_the_job(config, seed, **_):
        holder = LockHolder(url)
        # Meanwhile the lease lapsed and another worker reclaimed and claimed the job.
        holder.conn.execute("UPDATE jobs SET worker = 'other:1:abc', attempts = attempts + 1")
        holders.append(holder.release_after(1.0))
        return fake_result()

    fake_runs(run_then_lose_the_job)
    outcomes, lines = _loop(url)
    holders[0].join()
    assert outcomes == {"done": 0, "failed": 0, "released": 0, "lost": 1}
    assert any("finished but its lease was lost; result discarded" in line for line in lines)
    assert len(outage_lines(capfd.readouterr().err)[1]) == 1
    engine = create_engine(url)
    with engine.connect() as conn:
        assert conn.execute(select(Job.state, Job.worker, Job.attempts)).one() == (
            "running", "other:1:abc", 2)
        assert conn.execute(select(func.count()).select_from(Result)).scalar_one() == 0
    engine.dispose()


def test_an_outage_past_the_limit_ends_the_worker_with_one_error(tmp_path, fake_runs,
                                                                 short_busy_timeout, capfd):
    from aectl.runner import RunInterrupted

    url = one_job(tmp_path)
    holders = []

    def run_until_stopped(config, seed, should_stop=None, **_):
        holders.append(LockHolder(url))                               # held until the test ends
        while not should_stop():
            time.sleep(0.02)
        raise RunInterrupted("stopped")

    fake_runs(run_until_stopped)
    try:
        with pytest.raises(DatabaseError, match=r"unreachable or locked for \d+ s \(the limit is 0.5 s\)"):
            _loop(url, lease_s=0.3, outage_limit_s=0.5)           # the heartbeat beats every 0.1 s
    finally:
        for holder in holders:
            holder.release()
    started, ended = outage_lines(capfd.readouterr().err)
    assert len(started) == 1 and "(heartbeat: database is locked)" in started[0] and ended == []


# -- a finish whose COMMIT reply was lost ----------------------------------------------------------
def test_a_finish_retried_after_its_commit_landed_is_recognised_and_counted_once(url, tmp_path):
    create_sweep(url, tmp_path, BIMODAL.format(runs=1))
    engine = make_engine(url)
    job = queue.claim(engine, "me:1:abc", 60.0)
    assert not queue.ended_by(engine, job, "done")
    assert queue.finish(engine, job, fake_result()) is True
    assert queue.finish(engine, job, fake_result()) is False          # the retry is fenced ...
    assert queue.ended_by(engine, job, "done")                        # ... and finds its own result
    stale = queue.ClaimedJob(job.id, job.config_id, job.seed, job.attempts - 1, job.worker, job.spec)
    other = dataclasses.replace(job, worker="other:2:def")
    assert not queue.ended_by(engine, stale, "done") and not queue.ended_by(engine, other, "done")
    assert not queue.ended_by(engine, job, "failed")
    with engine.connect() as conn:
        assert conn.execute(select(func.count()).select_from(Result)).scalar_one() == 1
        assert conn.execute(select(func.count()).select_from(Evaluation)).scalar_one() == 2
    engine.dispose()


def test_a_worker_whose_finish_lost_its_reply_counts_the_job_done_once(tmp_path, fake_runs, monkeypatch):
    from aectl.checkpoint import CheckpointStore

    url = one_job(tmp_path)
    store = CheckpointStore(tmp_path / "one.db.checkpoints")
    store.save(1, {"t": 5})
    real_finish, calls = queue.finish, []

    def commit_then_lose_the_reply(*args, **kwargs):
        calls.append(real_finish(*args, **kwargs))
        if len(calls) == 1:  # committed, then the server went away before saying so
            raise OperationalError("COMMIT", {}, Exception("server closed the connection unexpectedly"),
                                   connection_invalidated=True)
        return calls[-1]

    monkeypatch.setattr(queue, "finish", commit_then_lose_the_reply)
    fake_runs(lambda config, seed, **_: fake_result())
    outcomes, lines = _loop(url)
    assert calls == [True, False]                                    # retried, and fenced
    assert outcomes == {"done": 1, "failed": 0, "released": 0, "lost": 0}
    assert not store.path(1).exists()                                # a done job's checkpoint goes
    engine = create_engine(url)
    with engine.connect() as conn:
        assert conn.execute(select(func.count()).select_from(Result)).scalar_one() == 1
    engine.dispose()


# -- commands under a lock: one line, exit 2, nothing changed --------------------------------------
@pytest.fixture
def cli():
    from typer.testing import CliRunner

    from aectl.cli import _register_commands, app

    if not app.registered_commands:
        _register_commands()
    return lambda *args: CliRunner().invoke(app, list(args))


def contents(url: str) -> list[str]:
    conn = sqlite3.connect(sqlite_path(url))
    try:
        return list(conn.iterdump())
    finally:
        conn.close()


@pytest.mark.parametrize("command", [
    ["retry"],
    ["retry", "--diverged", "--sweep", "faults"],
    ["sweep", "retry", "faults"],
    ["sweep", "create", "{sweep}"],
    ["worker", "--procs", "1", "--db-outage-limit", "0"],
])
def test_writing_commands_under_a_held_lock_say_so_in_one_line(command, tmp_path, cli, short_busy_timeout):
    url = f"sqlite:///{tmp_path / 'busy.db'}"
    create_sweep(url, tmp_path, BIMODAL.format(runs=1))
    (tmp_path / "more.toml").write_text(BIMODAL.format(runs=1).replace('"faults"', '"more"'))
    engine = create_engine(url)
    with engine.begin() as conn:                                     # something for retry to requeue
        conn.execute(Job.__table__.update().where(Job.id <= 3).values(state="failed", error="boom"))
    engine.dispose()
    before = contents(url)
    holder = LockHolder(url)
    try:
        result = cli(*[part.format(sweep=tmp_path / "more.toml") for part in command], "--db", url)
    finally:
        holder.release()
    assert result.exit_code == 2, result.output
    assert result.stdout == ""
    lines = result.stderr.splitlines()
    assert len(lines) == 1 and "Traceback" not in result.stderr, result.stderr
    assert lines[0].startswith("aectl: error: ") and "locked" in lines[0], lines[0]
    assert contents(url) == before


# -- the PostgreSQL server killed under two workers ------------------------------------------------
# Eight jobs (2 x 2 settings, 2 runs) of 60 steps: the faults sweep, smaller and a little longer.
OUTAGE = (BIMODAL.format(runs=2).replace("[1e-4, 1e-3, 1e-2]", "[1e-3, 1e-2]")
          .replace("[1e-3, 1e-2, 1e-1, 1.0]", "[1e-2, 1e-1]")
          .replace("train_steps = 20", "train_steps = 60").replace("eval_every = 10", "eval_every = 20")
          # Each worker holds one run at a time, so both hold one when the server dies.
          + "group_width = 0\n")


@pytest.fixture
def private_postgres():
    reason = pg_cluster.skip_reason()
    if reason:
        pytest.skip(reason)
    cluster = pg_cluster.PrivateCluster()
    try:
        cluster.start()
        yield cluster
    finally:
        cluster.stop()


def stored_results(url: str) -> dict:
    """Each job's stored result by (config, seed): its summary, episodes and evaluation curve."""
    engine = create_engine(url)
    with engine.connect() as conn:
        jobs = {row.id: (row.config_id, row.seed)
                for row in conn.execute(select(Job.id, Job.config_id, Job.seed))}
        states = conn.execute(select(Job.state)).scalars().all()
        curves: dict[int, list] = {}
        for row in conn.execute(select(Evaluation.job_id, Evaluation.step, Evaluation.mean, Evaluation.std)
                                .order_by(Evaluation.job_id, Evaluation.idx)):
            curves.setdefault(row.job_id, []).append((row.step, row.mean, row.std))
        results = {}
        for row in conn.execute(select(Result.__table__)):
            assert jobs[row.job_id] not in results                   # one result per job
            results[jobs[row.job_id]] = (row.score, row.last_half, row.final, row.diverged, row.steps,
                                         row.episode_returns, row.episode_lengths, curves.get(row.job_id))
    engine.dispose()
    assert set(states) == {"done"}
    assert len(results) == len(jobs)
    return results


def test_two_workers_survive_a_postgres_kill_and_restart(tmp_path, private_postgres):
    cluster = private_postgres
    reference = f"sqlite:///{tmp_path / 'reference.db'}"
    create_sweep(cluster.url, tmp_path, OUTAGE)
    create_sweep(reference, tmp_path, OUTAGE)
    # Lease 12 s: the heartbeat (every 4 s) meets the outage in each worker; 120 s to wait it out.
    workers = [Worker(cluster.url, tmp_path, "--lease", "12", "--db-outage-limit", "120") for _ in range(2)]
    clean = Worker(reference, tmp_path, env=environment(tmp_path / "reference"))
    watcher = make_engine(cluster.url)                               # aectl's engine, as workers open it

    def done() -> int:
        return queue.state_counts(watcher)["done"]

    deadline = time.monotonic() + 120
    while not (done() >= 2 and all(held_jobs(watcher, worker.pid) for worker in workers)):
        assert all(worker.alive() for worker in workers), [worker.output() for worker in workers]
        assert time.monotonic() < deadline, "the workers never both held a job"
        time.sleep(0.05)
    assert done() < 8                                                # the kill comes mid-sweep
    cluster.kill()
    time.sleep(5)
    cluster.restart()
    # The watcher's pooled connection died with the server; it is pinged and replaced, not used dead.
    assert sum(queue.state_counts(watcher).values()) == 8
    watcher.dispose()

    for worker in [*workers, clean]:
        assert worker.wait(180) == 0, worker.output()
    done_by = []
    for worker in workers:
        log = worker.output()
        assert "Traceback" not in log, log
        started, ended = outage_lines(log)
        assert len(started) >= 1 and len(ended) == len(started), log   # each outage noticed and ended
        (summary,) = [line for line in log.splitlines() if line.startswith("worker: ")]
        done_by.append(int(summary.split()[1]))
    assert sum(done_by) == 8                                         # every job recorded once in all
    assert stored_results(cluster.url) == stored_results(reference)  # bitwise as the clean run
