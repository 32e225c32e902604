"""Answers about results, kept until the next job finishes.

A sweep's curves or best settings change only when a job is done (or a done job is retried), so
each answer is stored under the database's *version*: how many jobs are done and when the last one
finished. A page polls with the version it holds; while nothing finished the server answers
"unchanged" after one indexed count instead of recomputing the report and resending its arrays.
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from typing import Any, Callable, Hashable

from sqlalchemy import func, select
from sqlalchemy.engine import Engine

from aectl.db import Job

KEPT_ANSWERS = 32


def results_version(engine: Engine) -> str:
    """Changes whenever a job becomes done or stops being done."""
    with engine.connect() as conn:
        done, last = conn.execute(select(func.count(), func.max(Job.finished_at))
                                  .where(Job.state == "done")).one()
    return f"{done}:{last!r}"


class ResultCache:
    """The last answers (by key) with the version they were computed at; one computation per key at once."""

    def __init__(self, engine: Engine, size: int = KEPT_ANSWERS):
        self.engine = engine
        self.size = size
        self._answers: OrderedDict[Hashable, tuple[str, Any]] = OrderedDict()
        self._locks: dict[Hashable, threading.Lock] = {}
        self._guard = threading.Lock()

    def get(self, key: Hashable, compute: Callable[[], Any]) -> tuple[str, Any]:
        """(version, answer) for ``key`` at the database's current version, computed at most once."""
        with self._guard:
            lock = self._locks.setdefault(key, threading.Lock())
        with lock:
            version = results_version(self.engine)
            kept = self._answers.get(key)
            if kept is not None and kept[0] == version:
                self._answers.move_to_end(key)
                return kept
            answer = compute()
            with self._guard:
                self._answers[key] = (version, answer)
                self._answers.move_to_end(key)
                while len(self._answers) > self.size:
                    self._answers.popitem(last=False)
            return version, answer
