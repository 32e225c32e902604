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
    # Opening it is the one test that tells (root passes every permission check, and /proc or a
    # read-only mount refuse only at the open): a new file is made and removed, an existing one is
    # opened for appending and left as it was.
    existed = path.exists()
    try:
        with open(path, "ab" if existed else "xb"):
            pass
    except OSError as error:
        return f"cannot write {str(path)!r}: {error.strerror or error}"
    if not existed:
        path.unlink(missing_ok=True)
    return None
