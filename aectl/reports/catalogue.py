"""The study's figures as data (``aectl/data/figures.toml``) and how to draw one from the database.

    figures()            every figure of the catalogue, checked once
    find_variants(...)   which sweep holds each series of a figure, in each of its panels
    draw_figure(...)     the figure, the tables of what it drew, and what is missing

A series is looked for in the sweeps made from its presets (the sweep's recorded source, so a sweep
created under another ``--name`` or at a reduced scale is found), in a sweep named like one of its
presets, or, failing those, in a sweep whose preset includes one of them (``thesis``, the whole
study, or ``bimodal-chapter``). ``--sweep`` restricts the search
to the sweeps named. When several sweeps are equally good candidates the figure refuses to guess.

A figure is complete when every series has a variant in every panel and every setting of those
variants has all the runs its sweep asks for. An incomplete figure is refused with one line saying
what is missing, unless the caller allows a partial one (then the same line is a warning).
"""

from __future__ import annotations

import dataclasses
import functools
import tomllib
from pathlib import Path
from typing import Any

import pandas as pd
from sqlalchemy import select
from sqlalchemy.engine import Engine

from aectl.db import Config, Sweep, SweepMember
from aectl.reports.data import (VARIANT_KEYS, ReportError, Selection, Study, describe_scale, json_object, load_curves,
                                load_study)
from aectl.reports.uncertainty import Interval

CATALOGUE_FILE = Path(__file__).resolve().parent.parent / "data" / "figures.toml"
KINDS = ("curves", "sensitivity")
STYLES = {"solid": "-", "dotted": ":", "dashed": "--"}


@dataclasses.dataclass(frozen=True)
class Series:
    labels: tuple[str, ...]        # alternatives: the first one found is drawn
    name: str                      # what the legend says
    presets: tuple[str, ...]
    style: str = "solid"


@dataclasses.dataclass(frozen=True)
class FigureSpec:
    id: str
    kind: str
    title: str
    caption: str
    envs: tuple[str, ...]
    series: tuple[Series, ...]
    params: tuple[str, ...] = ()

    @property
    def presets(self) -> tuple[str, ...]:
        return tuple(dict.fromkeys(p for s in self.series for p in s.presets))


class CatalogueError(ValueError):
    """The figure catalogue itself is malformed (a packaging mistake, not a user's)."""


@functools.lru_cache(maxsize=1)
def figures() -> dict[str, FigureSpec]:
    document = tomllib.loads(CATALOGUE_FILE.read_text(encoding="utf-8"))
    found = {}
    for figure_id, raw in document.get("figures", {}).items():
        where = f"{CATALOGUE_FILE.name}: figures.{figure_id}"
        kind = raw.get("kind")
        if kind not in KINDS:
            raise CatalogueError(f"{where}.kind must be one of {', '.join(KINDS)}")
        presets = tuple(raw.get("presets", []))
        series = []
        for i, entry in enumerate(raw.get("series", [])):
            labels = entry["label"] if isinstance(entry["label"], list) else [entry["label"]]
            style = entry.get("style", "solid")
            if style not in STYLES:
                raise CatalogueError(f"{where}.series[{i}].style must be one of {', '.join(STYLES)}")
            series.append(Series(tuple(labels), entry.get("name", labels[0]),
                                 tuple(entry.get("presets", presets)), style))
        if not series or not raw.get("envs"):
            raise CatalogueError(f"{where}: needs envs and series")
        params = tuple(raw.get("params", ()))
        if kind == "sensitivity" and not params:
            raise CatalogueError(f"{where}: a sensitivity figure needs params")
        found[figure_id] = FigureSpec(figure_id, kind, raw.get("title", ""), raw.get("caption", ""),
                                      tuple(raw["envs"]), tuple(series), params)
    return found


def get_figure(figure_id: str) -> FigureSpec:
    catalogue = figures()
    if figure_id not in catalogue:
        raise ReportError(f"no figure {figure_id!r} in the catalogue; figures: {', '.join(catalogue)}")
    return catalogue[figure_id]


# -- finding the series in the database -----------------------------------------------------------
@dataclasses.dataclass
class Found:
    """Where each (panel env, series) lives, and what could not be found."""

    variants: dict[tuple[str, int], tuple[str, str, str]]   # (env, series index) -> (sweep, env, label)
    missing: list[str]
    scales: dict[str, dict]                                  # sweep -> scale


def find_variants(engine: Engine, figure: FigureSpec, sweeps: tuple[str, ...] = ()) -> Found:
    with engine.connect() as conn:
        sweep_rows = conn.execute(select(Sweep.name, Sweep.source, Sweep.scale, Sweep.spec)).all()
        held = conn.execute(select(Sweep.name, Config.env, SweepMember.label).distinct()
                            .select_from(SweepMember).join(Sweep, Sweep.id == SweepMember.sweep_id)
                            .join(Config, Config.id == SweepMember.config_id)
                            .where(SweepMember.label.in_([l for s in figure.series for l in s.labels]),
                                   Config.env.in_(list(figure.envs)))).all()
    known = {name for name, *_ in sweep_rows}
    unknown = [name for name in sweeps if name not in known]
    if unknown:
        raise ReportError(f"no sweep named {', '.join(map(repr, unknown))}; known: {', '.join(sorted(known)) or 'none'}")
    # A sweep answers for a preset it was made from or is named like, and, after those, for the
    # presets it includes (a sweep made from `thesis` answers for every preset of the study).
    origins = {name: ({src or "", name}, set(_included(spec))) for name, src, _, spec in sweep_rows}
    scales = {name: json_object(scale) for name, _, scale, _ in sweep_rows}
    holders: dict[tuple[str, str], list[str]] = {}
    for name, env, label in held:
        holders.setdefault((env, label), []).append(name)

    variants, missing = {}, []
    for env in figure.envs:
        for index, series in enumerate(figure.series):
            choice, problem = _choose(series, env, holders, origins, sweeps)
            if choice is not None:
                variants[(env, index)] = choice
            else:
                missing.append(problem)
    return Found(variants, missing, scales)


def _choose(series: Series, env: str, holders, origins, restrict) -> tuple[tuple | None, str]:
    """The best candidate sweep for a series in one panel, or (None, why not)."""
    ranked = []
    for alternative, label in enumerate(series.labels):
        for sweep in holders.get((env, label), []):
            if restrict:
                rank = 0 if sweep in restrict else None
            else:
                rank = _preset_rank(series.presets, *origins.get(sweep, (set(), set())))
            if rank is not None:
                ranked.append(((rank, alternative), sweep, label))
    if not ranked:
        where = f"the sweeps {', '.join(restrict)}" if restrict else \
            f"any sweep made from {', '.join(series.presets) or 'its presets'}"
        return None, f"{series.name} ({env}): not in {where}"
    ranked.sort()
    best = [r for r in ranked if r[0] == ranked[0][0]]
    if len({sweep for _, sweep, _ in best}) > 1:
        return None, (f"{series.name} ({env}): held by several sweeps ({', '.join(sorted(s for _, s, _ in best))}); "
                      "choose with --sweep")
    _, sweep, label = best[0]
    return (sweep, env, label), ""


def _preset_rank(presets: tuple[str, ...], made_from: set[str], includes: set[str]) -> int | None:
    """How well a sweep answers for a series' presets (lower is better), None when it does not."""
    ranks = [i for i, preset in enumerate(presets) if preset in made_from] + \
            [len(presets) + i for i, preset in enumerate(presets) if preset in includes]
    return min(ranks, default=None)


def _included(spec_text: str | None) -> list[str]:
    """The presets or files a stored sweep definition names in its ``include`` list."""
    include = json_object(spec_text).get("include", [])
    return [name for name in include if isinstance(name, str)] if isinstance(include, list) else []


# -- drawing ---------------------------------------------------------------------------------------
@dataclasses.dataclass
class DrawnFigure:
    spec: FigureSpec
    figure: Any                 # matplotlib Figure
    tables: list                # tables.Table: what was drawn, with its numbers
    missing: list[str]          # what the figure lacks (empty when complete)
    warnings: list[str]         # everything else worth saying (e.g. a series that does not sweep a parameter)
    scale: str


def draw_figure(engine: Engine, figure_id: str, *, sweeps: tuple[str, ...] = (), allow_partial: bool = False,
                interval: Interval | None = None, reduce: str = "best") -> DrawnFigure:
    from aectl.reports import figures as drawing
    from aectl.reports import tables
    from aectl.reports.curves import default_per_run_lines, default_window, learning_curve
    from aectl.reports.selection import best_settings, sensitivity, setting_scores, shortfalls, variants

    spec = get_figure(figure_id)
    interval = interval or Interval()
    found = find_variants(engine, spec, sweeps)
    missing = list(found.missing)
    keys = sorted(set(found.variants.values()))
    study = None
    if keys:
        try:
            study = load_study(engine, Selection(labels=tuple(sorted({k[2] for k in keys}))))
        except ReportError:
            study = None
    if study is not None:
        study = _restrict(study, set(keys))
        scores = setting_scores(study)
        all_variants = {v.key: v for v in variants(study)}
        scored = set(map(tuple, scores.loc[scores["runs"] > 0, VARIANT_KEYS].to_numpy()))
    else:
        scores, all_variants, scored = None, {}, set()

    chosen, styles = [], {}
    for (env, index), key in sorted(found.variants.items(), key=lambda kv: (spec.envs.index(kv[0][0]), kv[0][1])):
        series = spec.series[index]
        if key not in scored:
            missing.append(f"{series.name} ({env}, sweep {key[0]}): no finished runs")
            continue
        variant = dataclasses.replace(all_variants[key], name=series.name)
        chosen.append(variant)
        styles[variant.key] = STYLES[series.style]
    if scores is not None and chosen:
        drawn_keys = pd.MultiIndex.from_frame(scores[VARIANT_KEYS]).isin([v.key for v in chosen])
        missing += shortfalls(scores[drawn_keys], {v.key: v.name for v in chosen})

    used = sorted({v.sweep for v in chosen})
    scale = "; ".join(sorted({describe_scale(found.scales.get(s, {})) for s in used})) or "nothing run"
    if missing and not allow_partial:
        raise ReportError(f"figure {spec.id} is incomplete: {'; '.join(missing)}; run the missing jobs "
                          "(aectl status) or draw what exists with --allow-partial")
    if not chosen:
        raise ReportError(f"figure {spec.id}: nothing to draw; {'; '.join(missing)}")

    title = f"Figure {spec.id}: {spec.title} ({scale}{', partial' if missing else ''})"
    warnings: list[str] = []
    if spec.kind == "curves":
        best = best_settings(scores).set_index(VARIANT_KEYS)
        wanted = study.runs.merge(best.reset_index()[VARIANT_KEYS + ["config_id"]])
        evaluations = load_curves(engine, wanted["job_id"])
        drawn, curves = [], []
        for variant in chosen:
            row = best.loc[variant.key]
            mine = wanted[(wanted["sweep"] == variant.sweep) & (wanted["env"] == variant.env)
                          & (wanted["label"] == variant.label)]
            window = default_window(variant.env)
            curve = learning_curve(evaluations, dict(zip(mine["job_id"], mine["seed"])), window,
                                   diverged=int(row["diverged"]), interval=interval,
                                   name="/".join(variant.key) + f"/{row['config_id']}")
            if len(curve.steps) == 0:
                warnings.append(f"{variant.name} ({variant.env}): fewer evaluations than the smoothing window "
                                f"{window}; nothing to draw")
            drawn.append((variant, row, window))
            curves.append((variant, curve))
        per_run = {env: default_per_run_lines(env) for env in spec.envs}
        figure = drawing.curves_figure(curves, per_run, styles=styles, title=title,
                                       envs=[e for e in spec.envs if any(v.env == e for v in chosen)])
        made = [tables.curves_table(study, drawn)]
    else:
        pieces = []
        for param in spec.params:
            try:
                pieces.append(sensitivity(study, scores, chosen, param, reduce=reduce, interval=interval))
            except ReportError as error:
                warnings.append(str(error))
                continue
            drawn_keys = set(map(tuple, pieces[-1][VARIANT_KEYS].to_numpy()))
            warnings += [f"{v.name} ({v.env}) does not sweep {param}; not on that panel"
                         for v in chosen if v.key not in drawn_keys]
        if not pieces:
            raise ReportError(f"figure {spec.id}: no series sweeps {', '.join(spec.params)}")
        sens = pd.concat(pieces, ignore_index=True)
        figure = drawing.sensitivity_figure(sens, chosen, styles=styles, title=title)
        made = tables.sensitivity_tables(sens, chosen, interval, reduce, scale)
    return DrawnFigure(spec, figure, made, missing, warnings, scale)


def _restrict(study: Study, keys: set[tuple[str, str, str]]) -> Study:
    """The study cut down to the given variants (load_study selects by label only)."""
    def keep(frame: pd.DataFrame) -> pd.DataFrame:
        index = pd.MultiIndex.from_frame(frame[VARIANT_KEYS])
        return frame[index.isin(list(keys))].reset_index(drop=True)

    return dataclasses.replace(study, members=keep(study.members), runs=keep(study.runs))
