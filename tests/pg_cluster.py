"""A private PostgreSQL cluster for tests that kill the server: its own data directory, port and
socket in a temporary directory, never the shared server on 5432.

``PrivateCluster.start()`` runs initdb and starts a postmaster (as the ``postgres`` user through
runuser when the tests run as root: PostgreSQL refuses to run as root); ``kill()`` sends the
postmaster SIGKILL, as a crash or an OOM killer would, and waits for it and its backends to be
gone; ``restart()`` starts it again on the same port (it recovers from its write-ahead log);
``stop()`` stops it and removes the directory. ``skip_reason()`` says why a test cannot run here.
"""

from __future__ import annotations

import glob
import os
import pwd
import shutil
import signal
import socket
import subprocess
import tempfile
import time
from pathlib import Path

OWNER = "postgres"


def _binaries() -> dict[str, str] | None:
    """initdb and pg_ctl of the newest PostgreSQL installed (Debian's layout first, then PATH)."""
    for directory in sorted(glob.glob("/usr/lib/postgresql/*/bin"), reverse=True):
        found = {name: os.path.join(directory, name) for name in ("initdb", "pg_ctl")}
        if all(os.access(path, os.X_OK) for path in found.values()):
            return found
    found = {name: shutil.which(name) for name in ("initdb", "pg_ctl")}
    return found if all(found.values()) else None


def skip_reason() -> str | None:
    if _binaries() is None:
        return "PostgreSQL server binaries (initdb, pg_ctl) not found in /usr/lib/postgresql/*/bin or on PATH"
    if os.geteuid() == 0:
        if shutil.which("runuser") is None:
            return "running as root and runuser is missing (PostgreSQL will not run as root)"
        try:
            pwd.getpwnam(OWNER)
        except KeyError:
            return f"running as root and there is no {OWNER!r} user to run PostgreSQL as"
    return None


def free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def _gone(pid: int) -> bool:
    """No such process, or only a zombie waiting to be reaped."""
    try:
        with open(f"/proc/{pid}/stat") as stat:
            return stat.read().rsplit(")", 1)[1].split()[0] == "Z"
    except FileNotFoundError:
        return True


class PrivateCluster:
    def __init__(self):
        self.bin = _binaries()
        self.root = Path(tempfile.mkdtemp(prefix="aectl-pg-"))   # not under pytest's root-only tmp
        self.data, self.log = self.root / "data", self.root / "server.log"
        self.port = free_port()
        if os.geteuid() == 0:
            owner = pwd.getpwnam(OWNER)
            os.chown(self.root, owner.pw_uid, owner.pw_gid)

    @property
    def url(self) -> str:
        return f"postgresql+psycopg://postgres@127.0.0.1:{self.port}/postgres"

    def _run(self, *command: str, check: bool = True) -> subprocess.CompletedProcess:
        prefix = ["runuser", "-u", OWNER, "--"] if os.geteuid() == 0 else []
        done = subprocess.run(prefix + list(command), capture_output=True, text=True, timeout=120)
        if check and done.returncode != 0:
            raise RuntimeError(f"{' '.join(command)} failed ({done.returncode}): {done.stderr or done.stdout}"
                               f"\n{self.server_log()}")
        return done

    def server_log(self) -> str:
        return self.log.read_text() if self.log.exists() else ""

    def start(self) -> None:
        # fsync off: a killed server still leaves its writes to the kernel; only a lost machine
        # would need them on disk. synchronous_commit stays on: a commit is in the WAL when acknowledged.
        self._run(self.bin["initdb"], "-D", str(self.data), "-U", "postgres", "--auth=trust",
                  "-E", "UTF8", "--no-sync")
        self._start()

    def _start(self) -> subprocess.CompletedProcess:
        options = (f"-p {self.port} -c listen_addresses=127.0.0.1 -c unix_socket_directories={self.root} "
                   "-c fsync=off -c full_page_writes=off")
        return self._run(self.bin["pg_ctl"], "-D", str(self.data), "-l", str(self.log), "-w", "-t", "60",
                         "-o", options, "start")

    def postmaster_pid(self) -> int:
        return int((self.data / "postmaster.pid").read_text().split()[0])

    def _backend_pids(self, postmaster: int) -> list[int]:
        pids = []
        for stat in glob.glob("/proc/[0-9]*/stat"):
            try:
                fields = Path(stat).read_text().rsplit(")", 1)[1].split()
            except OSError:
                continue
            if int(fields[1]) == postmaster:
                pids.append(int(stat.split("/")[2]))
        return pids

    def kill(self, timeout: float = 30) -> None:
        """SIGKILL the postmaster; return once it and its backends have exited."""
        postmaster = self.postmaster_pid()
        backends = self._backend_pids(postmaster)
        os.kill(postmaster, signal.SIGKILL)
        deadline = time.monotonic() + timeout
        while not all(_gone(pid) for pid in [postmaster, *backends]):
            if time.monotonic() > deadline:
                raise RuntimeError("the killed PostgreSQL server's processes did not exit")
            time.sleep(0.05)

    def restart(self, timeout: float = 60) -> None:
        """Start the killed server again (it recovers from its WAL); a start refused while the old
        shared memory is still being released is tried again."""
        deadline = time.monotonic() + timeout
        while True:
            try:
                self._start()
                return
            except RuntimeError:
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.5)

    def stop(self) -> None:
        if (self.data / "postmaster.pid").exists():
            self._run(self.bin["pg_ctl"], "-D", str(self.data), "-m", "immediate", "stop", check=False)
        shutil.rmtree(self.root, ignore_errors=True)
