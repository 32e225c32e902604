"""Printing tables for people and for pipes: rich boxes on a terminal, aligned plain text otherwise."""

from __future__ import annotations

import sys
from typing import Sequence


def print_table(headers: Sequence[str], rows: Sequence[Sequence], title: str | None = None,
                out=None) -> None:
    out = out or sys.stdout
    cells = [[_cell(value) for value in row] for row in rows]
    if out.isatty():
        from rich.console import Console
        from rich.table import Table

        table = Table(title=title, title_justify="left")
        for i, header in enumerate(headers):
            numeric = bool(cells) and all(_is_number(row[i]) for row in cells)
            table.add_column(header, justify="right" if numeric else "left")
        for row in cells:
            table.add_row(*row)
        Console(file=out).print(table)
        return
    # Plain text: one header line, then one line per row; every column as wide as its widest cell,
    # separated by two spaces, so `awk` and eyes both read it.
    widths = [max([len(h)] + [len(row[i]) for row in cells]) for i, h in enumerate(headers)]
    if title:
        print(title, file=out)
    print("  ".join(h.ljust(w) for h, w in zip(headers, widths)).rstrip(), file=out)
    for row in cells:
        print("  ".join(c.rjust(w) if _is_number(c) else c.ljust(w)
                        for c, w in zip(row, widths)).rstrip(), file=out)


def _cell(value) -> str:
    if value is None:
        return "-"
    if isinstance(value, float):
        return f"{value:.4g}"
    return str(value)


def _is_number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return text == "-"
    return True


def display_url(url: str) -> str:
    """A database URL fit to print: the password, if any, masked."""
    try:
        from sqlalchemy.engine import make_url

        return make_url(url).render_as_string(hide_password=True)
    except Exception:
        return url


class Ticker:
    """``done/total`` of long work on stderr, called as ``ticker(done, total)``: on a terminal one
    line redrawn in place (at most ten times a second), elsewhere a line at most every ``every_s``
    seconds, so that a log stays short. Work that ends within ``quiet_s`` shows nothing at all."""

    def __init__(self, what: str, out=None, every_s: float = 10.0, quiet_s: float = 1.0):
        import time

        self.clock = time.monotonic
        self.what, self.done, self.total = what, 0, 0
        self.out = out or sys.stderr
        self.live = self.out.isatty()
        self.every_s = 0.1 if self.live else every_s
        self.started = self.clock()
        self.shown_at = self.started + quiet_s - self.every_s   # the first line comes after quiet_s
        self.shown = False

    def __call__(self, done: int, total: int) -> None:
        self.done, self.total = done, total
        now = self.clock()
        if now - self.shown_at >= self.every_s:
            self.shown_at = now
            self._show()

    def _show(self) -> None:
        text = f"{self.what}: {self.done:,}/{self.total:,} ({self.clock() - self.started:.0f} s)"
        print(f"\r{text}" if self.live else text, end="" if self.live else "\n", file=self.out, flush=True)
        self.shown = True

    def close(self) -> None:
        """The final count, once, if anything was shown; on a terminal the line then ends."""
        if self.shown:
            self._show()
            if self.live:
                print(file=self.out, flush=True)

    def __enter__(self) -> "Ticker":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
