"""How well each variant learned, in returns with standard errors, from an aectl database.

    python benchmarks/learning_table.py --db sqlite:///pendulum.db --env Pendulum
        [--sweep NAME] [--at 2500 5000] [--format md|csv] [--runs-csv runs.csv]
        [--earlier-runs earlier.csv]

Per variant (label) of one environment: the number of runs (and how many diverged); the final
evaluation (the mean return of the last evaluation point); the end of the smoothed curve (the
mean of each run's last 10 evaluation points, what the last point of a thesis figure smoothed
by a moving average of 10 shows); the selection score (the mean over all evaluation points,
aectl/reports/selection.py, a diverged run scoring -inf); and the evaluation at the steps given
by ``--at``. Each is the mean over runs ± its standard error (ddof 1). ``--runs-csv`` writes one
row per run. ``--earlier-runs`` adds the rows of such a file, written from another database (runs
of the same sweep made elsewhere), to the database's; a (label, seed) in both is an error.
Everything is read through aectl.api, read-only.
"""

from __future__ import annotations

import _standalone  # noqa: F401  (imports the project's packages, not this folder's files)

import argparse
import io
import sys

import numpy as np
import pandas as pd

import aectl.api as api
from aectl.db import DatabaseError
from aectl.reports.selection import run_scores
from aectl.reports.tables import Table, format_score, render

SMOOTHING = 10  # the thesis' moving-average window for Pendulum and the MuJoCo robots


def per_run(runs: pd.DataFrame, curves: pd.DataFrame, at: list[int]) -> pd.DataFrame:
    """One row per run: label, seed, diverged, final, end (mean of the last SMOOTHING points), score,
    and the evaluation at each step of ``at`` (NaN where a run has no evaluation there)."""
    table = runs[["label", "seed", "diverged", "final"]].copy()
    table["score"] = run_scores(runs)
    by_run = curves.pivot_table(index=["label", "seed"], columns="step", values="mean").sort_index(axis=1)
    keys = list(zip(table["label"], table["seed"]))
    table["end"] = [by_run.loc[key].dropna().iloc[-SMOOTHING:].mean() if key in by_run.index else np.nan
                    for key in keys]
    for step in at:
        table[f"eval_{step}"] = [by_run.at[key, step] if key in by_run.index and step in by_run.columns
                                 else np.nan for key in keys]
    return table.sort_values(["label", "seed"]).reset_index(drop=True)


def mean_se(values: pd.Series) -> tuple[float, float]:
    values = values.to_numpy(dtype=float)
    if len(values) == 0 or not np.isfinite(values).all():
        return (-np.inf if len(values) else np.nan), np.nan
    se = values.std(ddof=1) / np.sqrt(len(values)) if len(values) > 1 else np.nan
    return float(values.mean()), float(se)


def summary(table: pd.DataFrame, at: list[int]) -> pd.DataFrame:
    """One row per variant: runs, diverged, and mean and SE of each per-run column."""
    rows = []
    columns = ["final", "end", "score", *(f"eval_{s}" for s in at)]
    for label, group in table.groupby("label", sort=True):
        row: dict = {"variant": label, "runs": len(group), "diverged": int(group["diverged"].sum())}
        for column in columns:
            row[column], row[f"{column}_se"] = mean_se(group[column])
        rows.append(row)
    return pd.DataFrame(rows)


def markdown(table: pd.DataFrame, at: list[int], env: str) -> str:
    """The summary as a Markdown table, best end of curve first, in the reports' number format."""
    columns = [*(f"eval_{s}" for s in at), "final", "end", "score"]
    names = {"final": "final evaluation", "end": f"mean of last {SMOOTHING} evaluations",
             "score": "mean of all evaluations", **{f"eval_{s}": f"evaluation at {s:,}" for s in at}}
    rows = [[row["variant"], str(row["runs"]), str(row["diverged"]),
             *(format_score(row[c], row[f"{c}_se"]) for c in columns)]
            for row in table.sort_values("end", ascending=False).to_dict("records")]
    header = ["variant", "runs", "diverged", *(names[c] for c in columns)]
    out = io.StringIO()
    render([Table(f"{env}: returns per variant (mean over runs ± standard error)", header, rows, records=[])],
           "md", out)
    return out.getvalue()


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--db", required=True, help="database URL, e.g. sqlite:///pendulum.db")
    parser.add_argument("--env", required=True, help="the environment, e.g. Pendulum or HalfCheetah")
    parser.add_argument("--sweep", default=None, help="only this sweep's runs")
    parser.add_argument("--at", type=int, nargs="*", default=[], metavar="STEP",
                        help="also the evaluation at these training steps")
    parser.add_argument("--format", choices=("md", "csv"), default="md")
    parser.add_argument("--runs-csv", default=None, help="also write one row per run to this file")
    parser.add_argument("--earlier-runs", default=None, metavar="CSV",
                        help="add the runs of a --runs-csv file written from another database")
    args = parser.parse_args(argv)
    try:
        runs = api.runs(args.db, sweep=args.sweep, env=args.env)
        curves = api.curves(args.db, sweep=args.sweep, env=args.env)
    except (api.ReportError, DatabaseError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    if runs.empty:
        print(f"error: no finished {args.env} runs in this selection", file=sys.stderr)
        return 2
    table = per_run(runs, curves, args.at)
    if args.earlier_runs:
        earlier = pd.read_csv(args.earlier_runs)
        twice = set(zip(earlier["label"], earlier["seed"])) & set(zip(table["label"], table["seed"]))
        if twice:
            print(f"error: runs in both the database and {args.earlier_runs}: {sorted(twice)}",
                  file=sys.stderr)
            return 2
        table = (pd.concat([earlier[table.columns], table]).sort_values(["label", "seed"])
                 .reset_index(drop=True))
    result = summary(table, args.at)
    if args.format == "md":
        print(markdown(result, args.at, args.env), end="")
    else:
        print(result.to_csv(index=False, float_format="%.6g"), end="")
    if args.runs_csv:
        table.to_csv(args.runs_csv, index=False, float_format="%.6g")
    return 0


if __name__ == "__main__":
    sys.exit(main())
