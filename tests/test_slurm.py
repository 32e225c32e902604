"""`aectl slurm`: the job-array script it writes, and that script on a real one-node Slurm."""

import os
import shlex
import subprocess
import time
from pathlib import Path

import pytest
from sqlalchemy import func, select
from typer.testing import CliRunner

from aectl import slurm
from aectl.db import Job, Result, init_schema, make_engine

SWEEP_TOML = """
name = "slurm-smoke"
runs = 1

[[experiments]]
label = "Actor-Expert"
agent = "ae"
env = "{env}"
[experiments.params]
actor_lr = {actor_lr}
[experiments.protocol]
train_steps = {steps}
eval_every = {eval_every}
"""


@pytest.fixture(scope="module")
def cli():
    from aectl.cli import _register_commands, app

    if not any(command.name == "slurm" for command in app.registered_commands):
        _register_commands()
    runner = CliRunner()
    return lambda *args, env=None: runner.invoke(app, list(args), env=env)


def script_parts(script: str) -> tuple[dict, list[str]]:
    """The #SBATCH directives and the argv of the exec'd command."""
    exec_lines = [line for line in script.splitlines() if line.startswith("exec ")]
    assert len(exec_lines) == 1
    return slurm.parse_directives(script), shlex.split(exec_lines[0])[1:]


def test_script_holds_the_directives_and_the_worker_command(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    monkeypatch.delenv("AECTL_CHECKPOINTS", raising=False)
    options = slurm.ArrayOptions(db_url="postgresql+psycopg://me@db.example/aectl", sweep="bimodal-ae",
                                 array=20, time="1-02:00:00", account="def-someprof", cpus_per_task=4,
                                 mem_per_cpu="3G", procs_per_task=3, setup=("module load python/3.11",),
                                 sbatch_options=("--partition=cpu",), aectl="/opt/env/bin/aectl")
    script = slurm.render_script(options)
    directives, argv = script_parts(script)
    assert directives == {
        "--job-name": "aectl-bimodal-ae", "--account": "def-someprof", "--array": "0-19",
        "--time": "1-02:00:00", "--ntasks": "1", "--cpus-per-task": "4", "--mem-per-cpu": "3G",
        "--output": "aectl-%A_%a.out", "--chdir": str(tmp_path), "--signal": "B:TERM@120",
        "--partition": "cpu"}
    limit = 26 * 3600
    assert argv == ["/opt/env/bin/aectl", "worker", "--db", "postgresql+psycopg://me@db.example/aectl",
                    "--sweep", "bimodal-ae", "--procs", "3", "--max-time", str(limit - 300)]
    # The worker stops before Slurm's warning signal, which comes before the limit.
    assert limit - 300 < limit - slurm.SIGNAL_LEAD_S
    assert "module load python/3.11\n" in script
    assert f"aectl_checkpoints={tmp_path}/aectl-checkpoints\n" in script
    assert 'export AECTL_CHECKPOINTS="${AECTL_CHECKPOINTS:-$aectl_checkpoints}"' in script
    assert "WARNING" not in script
    assert subprocess.run(["bash", "-n"], input=script, text=True).returncode == 0


def test_sqlite_is_allowed_with_a_warning_and_made_absolute(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    options = slurm.ArrayOptions(db_url="sqlite:///runs/aectl.db", array=2, time="8")
    script = slurm.render_script(options)
    directives, argv = script_parts(script)
    assert "--account" not in directives and directives["--job-name"] == "aectl"
    assert argv[argv.index("--db") + 1] == f"sqlite:///{tmp_path}/runs/aectl.db"
    assert "--sweep" not in argv
    assert argv[argv.index("--max-time") + 1] == str(8 * 60 - 8 * 60 // 4)  # a quarter of a short limit
    assert "# WARNING: SQLite is safe only on one machine" in script
    assert slurm.sqlite_warning(options) and not slurm.sqlite_warning(
        slurm.ArrayOptions(db_url="sqlite:///runs/aectl.db", array=1))


def test_a_gpu_array_asks_each_task_for_a_gpu_and_passes_the_device(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    base = {"db_url": "postgresql+psycopg://me@db/aectl", "device": "cuda"}
    directives, argv = script_parts(slurm.render_script(slurm.ArrayOptions(**base)))
    assert directives["--gpus-per-task"] == "1"
    assert argv[argv.index("--device") + 1] == "cuda"
    # A cluster that asks for GPUs its own way is not asked twice.
    directives, argv = script_parts(slurm.render_script(slurm.ArrayOptions(
        **base, sbatch_options=("--gres=gpu:a100:1",))))
    assert directives["--gres"] == "gpu:a100:1" and "--gpus-per-task" not in directives
    # On the host nothing changes: no GPU asked for, no --device passed.
    directives, argv = script_parts(slurm.render_script(slurm.ArrayOptions(db_url=base["db_url"])))
    assert "--gpus-per-task" not in directives and "--device" not in argv


@pytest.mark.parametrize("text, seconds", [("30", 1800), ("30:15", 1815), ("03:00:00", 10800),
                                           ("2-00", 172800), ("1-12:30", 131400), ("1-00:00:05", 86405)])
def test_slurm_time_formats(text, seconds):
    assert slurm.parse_time(text) == seconds


@pytest.mark.parametrize("args, message", [
    (["--time", "3h"], "bad Slurm time '3h'"),
    (["--array", "0"], "--array must be at least 1"),
    (["--cpus-per-task", "2", "--procs-per-task", "3"], "--procs-per-task 3 exceeds --cpus-per-task 2"),
    (["--mem-per-cpu", "lots"], "bad --mem-per-cpu 'lots'"),
    (["--sweep", "missing"], "no sweep named 'missing'"),
    (["--device", "gpu"], "--device must be cpu, cuda or cuda:N"),
])
def test_bad_options_are_one_line_errors(cli, sqlite_url, args, message):
    if args[0] == "--sweep":
        init_schema(make_engine(sqlite_url))  # a database, without that sweep
    result = cli("slurm", "--db", sqlite_url, *args)
    assert result.exit_code == 2
    assert message in result.stderr and len(result.stderr.strip().splitlines()) == 1
    assert result.stdout == ""


INJECTIONS = ["x\ntouch {owned} #", "x\rtouch {owned}", "$(touch {owned})", "`touch {owned}`",
              "x'; touch {owned}; '", 'x"; touch {owned}; "']


@pytest.mark.parametrize("option", ["--job-name", "--account", "--sbatch-option", "--setup", "--sweep"])
@pytest.mark.parametrize("payload", [p for p in INJECTIONS if "\n" in p or "\r" in p])
def test_a_line_break_in_any_value_is_refused(cli, tmp_path, option, payload):
    owned = tmp_path / "owned"
    value = payload.format(owned=owned)
    if option == "--sbatch-option":
        value = "--partition=" + value
    result = cli("slurm", "--db", f"sqlite:///{tmp_path}/a.db", option, value)
    assert result.exit_code == 2 and "line break" in result.stderr
    assert len(result.stderr.strip().splitlines()) == 1 and result.stdout == ""


def run_script(script: str, tmp_path) -> None:
    """Run the script's shell up to the worker (the exec line replaced by a harmless one)."""
    shell = script.replace("\nexec ", "\necho would run ")
    subprocess.run(["bash", "-c", shell], cwd=tmp_path, capture_output=True, text=True, timeout=30,
                   env={"PATH": os.environ["PATH"], "HOME": str(tmp_path)})


@pytest.mark.parametrize("payload", [p for p in INJECTIONS if "\n" not in p and "\r" not in p])
def test_shell_syntax_in_values_stays_text(tmp_path, monkeypatch, payload):
    """$(...), backticks and quotes in every value, the --db path and AECTL_CHECKPOINTS included,
    run nothing when the script runs, and each reaches sbatch or the worker as it was written."""
    monkeypatch.chdir(tmp_path)
    monkeypatch.delenv("AECTL_CHECKPOINTS", raising=False)
    owned = tmp_path / "owned"
    value = payload.format(owned=owned)
    options = slurm.ArrayOptions(db_url=f"sqlite:///{tmp_path}/{value}.db", sweep=value, job_name=value,
                                 account=value, sbatch_options=(f"--comment={value}",))
    script = slurm.render_script(options)
    directives, argv = script_parts(script)
    assert directives["--job-name"] == directives["--account"] == directives["--comment"] == value
    assert argv[argv.index("--db") + 1] == f"sqlite:///{tmp_path}/{value}.db"
    assert argv[argv.index("--sweep") + 1] == value
    run_script(script, tmp_path)
    assert not owned.exists()
    # The checkpoint directory from the environment, with shell syntax in it, is quoted too.
    monkeypatch.setenv("AECTL_CHECKPOINTS", str(tmp_path / value))
    script = slurm.render_script(slurm.ArrayOptions(db_url="postgresql+psycopg://me@db/aectl"))
    probe = script.replace("\nexec ", '\nprintf %s "$AECTL_CHECKPOINTS" > checkpoints.txt\nexec ')
    run_script(probe, tmp_path)
    assert not owned.exists()
    assert (tmp_path / "checkpoints.txt").read_text() == str(tmp_path / value)


def test_script_goes_to_stdout_or_a_file(cli, tmp_path, sqlite_url):
    printed = cli("slurm", "--db", sqlite_url, "--array", "3")
    assert printed.exit_code == 0 and printed.stdout.startswith("#!/bin/bash\n")
    assert "warning: SQLite is safe only on one machine" in printed.stderr
    out = tmp_path / "array.sh"
    written = cli("slurm", "--db", sqlite_url, "--out", str(out))
    assert written.exit_code == 0 and written.stdout == ""
    assert slurm.parse_directives(out.read_text())["--array"] == "0-0"
    assert out.stat().st_mode & 0o100


def make_db(cli, url, **sweep):
    """A database holding the sweep 'slurm-smoke' (two Bimodal configs by default)."""
    values = {"env": "Bimodal", "actor_lr": "[1e-3, 5e-3]", "steps": 40, "eval_every": 20, **sweep}
    path = Path(url.split(":///", 1)[1]).with_suffix(".toml")
    path.write_text(SWEEP_TOML.format(**values))
    created = cli("sweep", "create", str(path), "--db", url)
    assert created.exit_code == 0, created.stderr


def job_states(url) -> dict:
    engine = make_engine(url, read_only=True)
    try:
        with engine.connect() as conn:
            states = dict(conn.execute(select(Job.state, func.count()).group_by(Job.state)).all())
            states["results"] = conn.execute(select(func.count()).select_from(Result)).scalar()
            return states
    finally:
        engine.dispose()


def submit(cli, cluster, url, *args) -> str:
    """`aectl slurm --submit` in the current directory, against the test cluster; the array's job id."""
    done = cli("slurm", "--sweep", "slurm-smoke", "--db", url, "--submit", *args,
               env={"SLURM_CONF": cluster.env["SLURM_CONF"]})
    assert done.exit_code == 0, done.stderr
    job_id = done.stdout.strip()
    assert job_id.isdigit(), done.stdout
    return job_id


def test_a_job_array_runs_a_sweep_to_completion(slurm_cluster, cli, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    url = f"sqlite:///{tmp_path / 'aectl.db'}"
    make_db(cli, url)
    assert job_states(url) == {"pending": 2, "results": 0}
    job_id = submit(cli, slurm_cluster, url, "--array", "2", "--time", "00:10:00", "--out", "array.sh")
    assert slurm.parse_directives((tmp_path / "array.sh").read_text())["--array"] == "0-1"
    records = slurm_cluster.wait(job_id, timeout=45)
    assert sorted(r.get("ArrayTaskId") for r in records) == ["0", "1"], records
    logs = [(tmp_path / f"aectl-{job_id}_{task}.out").read_text() for task in (0, 1)]
    assert [(r["JobState"], r["ExitCode"]) for r in records] == [("COMPLETED", "0:0")] * 2, logs
    assert job_states(url) == {"done": 2, "results": 2}
    for task, log in enumerate(logs):
        assert f"aectl: array job {job_id} task {task} on" in log


def test_the_batch_shell_signal_releases_the_running_job(slurm_cluster, cli, tmp_path, monkeypatch):
    # A long Pendulum run; Slurm's warning signal (B:TERM, to the batch shell only) must reach the
    # exec'd worker, which puts the job back in the queue and exits 0.
    monkeypatch.chdir(tmp_path)
    url = f"sqlite:///{tmp_path / 'aectl.db'}"
    make_db(cli, url, env="Pendulum", actor_lr="1e-3", steps=100_000, eval_every=50_000)
    job_id = submit(cli, slurm_cluster, url, "--time", "00:10:00")  # the script goes to sbatch's stdin
    deadline = time.monotonic() + 30
    while job_states(url).get("running") != 1:
        assert time.monotonic() < deadline, f"the job never started: {job_states(url)}"
        time.sleep(0.2)
    time.sleep(1.0)  # into the training loop
    slurm_cluster.run("scancel", "--batch", "--signal=TERM", job_id)
    records = slurm_cluster.wait(job_id, timeout=30)
    assert [(r["JobState"], r["ExitCode"]) for r in records] == [("COMPLETED", "0:0")], records
    assert job_states(url) == {"pending": 1, "results": 0}
