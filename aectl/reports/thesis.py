"""The study's own best settings (Appendix A, Tables A.1 to A.5) beside ours: `best-params --compare`.

The tables ship as data (``aectl/data/thesis_best_params.csv``); ``aectl/data/thesis.toml`` says
which of our labels name which row and which grids the study swept. A variant is compared with the
row of its environment whose algorithm is its label (or an alias of it) *and* whose agent is the
variant's agent.

Agreement of one parameter, in steps of the grid the study swept (joined with the values the
variant swept, so a coarser grid still has neighbours):

    exact       our best value is the study's
    one step    our best value is the study's neighbour in that grid
    different   further away (or, for a parameter without a grid, not equal)
    missing     the study names a value and our variant has none

A row's agreement is the worst of its parameters'.
"""

from __future__ import annotations

import csv
import dataclasses
import functools
import math
import tomllib
from pathlib import Path
from typing import Any

import pandas as pd

from aectl.reports.data import VARIANT_KEYS, Study
from aectl.reports.selection import ACTOR_LR, Variant
from aectl.reports.tables import MISSING, Table, _plain, _value_lr_name, format_runs, format_sci, format_score, format_value

DATA_DIR = Path(__file__).resolve().parent.parent / "data"
TABLE_FILE = DATA_DIR / "thesis_best_params.csv"
MAPPING_FILE = DATA_DIR / "thesis.toml"

LEVELS = ("exact", "one step", "different", "missing")
MARKS = {"exact": "✓", "one step": "≈", "different": "✗", "missing": "✗"}
LEGEND = "✓ the study's value, ≈ one grid step away, ✗ further"


@dataclasses.dataclass(frozen=True)
class ThesisRow:
    table: str
    env: str
    algorithm: str
    agent: str
    actor_lr: float | None
    value_lr: float | None
    others: tuple[tuple[str, float], ...]
    order: int                   # position in its table

    def others_text(self, names: dict[str, str]) -> str:
        return ", ".join(f"{names.get(k, k.replace('_', ' '))} ({format_value(v)})" for k, v in self.others) or MISSING


@functools.lru_cache(maxsize=1)
def thesis_rows() -> tuple[ThesisRow, ...]:
    rows = []
    with TABLE_FILE.open(newline="", encoding="utf-8") as handle:
        for i, record in enumerate(csv.DictReader(handle)):
            others = []
            for item in filter(None, (record["others"] or "").split(";")):
                key, _, value = item.partition("=")
                others.append((key.strip(), float(value)))
            rows.append(ThesisRow(record["table"], record["env"], record["algorithm"], record["agent"],
                                  _number(record["actor_lr"]), _number(record["value_lr"]), tuple(others), i))
    return tuple(rows)


@functools.lru_cache(maxsize=1)
def mapping() -> dict[str, Any]:
    return tomllib.loads(MAPPING_FILE.read_text(encoding="utf-8"))


def _number(text: str | None) -> float | None:
    text = (text or "").strip()
    return float(text) if text and text != "-" else None


def _normal(label: str) -> str:
    return " ".join(label.lower().split())


def row_for(env: str, label: str, agent: str) -> ThesisRow | None:
    """The study's row for our variant, or None when the study has no such row."""
    aliases = {_normal(k): v for k, v in mapping().get("aliases", {}).items()}
    wanted = {_normal(label), _normal(aliases.get(_normal(label), label))}
    for row in thesis_rows():
        if row.env == env and row.agent == agent and _normal(row.algorithm) in wanted:
            return row
    return None


def table_of(env: str) -> str | None:
    return next((row.table for row in thesis_rows() if row.env == env), None)


# -- agreement ------------------------------------------------------------------------------------
def grid_steps(ours: float | None, theirs: float | None, grid: list[float]) -> int | None:
    """How many grid positions apart two values are (None when either is missing)."""
    if ours is None or theirs is None or not _finite(ours) or not _finite(theirs):
        return None
    if math.isclose(ours, theirs, rel_tol=1e-9, abs_tol=0.0):
        return 0
    values: list[float] = []
    for value in sorted([*grid, ours, theirs]):
        if not values or not math.isclose(value, values[-1], rel_tol=1e-9):
            values.append(value)
    position = {v: i for i, v in enumerate(values)}

    def index(x: float) -> int:
        return next(i for v, i in position.items() if math.isclose(v, x, rel_tol=1e-9))

    return abs(index(ours) - index(theirs))


def agreement(ours: Any, theirs: float | None, grid: list[float] | None) -> tuple[str | None, int | None]:
    """(level, steps) for one parameter; (None, None) when the study names no value."""
    if theirs is None:
        return None, None
    if ours is None or not _finite(ours):
        return "missing", None
    if not grid:
        same = math.isclose(float(ours), theirs, rel_tol=1e-9)
        return ("exact" if same else "different"), (0 if same else None)
    steps = grid_steps(float(ours), theirs, grid)
    return ("exact" if steps == 0 else "one step" if steps == 1 else "different"), steps


def worst(levels: list[str | None]) -> str | None:
    present = [level for level in levels if level is not None]
    return max(present, key=LEVELS.index) if present else None


def _finite(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def _grid(env: str, name: str, variant_values: list[Any]) -> list[float]:
    grids = mapping().get("grids", {})
    base = grids.get(env, {}).get(name) or grids.get("all", {}).get(name) or []
    return [float(v) for v in [*base, *variant_values] if _finite(v)]


def _mark(value_text: str, level: str | None) -> str:
    return f"{value_text} {MARKS[level]}" if level and value_text != MISSING else value_text


# -- the table ------------------------------------------------------------------------------------
def compare_table(study: Study, chosen: list[Variant], best: pd.DataFrame) -> tuple[Table, list[str]]:
    """Our best settings beside the study's, one row per variant; and notes (what is not compared)."""
    names = mapping().get("names", {})
    best = best.set_index(VARIANT_KEYS)
    values_of: dict[tuple, dict[str, list]] = {}
    for key, group in study.members.groupby(VARIANT_KEYS, sort=False):
        swept: dict[str, list] = {}
        for config_id in group["config_id"].unique():
            for name, value in study.params[config_id].items():
                swept.setdefault(name, []).append(value)
        values_of[key] = swept

    many_envs = len({v.env for v in chosen}) > 1
    columns = (["Env"] if many_envs else []) + [
        "Algorithm (study)", "Variant (ours)", "Actor LR: study", "ours", "Expert/Critic LR: study", "ours",
        "Others: study", "ours", "Agreement", "Score ± SE", "Runs"]
    # Presets share experiments (Actor-Expert on Bimodal is in four of them): a variant whose label,
    # configurations and runs equal an earlier one's is the same result, shown once.
    entries, seen, shared = [], {}, {}
    planned = study.members.groupby(VARIANT_KEYS, sort=False)
    settings = {key: frozenset(zip(group["config_id"], group["planned"])) for key, group in planned}
    for variant in chosen:
        if variant.key not in best.index:
            continue
        thesis = row_for(variant.env, variant.label, variant.agent)
        same = seen.setdefault((variant.env, thesis.algorithm if thesis else variant.label,
                                settings[variant.key]), variant)
        if same is not variant:
            also = variant.sweep if variant.label == same.label else f"{variant.label} in {variant.sweep}"
            shared.setdefault(same.key, []).append(also)
            continue
        entries.append((variant, best.loc[variant.key], thesis))
    entries = [(dataclasses.replace(v, name=v.label) if v.key in shared else v, row, thesis)
               for v, row, thesis in entries]
    env_order = {env: i for i, env in enumerate(dict.fromkeys(r.env for r in thesis_rows()))}
    entries.sort(key=lambda e: (env_order.get(e[0].env, len(env_order)), e[0].env,
                                e[2].order if e[2] else 10_000, e[0].name))

    rows, records, counts = [], [], {level: 0 for level in LEVELS}
    for variant, setting, thesis in entries:
        params = study.params[setting["config_id"]]
        swept_values = values_of.get(variant.key, {})
        value_lr = _value_lr_name(params, variant.swept)
        ours_actor = params.get(ACTOR_LR)
        ours_value = params.get(value_lr) if value_lr else None
        actor_level, actor_steps = agreement(ours_actor, thesis.actor_lr if thesis else None,
                                             _grid(variant.env, "actor_lr", swept_values.get(ACTOR_LR, [])))
        value_level, value_steps = agreement(ours_value, thesis.value_lr if thesis else None,
                                             _grid(variant.env, "value_lr", swept_values.get(value_lr, [])))
        other_levels, other_cells, other_records = [], [], {}
        compared = [k for k, _ in thesis.others] if thesis else []
        shown = compared + [p for p in variant.swept if p not in compared and p != ACTOR_LR and p != value_lr]
        for name in shown:
            theirs = dict(thesis.others).get(name) if thesis else None
            # a parameter neither swept here nor by the study (control points, say) has no grid:
            # it agrees or it does not
            grid = _grid(variant.env, name, swept_values.get(name, [])) if name in variant.swept else \
                _grid(variant.env, name, [])
            level, _ = agreement(params.get(name), theirs, grid)
            other_levels.append(level)
            other_cells.append(_mark(f"{names.get(name, name.replace('_', ' '))} ({format_value(params.get(name))})", level))
            other_records[f"{name}"] = params.get(name)
            other_records[f"thesis_{name}"] = theirs
            other_records[f"{name}_agreement"] = level
        overall = worst([actor_level, value_level, *other_levels]) if thesis else None
        if overall:
            counts[overall] += 1
        rows.append(([variant.env] if many_envs else []) + [
            thesis.algorithm if thesis else MISSING,
            variant.name,
            format_sci(thesis.actor_lr) if thesis and thesis.actor_lr is not None else MISSING,
            _mark(format_sci(ours_actor) if ours_actor is not None else MISSING, actor_level),
            format_sci(thesis.value_lr) if thesis and thesis.value_lr is not None else MISSING,
            _mark(format_sci(ours_value) if ours_value is not None else MISSING, value_level),
            thesis.others_text(names) if thesis else MISSING,
            ", ".join(other_cells) or MISSING,
            overall or "no row in the study",
            format_score(setting["score"], setting["se"]),
            format_runs(int(setting["runs"]), int(setting["planned"])),
        ])
        record = {"env": variant.env, "table": thesis.table if thesis else None,
                  "algorithm": thesis.algorithm if thesis else None, "sweep": variant.sweep,
                  "label": variant.label, "agent": variant.agent, "config_id": setting["config_id"],
                  "thesis_actor_lr": thesis.actor_lr if thesis else None, "actor_lr": ours_actor,
                  "actor_lr_agreement": actor_level, "actor_lr_steps": actor_steps,
                  "thesis_value_lr": thesis.value_lr if thesis else None, "value_lr": ours_value,
                  "value_lr_param": value_lr, "value_lr_agreement": value_level, "value_lr_steps": value_steps,
                  **other_records, "agreement": overall, "score": setting["score"], "se": setting["se"],
                  "runs": int(setting["runs"]), "planned_runs": int(setting["planned"]),
                  "scale": study.scale_text([variant.sweep])}
        records.append({k: _plain(v) for k, v in record.items()})

    envs = list(dict.fromkeys(v.env for v, _, _ in entries))
    tables = ", ".join(f"Table {table_of(env)} ({env})" if table_of(env) else f"{env} (no table in the study)"
                       for env in envs)
    scale = study.scale_of(v for v, _, _ in entries)
    title = f"Best settings beside the study's {tables}; ours at {scale}. {LEGEND}"
    compared = sum(counts.values())
    notes = [f"agreement over {compared} variants with a row in the study: {counts['exact']} exact, "
             f"{counts['one step']} within one grid step, {counts['different']} further"
             + (f", {counts['missing']} missing a value" if counts["missing"] else "")]
    repeated = [f"{v.label} ({v.env}, {v.sweep}; also {', '.join(shared[v.key])})" for v, _, _ in entries
                if v.key in shared]
    if repeated:
        notes.append("the same settings and runs in several sweeps, shown once: " + "; ".join(repeated))
    matched = {(e[2].env, e[2].algorithm) for e in entries if e[2]}
    for env in envs:
        unmatched = [r.algorithm for r in thesis_rows() if r.env == env and (env, r.algorithm) not in matched]
        if unmatched:
            notes.append(f"rows of Table {table_of(env)} ({env}) with no variant here: {', '.join(unmatched)}")
    table = Table(title, columns, rows, records, text_columns=columns.index("Actor LR: study"), notes=notes)
    return table, notes
