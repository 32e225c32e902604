"""Progress: a running job's step from the runner to the database to `aectl status` and the worker's
line; the ETA weighed by the cost model; progress lines of long commands."""

from __future__ import annotations

import dataclasses
import io
import json
import os
import socket
import threading
import time

import pytest
from sqlalchemy import select

from aectl import progress, queue, sweeps, worker
from aectl.console import Ticker
from aectl.costs import CostCache, RunCost, cost_kind
from aectl.db import Job, db_now, make_engine
from test_cli import TWO_AGENTS, _created, _fake_result, _loop, aectl

# TWO_AGENTS with both experiments at 20 training steps (its protocol table is its second's only).
TWENTY_STEPS = TWO_AGENTS.replace(
    'agent = "ae"\nenv = "Bimodal"\n',
    'agent = "ae"\nenv = "Bimodal"\n'
    "[experiments.protocol]\ntrain_steps = 20\neval_every = 10\nbatch_size = 8\n", 1)


def _wait_for(condition, what: str, timeout: float = 60.0):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = condition()
        if value:
            return value
        time.sleep(0.05)
    pytest.fail(f"timed out waiting for {what}")


def test_a_running_jobs_step_is_in_the_database_in_status_and_in_the_workers_line(tmp_path, fake_runs):
    url = _created(tmp_path, TWENTY_STEPS)                   # 4 jobs of 20 training steps
    release = threading.Event()

    def slow_run(config, seed, on_progress=None, **_):
        on_progress(12, 20)                                  # as the runner reports after step 12
        assert release.wait(120), "the test never let the run finish"
        return _fake_result()

    fake_runs(slow_run)
    outcomes = {}
    loop = threading.Thread(target=lambda: outcomes.update(_loop(url, lease_s=0.6, max_jobs=1)[0]))
    loop.start()
    engine = make_engine(url)
    try:
        def reported():
            with engine.connect() as conn:
                return conn.execute(select(Job.id, Job.step).where(Job.state == "running")).first()
        job_id, step = _wait_for(lambda: (row := reported()) and row.step is not None and row, "a heartbeat")
        assert step == 12

        shown = aectl("status", db=url)
        assert shown.returncode == 0, shown.stderr
        lines = shown.stdout.splitlines()
        header = next(line for line in lines if line.startswith("job "))
        assert header.split() == ["job", "agent", "env", "seed", "worker", "host", "step", "elapsed",
                                  "job", "ETA"]
        row = lines[lines.index(header) + 1].split()
        assert row[0] == str(job_id) and row[5] == socket.gethostname() and row[6] == "12/20"
        running = json.loads(aectl("status", "--json", db=url).stdout)["running"]
        assert [(job["id"], job["step"], job["total"]) for job in running] == [(job_id, 12, 20)]
        # 12 of 20 steps in `elapsed` seconds: 8 more take two thirds of that again.
        assert running[0]["eta_s"] == pytest.approx(running[0]["elapsed_s"] * 8 / 12, rel=1e-6)

        monitor = worker.Monitor(engine, None, io.StringIO(), rich=False)  # this process runs the loop
        line = monitor.line(monitor.read())
        assert f"1 running (job {job_id} at 12/20)" in line and line.startswith("progress: 0/4 done")
        monitor.pids = [os.getpid() + 1]                                   # another worker's job
        assert "at 12/20" not in monitor.line(monitor.read())
    finally:
        release.set()
        loop.join(timeout=120)
    assert outcomes == {"done": 1, "failed": 0, "released": 0, "lost": 0}
    with engine.connect() as conn:
        assert conn.execute(select(Job.state).where(Job.id == job_id)).scalar_one() == "done"
    engine.dispose()


MIXED = """
name = "mixed"
runs = 3

[[experiments]]
label = "cheap"
agent = "ae"
env = "Bimodal"
[experiments.params]
actor_lr = [1e-3, 5e-3, 1e-2, 5e-2]
[experiments.protocol]
train_steps = 20
eval_every = 10
batch_size = 8

[[experiments]]
label = "dear"
agent = "ddpg"
env = "Bimodal"
[experiments.protocol]
train_steps = 20
eval_every = 10
batch_size = 8
"""


def test_the_eta_weighs_each_pending_job_by_the_cost_model(tmp_path):
    url = _created(tmp_path, MIXED, "mixed.db")              # 4 cheap configs and 1 dear one, 3 seeds
    engine = make_engine(url)
    plan = sweeps.plan_sweep(sweeps.load_sweep(tmp_path / "mixed.db.toml"))
    cheap = next(c for c in plan.configs.values() if c.agent == "ae")
    dear = next(c for c in plan.configs.values() if c.agent == "ddpg")
    cache = CostCache(tmp_path / "costs.json")
    cache.costs = {cost_kind(cheap): RunCost(0.05, 0.0),    # 20 steps: 1 s a job
                   cost_kind(dear): RunCost(3.0, 0.0)}      # 60 s a job
    # Seed 0: the cheap jobs ran in 2 s each (twice the model: the machine is shared), the dear one
    # is at step 5 of 20 after 10 s.
    held = None
    while (job := queue.claim(engine, "host-a:1:x", lease_s=600)) is not None and job.seed == 0:
        if job.config_id == dear.config_id:
            held = job
            continue
        assert queue.finish(engine, job, dataclasses.replace(_fake_result(), wall_time=2.0), {})
    assert queue.release(engine, job)                        # a seed-1 job: back to pending
    assert held is not None and queue.heartbeat(engine, held, 600, step=5)
    with engine.begin() as conn:
        now = conn.execute(select(db_now())).scalar_one()
        conn.execute(Job.__table__.update().where(Job.id == held.id).values(started_at=now - 10.0))

    now = progress.ProgressReader(engine, cache=cache).read()
    assert now.pace == pytest.approx(2.0)
    (running,) = now.running
    assert running.eta_s == pytest.approx(10.0 * 15 / 5, rel=0.05)          # its own pace: 30 s
    # 8 cheap pending jobs x 1 s and 2 dear ones x 60 s, at twice the model, and the running one.
    assert now.eta_s == pytest.approx(2.0 * (8 * 1.0 + 2 * 60.0) + 30.0, rel=0.01)
    assert now.workers == 1 and now.uncosted == 0
    # By recent throughput (4 jobs done in ~2 s each) the 11 left would look like ~22 s of work.

    # A kind this machine never timed: its configuration's finished seeds stand in, and with none
    # the jobs are counted as left out rather than guessed.
    del cache.costs[cost_kind(dear)]
    now = progress.ProgressReader(engine, cache=cache).read(workers=2)
    assert now.uncosted == 2 and now.workers == 2
    assert now.eta_s == pytest.approx((2.0 * 8 * 1.0 + 30.0) / 2, rel=0.01)
    lines = progress.eta_text(now)
    assert "(+2 jobs of unknown cost)" in lines
    engine.dispose()


def test_a_ticker_shows_long_work_rate_limited_and_nothing_for_short_work():
    out = io.StringIO()
    with Ticker("configs built", out=out, every_s=3600.0, quiet_s=0.0) as ticker:
        for done in range(1, 101):
            ticker(done, 100)
    lines = out.getvalue().splitlines()
    assert [line.split(" (")[0] for line in lines] == ["configs built: 1/100", "configs built: 100/100"]
    quiet = io.StringIO()
    with Ticker("configs built", out=quiet, quiet_s=3600.0) as ticker:
        ticker(1, 1)
    assert quiet.getvalue() == ""
