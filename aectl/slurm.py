"""Slurm job arrays of aectl workers: write the sbatch script, and submit it.

Every array task is one ``aectl worker`` that claims jobs from the database until the queue is
empty or its time is nearly up. The script ``exec``s the worker, so the batch shell *is* the
worker and the signal Slurm sends before the time limit (``--signal=B:TERM@120``: to the batch
shell only) reaches it; Slurm's SIGTERM on pre-emption or ``scancel`` reaches it too. On SIGTERM
the worker stops its run at the next step and puts the job back in the queue, so nothing is lost
but the unfinished run's progress since its last checkpoint. Before that, the worker's own
``--max-time`` (the time limit minus a margin) usually ends it first, without any signal.

Nothing here talks to the database: the command checks the sweep, this module writes text.
"""

from __future__ import annotations

import dataclasses
import datetime
import os
import re
import shlex
import shutil
import subprocess
import sys
from pathlib import Path

from aectl.checkpoint import CHECKPOINTS_ENV, checkpoint_dir
from aectl.devices import check_device_name

SIGNAL_LEAD_S = 120          # Slurm warns the batch shell this long before the time limit
MAX_MARGIN_S = 300           # the worker stops this long before the limit (less for short limits)
OUTPUT_PATTERN = "aectl-%A_%a.out"   # %A: the array's job id, %a: the task index
_MEMORY = re.compile(r"^\d+[KMGT]?$")
# A line break (or any other control character) in a value would end the line it is written on and
# put whatever follows on a line of its own, where the shell runs it: such values are refused.
_CONTROL = re.compile(r"[\x00-\x1f\x7f]")


class SlurmError(ValueError):
    """Options that cannot make a valid job array, or sbatch refusing one: one clear line."""


def parse_time(text: str) -> int:
    """A Slurm time limit in seconds: MM, MM:SS, HH:MM:SS, D-HH, D-HH:MM or D-HH:MM:SS."""
    match = re.fullmatch(r"(?:(\d+)-)?(\d+)(?::(\d+))?(?::(\d+))?", text.strip())
    if not match:
        raise SlurmError(f"bad Slurm time {text!r}: use HH:MM:SS, D-HH:MM:SS or minutes")
    days, a, b, c = match.groups()
    if days is None:
        if b is None:                     # MM
            seconds = int(a) * 60
        elif c is None:                   # MM:SS
            seconds = int(a) * 60 + int(b)
        else:                             # HH:MM:SS
            seconds = int(a) * 3600 + int(b) * 60 + int(c)
    else:                                 # D-HH[:MM[:SS]]
        seconds = int(days) * 86400 + int(a) * 3600 + int(b or 0) * 60 + int(c or 0)
    if seconds <= 0:
        raise SlurmError(f"the Slurm time {text!r} must be positive")
    return seconds


def worker_time(limit_s: int) -> int:
    """The worker's --max-time: the limit less a margin (5 minutes, or a quarter of a short limit)."""
    return max(1, limit_s - min(MAX_MARGIN_S, limit_s // 4))


def is_sqlite(url: str) -> bool:
    return url.startswith("sqlite")


def absolute_sqlite(url: str) -> str:
    """A relative SQLite path made absolute, so every task opens the same file whatever its directory."""
    prefix = "sqlite:///"
    if not url.startswith(prefix):
        return url
    path = url[len(prefix):]
    if not path or path == ":memory:" or path.startswith(("/", "file:")):
        return url
    return prefix + os.path.abspath(path)


def default_aectl() -> str:
    """The aectl that is running now (its virtual environment's script), else whatever PATH finds."""
    beside_python = Path(sys.executable).parent / "aectl"
    if beside_python.exists():
        return str(beside_python)
    return shutil.which("aectl") or "aectl"


@dataclasses.dataclass(frozen=True)
class ArrayOptions:
    db_url: str
    sweep: str | None = None
    array: int = 1
    time: str = "03:00:00"
    account: str | None = None
    cpus_per_task: int = 1
    mem_per_cpu: str = "2G"
    procs_per_task: int | None = None   # default: one worker process per CPU
    job_name: str | None = None
    output: str = OUTPUT_PATTERN
    chdir: str | None = None            # default: the directory the script is written from
    setup: tuple[str, ...] = ()         # shell lines before the worker starts (module load, ...)
    sbatch_options: tuple[str, ...] = ()  # any further directives, e.g. "--partition=cpu"
    aectl: str | None = None
    device: str = "cpu"                 # the workers' --device; a GPU is asked of Slurm per task

    def validate(self) -> None:
        if self.array < 1:
            raise SlurmError(f"--array must be at least 1, got {self.array}")
        if self.cpus_per_task < 1:
            raise SlurmError(f"--cpus-per-task must be at least 1, got {self.cpus_per_task}")
        if self.procs < 1:
            raise SlurmError(f"--procs-per-task must be at least 1, got {self.procs}")
        if self.procs > self.cpus_per_task:
            raise SlurmError(f"--procs-per-task {self.procs} exceeds --cpus-per-task {self.cpus_per_task}: "
                             "each worker process needs a core of its own")
        if not _MEMORY.match(self.mem_per_cpu):
            raise SlurmError(f"bad --mem-per-cpu {self.mem_per_cpu!r}: use a number with K, M, G or T, "
                             "e.g. 2G")
        parse_time(self.time)
        try:
            check_device_name(self.device)   # whether a node has that device is the node's to say
        except ValueError as error:
            raise SlurmError(str(error)) from None
        for option in self.sbatch_options:
            if not option.startswith("--"):
                raise SlurmError(f"bad sbatch option {option!r}: write it as --name=value")
        for label, value in self.script_values():
            if _CONTROL.search(value):
                raise SlurmError(f"{label} {value!r} holds a line break or another control character, "
                                 "which cannot be written into a batch script safely")

    def script_values(self) -> list[tuple[str, str]]:
        """Every value of these options that is written into the script, with the option it came from."""
        values = [("--db", self.db_url), ("--sweep", self.sweep), ("--time", self.time),
                  ("--account", self.account), ("--mem-per-cpu", self.mem_per_cpu),
                  ("--job-name", self.job_name), ("the output pattern", self.output),
                  ("the working directory", self.chdir or os.getcwd()),
                  ("the aectl executable", self.aectl),
                  (f"${CHECKPOINTS_ENV}", os.environ.get(CHECKPOINTS_ENV))]
        values += [("--setup", line) for line in self.setup]
        values += [("--sbatch-option", option) for option in self.sbatch_options]
        return [(label, value) for label, value in values if value is not None]

    @property
    def procs(self) -> int:
        return self.procs_per_task if self.procs_per_task is not None else self.cpus_per_task

    @property
    def limit_s(self) -> int:
        return parse_time(self.time)


SQLITE_WARNING = (
    "SQLite is safe only on one machine's local disk: array tasks that land on several nodes, or",
    "a database on a network file system, can corrupt it or lose jobs. Use PostgreSQL",
    "(--db postgresql+psycopg://user@host/db) for arrays spread over nodes.",
)


def sqlite_warning(options: ArrayOptions) -> str | None:
    """Why this array may be unsafe, or None: SQLite is allowed (one node is fine) but risky."""
    if is_sqlite(options.db_url) and options.array > 1:
        return " ".join(SQLITE_WARNING)
    return None


def directives(options: ArrayOptions) -> list[tuple[str, str]]:
    """The #SBATCH directives, as (option, value) in the order they are written."""
    name = options.job_name or (f"aectl-{options.sweep}" if options.sweep else "aectl")
    pairs = [("--job-name", name)]
    if options.account:
        pairs.append(("--account", options.account))
    pairs += [
        ("--array", f"0-{options.array - 1}"),
        ("--time", options.time),
        ("--ntasks", "1"),
        ("--cpus-per-task", str(options.cpus_per_task)),
        ("--mem-per-cpu", options.mem_per_cpu),
        ("--output", options.output),
        ("--chdir", options.chdir or os.getcwd()),
        ("--signal", f"B:TERM@{SIGNAL_LEAD_S}"),
    ]
    asks_for_gpus = any(re.match(r"--(gres|gpus)", option) for option in options.sbatch_options)
    if options.device != "cpu" and not asks_for_gpus:
        pairs.append(("--gpus-per-task", "1"))   # else the cluster's own --gres=gpu:... says it
    for option in options.sbatch_options:
        key, _, value = option.partition("=")
        pairs.append((key, value))
    return pairs


def worker_command(options: ArrayOptions) -> list[str]:
    command = [options.aectl or default_aectl(), "worker", "--db", absolute_sqlite(options.db_url)]
    if options.sweep:
        command += ["--sweep", options.sweep]
    command += ["--procs", str(options.procs), "--max-time", str(worker_time(options.limit_s))]
    if options.device != "cpu":
        command += ["--device", options.device]
    return command


def render_script(options: ArrayOptions, invocation: str = "aectl slurm") -> str:
    """The sbatch script for ``options`` (validated first)."""
    options.validate()
    db_url = absolute_sqlite(options.db_url)
    workdir = options.chdir or os.getcwd()
    checkpoints = Path(workdir, checkpoint_dir(db_url)).resolve()
    lines = [
        "#!/bin/bash",
        f"# Written by `{_CONTROL.sub('?', invocation)}` on {datetime.datetime.now():%Y-%m-%d %H:%M}.",
        f"# {options.array} array task(s); each runs one aectl worker ({options.procs} process(es)) that",
        "# claims jobs until the queue is empty, stops itself before the time limit, and on SIGTERM",
        "# (pre-emption, scancel, the warning signal below) puts its unfinished job back in the queue.",
    ]
    if sqlite_warning(options):
        lines += ["#", "# WARNING: " + SQLITE_WARNING[0], *("#   " + line for line in SQLITE_WARNING[1:])]
    lines += [f"#SBATCH {key}={sbatch_quote(value)}" if value else f"#SBATCH {key}"
              for key, value in directives(options)]
    lines += [
        "",
        "set -eo pipefail  # not -u: the module command of some clusters trips over it",
        "# One thread per worker process: the processes share the cores Slurm gave the task.",
        "export OMP_NUM_THREADS=1 MKL_NUM_THREADS=1",
        "# Every task, on any node, must find the same checkpoints (a shared file system).",
        # The path is quoted and read back through a variable: an expansion is never evaluated twice,
        # so `$(...)` or a quote in the path stays text.
        f"aectl_checkpoints={shlex.quote(str(checkpoints))}",
        f'export {CHECKPOINTS_ENV}="${{{CHECKPOINTS_ENV}:-$aectl_checkpoints}}"',
        *options.setup,
        'echo "aectl: array job ${SLURM_ARRAY_JOB_ID:-?} task ${SLURM_ARRAY_TASK_ID:-?} on $(hostname)"',
        "# exec: the worker replaces this shell, so the batch-shell signal reaches it.",
        "exec " + shlex.join(worker_command(options)),
        "",
    ]
    return "\n".join(lines)


_SBATCH_PLAIN = re.compile(r"^[A-Za-z0-9_@%+=:,./-]+$")


def sbatch_quote(value: str) -> str:
    """``value`` as one word of an #SBATCH line. sbatch's reader is not the shell's: double quotes
    group a word, a backslash makes the next character literal, an unescaped ``#`` ends the line
    (single quotes are ordinary characters)."""
    if _SBATCH_PLAIN.match(value):
        return value
    return '"' + re.sub(r'(["\\#])', r"\\\1", value) + '"'


def sbatch_words(text: str) -> list[str]:
    """The words sbatch reads from the rest of an #SBATCH line (the inverse of ``sbatch_quote``)."""
    words, word, quoted, escaped, started = [], [], False, False, False
    for char in text:
        if escaped:
            word.append(char)
            escaped = False
        elif char == "\\":
            escaped = started = True
        elif char == '"':
            quoted, started = not quoted, True
        elif char == "#":
            break
        elif char.isspace() and not quoted:
            if started:
                words.append("".join(word))
            word, started = [], False
        else:
            word.append(char)
            started = True
    if started:
        words.append("".join(word))
    return words


def parse_directives(script: str) -> dict[str, str]:
    """The #SBATCH options of a script (before its first command, as sbatch reads them)."""
    found: dict[str, str] = {}
    for line in script.splitlines():
        stripped = line.strip()
        if stripped and not stripped.startswith("#"):
            break
        if stripped.startswith("#SBATCH"):
            for token in sbatch_words(stripped[len("#SBATCH"):]):
                key, _, value = token.partition("=")
                found[key] = value
    return found


def submit(script: str, path: str | None = None) -> str:
    """sbatch the script (the file at ``path``, else the text on stdin); returns the array's job id."""
    sbatch = shutil.which("sbatch")
    if sbatch is None:
        raise SlurmError("sbatch not found: run this on a Slurm login node, or write the script "
                         "with --out and submit it there")
    command = [sbatch, "--parsable"] + ([path] if path else [])
    done = subprocess.run(command, input=None if path else script, capture_output=True, text=True)
    if done.returncode != 0:
        message = (done.stderr or done.stdout).strip().splitlines()
        raise SlurmError(f"sbatch failed: {message[-1] if message else f'exit status {done.returncode}'}")
    # --parsable prints "jobid" or "jobid;cluster".
    return done.stdout.strip().split(";")[0]
