"""Run many `aectl` command lines, each in a process of its own, without paying Python's start-up
and imports for each: a fresh interpreter imports aectl (and what its commands import) once, then
forks one child per command line. A child is what the console script would be after its imports:
it changes to its directory, takes its environment, sends its output to files and calls the same
``app`` that ``aectl.cli.main`` calls.

    python tests/cli_forks.py < cases.json > outcomes.json

cases.json: {"parallel": N, "cases": [{"args": [...], "cwd": "...", "env": {...},
"out": "...", "err": "..."}, ...]}; outcomes.json: one exit status per case, in order. The output
files must lie outside the case's directory (the callers check that nothing in it changes).

Used by tests/test_bad_inputs.py, whose table of ~200 command lines took minutes of imports as
separate console-script processes; tests/test_bad_inputs.py also checks that the console script
itself answers a sample of them exactly as these children do.
"""

from __future__ import annotations

import importlib
import json
import os
import sys

# What the commands import when they run: imported once here so that no child imports them.
# (The agents come with agents.registry._load_all, below.)
WARM_UP = ("torch", "numpy", "sqlalchemy", "pandas", "matplotlib.pyplot", "aectl.sweeps",
           "aectl.config", "aectl.db", "aectl.queue", "aectl.worker", "aectl.reports", "aectl.api")


def _child(case: dict) -> None:
    """Never returns: runs one command line and exits with its status."""
    code = 1
    try:
        out = os.open(case["out"], os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        err = os.open(case["err"], os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        os.dup2(out, 1)
        os.dup2(err, 2)
        os.chdir(case["cwd"])
        os.environ.clear()
        os.environ.update(case["env"])
        sys.argv = ["aectl", *case["args"]]
        from aectl.cli import app

        try:
            app()
            code = 0
        except SystemExit as stop:
            code = stop.code if isinstance(stop.code, int) else (0 if stop.code is None else 1)
    except BaseException:   # what the console script would print: the traceback, status 1
        import traceback

        traceback.print_exc()
        code = 1
    finally:
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code)


def main() -> None:
    request = json.load(sys.stdin)
    os.environ.setdefault("MPLBACKEND", "Agg")
    for name in WARM_UP:
        importlib.import_module(name)
    from aectl.cli import _register_commands
    from agents.registry import _load_all

    _load_all()
    _register_commands()
    cases, parallel = request["cases"], max(1, int(request["parallel"]))
    codes: list[int | None] = [None] * len(cases)
    running: dict[int, int] = {}   # pid -> case index
    queued = iter(range(len(cases)))
    while True:
        while len(running) < parallel and (index := next(queued, None)) is not None:
            sys.stdout.flush()
            sys.stderr.flush()
            pid = os.fork()
            if pid == 0:
                _child(cases[index])
            running[pid] = index
        if not running:
            break
        pid, status = os.wait()
        codes[running.pop(pid)] = os.waitstatus_to_exitcode(status)
    json.dump(codes, sys.stdout)


if __name__ == "__main__":
    main()
