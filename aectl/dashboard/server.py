"""Serving the dashboard: the socket is bound here, before uvicorn starts, so that a port in use or
a host that is not this machine's is one clear error, and so that port 0 (any free port) can be
announced with the port it got."""

from __future__ import annotations

import ipaddress
import socket
from typing import Callable

from sqlalchemy.engine import Engine

from aectl.dashboard.app import DEFAULT_REFRESH_S, create_app


def listen(host: str, port: int) -> socket.socket:
    """A listening TCP socket on (host, port); OSError (with its reason) when that is not possible."""
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    sock = socket.socket(family, socket.SOCK_STREAM)
    try:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        sock.bind((host, port))
        sock.listen(128)
    except OSError:
        sock.close()
        raise
    sock.set_inheritable(True)
    return sock


def address(sock: socket.socket) -> str:
    host, port = sock.getsockname()[:2]
    return f"http://[{host}]:{port}/" if ":" in host else f"http://{host}:{port}/"


def is_loopback(host: str) -> bool:
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return host == "localhost"


def serve(engine: Engine, sock: socket.socket, database: str, refresh_s: float = DEFAULT_REFRESH_S,
          announce: Callable[[str], None] = print) -> None:
    """Run the dashboard on ``sock`` until Ctrl-C or SIGTERM (uvicorn stops gracefully on either).

    ``database`` is what the announcement calls the database (the URL as the user gave it)."""
    import uvicorn

    config = uvicorn.Config(create_app(engine, refresh_s), log_level="warning", access_log=False)
    announce(f"aectl dashboard: open {address(sock)} (read-only view of {database}; Ctrl-C to stop)")
    uvicorn.Server(config).run(sockets=[sock])
