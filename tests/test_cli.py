"""End to end through the installed `aectl` console script, in subprocesses, as a user runs it."""

from __future__ import annotations

import csv
import io
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from sqlalchemy import create_engine, func, select

from aectl.db import SCHEMA_VERSION, Config, Evaluation, Job, Result, Sweep, SweepMember, db_now

AECTL = shutil.which("aectl") or str(Path(sys.executable).with_name("aectl"))

TINY = """
name = "tiny"
runs = 2

[[experiments]]
label = "AE"
agent = "{agent}"
env = "Bimodal"

[experiments.params]
actor_lr = [1e-3, 1e-2]
expert_lr = [1e-2]

[experiments.protocol]
train_steps = {steps}
eval_every = 20
"""


def aectl(*args: str, db: str | None = None, timeout: float = 120, **kwargs) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k != "AECTL_DB"}
    command = [AECTL, *args] + (["--db", db] if db else [])
    return subprocess.run(command, capture_output=True, text=True, timeout=timeout, env=env, **kwargs)


def sweep_file(tmp_path: Path, agent: str = "ae", steps: int = 60, name: str = "tiny.toml") -> Path:
    path = tmp_path / name
    path.write_text(TINY.format(agent=agent, steps=steps))
    return path


def dump(url: str) -> dict:
    engine = create_engine(url)
    with engine.connect() as conn:
        tables = {model.__tablename__: sorted(map(tuple, conn.execute(select(model.__table__))), key=repr)
                  for model in (Sweep, Config, SweepMember, Job, Result, Evaluation)}
    engine.dispose()
    return tables


@pytest.fixture(scope="module")
def finished_db(tmp_path_factory):
    """A database whose tiny sweep (2 configs x 2 runs) was run by `aectl worker --procs 2`. Its runs
    train one at a time (no groups): a group would take all four jobs in the first process's claim."""
    tmp_path = tmp_path_factory.mktemp("cli")
    url = f"sqlite:///{tmp_path / 'cli.db'}"
    created = aectl("sweep", "create", str(sweep_file(tmp_path, steps=300)), "--group-width", "0", db=url)
    assert created.returncode == 0, created.stderr
    worker = aectl("worker", "--procs", "2", db=url)
    assert worker.returncode == 0, worker.stderr
    return tmp_path, url, created, worker


def test_worker_runs_every_job_exactly_once(finished_db):
    _, url, created, worker = finished_db
    assert "4 jobs (4 new)" in created.stdout
    engine = create_engine(url)
    with engine.connect() as conn:
        jobs = conn.execute(select(Job.id, Job.state, Job.attempts, Job.worker)).all()
        results = conn.execute(select(Result.job_id, Result.num_evals, Result.steps, Result.provenance)).all()
        evals = dict(conn.execute(select(Evaluation.job_id, func.count()).group_by(Evaluation.job_id)).all())
        steps = set(conn.execute(select(Evaluation.step)).scalars())
    engine.dispose()
    assert len(jobs) == 4 and {(state, attempts) for _, state, attempts, _ in jobs} == {("done", 1)}
    assert len({w.split(":")[1] for *_, w in jobs}) == 2                 # two processes shared the work
    assert sorted(r.job_id for r in results) == sorted(j.id for j in jobs)  # one result per job
    assert {(r.num_evals, r.steps) for r in results} == {(16, 300)}
    assert evals == {j.id: 16 for j in jobs} and steps == set(range(0, 301, 20))
    provenance = json.loads(results[0].provenance)
    assert {"aectl", "torch", "numpy", "gymnasium", "mujoco", "python", "cpu", "hostname",
            "pid"} <= set(provenance)
    assert provenance["cpu"] and provenance["device"] == "cpu"   # the group engine's default device
    summary = worker.stdout.strip().splitlines()[-1]
    assert summary.startswith("worker: 4 done, 0 failed, 0 released")
    assert "4 done, 0 failed" in summary.split("queue")[-1]


def test_status_numbers_match_the_database(finished_db):
    _, url, _, _ = finished_db
    engine = create_engine(url)
    with engine.connect() as conn:
        by_state = dict(conn.execute(select(Job.state, func.count()).group_by(Job.state)).all())
        diverged = conn.execute(select(func.count()).where(Result.diverged)).scalar()
    engine.dispose()
    shown = aectl("status", "--json", db=url)
    assert shown.returncode == 0, shown.stderr
    status = json.loads(shown.stdout)
    (group,) = status["groups"]
    assert (group["sweep"], group["label"], group["agent"], group["env"]) == ("tiny", "AE", "ae", "Bimodal")
    assert group["done"] == by_state.get("done", 0) == 4 and group["jobs"] == sum(by_state.values())
    assert group["diverged"] == diverged and group["pending"] == group["failed"] == 0
    assert status["totals"]["done"] == 4
    table = aectl("status", db=url)
    header, row = table.stdout.splitlines()[:2]
    assert header.split() == ["sweep", "label", "agent", "env", "jobs", "pending", "running", "done",
                              "failed", "diverged"]
    assert row.split() == ["tiny", "AE", "ae", "Bimodal", "4", "0", "0", "4", "0", str(diverged)]


def _one_line_error(result: subprocess.CompletedProcess) -> str:
    assert result.returncode != 0
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("aectl: error: "), result.stderr
    return lines[0]


def test_user_errors_are_one_line_and_change_nothing(finished_db):
    tmp_path, url, _, _ = finished_db
    before = dump(url)
    bad_toml = tmp_path / "bad.toml"
    bad_toml.write_text("[[experiments]]\nagent = 'ae'\nenv = 'Bimodal'\n"
                        "[experiments.params]\nactor_lr = [1e-3, -2]\n")
    unknown_agent = sweep_file(tmp_path, agent="no_such_agent", name="unknown.toml")

    assert "bad.toml: experiments[0].params.actor_lr[1]" in _one_line_error(
        aectl("sweep", "create", str(bad_toml), db=url))
    assert "experiments[0].agent: unknown agent 'no_such_agent'" in _one_line_error(
        aectl("sweep", "create", str(unknown_agent), db=url))
    assert "no sweep named 'nope'" in _one_line_error(aectl("worker", "--sweep", "nope", db=url))
    assert dump(url) == before

    unreachable = "postgresql+psycopg://postgres@127.0.0.1:1/x"
    missing_dir = tmp_path / "no" / "such" / "dir"
    assert "Connection refused" in _one_line_error(
        aectl("sweep", "create", str(sweep_file(tmp_path)), db=unreachable))
    for args in (("worker",), ("status",)):
        assert "Connection refused" in _one_line_error(aectl(*args, db=unreachable))
        assert str(missing_dir) in _one_line_error(aectl(*args, db=f"sqlite:///{missing_dir / 'x.db'}"))
    assert not missing_dir.parent.parent.exists()
    assert dump(url) == before


def test_sigterm_releases_the_running_job_and_exits_cleanly(tmp_path):
    url = f"sqlite:///{tmp_path / 'signal.db'}"
    assert aectl("sweep", "create", str(sweep_file(tmp_path, steps=200_000)), "--runs", "1",
                 db=url).returncode == 0
    env = {k: v for k, v in os.environ.items() if k != "AECTL_DB"}
    worker = subprocess.Popen([AECTL, "worker", "--procs", "1", "--db", url], env=env, text=True,
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    engine = create_engine(url)
    deadline = time.monotonic() + 60
    try:
        while time.monotonic() < deadline:
            with engine.connect() as conn:
                if conn.execute(select(func.count()).where(Job.state == "running")).scalar():
                    break
            time.sleep(0.2)
        else:
            pytest.fail("the worker never claimed a job")
        time.sleep(0.5)                      # let it get into the training loop
        worker.send_signal(signal.SIGTERM)
        out, err = worker.communicate(timeout=60)
    finally:
        if worker.poll() is None:
            worker.kill()
    assert worker.returncode == 0, err
    assert "released" in out
    with engine.connect() as conn:
        jobs = conn.execute(select(Job.state, Job.attempts, Job.worker)).all()
        results = conn.execute(select(func.count()).select_from(Result)).scalar()
    engine.dispose()
    assert set(jobs) == {("pending", 0, None)} and results == 0    # back in the queue, no attempt burnt


# -- the worker loop in-process, with a stand-in for the runner (fast, no training) ----------------
def _fake_result(diverged: bool = False):
    from aectl.runner import RunResult

    return RunResult([0, 20], [1.0, 2.0], [0.0, 0.0], [1.0], [1], diverged=diverged, steps=20, wall_time=0.1)


def _loop(url: str, **options):
    from aectl import worker

    defaults = {"url": url, "lease_s": 60.0}
    tally = worker.Tally()
    lines: list[str] = []
    worker.work_loop(worker.WorkerOptions(**{**defaults, **options}), worker.StopRequest(),
                     worker.JobSlots(options.get("max_jobs")), tally, lines.append)
    return tally.as_dict(), lines


def _tiny_sweep(tmp_path) -> str:
    from aectl import sweeps
    from aectl.db import make_engine

    url = f"sqlite:///{tmp_path / 'loop.db'}"
    sweeps.create_sweep(make_engine(url), sweeps.load_sweep(sweep_file(tmp_path)))
    return url


def test_a_raising_run_fails_its_job_and_the_worker_goes_on(tmp_path, fake_runs):
    url = _tiny_sweep(tmp_path)
    seen = []

    def fake_run(config, seed, should_stop=None, **_):
        seen.append((config.params["actor_lr"], seed))
        if len(seen) == 2:
            raise RuntimeError("boom")
        return _fake_result(diverged=len(seen) == 3)

    fake_runs(fake_run)
    outcomes, lines = _loop(url)
    assert outcomes == {"done": 3, "failed": 1, "released": 0, "lost": 0}
    assert [seed for _, seed in seen] == [0, 0, 1, 1]                    # lowest seed first
    engine = create_engine(url)
    with engine.connect() as conn:
        jobs = conn.execute(select(Job.state, Job.error).order_by(Job.seed, Job.id)).all()
        diverged = conn.execute(select(func.count()).where(Result.diverged)).scalar()
    engine.dispose()
    (failed_error,) = [error for state, error in jobs if state == "failed"]
    assert failed_error.startswith("RuntimeError: boom\nTraceback") and "fake_run" in failed_error
    assert [state for state, _ in jobs].count("done") == 3 and diverged == 1  # diverged is a result
    assert any("FAILED RuntimeError: boom" in line for line in lines)


def test_a_lost_lease_drops_the_run_and_max_jobs_limits_claims(tmp_path, fake_runs):
    from aectl.runner import RunInterrupted

    url = _tiny_sweep(tmp_path)
    engine = create_engine(url)

    def stolen_run(config, seed, should_stop=None, **_):
        with engine.begin() as conn:  # another worker took the job over (its lease had expired)
            conn.execute(Job.__table__.update().where(Job.state == "running").values(worker="thief"))
        deadline = time.monotonic() + 10
        while not should_stop():      # the heartbeat notices within a third of the lease
            if time.monotonic() > deadline:
                pytest.fail("the heartbeat never noticed the lost lease")
            time.sleep(0.02)
        raise RunInterrupted("stopped")

    fake_runs(stolen_run)
    outcomes, _ = _loop(url, lease_s=0.3, max_jobs=1)
    assert outcomes == {"done": 0, "failed": 0, "released": 0, "lost": 1}
    with engine.connect() as conn:
        states = conn.execute(select(Job.state, Job.worker)).all()
    engine.dispose()
    assert sorted(states, key=repr)[-1] == ("running", "thief")           # the thief's claim untouched
    assert [s for s, _ in states].count("pending") == 3                   # --max-jobs 1: one claim only


def test_db_init_and_upgrade_and_a_newer_schema_is_refused(tmp_path):
    url = f"sqlite:///{tmp_path / 'schema.db'}"
    assert "nothing to upgrade" not in _one_line_error(aectl("db", "upgrade", db=url))  # no database yet
    assert not (tmp_path / "schema.db").exists()
    init = aectl("db", "init", db=url)
    assert init.returncode == 0 and f"schema {SCHEMA_VERSION}" in init.stdout
    assert "nothing to upgrade" in aectl("db", "upgrade", db=url).stdout
    engine = create_engine(url)
    with engine.begin() as conn:
        conn.exec_driver_sql(f"UPDATE schema_info SET value = '{SCHEMA_VERSION + 1}' WHERE key = "
                             "'schema_version'")
    engine.dispose()
    before = dump(url)
    assert "newer aectl" in _one_line_error(aectl("db", "upgrade", db=url))
    assert "newer aectl" in _one_line_error(aectl("worker", db=url))
    assert dump(url) == before


# -- status: throughput, ETA, --watch; retry; a newer database ------------------------------------
TWO_AGENTS = """
name = "two"
runs = 2

[[experiments]]
label = "AE"
agent = "ae"
env = "Bimodal"

[[experiments]]
label = "AE+"
agent = "ae_plus"
env = "Bimodal"

[experiments.protocol]
train_steps = 20
eval_every = 10
batch_size = 8   # smaller than train_steps: a run that never updates is refused
"""


def _created(tmp_path, text: str = TWO_AGENTS, name: str = "queue.db") -> str:
    """A database holding the sweep, made in this process (no worker runs)."""
    from aectl import sweeps
    from aectl.db import make_engine

    path = tmp_path / f"{name}.toml"
    path.write_text(text)
    url = f"sqlite:///{tmp_path / name}"
    engine = make_engine(url)
    sweeps.create_sweep(engine, sweeps.load_sweep(path))
    engine.dispose()
    return url


def _set_times(url: str, times: dict[int, tuple[str, float, float]]) -> None:
    """Put jobs in a state with started_at / finished_at so many seconds before the database's now."""
    engine = create_engine(url)
    with engine.begin() as conn:
        now = conn.execute(select(db_now())).scalar_one()
        for job_id, (state, started_ago, finished_ago) in times.items():
            conn.execute(Job.__table__.update().where(Job.id == job_id).values(
                state=state, started_at=now - started_ago, finished_at=now - finished_ago))
    engine.dispose()


def test_status_shows_throughput_and_eta(tmp_path):
    url = _created(tmp_path)
    # Two jobs finished in the last 10 minutes (work began before the window), one more in the hour.
    _set_times(url, {1: ("done", 700, 100), 2: ("failed", 400, 300), 3: ("done", 2500, 2000)})
    status = json.loads(aectl("status", "--json", db=url).stdout)
    speed = status["throughput"]
    assert (speed["finished_10min"], speed["finished_1h"]) == (2, 3)
    assert speed["rate_per_h"] == pytest.approx(2 / 600 * 3600)        # 12 jobs an hour
    assert status["eta"]["eta_s"] is None and status["eta"]["uncosted"] == 1   # never timed, no results
    shown = aectl("status", db=url)
    assert shown.returncode == 0, shown.stderr
    lines = shown.stdout.splitlines()
    assert "throughput: 2 jobs finished in the last 10 min, 3 in the last hour (12 jobs/h)" in lines
    assert any(line.startswith("ETA: unknown for 1 job pending or running: no cost is known")
               for line in lines)
    refused = _one_line_error(aectl("status", "3", db=url))
    assert "`aectl status` got an argument it does not take: '3'" in refused


def test_status_watch_refreshes_until_ctrl_c(tmp_path):
    url = _created(tmp_path)
    env = {k: v for k, v in os.environ.items() if k != "AECTL_DB"}
    out_path = tmp_path / "watch.out"
    with open(out_path, "w") as out:
        watcher = subprocess.Popen([AECTL, "status", "--watch", "0.2", "--db", url], stdout=out,
                                   stderr=subprocess.PIPE, text=True, env=env)

    def printouts():
        return [block for block in out_path.read_text().split("\n-- ") if "ETA:" in block]

    try:
        deadline = time.monotonic() + 60
        while len(printouts()) < 2 and time.monotonic() < deadline:
            time.sleep(0.1)
        assert "4 pending, 0 running, 0 done" in printouts()[0]
        _set_times(url, {1: ("done", 20, 10)})                         # a worker finished a job
        while "3 pending, 0 running, 1 done" not in printouts()[-1] and time.monotonic() < deadline:
            time.sleep(0.1)
        assert "1 job finished in the last 10 min" in printouts()[-1]
        watcher.send_signal(signal.SIGINT)
        _, err = watcher.communicate(timeout=30)
    finally:
        if watcher.poll() is None:
            watcher.kill()
    assert watcher.returncode == 0 and "Traceback" not in err, err
    assert len(printouts()) >= 3


def test_ctrl_c_ends_a_watch_between_refreshes_never_inside_one():
    import threading

    from aectl.commands.status import CtrlC

    before = signal.getsignal(signal.SIGINT)
    with CtrlC() as ctrl_c:
        os.kill(os.getpid(), signal.SIGINT)   # during a refresh: noted, nothing interrupted
        assert ctrl_c.pressed
        started = time.monotonic()
        ctrl_c.wait(60)                        # the wait that follows ends at once
        assert time.monotonic() - started < 30
    assert signal.getsignal(signal.SIGINT) is before
    with CtrlC() as ctrl_c:                    # during the wait: it ends the wait
        threading.Timer(0.3, os.kill, (os.getpid(), signal.SIGINT)).start()
        started = time.monotonic()
        ctrl_c.wait(60)
        assert ctrl_c.pressed and time.monotonic() - started < 30

def _finish_all(url: str, outcomes: dict[int, str]) -> None:
    """Claim every job and end it as 'done', 'diverged' or 'failed' (no training)."""
    from aectl import queue
    from aectl.runner import RunResult

    engine = queue.open_queue(url)
    while (job := queue.claim(engine, "test", 60)) is not None:
        outcome = outcomes.get(job.id, "done")
        if outcome == "failed":
            assert queue.fail_job(engine, job, "RuntimeError: boom")
        else:
            result = RunResult([0, 10], [1.0, 2.0], [0.0, 0.0], [1.0], [1], diverged=outcome == "diverged",
                               steps=10, wall_time=0.1)
            assert queue.finish(engine, job, result, {})
    engine.dispose()


def _jobs(url: str) -> dict[int, tuple]:
    engine = create_engine(url)
    with engine.connect() as conn:
        jobs = {row.id: (row.state, row.attempts)
                for row in conn.execute(select(Job.id, Job.state, Job.attempts))}
        results = set(conn.execute(select(Result.job_id)).scalars())
        curves = set(conn.execute(select(Evaluation.job_id)).scalars())
    engine.dispose()
    return {job_id: (*state, job_id in results, job_id in curves) for job_id, state in jobs.items()}


def test_retry_requeues_failed_and_diverged_jobs_selectively(tmp_path):
    url = _created(tmp_path)
    engine = create_engine(url)
    with engine.connect() as conn:
        agent_of = dict(conn.execute(select(Job.id, Config.agent).join(Config)).all())
    engine.dispose()
    ae = sorted(i for i, agent in agent_of.items() if agent == "ae")
    plus = sorted(i for i, agent in agent_of.items() if agent == "ae_plus")
    # Each agent: one job failed, one diverged.
    _finish_all(url, {ae[0]: "failed", ae[1]: "diverged", plus[0]: "failed", plus[1]: "diverged"})
    before = dump(url)

    dry = aectl("retry", "--failed", "--diverged", "--dry-run", db=url)
    assert dry.returncode == 0, dry.stderr
    assert dry.stdout.startswith("would requeue 4 jobs (2 failed, 2 diverged); dry run")
    assert "no label 'nope' in sweep two (known: AE, AE+)" in _one_line_error(
        aectl("retry", "--sweep", "two", "--label", "nope", db=url))
    assert "no sweep named 'other'" in _one_line_error(aectl("retry", "--sweep", "other", db=url))
    assert dump(url) == before

    # Only the diverged run of AE+: its result and curve go, in the same step as it turns pending.
    only = aectl("retry", "--sweep", "two", "--diverged", "--label", "AE+", db=url)
    assert only.returncode == 0, only.stderr
    assert only.stdout.startswith("requeued 1 job of sweep two (1 diverged)")
    jobs = _jobs(url)
    assert jobs[plus[1]] == ("pending", 0, False, False)
    assert jobs[ae[1]] == ("done", 1, True, True)                       # the other diverged run kept
    assert jobs[ae[0]] == jobs[plus[0]] == ("failed", 1, False, False)

    # No kind given: failed jobs only; --agent narrows it.
    assert aectl("retry", "--agent", "ae", db=url).stdout.startswith("requeued 1 job (1 failed)")
    jobs = _jobs(url)
    assert jobs[ae[0]] == ("pending", 0, False, False) and jobs[plus[0]][0] == "failed"
    assert jobs[ae[1]] == ("done", 1, True, True)
    assert aectl("sweep", "retry", "two", db=url).stdout.startswith("1 failed jobs of two back to pending")
    assert _jobs(url)[plus[0]] == ("pending", 0, False, False)


def test_a_database_from_a_newer_aectl_is_refused_and_left_alone(tmp_path):
    url = _created(tmp_path)
    engine = create_engine(url)
    with engine.begin() as conn:
        conn.exec_driver_sql("UPDATE schema_info SET value = '999' WHERE key = 'schema_version'")
    engine.dispose()
    before = dump(url)
    commands = [("worker",), ("status",), ("retry", "--failed"),
                ("sweep", "create", str(sweep_file(tmp_path)))]
    for args in commands:
        error = _one_line_error(aectl(*args, db=url))
        assert "created by a newer aectl (schema 999" in error, (args, error)
    assert dump(url) == before
    engine = create_engine(url)
    with engine.connect() as conn:
        assert conn.exec_driver_sql("SELECT value FROM schema_info").scalars().all() == ["999"]
    engine.dispose()


def test_a_figure_with_a_mujoco_panel_from_real_runs(tmp_path):
    """Figure 9.1 (Pendulum and HalfCheetah) end to end: presets at a reduced scale, a worker,
    the figure, as a user runs them; the MuJoCo panel is drawn from real HalfCheetah runs."""
    url = f"sqlite:///{tmp_path / 'better-action.db'}"
    for preset in ("pendulum-better-action", "halfcheetah-better-action"):
        created = aectl("sweep", "create", preset, "--runs", "1", "--train-steps", "40", "--grid-stride", "3",
                        db=url)
        assert created.returncode == 0, created.stderr
    worker = aectl("worker", "--procs", "2", db=url, timeout=600)
    assert worker.returncode == 0, worker.stderr
    out = tmp_path / "figure-9.1.svg"
    drawn = aectl("report", "figure", "9.1", "--out", str(out), "--format", "csv", db=url)
    assert drawn.returncode == 0, drawn.stderr
    rows = list(csv.DictReader(io.StringIO(drawn.stdout)))
    labels = ["Actor-Expert", "Actor-Expert (ascent for target)", "Actor-Expert (ascent for evaluation)",
              "Actor-Expert (ascent for target and evaluation)"]
    assert [(r["env"], r["label"]) for r in rows] == [(env, label) for env in ("Pendulum", "HalfCheetah")
                                                      for label in labels]
    assert all(r["runs"] == "1" and r["diverged"] == "0" for r in rows)
    assert "figure 9.1, grid_stride=3, runs=1, train_steps=40" in drawn.stderr
    svg = out.read_text()
    assert all(svg.count(f'id="mean:{label}"') == 2 for label in labels)   # one curve per panel
