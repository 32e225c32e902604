"""Where Bimodal runs end and how fast they get there, per variant, from an aectl database.

    python benchmarks/bimodal_outcomes.py --db sqlite:///after.db [--sweep table-a1-settings]
        [--format md|csv] [--runs-csv runs.csv] [--seeds N] [--best | --by PARAM]

Per variant (label): the fraction of runs whose final evaluation is at the global peak (>= 1.4;
the peak is 1.5), at the local peak (0.9 <= final < 1.4; the peak is 1.0) or elsewhere (diverged
runs count there and are also counted apart); the run-averaged evaluation at steps 25, 50 and 100;
the thesis' selection score (the mean over runs of each run's mean evaluation, a diverged run
scoring -inf, aectl/reports/selection.py) with its standard error; and the first step at which the
run-averaged curve reaches 1.3 ("-" if it never does). ``--runs-csv`` writes one row per run.
A sweep of one setting per variant (Table A.1's) is read whole; ``--best`` reads a sweep of grids
at each variant's best setting, as `aectl best-params` chooses it; ``--by expert_lr`` gives a row
per variant and value of that parameter (a grid over one parameter, read setting by setting).
Everything is read through aectl.api, read-only.
"""

from __future__ import annotations

import _standalone  # noqa: F401  (imports the project's packages, not this folder's files)

import argparse
import sys

import numpy as np
import pandas as pd

import aectl.api as api
from aectl.db import DatabaseError
from aectl.reports.selection import run_scores

GLOBAL, LOCAL = 1.4, 0.9
STEPS = (25, 50, 100)
REACH = 1.3


def outcome(final: float, diverged: bool) -> str:
    if diverged or not np.isfinite(final):
        return "elsewhere"
    return "global" if final >= GLOBAL else "local" if final >= LOCAL else "elsewhere"


def first_step_at(curve: pd.Series, level: float) -> float:
    """The first step (the curve's index) whose value is at least ``level``; NaN if none is."""
    reached = curve[curve >= level]
    return float(reached.index[0]) if len(reached) else float("nan")


def per_run(runs: pd.DataFrame, curves: pd.DataFrame) -> pd.DataFrame:
    """One row per run: label, seed, final, score, outcome, the evaluation at STEPS, first step >= REACH."""
    table = runs[["label", "seed", "final", "score", "diverged"]].copy()
    table["score"] = run_scores(runs)
    table["outcome"] = [outcome(f, d) for f, d in zip(table["final"], table["diverged"])]
    by_run = curves.pivot_table(index=["label", "seed"], columns="step", values="mean")
    for step in STEPS:
        table[f"eval_{step}"] = [by_run.at[run, step] if run in by_run.index and step in by_run.columns
                                 else np.nan for run in zip(table["label"], table["seed"])]
    table[f"first_step_{REACH}"] = [first_step_at(by_run.loc[run].dropna(), REACH) if run in by_run.index
                                    else np.nan for run in zip(table["label"], table["seed"])]
    return table.sort_values(["label", "seed"]).reset_index(drop=True)


def summary(runs: pd.DataFrame, curves: pd.DataFrame) -> pd.DataFrame:
    """One row per variant, in the columns the module's docstring describes."""
    table = per_run(runs, curves)
    rows = []
    for label, group in table.groupby("label", sort=True):
        averaged = curves[curves["label"] == label].groupby("step")["mean"].mean()
        scores = group["score"].to_numpy(dtype=float)
        finite = np.isfinite(scores).all()
        n = len(group)
        rows.append({
            "variant": label, "runs": n,
            "global": (group["outcome"] == "global").mean(),
            "local": (group["outcome"] == "local").mean(),
            "elsewhere": (group["outcome"] == "elsewhere").mean(),
            "diverged": int(group["diverged"].sum()),
            **{f"eval@{s}": averaged.get(s, np.nan) for s in STEPS},
            "score": scores.mean() if finite else -np.inf,
            "se": scores.std(ddof=1) / np.sqrt(n) if finite and n > 1 else np.nan,
            f"steps to {REACH}": first_step_at(averaged, REACH),
        })
    return pd.DataFrame(rows)


def split_by(runs: pd.DataFrame, curves: pd.DataFrame, param: str) -> tuple[pd.DataFrame, pd.DataFrame]:
    """Each run's label extended by its value of ``param`` ("PICNN, expert_lr 0.05"), in runs and curves."""
    runs = runs.copy()
    runs["label"] = [f"{label}, {param} {value:g}" if isinstance(value, float)
                     else f"{label}, {param} {value}"
                     for label, value in zip(runs["label"], runs[param])]
    curves = curves.copy()
    curves["label"] = curves["job_id"].map(dict(zip(runs["job_id"], runs["label"])))
    return runs, curves[curves["label"].notna()]


def markdown(table: pd.DataFrame) -> str:
    header = ["variant", "runs", "final >= 1.4", "0.9-1.4 (local)", "elsewhere", "diverged",
              *(f"eval @ {s}" for s in STEPS), "score ± SE", f"steps to {REACH}"]
    lines = ["| " + " | ".join(header) + " |", "|:---|" + "---:|" * (len(header) - 1)]
    for row in table.to_dict("records"):
        reach = row[f"steps to {REACH}"]
        cells = [row["variant"], str(row["runs"]),
                 *(f"{row[k]:.2f}" for k in ("global", "local", "elsewhere")),
                 str(row["diverged"]), *(f"{row[f'eval@{s}']:.2f}" for s in STEPS),
                 f"{row['score']:.3f} ± {row['se']:.3f}", "-" if not np.isfinite(reach) else f"{reach:.0f}"]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--db", required=True, help="database URL, e.g. sqlite:///after.db")
    parser.add_argument("--sweep", default=None, help="only this sweep's runs")
    parser.add_argument("--format", choices=("md", "csv"), default="md")
    parser.add_argument("--runs-csv", default=None, help="also write one row per run to this file")
    parser.add_argument("--seeds", type=int, default=None,
                        help="only seeds 0 .. SEEDS-1 (to compare databases on the same seeds)")
    choice = parser.add_mutually_exclusive_group()
    choice.add_argument("--best", action="store_true",
                        help="only each variant's best setting (aectl best-params' choice)")
    choice.add_argument("--by", metavar="PARAM", default=None,
                        help="a row per variant and value of this parameter, e.g. expert_lr")
    args = parser.parse_args(argv)
    try:
        runs = api.runs(args.db, sweep=args.sweep, env="Bimodal")
        curves = api.curves(args.db, sweep=args.sweep, env="Bimodal")
        if args.best:
            best = set(api.best_settings(args.db, sweep=args.sweep, env="Bimodal")[["label", "config_id"]]
                       .itertuples(index=False, name=None))
            runs = runs[[key in best for key in zip(runs["label"], runs["config_id"])]]
            curves = curves[curves["job_id"].isin(runs["job_id"])]
    except (api.ReportError, DatabaseError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    if args.seeds is not None:
        runs, curves = runs[runs["seed"] < args.seeds], curves[curves["seed"] < args.seeds]
    if runs.empty:
        print("error: no finished Bimodal runs in this selection", file=sys.stderr)
        return 2
    if args.by is not None:
        if args.by not in runs.columns:
            print(f"error: no run has a parameter {args.by!r}", file=sys.stderr)
            return 2
        runs, curves = split_by(runs, curves, args.by)
    table = summary(runs, curves)
    print(markdown(table) if args.format == "md" else table.to_csv(index=False, float_format="%.6g"),
          end="\n")
    if args.runs_csv:
        per_run(runs, curves).to_csv(args.runs_csv, index=False, float_format="%.6g")
    return 0


if __name__ == "__main__":
    sys.exit(main())
