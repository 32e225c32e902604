"""Bad input, every command: `aectl` answers with one line, exit status 2, and changes nothing.

Each case runs in a process of its own, in a directory of its own holding a copy of one small
database (a sweep with a finished, a failed and pending jobs; the default `aectl.db`, so no --db is
needed) and whatever files the case brings. After it: exit status 2, exactly one line on stderr
starting with "aectl: error:" and holding the expected words, nothing on stdout, no "Traceback",
every table of the database with the same rows (counts and a hash of the rows), and no file added,
removed or changed in the directory. The cases' processes are forked from one interpreter that
has imported aectl once (tests/cli_forks.py): as console-script processes, most of each case's
time was Python starting and importing. A sample of the cases, one per command, also runs as the
installed console script, which must answer exactly as the forked process did.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import hashlib
import json
import os
import shutil
import sqlite3
import subprocess
import sys
from pathlib import Path
from typing import Callable

import pytest

AECTL = str(Path(sys.executable).parent / "aectl")
FORKS = str(Path(__file__).with_name("cli_forks.py"))
PARALLEL = 4   # processes at once: they wait on the disk as much as on the cores


def _cuda_available() -> bool:
    import torch
    return torch.cuda.is_available()


CUDA = _cuda_available()   # a machine with a GPU has no "no CUDA device" case


@dataclasses.dataclass(frozen=True)
class Case:
    id: str
    args: tuple[str, ...]
    expect: str                               # words the one line of error must hold (case-insensitive)
    files: tuple[tuple[str, str], ...] = ()   # (name, text) written into the case's directory first
    database: str = "template"                # which database the directory holds (DATABASES)


def case(id: str, args: str | list[str], expect: str, files: dict[str, str] | None = None,
         database: str = "template") -> Case:
    return Case(id, tuple(args.split() if isinstance(args, str) else args), expect,
                tuple((files or {}).items()), database)


def sweep_file(body: str, name: str = "s.toml") -> dict[str, str]:
    return {name: body}


BIMODAL = '[[experiments]]\nagent = "ae"\nenv = "Bimodal"\n'
PENDULUM = '[[experiments]]\nagent = "ae"\nenv = "Pendulum"\n'


def bimodal(section: str, body: str) -> dict[str, str]:
    return sweep_file(f"{BIMODAL}[experiments.{section}]\n{body}\n")


def pendulum(section: str, body: str) -> dict[str, str]:
    return sweep_file(f"{PENDULUM}[experiments.{section}]\n{body}\n")


def create(files: dict[str, str], *extra: str) -> list[str]:
    return ["sweep", "create", "s.toml", "--no-estimate", *extra]


FOUR_LISTS = "\n".join(f"{name} = [{', '.join(str(0.01 * (i + 1)) for i in range(10))}]"
                       for name in ("actor_lr", "expert_lr", "gamma", "tau"))

SWEEP_FILES = [
    case("missing-file", "sweep create missing.toml", "no such file"),
    case("unknown-preset", "sweep create nosuchpreset", "neither a sweep file nor a preset"),
    case("not-toml", create({}), "not valid TOML", sweep_file("[[experiments]\nagent = 1")),
    case("not-utf8", create({}), "cannot read", sweep_file("\udcff")),
    case("top-unknown-key", create({}), "unknown key 'runz'", sweep_file("runz = 2\n" + BIMODAL)),
    case("bad-name", create({}), "name", sweep_file('name = "a b"\n' + BIMODAL)),
    case("runs-zero", create({}), "runs", sweep_file("runs = 0\n" + BIMODAL)),
    case("runs-huge", create({}), "jobs", sweep_file("runs = 1000000000\n" + BIMODAL)),
    case("no-experiments", create({}), "experiments", sweep_file('name = "x"\n')),
    case("missing-agent", create({}), "missing 'agent'", sweep_file('[[experiments]]\nenv = "Bimodal"\n')),
    case("missing-env", create({}), "missing 'env'", sweep_file('[[experiments]]\nagent = "ae"\n')),
    case("unknown-agent", create({}), "agent",
         sweep_file('[[experiments]]\nagent = "nope"\nenv = "Bimodal"\n')),
    case("unknown-env", create({}), "unknown environment",
         sweep_file('[[experiments]]\nagent = "ae"\nenv = "Nowhere"\n')),
    case("env-id-unknown", create({}), "NoSuchEnv-v9", sweep_file(BIMODAL + 'env_id = "NoSuchEnv-v9"\n')),
    case("env-id-module", create({}), "mod:Foo-v0", sweep_file(BIMODAL + 'env_id = "mod:Foo-v0"\n')),
    case("experiment-unknown-key", create({}), "unknown key 'parms'", sweep_file(BIMODAL + "parms = 1\n")),
    case("protocol-not-table", create({}), "protocol", sweep_file(BIMODAL + "protocol = 3\n")),
    case("label-two-agents", create({}), "already names agent",
         sweep_file(BIMODAL + 'label = "X"\n'
                    '[[experiments]]\nagent = "ddpg"\nenv = "Bimodal"\nlabel = "X"\n')),
    case("param-unknown", create({}), "unknown hyperparameter", bimodal("params", "actor_rate = 1e-3")),
    case("param-string", create({}), "actor_lr", bimodal("params", 'actor_lr = "fast"')),
    case("param-nan", create({}), "finite", bimodal("params", "actor_lr = nan")),
    case("param-empty-list", create({}), "empty list", bimodal("params", "actor_lr = []")),
    case("param-repeated", create({}), "appears twice", bimodal("params", "actor_lr = [1e-3, 1e-3]")),
    case("num-samples-huge", create({}), "num_samples", bimodal("params", "num_samples = 1000000000000")),
    case("components-huge", create({}), "num_components", bimodal("params", "num_components = 1000")),
    case("qt-opt-elites", create({}), "num_elites",
         sweep_file('[[experiments]]\nagent = "qt_opt"\nenv = "Bimodal"\n'
                    '[experiments.params]\nnum_elites = 100\n')),
    case("grid-huge", create({}), "--job-limit",
         {"s.toml": f"runs = 1000\n{BIMODAL}[experiments.params]\n{FOUR_LISTS}\n"}),
    case("env-g-nan", create({}), "finite", pendulum("env_kwargs", "g = nan")),
    case("env-g-string", create({}), "fails when stepped", pendulum("env_kwargs", 'g = "heavy"')),
    case("env-unknown-kwarg", create({}), "rejected its arguments", pendulum("env_kwargs", "gravity = 3")),
    case("env-steps-negative", create({}), "max_episode_steps",
         pendulum("env_kwargs", "max_episode_steps = -1")),
    case("env-steps-huge", create({}), "max_episode_steps",
         pendulum("env_kwargs", "max_episode_steps = 100000000000")),
    case("bimodal-bound-nan", create({}), "finite", bimodal("env_kwargs", "action_bound = nan")),
    case("bimodal-bound-string", create({}), "action_bound", bimodal("env_kwargs", 'action_bound = "wide"')),
    case("protocol-nan", create({}), "train_steps", bimodal("protocol", "train_steps = nan")),
    case("protocol-inf", create({}), "train_steps", bimodal("protocol", "train_steps = inf")),
    case("protocol-float", create({}), "train_steps", bimodal("protocol", "train_steps = 1.5")),
    case("protocol-huge", create({}), "at most", bimodal("protocol", "train_steps = 1000000000000")),
    case("protocol-unknown", create({}), "unknown protocol setting", bimodal("protocol", "steps = 10")),
    case("eval-episodes-huge", create({}), "eval_episodes",
         bimodal("protocol", "eval_episodes = 1000000000")),
    case("buffer-huge", create({}), "buffer_size", bimodal("protocol", "buffer_size = 1000000000000")),
    case("batch-over-steps", create({}), "never makes an update",
         bimodal("protocol", "train_steps = 20\nbatch_size = 64")),
    case("include-self", create({}), "includes other sweeps", sweep_file('include = ["s.toml"]\n')),
    case("include-missing", create({}), "no such file", sweep_file('include = ["gone.toml"]\n')),
    case("include-nested", create({}), "includes other sweeps",
         {"s.toml": 'include = ["t.toml"]\n', "t.toml": 'include = ["bimodal-ae"]\n'}),
    case("frame-skip-huge", create({}), "frame_skip",
         sweep_file('[[experiments]]\nagent = "ddpg"\nenv = '
                    '"HalfCheetah"\n[experiments.env_kwargs]\nframe_skip = 1000000\n')),
]

CREATE_OPTIONS = [
    case("runs-option-huge", "sweep create bimodal-ae --no-estimate --runs 1000000000", "--job-limit"),
    case("runs-option-zero", "sweep create bimodal-ae --no-estimate --runs 0", "--runs"),
    case("dry-run-huge", "sweep create bimodal-ae --dry-run --no-estimate --runs 1000000000", "--job-limit"),
    case("train-steps-zero", "sweep create bimodal-ae --no-estimate --train-steps 0", "--train-steps"),
    case("train-steps-tiny", "sweep create bimodal-ae --no-estimate --train-steps 5",
         "never makes an update"),
    case("grid-stride-zero", "sweep create bimodal-ae --no-estimate --grid-stride 0", "--grid-stride"),
    case("job-limit-zero", "sweep create bimodal-ae --no-estimate --job-limit 0", "--job-limit"),
    case("job-limit-small", "sweep create bimodal-ae --no-estimate --job-limit 10", "1,470 jobs"),
    case("create-bad-url", "sweep create bimodal-ae --no-estimate --runs 1 --db nosuch://x", "nosuch"),
    case("create-not-sqlite", "sweep create bimodal-ae --no-estimate --runs 1", "database",
         database="garbage"),
    case("create-newer-schema", "sweep create bimodal-ae --no-estimate --runs 1", "newer aectl",
         database="newer"),
]

DAMAGED = [("garbage", "database"), ("newer", "newer aectl"), ("schema-word", "not a number"),
           ("no-jobs", "jobs"), ("none", "no aectl database"), ("no-schema-row", "schema version")]


def on_every_damaged_database(name: str, args: str) -> list[Case]:
    return [case(f"{name}-{database}", args, expect, database=database) for database, expect in DAMAGED]


SWEEP_COMMANDS = [
    case("sweep-list-garbage", "sweep list", "database", database="garbage"),
    case("sweep-list-schema-word", "sweep list", "not a number", database="schema-word"),
    case("sweep-list-procs-zero", "sweep list --presets --procs 0", "--procs"),
    case("sweep-show-unknown", "sweep show nosuch", "nosuch"),
    case("sweep-show-no-jobs", "sweep show small", "jobs", database="no-jobs"),
    case("sweep-show-none", "sweep show small", "no aectl database", database="none"),
    case("sweep-retry-unknown", "sweep retry nosuch", "nosuch"),
    case("sweep-unknown-subcommand", "sweep remove small", "remove"),
]

WORKER = [
    case("lease-nan", "worker --lease nan", "--lease"),
    case("lease-inf", "worker --lease inf", "--lease"),
    case("lease-negative", "worker --lease -1", "--lease"),
    case("lease-years", "worker --lease 1e9", "--lease"),
    case("lease-word", "worker --lease long", "--lease"),
    case("checkpoint-nan", "worker --checkpoint-every nan", "--checkpoint-every"),
    case("checkpoint-negative", "worker --checkpoint-every -1", "--checkpoint-every"),
    case("max-time-nan", "worker --max-time nan", "--max-time"),
    case("max-time-inf", "worker --max-time inf", "--max-time"),
    case("max-time-zero", "worker --max-time 0", "--max-time"),
    case("procs-zero-worker", "worker --procs 0", "--procs"),
    case("max-jobs-zero", "worker --max-jobs 0", "--max-jobs"),
    case("max-attempts-zero", "worker --max-attempts 0", "--max-attempts"),
    case("worker-unknown-sweep", "worker --sweep nosuch", "nosuch"),
    case("device-unknown", "worker --device gpu", "cpu, cuda or cuda:N"),
    case("device-index-malformed", "worker --device cuda:x", "cpu, cuda or cuda:N"),
    *([] if CUDA else [case("device-cuda-absent", "worker --device cuda", "no CUDA device")]),
    *on_every_damaged_database("worker", "worker"),
    case("worker-unknown-option", "worker --bogus", "--bogus"),
]

STATUS = [
    *on_every_damaged_database("status", "status"),
    case("status-unknown-sweep", "status --sweep nosuch", "nosuch"),
]

# Each is refused before the server listens: a case that got through would serve until its timeout.
DASHBOARD = [
    *on_every_damaged_database("dashboard", "dashboard --port 0"),
    case("dashboard-port-high", "dashboard --port 70000", "--port"),
    case("dashboard-port-negative", "dashboard --port -1", "--port"),
    case("dashboard-port-word", "dashboard --port http", "--port"),
    case("dashboard-refresh-zero", "dashboard --refresh 0", "--refresh"),
    case("dashboard-refresh-nan", "dashboard --refresh nan", "--refresh"),
    case("dashboard-refresh-word", "dashboard --refresh often", "--refresh"),
]

FIGURE_OUTPUTS = [("dir", "--out sub.png", "directory"), ("no-dir", "--out gone/x.png", "no directory"),
                  ("suffix", "--out x.txt", ".png"), ("proc", "--out /proc/x.png", "/proc")]


def report_cases(name: str, command: str, every: bool = True) -> list[Case]:
    """The options every drawing report shares (``every=False``: the outputs and a few others)."""
    files = {"sub.png/keep": ""}
    cases = [
        *[case(f"{name}-out-{kind}", f"{command} {out}", expect, files)
          for kind, out, expect in FIGURE_OUTPUTS],
        case(f"{name}-format", f"{command} --format html", "html"),
        case(f"{name}-sweep", f"{command} --sweep nosuch", "nosuch"),
        case(f"{name}-none", command, "no aectl database", database="none"),
    ]
    if every:
        cases += [
            case(f"{name}-ci", f"{command} --ci wide", "wide"),
            case(f"{name}-resamples-zero", f"{command} --ci bootstrap --resamples 0", "resamples"),
            case(f"{name}-resamples-negative", f"{command} --ci bootstrap --resamples -5", "resamples"),
            case(f"{name}-reduce", f"{command} --reduce worst", "worst"),
            case(f"{name}-damaged", command, "not a number", database="schema-word"),
        ]
    return cases


REPORTS = [
    *report_cases("sensitivity", "report sensitivity"),
    case("sensitivity-param", "report sensitivity --param nosuch_lr", "nosuch_lr"),
    case("sensitivity-env", "report sensitivity --env Nowhere", "Nowhere"),
    case("sensitivity-label", "report sensitivity --label Nobody", "Nobody"),
    *report_cases("curves", "report curves", every=False),
    case("curves-smooth-zero", "report curves --smooth 0", "--smooth"),
    case("curves-smooth-negative", "report curves --smooth -3", "--smooth"),
    *report_cases("figure", "report figure 6.1", every=False),
    case("figure-unknown", "report figure 99.9", "99.9"),
    case("figure-word", "report figure six", "six"),
    case("report-unknown", "report pie", "pie"),
    case("best-format", "best-params --format html", "html"),
    case("best-bootstrap", "best-params --bootstrap -1", "bootstrap"),
    case("best-sweep", "best-params --sweep nosuch", "nosuch"),
    case("best-env", "best-params --env Nowhere", "Nowhere"),
    case("best-label", "best-params --label Nobody", "Nobody"),
    case("best-garbage", "best-params", "database", database="garbage"),
    case("best-newer", "best-params", "newer aectl", database="newer"),
]

EXPORT = [
    case("export-into-file", "export afile", "afile", {"afile": "x"}),
    case("export-proc", "export /proc/aectl-export", "/proc"),
    case("export-format", "export out --format xlsx", "xlsx"),
    case("export-table", "export out --table everything", "everything"),
    case("export-sweep", "export out --sweep nosuch", "nosuch"),
    case("export-label", "export out --label Nobody", "Nobody"),
    case("export-none", "export out", "no aectl database", database="none"),
    case("export-damaged", "export out", "jobs", database="no-jobs"),
    case("export-no-dir", "export", "DIR"),
]

RETRY = [
    case("retry-sweep", "retry --sweep nosuch", "nosuch"),
    case("retry-label", "retry --label Nobody", "Nobody"),
    case("retry-agent", "retry --agent nobody", "nobody"),
    case("retry-env", "retry --env Nowhere", "Nowhere"),
    *on_every_damaged_database("retry", "retry"),
]

NEWLINE = "x\ntouch owned #"
SLURM = [
    case("slurm-job-name-newline", ["slurm", "--job-name", NEWLINE], "line break"),
    case("slurm-account-newline", ["slurm", "--account", NEWLINE], "line break"),
    case("slurm-option-newline", ["slurm", "--sbatch-option", "--partition=" + NEWLINE], "line break"),
    case("slurm-setup-newline", ["slurm", "--setup", "module load x\ntouch owned"], "line break"),
    case("slurm-sweep-newline", ["slurm", "--sweep", NEWLINE], "line break"),
    case("slurm-time-newline", ["slurm", "--time", "03:00:00\n"], "line break"),
    case("slurm-db-newline", ["slurm", "--db", "sqlite:///a\nb.db"], "line break"),
    case("slurm-out-dir", "slurm --out sub", "directory", {"sub/keep": ""}),
    case("slurm-out-no-dir", "slurm --out gone/s.sh", "no directory"),
    case("slurm-out-proc", "slurm --out /proc/aectl.sh", "/proc"),
    case("slurm-time-word", "slurm --time 3h", "3h"),
    case("slurm-time-zero", "slurm --time 0", "positive"),
    case("slurm-array-zero", "slurm --array 0", "--array"),
    case("slurm-cpus-zero", "slurm --cpus-per-task 0", "--cpus-per-task"),
    case("slurm-procs-over", "slurm --cpus-per-task 2 --procs-per-task 3", "--procs-per-task"),
    case("slurm-mem", "slurm --mem-per-cpu lots", "--mem-per-cpu"),
    case("slurm-sweep-missing", "slurm --sweep nosuch", "nosuch"),
    case("slurm-option-dashless", "slurm --sbatch-option partition=cpu", "--name=value"),
    case("slurm-sweep-damaged", "slurm --sweep small", "not a number", database="schema-word"),
]

DB = [
    case("db-init-bad-url", "db init --db nosuch://x", "nosuch"),
    case("db-init-garbage", "db init", "database", database="garbage"),
    case("db-init-newer", "db init", "newer aectl", database="newer"),
    case("db-init-schema-word", "db init", "not a number", database="schema-word"),
    case("db-init-missing-dir", "db init --db sqlite:///gone/a.db", "database"),
    *on_every_damaged_database("db-upgrade", "db upgrade"),
    case("db-unknown", "db drop", "drop"),
]

GLOBAL = [
    case("unknown-command", "launch", "launch"),
    case("unknown-global-option", "--verbose status", "--verbose"),
]

CASES = [*SWEEP_FILES, *CREATE_OPTIONS, *SWEEP_COMMANDS, *WORKER, *STATUS, *DASHBOARD, *REPORTS, *EXPORT,
         *RETRY, *SLURM, *DB, *GLOBAL]


# -- the databases ---------------------------------------------------------------------------------
def _template(path: Path) -> None:
    """A small sweep: one job done, one failed, the rest pending."""
    from aectl import queue, sweeps
    from aectl.db import make_engine
    from aectl.worker import WorkerOptions, run_workers

    url = f"sqlite:///{path}"
    spec = sweeps.parse_sweep({"name": "small", "runs": 2, "experiments": [{
        "agent": "ae", "env": "Bimodal", "params": {"actor_lr": [1e-3, 1e-2]},
        "protocol": {"train_steps": 20, "eval_every": 10, "batch_size": 8, "eval_episodes": 2}}]},
        "small.toml", default_name="small")
    engine = make_engine(url)
    sweeps.create_sweep(engine, spec)
    run_workers(WorkerOptions(url=url, max_jobs=1, checkpoint_every_s=None), 1, progress=False,
                out=open(os.devnull, "w"))
    job = queue.claim(engine, "test-worker", 60.0)
    queue.fail_job(engine, job, "RuntimeError: made to fail", "Traceback: made to fail")
    engine.dispose()


def _sql(statement: str) -> Callable[[Path], None]:
    def damage(path: Path) -> None:
        with sqlite3.connect(path) as conn:
            conn.execute(statement)
        conn.close()
    return damage


DATABASES: dict[str, Callable[[Path], None] | None] = {
    "template": None,
    "garbage": lambda path: path.write_bytes(b"this is not a database" * 100),
    "newer": _sql("UPDATE schema_info SET value = '99' WHERE key = 'schema_version'"),
    "schema-word": _sql("UPDATE schema_info SET value = 'one' WHERE key = 'schema_version'"),
    "no-schema-row": _sql("DELETE FROM schema_info"),
    "no-jobs": _sql("DROP TABLE jobs"),
    "none": lambda path: path.unlink(),
}


def table_digests(path: Path) -> dict[str, tuple[int, str]] | bytes | None:
    """Every table's row count and a hash of its rows; the raw bytes of a file SQLite cannot read."""
    if not path.exists():
        return None
    try:
        with sqlite3.connect(f"file:{path}?mode=ro", uri=True) as conn:
            names = [row[0] for row in conn.execute("SELECT name FROM sqlite_master WHERE type = 'table'")]
            digests = {}
            for name in sorted(names):
                rows = sorted(repr(row) for row in conn.execute(f'SELECT * FROM "{name}"'))
                digests[name] = (len(rows), hashlib.sha256("\n".join(rows).encode()).hexdigest())
        conn.close()
        return digests
    except sqlite3.DatabaseError:
        return path.read_bytes()


def directory_listing(root: Path) -> dict[str, str]:
    """Every file under ``root`` and a hash of it; SQLite's -wal and -shm companions and the
    database itself (compared table by table) left out."""
    listing = {}
    for path in sorted(root.rglob("*")):
        name = path.relative_to(root).as_posix()
        if path.is_file() and not name.startswith("aectl.db"):
            listing[name] = hashlib.sha256(path.read_bytes()).hexdigest()
        elif path.is_dir():
            listing[name + "/"] = ""
    return listing


@dataclasses.dataclass
class Outcome:
    returncode: int
    stdout: str
    stderr: str
    tables_before: object
    tables_after: object
    files_before: dict
    files_after: dict
    directory: str   # the case's directory, which a message may name

    def shown_stdout(self) -> str:
        return self.stdout.replace(self.directory, "<case>")

    def shown_stderr(self) -> str:
        return self.stderr.replace(self.directory, "<case>")


def prepare_case(item: Case, root: Path, databases: dict[str, Path]) -> Path:
    """The case's directory: a copy of its database and the files it brings."""
    directory = root / item.id
    directory.mkdir()
    source = databases[item.database]
    if source.exists():
        shutil.copyfile(source, directory / "aectl.db")
    for name, text in item.files:
        target = directory / name
        target.parent.mkdir(parents=True, exist_ok=True)
        if name == "s.toml" and text == "\udcff":
            target.write_bytes(b"\xff\xfe not utf-8 \x80")
        else:
            target.write_text(text)
    return directory


def case_environment(root: Path) -> dict[str, str]:
    env = {key: value for key, value in os.environ.items() if not key.startswith("AECTL_")}
    env["AECTL_CACHE_DIR"] = str(root / "cache")
    env["COLUMNS"] = "200"
    return env


def run_cases(items: list[Case], root: Path, databases: dict[str, Path]) -> dict[str, Outcome]:
    """Every case in a forked process of its own (tests/cli_forks.py), PARALLEL at a time."""
    directories = {item.id: prepare_case(item, root / "cases", databases) for item in items}
    before = {name: (table_digests(d / "aectl.db"), directory_listing(d)) for name, d in directories.items()}
    output = root / "output"
    output.mkdir()
    env = case_environment(root)
    request = {"parallel": PARALLEL, "cases": [
        {"args": list(item.args), "cwd": str(directories[item.id]), "env": env,
         "out": str(output / f"{item.id}.out"), "err": str(output / f"{item.id}.err")} for item in items]}
    done = subprocess.run([sys.executable, FORKS], input=json.dumps(request), capture_output=True,
                          text=True, env=env, timeout=900)
    assert done.returncode == 0, done.stderr
    codes = json.loads(done.stdout)
    outcomes = {}
    for item, code in zip(items, codes):
        directory, (tables_before, files_before) = directories[item.id], before[item.id]
        outcomes[item.id] = Outcome(code, (output / f"{item.id}.out").read_text(errors="replace"),
                                    (output / f"{item.id}.err").read_text(errors="replace"),
                                    tables_before, table_digests(directory / "aectl.db"),
                                    files_before, directory_listing(directory), str(directory))
    return outcomes


def run_console_script(item: Case, root: Path, databases: dict[str, Path]) -> Outcome:
    """One case as the installed console script, a new interpreter of its own."""
    directory = prepare_case(item, root, databases)
    tables_before, files_before = table_digests(directory / "aectl.db"), directory_listing(directory)
    done = subprocess.run([AECTL, *item.args], cwd=directory, env=case_environment(root),
                          capture_output=True, text=True, timeout=300)
    return Outcome(done.returncode, done.stdout, done.stderr, tables_before,
                   table_digests(directory / "aectl.db"), files_before, directory_listing(directory),
                   str(directory))


@pytest.fixture(scope="module")
def databases(tmp_path_factory) -> dict[str, Path]:
    """The template database and its damaged copies, each case's starting point."""
    root = tmp_path_factory.mktemp("bad-input-databases")
    template = root / "base.db"
    _template(template)
    paths = {}
    for name, damage in DATABASES.items():
        path = root / f"{name}.db"
        shutil.copyfile(template, path)
        if damage is not None:
            damage(path)
        paths[name] = path
    return paths


@pytest.fixture(scope="module")
def outcomes(tmp_path_factory, databases) -> dict[str, Outcome]:
    """Every case of the table, run once."""
    root = tmp_path_factory.mktemp("bad-inputs")
    (root / "cases").mkdir()
    return run_cases(CASES, root, databases)


def test_the_table_is_large_and_covers_every_command():
    assert len(CASES) >= 150
    assert len({item.id for item in CASES}) == len(CASES)
    from aectl.cli import _register_commands, app

    _register_commands()
    commands = {command.name for command in app.registered_commands} | {g.name for g in app.registered_groups}
    covered = {item.args[0] for item in CASES}
    assert commands <= covered, commands - covered


@pytest.mark.parametrize("item", CASES, ids=[item.id for item in CASES])
def test_bad_input_is_one_line_and_changes_nothing(outcomes, item):
    outcome = outcomes[item.id]
    shown = f"aectl {' '.join(map(repr, item.args))}\nstdout: {outcome.stdout!r}\nstderr: {outcome.stderr!r}"
    assert "Traceback" not in outcome.stdout + outcome.stderr, shown
    assert outcome.returncode == 2, shown
    lines = [line for line in outcome.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("aectl: error: "), shown
    assert item.expect.lower() in lines[0].lower(), shown
    assert outcome.stdout == "", shown
    assert outcome.tables_after == outcome.tables_before, f"the database changed\n{shown}"
    assert outcome.files_after == outcome.files_before, f"files changed\n{shown}"


def console_script_sample() -> list[Case]:
    """The first case of every command."""
    firsts: dict[str, Case] = {}
    for item in CASES:
        firsts.setdefault(item.args[0], item)
    return list(firsts.values())


def test_the_console_script_answers_as_the_forked_processes(outcomes, databases, tmp_path):
    """The forked processes stand for the installed `aectl`: on a sample, a case of every command,
    the console script gives the same status, output and (un)changed database and files."""
    sample = console_script_sample()
    assert len(sample) >= 10
    with concurrent.futures.ThreadPoolExecutor(PARALLEL) as pool:
        scripts = list(pool.map(lambda item: run_console_script(item, tmp_path, databases), sample))
    for item, script in zip(sample, scripts):
        forked = outcomes[item.id]
        assert script.returncode == forked.returncode, item.id
        assert script.shown_stdout() == forked.shown_stdout(), item.id
        assert script.shown_stderr() == forked.shown_stderr(), item.id
        assert (script.tables_after == script.tables_before) == (forked.tables_after == forked.tables_before)
        assert (script.files_after == script.files_before) == (forked.files_after == forked.files_before)
