"""How fast does `aectl dashboard` answer on a database the size of the whole Bimodal chapter?

    python benchmarks/dashboard.py [--db PATH] [--repeat 5] [--runs 30]

Builds (or, with --db naming an existing file, reuses) the synthetic 35,700-run database of
benchmarks/reports.py, starts `aectl dashboard` on a free loopback port as a user would, and times
over HTTP, as a browser asks:

    `aectl status`'s own counting in-process, the baseline the sweeps page builds on;
    the sweeps page's data (/api/sweeps), computed afresh on every poll;
    the running jobs (/api/running);
    each sweep's learning curves (/api/curves) the first time (computed by the reports), then a
    poll while nothing finished (answered "unchanged" from the cache), and the computation alone
    in-process (the cache bypassed), which is what a page costs each time a job finishes;
    the same for the sensitivity page.

Prints medians of --repeat requests: wall seconds, and the CPU seconds they cost (the server's,
read from /proc, for a request; this process's in-process), which move far less than wall time
with the load of a shared machine; the answers' sizes and the load average.
"""

from __future__ import annotations

from _standalone import sibling  # first: takes this folder off sys.path (see benchmarks/_standalone.py)

import argparse
import json
import math
import os
import re
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
import urllib.parse
import urllib.request
from pathlib import Path


def chapter_database(path: Path, runs: int) -> None:
    """benchmarks/reports.py's builder (imported by path: this folder is not on sys.path)."""
    info = sibling("reports").build(path, runs)
    print(f"built {info['runs']:,} runs of {info['configs']:,} configs, "
          f"{info['evaluations']:,} evaluation rows in {info['build_s']:.0f} s")


SERVER_PID: int | None = None


def server_cpu_s() -> float:
    """CPU seconds the dashboard's process has used (user + system, from /proc): unlike wall time,
    this hardly moves with how busy the machine's other processes keep its cores."""
    if SERVER_PID is None or not Path(f"/proc/{SERVER_PID}/stat").exists():
        return math.nan
    fields = Path(f"/proc/{SERVER_PID}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def get(url: str) -> tuple[float, bytes, float]:
    """(wall seconds, body, server CPU seconds) of one request."""
    cpu, started = server_cpu_s(), time.perf_counter()
    with urllib.request.urlopen(url, timeout=600) as response:
        body = response.read()
    return time.perf_counter() - started, body, server_cpu_s() - cpu


def median_of(fn, repeat: int):
    """Medians of each element of what ``fn`` returns (a number, or a tuple of numbers)."""
    runs = [fn() for _ in range(repeat)]
    if isinstance(runs[0], tuple):
        return tuple(statistics.median(r[i] for r in runs) for i in range(len(runs[0])))
    return statistics.median(runs)


def timed_request(url: str) -> tuple[float, float]:
    wall, _, cpu = get(url)
    return wall, cpu


def start_dashboard(url: str) -> tuple[subprocess.Popen, str]:
    aectl = shutil.which("aectl") or str(Path(sys.executable).with_name("aectl"))
    process = subprocess.Popen([aectl, "dashboard", "--db", url, "--port", "0"], stdout=subprocess.PIPE,
                               text=True)
    found = re.search(r"open (http://\S+/)", process.stdout.readline())
    if not found:
        process.kill()
        raise SystemExit("aectl dashboard did not announce an address")
    return process, found.group(1)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--db", type=Path, help="database file: reused if it exists, else built there")
    parser.add_argument("--runs", type=int, default=30,
                        help="runs per configuration when building (the chapter: 30)")
    parser.add_argument("--repeat", type=int, default=5)
    args = parser.parse_args(argv)

    work = Path(tempfile.mkdtemp(prefix="aectl-dashboard-bench-"))
    path = args.db or work / "bimodal-chapter.db"
    if not path.exists():
        chapter_database(path, args.runs)
    url = f"sqlite:///{path}"
    from aectl.commands.status import read_status
    from aectl.dashboard import results
    from aectl.reports import open_database

    engine = open_database(url)
    global SERVER_PID
    process, base = start_dashboard(url)
    SERVER_PID = process.pid
    try:
        load = ", ".join(f"{x:.2f}" for x in os.getloadavg())
        print(f"load average before: {load} on {os.cpu_count()} cores")
        print("wall seconds, and in brackets CPU seconds "
              "(of the server for a request, of this process in-process)")
        print(f"| request (median of {args.repeat}) | seconds (CPU) | answer |")
        print("|---|---:|---:|")
        status = median_of(lambda: _timed(read_status, engine, None), args.repeat)
        print(f"| `aectl status`'s counting (read_status, in-process), the baseline | {_pair(status)} | |")
        for name in ("sweeps", "running"):
            size = len(get(base + f"api/{name}")[1])
            took = median_of(lambda: timed_request(base + f"api/{name}"), args.repeat)
            print(f"| `/api/{name}` | {_pair(took)}, {took[1] / status[1]:.1f}x the baseline's CPU | "
                  f"{size / 1e3:,.0f} kB |", flush=True)
        sweeps = [s["name"] for s in json.loads(get(base + "api/sweeps")[1])["sweeps"]]
        for page, compute in (("curves", results.curves), ("sensitivity", results.sensitivities)):
            for sweep in sweeps:
                address = base + f"api/{page}?" + urllib.parse.urlencode({"sweep": sweep})
                first, body, first_cpu = get(address)
                version = json.loads(body)["version"]
                since = address + "&" + urllib.parse.urlencode({"since": version})
                unchanged = median_of(lambda: timed_request(since), args.repeat)
                computed = median_of(lambda: _timed(compute, engine, sweep), max(1, args.repeat // 2))
                print(f"| `/api/{page}?sweep={sweep}`: first / unchanged poll / recomputed in-process | "
                      f"{_pair((first, first_cpu))} / {_pair(unchanged)} / {_pair(computed)} | "
                      f"{len(body) / 1e3:,.0f} kB |", flush=True)
        print(f"load average after: {', '.join(f'{x:.2f}' for x in os.getloadavg())}")
    finally:
        process.terminate()
        process.wait(30)
        engine.dispose()
        if args.db is None:
            shutil.rmtree(work, ignore_errors=True)


def _timed(fn, *args) -> tuple[float, float]:
    """(wall, CPU) seconds of one in-process call."""
    cpu, started = time.process_time(), time.perf_counter()
    fn(*args)
    return time.perf_counter() - started, time.process_time() - cpu


def _pair(times: tuple[float, float]) -> str:
    return f"{times[0]:.3f} ({times[1]:.3f})"


if __name__ == "__main__":
    main()
