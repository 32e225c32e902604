"""Output files checked before any work: a report or a script that cannot be written is refused
first, in one line, rather than failing after the work is done (or half-way through writing)."""

from __future__ import annotations

import os
from pathlib import Path


def output_problem(path: str | os.PathLike) -> str | None:
    """Why ``path`` cannot be written as a file, or None when it can (as far as can be told now)."""
    path = Path(path)
    parent = path.parent if str(path.parent) else Path(".")
    if not parent.is_dir():
        return f"cannot write {str(path)!r}: no directory {str(parent)!r}"
    if path.is_dir():
        return f"cannot write {str(path)!r}: it is a directory; name a file in it"
    if not os.access(parent, os.W_OK) or (path.exists() and not os.access(path, os.W_OK)):
        return f"cannot write {str(path)!r}: permission denied"
    return None
