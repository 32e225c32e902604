"""Drawing the reports with matplotlib's object API (no pyplot state, no display needed).

The drawing functions return the ``Figure`` so that callers (and tests) can inspect exactly what was
drawn: every variant's line carries the variant's name as its label; per-run lines and divergence
markers carry a ``gid`` saying what they are.
"""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")  # reports run on clusters and in CI: never reach for a display

import numpy as np
import pandas as pd
from matplotlib.figure import Figure

from aectl.outputs import output_problem
from aectl.reports.curves import LearningCurve
from aectl.reports.data import ReportError
from aectl.reports.selection import ACTOR_LR, PANEL_TITLES, VALUE_LR, Variant
from aectl.reports.tables import format_sci, format_value

FIGURE_FORMATS = (".png", ".pdf", ".svg")
PANEL_SIZE = (5.0, 3.6)
LEGEND_WIDTH = 2.4         # inches added on the right for the legend the panels share
SMALL_MULTIPLES_FROM = 5   # this many series with every run drawn: a panel per series, as the study draws them
SMALL_MULTIPLES_COLUMNS = 5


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


def variant_colors(chosen: list[Variant]) -> dict[str, Any]:
    """One colour per series name, so that a series has the same colour in every panel."""
    names = list(dict.fromkeys(v.name for v in chosen))
    cmap = matplotlib.colormaps["tab10" if len(names) <= 10 else "tab20"]
    return {name: cmap(i % cmap.N) for i, name in enumerate(names)}


def _grid(rows: int, cols: int) -> tuple[Figure, np.ndarray]:
    figure = Figure(figsize=(PANEL_SIZE[0] * cols, PANEL_SIZE[1] * rows), layout="constrained")
    axes = np.atleast_2d(figure.subplots(rows, cols, squeeze=False))
    return figure, axes


def _panel_order(panel: str) -> tuple[int, str]:
    return ({ACTOR_LR: 0, VALUE_LR: 1}.get(panel, 2), panel)


# -- sensitivity ---------------------------------------------------------------------------------
def sensitivity_figure(sens: pd.DataFrame, chosen: list[Variant], styles: dict | None = None,
                       title: str | None = None) -> Figure:
    """One panel per (env, parameter); per variant, score against value with standard-error bars.

    The bars are the rows' ci_low/ci_high (score ± se by default, or a bootstrap interval).

    A value whose best setting still has a diverged run scores -inf: it is drawn as a downward
    triangle on the panel's lower edge instead of vanishing from the curve. Artists' gids:
    ``score:<name>`` (the curve), ``se:<name>`` (its error bars), ``diverged:<name>`` (markers).
    """
    envs = list(dict.fromkeys(v.env for v in chosen if v.env in set(sens["env"])))
    panels = {env: sorted(sens.loc[sens["env"] == env, "panel"].unique(), key=_panel_order) for env in envs}
    figure, axes = _grid(len(envs), max(len(p) for p in panels.values()))
    colors = variant_colors(chosen)
    for r, env in enumerate(envs):
        for c in range(axes.shape[1]):
            ax = axes[r, c]
            if c >= len(panels[env]):
                ax.set_visible(False)
                continue
            panel = panels[env][c]
            _draw_sensitivity_panel(ax, sens[(sens["env"] == env) & (sens["panel"] == panel)], chosen, colors,
                                    styles)
            ax.set_title(f"{env}: {PANEL_TITLES.get(panel, panel.replace('_', ' '))}", fontsize=10)
            ax.set_ylabel("Mean evaluation return (area under curve)")
    _legends(figure, axes)
    if title:
        figure.suptitle(title, fontsize=11)
    return figure


def _legends(figure: Figure, axes: np.ndarray) -> None:
    """One legend for all panels, right of them: a variant has the same colour in every panel, and a
    legend inside a panel hides the curves it explains."""
    handles: dict[str, Any] = {}
    for ax in axes.flat:
        if ax.get_visible():
            for handle, label in zip(*ax.get_legend_handles_labels()):
                handles.setdefault(label, handle)
    if not handles:
        return
    columns = 1 if len(handles) <= 24 else 2
    figure.legend(list(handles.values()), list(handles), loc="outside right center", fontsize=7, ncols=columns,
                  frameon=False)
    width, height = figure.get_size_inches()
    figure.set_size_inches(width + LEGEND_WIDTH * columns, height)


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


def _draw_sensitivity_panel(ax, data: pd.DataFrame, chosen: list[Variant], colors, styles=None) -> None:
    values = data["value"].to_numpy()
    numeric = all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in values)
    log_axis = numeric and all(float(v) > 0 for v in values)
    positions = _positions(values, numeric)
    diverged_points = []
    for variant in chosen:
        mine = data[(data["sweep"] == variant.sweep) & (data["label"] == variant.label)]
        if mine.empty:
            continue
        x = np.asarray([positions[v] for v in mine["value"]], dtype=float)
        y = mine["score"].to_numpy(dtype=float)
        finite = np.isfinite(y)
        drawn = ax.errorbar(x, np.where(finite, y, np.nan), yerr=_error_bars(mine, y), marker="o",
                            markersize=4, capsize=3, linewidth=1.4, color=colors[variant.name], label=variant.name,
                            linestyle=(styles or {}).get(variant.key, "-"))
        data_line, _caps, bars = drawn.lines
        data_line.set_gid(f"score:{variant.name}")
        for collection in bars:
            collection.set_gid(f"se:{variant.name}")
        diverged_points += [(xi, variant) for xi in x[~finite]]
    if log_axis:
        ax.set_xscale("log")
    ticks = sorted(set(positions.values()))
    ax.set_xticks(ticks, [_tick_label(v, data["panel"].iloc[0]) for v in sorted(positions, key=positions.get)])
    ax.minorticks_off()
    if diverged_points:
        low, high = ax.get_ylim()
        floor = low if math.isfinite(low) else 0.0
        for i, (xi, variant) in enumerate(diverged_points):
            ax.plot([xi], [floor], linestyle="none", marker="v", markersize=7, color=colors[variant.name],
                    gid=f"diverged:{variant.name}", label="diverged (-inf)" if i == 0 else "_nolegend_",
                    clip_on=False)
        ax.set_ylim(low, high)
    ax.set_xlabel(data["param"].iloc[0] if data["param"].nunique() == 1 else " / ".join(sorted(data["param"].unique())))
    ax.grid(alpha=0.3)


def _positions(values, numeric: bool) -> dict[Any, float]:
    unique = sorted(set(values), key=(lambda v: float(v)) if numeric else str)
    return {v: float(v) for v in unique} if numeric else {v: float(i) for i, v in enumerate(unique)}


def _tick_label(value: Any, panel: str) -> str:
    return format_sci(value) if panel.endswith("_lr") else format_value(value)


# -- learning curves -----------------------------------------------------------------------------
def curves_figure(curves: list[tuple[Variant, LearningCurve]], per_run_lines: dict[str, bool],
                  styles: dict | None = None, title: str | None = None, envs: list[str] | None = None) -> Figure:
    """One panel per env: each variant's mean curve, its band (± se or a bootstrap), optionally each run.

    Where every run is drawn (Bimodal) and there are many variants, overlaid runs would hide each
    other: one env then gets small multiples, a panel per variant with its runs faint and its mean
    dark, on shared axes, as the study draws its Bimodal figures. ``styles`` maps a variant key to a
    matplotlib line style (the study draws earlier results dotted in Figure 9.3); ``envs`` fixes the
    panel order (default: as the curves come). Artists' gids: ``mean:<name>``, ``se:<name>`` (the
    band) and ``run:<name>:<seed>``.
    """
    envs = envs or list(dict.fromkeys(v.env for v, _ in curves))
    colors = variant_colors([v for v, _ in curves])
    styles = styles or {}
    if len(envs) == 1 and per_run_lines.get(envs[0], False) and len(curves) >= SMALL_MULTIPLES_FROM:
        return _small_multiples(curves, envs[0], colors, styles, title)
    figure, axes = _grid(1, len(envs))
    for c, env in enumerate(envs):
        ax = axes[0, c]
        mine = [(variant, curve) for variant, curve in curves if variant.env == env]
        for variant, curve in mine:
            # One panel: the legend can say each series' runs; several: each panel's title does.
            label = f"{variant.name} ({_runs_note(curve)})" if len(envs) == 1 else variant.name
            _draw_curve(ax, variant, curve, colors[variant.name], styles.get(variant.key, "-"),
                        per_run_lines.get(env, False), label)
        runs = "" if len(envs) == 1 else _runs_range(mine)
        ax.set_title(f"{env}: best setting of each variant{runs}{_smoothing(mine)}", fontsize=10)
        _curve_axes(ax)
    _legends(figure, axes)
    if title:
        figure.suptitle(title, fontsize=11)
    return figure


def _small_multiples(curves, env: str, colors, styles, title: str | None) -> Figure:
    columns = min(SMALL_MULTIPLES_COLUMNS, len(curves))
    rows = math.ceil(len(curves) / columns)
    figure = Figure(figsize=(3.0 * columns, 2.4 * rows + 0.4), layout="constrained")
    axes = figure.subplots(rows, columns, squeeze=False, sharex=True, sharey=True)
    for ax, (variant, curve) in zip(axes.flat, curves):
        _draw_curve(ax, variant, curve, colors[variant.name], styles.get(variant.key, "-"), True, variant.name)
        ax.set_title(f"{variant.name} ({_runs_note(curve)})", fontsize=9)
        ax.grid(alpha=0.3)
    for ax in list(axes.flat)[len(curves):]:
        ax.set_visible(False)
    for ax in axes[-1]:
        ax.set_xlabel("Training steps")
    for ax in axes[:, 0]:
        ax.set_ylabel("Mean evaluation return")
    heading = f"{env}: best setting of each variant; faint lines are runs, the dark line their mean{_smoothing(curves)}"
    figure.suptitle(f"{title}\n{heading}" if title else heading, fontsize=11)
    return figure


def _draw_curve(ax, variant: Variant, curve: LearningCurve, color, style: str, per_run: bool,
                label: str) -> None:
    if per_run:
        for seed, (steps, values) in curve.runs.items():
            ax.plot(steps, values, color=color, alpha=0.15, linewidth=0.6,
                    gid=f"run:{variant.name}:{seed}", label="_nolegend_", zorder=1)
    ax.fill_between(curve.steps, curve.low, curve.high,
                    color=color, alpha=0.25, linewidth=0, gid=f"se:{variant.name}", zorder=2)
    # A curve of one or two evaluations (a very short run) would be an invisible line: mark its points.
    ax.plot(curve.steps, curve.mean, color=color, linewidth=1.6, label=label, gid=f"mean:{variant.name}",
            zorder=3, linestyle=style, marker="o" if len(curve.steps) < 3 else None, markersize=4)


def _runs_note(curve: LearningCurve) -> str:
    runs = len(curve.runs)
    return f"{runs} run{'s' if runs != 1 else ''}" + (f", {curve.diverged} diverged" if curve.diverged else "")


def _runs_range(curves) -> str:
    """" (3 to 30 runs, 2 diverged)": the runs of a panel's series, for its title."""
    counts = sorted({len(curve.runs) for _, curve in curves})
    if not counts:
        return ""
    text = f"{counts[0]}" if len(counts) == 1 else f"{counts[0]} to {counts[-1]}"
    diverged = sum(curve.diverged for _, curve in curves)
    return f" ({text} run{'s' if counts[-1] != 1 else ''}" + (f", {diverged} diverged" if diverged else "") + ")"


def _smoothing(curves) -> str:
    windows = {curve.window for _, curve in curves}
    return "" if windows <= {1} else f", moving average of {'/'.join(map(str, sorted(windows)))}"


def _curve_axes(ax) -> None:
    ax.set_xlabel("Training steps")
    ax.set_ylabel("Mean evaluation return")
    ax.grid(alpha=0.3)
