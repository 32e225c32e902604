"""Drawing the reports with matplotlib's object API (no pyplot state, no display needed).

The drawing functions return the ``Figure`` so that callers (and tests) can inspect exactly what was
drawn: every variant's line carries the variant's name as its label; per-run lines, bands,
divergence markers and reference lines carry a ``gid`` saying what they are.

Every figure says on the image what it shows: its axis labels are words, and a note under the
panels (``note_of``: the legend's title, or the figure's ``supxlabel`` without a legend) says what
a line, a band or a bar is (standard error, or a
bootstrap interval with its level and resamples) and how curves were smoothed, with the window
the curves were smoothed by (the one the panel titles and the printed table give). Looks and
sizes are styling.py's.
"""

from __future__ import annotations

import math
import os
import textwrap
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")  # reports run on clusters and in CI: never reach for a display

import numpy as np
import pandas as pd
from matplotlib.figure import Figure
from matplotlib.ticker import FuncFormatter, MaxNLocator

from aectl.outputs import output_problem
from aectl.reports import styling
from aectl.reports.curves import LearningCurve
from aectl.reports.data import ReportError
from aectl.reports.selection import ACTOR_LR, VALUE_LR, Variant
from aectl.reports.tables import format_sci, format_value
from aectl.reports.uncertainty import Interval

FIGURE_FORMATS = (".png", ".pdf", ".svg")
PANEL_HEIGHT = 2.3         # inches, of a panel in a one- or two-panel row
# this many series with every run drawn: a panel per series, as the study draws them
SMALL_MULTIPLES_FROM = 5
SMALL_MULTIPLES_COLUMNS = 5  # at most
CHARS_PER_INCH = 17        # of 7-point text: where a title or note wraps, how many legend columns fit


def check_output(path: str | os.PathLike) -> Path:
    """Refuse, before any work, an output the figure cannot be written to."""
    path = Path(path)
    if path.suffix.lower() not in FIGURE_FORMATS:
        raise ReportError(f"cannot draw to {str(path)!r}: the file name must end in "
                          f"{', '.join(FIGURE_FORMATS)}")
    problem = output_problem(path)
    if problem:
        raise ReportError(problem)
    return path


def save_figure(figure: Figure, path: str | os.PathLike) -> Path:
    path = check_output(path)
    figure.savefig(path, bbox_inches="tight", dpi=150)
    return path


def looks_of(chosen: list[Variant], styles: dict | None = None,
             order: list[str] | None = None) -> dict[str, styling.Look]:
    """A look per series name (the same in every panel); ``styles`` maps a variant key to a line
    style; ``order`` lists the names in the order looks are handed out (a figure's series order,
    so a series keeps its colour whichever others are missing)."""
    fixed = {v.name: styles[v.key] for v in chosen if styles and v.key in styles}
    return styling.series_looks(list(order or ()) + [v.name for v in chosen], fixed)


def _grid(rows: int, cols: int, panel_height: float = PANEL_HEIGHT) -> tuple[Figure, np.ndarray]:
    """Panels sized for a paper: one column (3.5 in) for one panel across, two columns (7 in) else."""
    figure = Figure(figsize=(styling.figure_width(cols), panel_height * rows + 0.9), layout="constrained")
    axes = np.atleast_2d(figure.subplots(rows, cols, squeeze=False))
    return figure, axes


def _panel_order(panel: str) -> tuple[int, str]:
    return ({ACTOR_LR: 0, VALUE_LR: 1}.get(panel, 2), panel)


def _wrap(text: str, figure: Figure, size: float = styling.SMALL_FONT) -> str:
    width = figure.get_size_inches()[0]
    return textwrap.fill(text, width=max(30, int(width * CHARS_PER_INCH * styling.SMALL_FONT / size)))


def _finish(figure: Figure, axes, title: str | None, note: str) -> None:
    """The title above the panels; under them the legend, headed by the note saying what is drawn
    (or the note alone when there is no legend: constrained layout places one of the two there)."""
    title = _wrap(title, figure, styling.FONT + 1) if title else ""
    if title:
        figure.suptitle(title, fontsize=styling.FONT + 1)
    note = _wrap(note, figure)
    legend = _legend(figure, axes, note)
    if legend is None:
        figure.supxlabel(note, fontsize=styling.SMALL_FONT, color="0.25")
    # The text around the panels takes height of its own; the panels keep theirs.
    entries = len(legend.get_texts()) if legend else 0
    rows = math.ceil(entries / legend._ncols) if legend else 0
    lines = note.count("\n") + 1 + title.count("\n")
    width, height = figure.get_size_inches()
    figure.set_size_inches(width, height + 0.15 * rows + 0.12 * lines)


def note_of(figure: Figure) -> str:
    """The note a figure carries under its panels (what lines, bands and bars are), unwrapped."""
    text = figure.legends[0].get_title().get_text() if figure.legends else figure.get_supxlabel()
    return " ".join(text.split())


def band_words(interval: Interval) -> str:
    """What a band or an error bar is, in words."""
    if interval.is_bootstrap:
        return f"{interval.level:.0%} bootstrap CI of the mean over runs ({interval.resamples} resamples)"
    return "± 1 standard error over runs"


def _style_axes(ax, xlabel: str, ylabel: str) -> None:
    ax.set_xlabel(xlabel, fontsize=styling.FONT)
    ax.set_ylabel(ylabel, fontsize=styling.FONT)
    ax.tick_params(labelsize=styling.SMALL_FONT)
    ax.grid(alpha=0.3)


def _references(ax, env: str, named: bool = True) -> None:
    """The environment's reference returns (Bimodal: the optimal and the sub-optimal action);
    ``named`` writes what each is under its line (small multiples name them in their note)."""
    for value, what in styling.REFERENCES.get(env, ()):
        ax.axhline(value, color="0.45", linewidth=0.8, linestyle=(0, (1, 1.5)), zorder=0.5,
                   gid=f"reference:{value:.1f}", label="_nolegend_")
        if named:
            ax.text(0.98, value, f"{what} ({value:.1f})", transform=ax.get_yaxis_transform(), ha="right",
                    va="top", fontsize=styling.SMALL_FONT - 1, color="0.3", gid=f"reference-text:{value:.1f}")


def _legend(figure: Figure, axes, note: str):
    """One legend for all panels, under them, headed by the note: a series has one look in every
    panel, and a legend inside a panel hides the curves it explains, one beside them takes the
    plot's width. None when nothing has a label."""
    handles: dict[str, Any] = {}
    for ax in np.ravel(axes):
        if ax.get_visible():
            for handle, label in zip(*ax.get_legend_handles_labels()):
                handles.setdefault(label, handle)
    if not handles:
        return None
    longest = max(len(label) for label in handles) + 6
    columns = max(1, min(len(handles), int(figure.get_size_inches()[0] * CHARS_PER_INCH // longest)))
    legend = figure.legend(list(handles.values()), list(handles), loc="outside lower center", ncols=columns,
                           fontsize=styling.SMALL_FONT, frameon=False, handlelength=2.6, columnspacing=1.2,
                           title=note, title_fontsize=styling.SMALL_FONT)
    legend.get_title().set_color("0.25")
    return legend


# -- sensitivity ---------------------------------------------------------------------------------
def sensitivity_figure(sens: pd.DataFrame, chosen: list[Variant], styles: dict | None = None,
                       title: str | None = None, interval: Interval | None = None,
                       order: list[str] | None = None) -> Figure:
    """One panel per (env, parameter); per variant, score against value with error bars.

    The bars are the rows' ci_low/ci_high (score ± se by default, or a bootstrap interval; the
    note under the panels says which, ``interval`` being what made them).

    A value whose best setting still has a diverged run scores -inf: it is drawn as a downward
    triangle on the panel's lower edge instead of vanishing from the curve. Artists' gids:
    ``score:<name>`` (the curve), ``se:<name>`` (its error bars), ``diverged:<name>`` (markers),
    ``reference:<value>`` (Bimodal's reference returns).
    """
    envs = list(dict.fromkeys(v.env for v in chosen if v.env in set(sens["env"])))
    panels = {env: sorted(sens.loc[sens["env"] == env, "panel"].unique(), key=_panel_order) for env in envs}
    figure, axes = _grid(len(envs), max(len(p) for p in panels.values()))
    looks = looks_of(chosen, styles, order)
    diverged = False
    for r, env in enumerate(envs):
        for c in range(axes.shape[1]):
            ax = axes[r, c]
            if c >= len(panels[env]):
                ax.set_visible(False)
                continue
            panel = panels[env][c]
            data = sens[(sens["env"] == env) & (sens["panel"] == panel)]
            diverged |= _draw_sensitivity_panel(ax, data, chosen, looks, crowded=axes.shape[1] >= 3)
            _references(ax, env)
            ax.set_title(env, fontsize=styling.FONT)
            _style_axes(ax, _param_words(data), "Mean return over evaluations")
    note = (f"Each point: the best setting with that value (over the other swept parameters); its score is "
            f"the mean over runs of a run's mean return over all its evaluations. Bars: "
            f"{band_words(interval or Interval())}."
            + (" ▼: every setting with that value had a run diverge (score -inf)." if diverged else ""))
    _finish(figure, axes, title, note)
    return figure


def _param_words(data: pd.DataFrame) -> str:
    """The x axis of a sensitivity panel in words; value_lr names whichever rates its series have."""
    params = sorted(data["param"].unique())
    if len(params) == 1:
        return styling.axis_words(params[0])
    return styling.axis_words(VALUE_LR if data["panel"].iloc[0] == VALUE_LR else " / ".join(params))


def _error_bars(points: pd.DataFrame, y: np.ndarray):
    """Distances below and above each score: its interval (score ± se unless a bootstrap was asked)."""
    if "ci_low" not in points or "ci_high" not in points:
        return points["se"].to_numpy(dtype=float)
    low = points["ci_low"].to_numpy(dtype=float)
    high = points["ci_high"].to_numpy(dtype=float)
    with np.errstate(invalid="ignore"):
        below, above = y - low, high - y
    usable = np.isfinite(below) & np.isfinite(above) & np.isfinite(y)
    return np.vstack([np.where(usable, below, np.nan), np.where(usable, above, np.nan)])


def _draw_sensitivity_panel(ax, data: pd.DataFrame, chosen: list[Variant], looks,
                            crowded: bool = False) -> bool:
    """Draw one panel's curves; True when a value was drawn as diverged. ``crowded``: a panel of
    a row of three or more, where a 1-5 grid's labels ("5e-4" beside "1e-3") run into each other:
    every value keeps its tick, and only the powers of ten their labels."""
    values = data["value"].to_numpy()
    numeric = all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in values)
    log_axis = numeric and all(float(v) > 0 for v in values)
    positions = _positions(values, numeric)
    diverged_points = []
    for variant in chosen:
        mine = data[(data["sweep"] == variant.sweep) & (data["label"] == variant.label)]
        if mine.empty:
            continue
        look = looks[variant.name]
        x = np.asarray([positions[v] for v in mine["value"]], dtype=float)
        y = mine["score"].to_numpy(dtype=float)
        finite = np.isfinite(y)
        drawn = ax.errorbar(x, np.where(finite, y, np.nan), yerr=_error_bars(mine, y), marker=look.marker,
                            markersize=3.5, capsize=2, linewidth=1.1, elinewidth=0.8, color=look.color,
                            label=variant.name, linestyle=look.linestyle)
        data_line, _caps, bars = drawn.lines
        data_line.set_gid(f"score:{variant.name}")
        for collection in bars:
            collection.set_gid(f"se:{variant.name}")
        diverged_points += [(xi, variant) for xi in x[~finite]]
    if log_axis:
        ax.set_xscale("log")
    ticks = sorted(set(positions.values()))
    labels = [_tick_label(v, data["panel"].iloc[0]) for v in sorted(positions, key=lambda v: positions[v])]
    decades = [log_axis and math.log10(t).is_integer() for t in ticks]
    if crowded and any(decades) and not all(decades):
        labels = [label if decade else "" for label, decade in zip(labels, decades)]
    ax.set_xticks(ticks, labels)
    ax.minorticks_off()
    if diverged_points:
        low, high = ax.get_ylim()
        floor = low if math.isfinite(low) else 0.0
        for i, (xi, variant) in enumerate(diverged_points):
            ax.plot([xi], [floor], linestyle="none", marker="v", markersize=6,
                    color=looks[variant.name].color, gid=f"diverged:{variant.name}",
                    label="diverged (-inf)" if i == 0 else "_nolegend_", clip_on=False)
        ax.set_ylim(low, high)
    return bool(diverged_points)


def _positions(values, numeric: bool) -> dict[Any, float]:
    unique = sorted(set(values), key=(lambda v: float(v)) if numeric else str)
    return {v: float(v) for v in unique} if numeric else {v: float(i) for i, v in enumerate(unique)}


def _tick_label(value: Any, panel: str) -> str:
    return format_sci(value) if panel.endswith("_lr") else format_value(value)


# -- learning curves -----------------------------------------------------------------------------
def curves_figure(curves: list[tuple[Variant, LearningCurve]], per_run_lines: dict[str, bool],
                  styles: dict | None = None, title: str | None = None, envs: list[str] | None = None,
                  order: list[str] | None = None) -> Figure:
    """One panel per env: each variant's mean curve, its band (± se or a bootstrap), optionally each run.

    Where every run is drawn (Bimodal) and there are many variants, overlaid runs would hide each
    other: one env then gets small multiples, a panel per variant with its runs faint and its mean
    dark, on shared axes, as the study draws its Bimodal figures. ``styles`` maps a variant key to a
    matplotlib line style that overrides styling's; ``envs`` fixes the panel order (default: as
    the curves come) and ``order`` the order series get their looks in; two panels share a row,
    three or four make a 2 x 2 grid. Artists' gids:
    ``mean:<name>``, ``se:<name>`` (the band), ``run:<name>:<seed>``, ``reference:<value>``.
    """
    envs = envs or list(dict.fromkeys(v.env for v, _ in curves))
    looks = looks_of([v for v, _ in curves], styles, order)
    if len(envs) == 1 and per_run_lines.get(envs[0], False) and len(curves) >= SMALL_MULTIPLES_FROM:
        return _small_multiples(curves, envs[0], looks, title)
    columns = 1 if len(envs) == 1 else 2
    figure, axes = _grid(math.ceil(len(envs) / columns), columns)
    for ax in list(axes.flat)[len(envs):]:
        ax.set_visible(False)
    for ax, env in zip(axes.flat, envs):
        mine = [(variant, curve) for variant, curve in curves if variant.env == env]
        for variant, curve in mine:
            # One panel: the legend can say each series' runs; several: each panel's title does.
            label = f"{variant.name} ({_runs_note(curve)})" if len(envs) == 1 else variant.name
            _draw_curve(ax, variant, curve, looks[variant.name], per_run_lines.get(env, False), label)
        _references(ax, env)
        steps = {int(step) for _, curve in mine for step in curve.steps}
        if len(steps) == 1:                 # one evaluation (a smoke run): one tick, not a range around it
            ax.set_xticks(sorted(steps))
        else:
            _step_ticks(ax, max(steps))
        runs = "" if len(envs) == 1 else _runs_range(mine)
        ax.set_title(f"{env}{runs}{_smoothing(mine)}", fontsize=styling.FONT)
        _style_axes(ax, "Training steps", "Evaluation return")
    _finish(figure, axes, title, _curves_note(curves, per_run_lines))
    return figure


def _step_ticks(ax, last_step: int) -> None:
    """Training steps in thousands ("200k") once the numbers are long: six-digit labels at
    matplotlib's default density run into each other on a one-column figure."""
    if last_step >= 100_000:
        ax.xaxis.set_major_locator(MaxNLocator(nbins=5, steps=[1, 2, 2.5, 5, 10]))
        ax.xaxis.set_major_formatter(FuncFormatter(lambda x, _: f"{x / 1000:g}k"))


def _small_multiples(curves, env: str, looks, title: str | None) -> Figure:
    rows = math.ceil(len(curves) / SMALL_MULTIPLES_COLUMNS)
    columns = math.ceil(len(curves) / rows)          # rows as full as they can be: 6 panels are 3 x 2
    figure = Figure(figsize=(styling.TWO_COLUMNS, 1.5 * rows + 1.0), layout="constrained")
    axes = figure.subplots(rows, columns, squeeze=False, sharex=True, sharey=True)
    for i, (ax, (variant, curve)) in enumerate(zip(axes.flat, curves)):
        _draw_curve(ax, variant, curve, looks[variant.name], True, variant.name)
        _references(ax, env, named=False)   # named in the note: in a small panel a name covers curves
        ax.set_title(f"{variant.name}\n({_runs_note(curve)})", fontsize=styling.SMALL_FONT)
        _style_axes(ax, "", "")
    for ax in list(axes.flat)[len(curves):]:
        ax.set_visible(False)
    for ax in axes[-1]:
        ax.set_xlabel("Training steps", fontsize=styling.FONT)
    _step_ticks(axes.flat[0], max(int(step) for _, curve in curves for step in curve.steps))  # shared x
    for ax in axes[:, 0]:
        ax.set_ylabel("Evaluation return", fontsize=styling.FONT)
    heading = f"{env}: best setting of each series{_smoothing(curves)}"
    _finish(figure, axes, f"{title}. {heading}" if title else heading,
            _curves_note(curves, {env: True}) + _references_note(env))
    return figure


def _references_note(env: str) -> str:
    """" Dotted lines: optimal action (1.5), sub-optimal action (1.0).", or "" for an environment
    without reference returns."""
    named = [f"{what} ({value:.1f})" for value, what in styling.REFERENCES.get(env, ())]
    return f" Dotted lines: {', '.join(named)}." if named else ""


def _draw_curve(ax, variant: Variant, curve: LearningCurve, look: styling.Look, per_run: bool,
                label: str) -> None:
    if per_run:
        for seed, (steps, values) in curve.runs.items():
            ax.plot(steps, values, color=look.color, alpha=0.2, linewidth=0.5,
                    gid=f"run:{variant.name}:{seed}", label="_nolegend_", zorder=1)
    ax.fill_between(curve.steps, curve.low, curve.high,
                    color=look.color, alpha=0.2, linewidth=0, gid=f"se:{variant.name}", zorder=2)
    # Markers tell series apart where colours do not (print, colour blindness); a few per curve.
    every = max(1, len(curve.steps) // styling.MARKERS_PER_CURVE)
    ax.plot(curve.steps, curve.mean, color=look.color, linewidth=1.2, label=label, gid=f"mean:{variant.name}",
            zorder=3, linestyle=look.linestyle, marker=look.marker, markersize=3.5, markevery=every)


def _runs_note(curve: LearningCurve) -> str:
    runs = len(curve.runs)
    diverged = f", {curve.diverged} diverged" if curve.diverged else ""
    return f"{runs} run{'s' if runs != 1 else ''}{diverged}"


def _runs_range(curves) -> str:
    """" (3 to 30 runs, 2 diverged)": the runs of a panel's series, for its title."""
    counts = sorted({len(curve.runs) for _, curve in curves})
    if not counts:
        return ""
    text = f"{counts[0]}" if len(counts) == 1 else f"{counts[0]} to {counts[-1]}"
    diverged = sum(curve.diverged for _, curve in curves)
    diverged_text = f", {diverged} diverged" if diverged else ""
    return f" ({text} run{'s' if counts[-1] != 1 else ''}{diverged_text})"


def _windows(curves) -> list[int]:
    return sorted({curve.window for _, curve in curves})


def _smoothing(curves) -> str:
    windows = _windows(curves)
    return "" if windows in ([], [1]) else f", moving average of {'/'.join(map(str, windows))}"


def _curves_note(curves, per_run_lines: dict[str, bool]) -> str:
    """What a curves figure draws: the line, the band, the faint lines, the smoothing (its window)."""
    intervals = {band_words(curve.interval) for _, curve in curves} or {band_words(Interval())}
    by_env: dict[str, list] = {}
    for variant, curve in curves:
        by_env.setdefault(variant.env, []).append((variant, curve))
    smoothing = []
    for env, mine in by_env.items():
        windows = _windows(mine)
        text = ("none" if windows == [1] else
                f"a trailing moving average of {'/'.join(map(str, windows))} evaluations per run, "
                "before averaging")
        smoothing.append(text if len(by_env) == 1 else f"{env}: {text}")
    faint = any(per_run_lines.get(env, False) for env in by_env)
    return (f"Line: mean over runs of each series' best setting; shaded: {'; '.join(sorted(intervals))}"
            + ("; faint lines: single runs" if faint else "") + f". Smoothing: {'; '.join(smoothing)}.")
