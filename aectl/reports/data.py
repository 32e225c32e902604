"""Loading what reports need into DataFrames, with as few and as narrow queries as possible.

A whole chapter is tens of thousands of runs with ~150 evaluations each, so:
  * memberships (which config belongs to which variant) come in one query, and each config's JSON
    is parsed once, however many runs it has;
  * run summaries (score, divergence) come in one query joining results, jobs, sweep_members,
    sweeps and configs, with only jobs in state 'done' and only the seeds a membership owns;
  * evaluation curves are read only for the runs a figure draws, selected by job id in SQL.

A *variant* is (sweep, env, label): the label comes from the sweep's membership rows.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
from typing import Any, Iterable, Iterator

import pandas as pd
from sqlalchemy import and_, select
from sqlalchemy.engine import Engine
from sqlalchemy.sql.expression import ColumnElement

from aectl.config import GROUP_WIDTH
from aectl.db import Config, DatabaseError, Evaluation, Job, Result, Sweep, SweepMember
from aectl.queue import open_queue

VARIANT_KEYS = ["sweep", "env", "label"]
SETTING_KEYS = VARIANT_KEYS + ["config_id"]

# SQLite caps the number of bound parameters per statement; stay far below every version's cap.
_IN_CHUNK = 500


class ReportError(ValueError):
    """A report that cannot be made from what the user asked: no such sweep, no finished runs..."""


@dataclasses.dataclass(frozen=True)
class Selection:
    """Which variants a report covers; None (or empty) means all.

    ``sweep`` is one sweep name or several (a tuple): reports draw and tabulate several sweeps at once.
    """

    sweep: str | tuple[str, ...] | None = None
    env: str | None = None
    labels: tuple[str, ...] = ()

    def __post_init__(self):
        if isinstance(self.sweep, (list, tuple)):
            object.__setattr__(self, "sweep", tuple(dict.fromkeys(self.sweep)) or None)

    @property
    def sweeps(self) -> tuple[str, ...]:
        if self.sweep is None:
            return ()
        return (self.sweep,) if isinstance(self.sweep, str) else self.sweep

    def describe(self) -> str:
        names = self.sweeps
        parts = [f"sweep{'s' if len(names) > 1 else ''} {', '.join(map(repr, names))}" if names else "",
                 f"env {self.env!r}" if self.env else "",
                 f"label {', '.join(map(repr, self.labels))}" if self.labels else ""]
        return ", ".join(p for p in parts if p) or "the whole database"


@dataclasses.dataclass
class Study:
    """Everything a report starts from.

    members: one row per (sweep, env, label, config_id) with agent and planned runs
    params:  config_id -> that config's agent hyperparameters (parsed once)
    runs:    one row per finished run: variant keys, config_id, seed, job_id, score, diverged
    label_order: (sweep, label) -> position of the label in its sweep's definition, for row order
    scales: sweep -> the scale it was created at ({} = as defined; e.g. {"runs": 3, "train_steps": 100})
    sources: sweep -> the preset or file it was made from
    """

    members: pd.DataFrame
    params: dict[str, dict[str, Any]]
    runs: pd.DataFrame
    label_order: dict[tuple[str, str], int]
    sweeps: tuple[str, ...]
    scales: dict[str, dict] = dataclasses.field(default_factory=dict)
    sources: dict[str, str] = dataclasses.field(default_factory=dict)

    def scale_text(self, sweeps: Iterable[str] | None = None) -> str:
        """"full scale", or the scales the given sweeps were created at, e.g. "runs=3, train_steps=100"."""
        texts = sorted({describe_scale(self.scales.get(name, {})) for name in (sweeps or self.sweeps)})
        return "; ".join(texts) if texts else describe_scale({})

    def scale_of(self, variants: Iterable) -> str:
        """``scale_text`` of the sweeps the given variants (selection.Variant) come from."""
        return self.scale_text([variant.sweep for variant in variants])


def describe_scale(scale: dict) -> str:
    """"full scale" or e.g. "runs=3, train_steps=100"; the build's group width, the engine every
    sweep trains with by default, is not a scale and goes unsaid."""
    shown = {k: v for k, v in scale.items() if not (k == "group_width" and v == GROUP_WIDTH)}
    return ", ".join(f"{k}={v}" for k, v in sorted(shown.items())) or "full scale"


def open_database(url: str | None) -> Engine:
    """A read-only engine on an existing aectl database, or a DatabaseError saying why not."""
    return open_queue(url, read_only=True)


@contextlib.contextmanager
def reading(url: str | None) -> Iterator[Engine]:
    """``open_database`` for one block of reads; the engine's connections are closed after it."""
    engine = open_database(url)
    try:
        yield engine
    finally:
        engine.dispose()


def load_study(engine: Engine, selection: Selection = Selection()) -> Study:
    with engine.connect() as conn:
        sweep_rows = _sweeps(conn, selection)
        members = _members(conn, selection)
        runs = _runs(conn, selection)
    sweep_specs = {name: spec for name, (spec, _, _) in sweep_rows.items()}
    params: dict[str, dict[str, Any]] = {}
    for config_id, spec in zip(members["config_id"], members.pop("spec")):
        if config_id not in params:
            params[config_id] = _params_of(spec)
    members = members.drop_duplicates(SETTING_KEYS).reset_index(drop=True)
    if runs.empty:
        raise ReportError(f"no finished runs for {selection.describe()} yet ({len(members)} settings "
                          "configured); run `aectl worker` and check `aectl status`")
    return Study(members, params, runs, _label_order(sweep_specs), tuple(sorted(sweep_specs)),
                 {name: json_object(scale) for name, (_, scale, _) in sweep_rows.items()},
                 {name: source for name, (_, _, source) in sweep_rows.items()})


def load_curves(engine: Engine, job_ids: Iterable[int]) -> pd.DataFrame:
    """Evaluation points (job_id, step, mean) of the given runs only, ordered by job and step."""
    ids = sorted({int(i) for i in job_ids})
    frames = []
    with engine.connect() as conn:
        for start in range(0, len(ids), _IN_CHUNK):
            chunk = ids[start:start + _IN_CHUNK]
            rows = conn.execute(
                select(Evaluation.job_id, Evaluation.step, Evaluation.mean)
                .where(Evaluation.job_id.in_(chunk))
                .order_by(Evaluation.job_id, Evaluation.idx)).all()
            frames.append(frame_of(rows, ["job_id", "step", "mean"]))
    if not frames:
        return pd.DataFrame({"job_id": pd.Series(dtype=int), "step": pd.Series(dtype=int),
                             "mean": pd.Series(dtype=float)})
    curves = pd.concat(frames, ignore_index=True)
    curves["mean"] = pd.to_numeric(curves["mean"], errors="coerce").astype(float)
    return curves


def frame_of(rows, columns: list[str]) -> pd.DataFrame:
    """A DataFrame of query rows. The rows are made plain tuples first: pandas probes every
    SQLAlchemy Row for namedtuple fields, and each probe raises and catches an exception inside
    SQLAlchemy (about 9x slower on the 70,000 evaluation rows of a chapter's curves)."""
    return pd.DataFrame([tuple(row) for row in rows], columns=columns)


# -- queries ------------------------------------------------------------------------------------
def _sweeps(conn, selection: Selection) -> dict[str, tuple[str, str, str]]:
    """name -> (spec, scale, source) of every sweep, or of the selected one."""
    rows = conn.execute(select(Sweep.name, Sweep.spec, Sweep.scale, Sweep.source).order_by(Sweep.name)).all()
    specs = {name: (spec, scale, source) for name, spec, scale, source in rows}
    if not specs:
        raise ReportError("the database holds no sweeps yet; create one with `aectl sweep create`")
    unknown = [name for name in selection.sweeps if name not in specs]
    if unknown:
        raise ReportError(f"no sweep named {', '.join(map(repr, unknown))}; known: {', '.join(specs)}")
    if selection.sweeps:
        specs = {name: specs[name] for name in specs if name in selection.sweeps}
    return specs


def _filters(selection: Selection) -> list[ColumnElement[bool]]:
    where: list[ColumnElement[bool]] = []
    if selection.sweeps:
        where.append(Sweep.name.in_(list(selection.sweeps)))
    if selection.env is not None:
        where.append(Config.env == selection.env)
    if selection.labels:
        where.append(SweepMember.label.in_(list(selection.labels)))
    return where


def _members(conn, selection: Selection) -> pd.DataFrame:
    query = (select(Sweep.name.label("sweep"), Config.env, SweepMember.label, SweepMember.config_id,
                    Config.agent, SweepMember.runs.label("planned"), Config.spec)
             .select_from(SweepMember)
             .join(Sweep, Sweep.id == SweepMember.sweep_id)
             .join(Config, Config.id == SweepMember.config_id)
             .where(*_filters(selection)))
    members = frame_of(conn.execute(query).all(),
                       columns=["sweep", "env", "label", "config_id", "agent", "planned", "spec"])
    if members.empty:
        raise ReportError(_nothing_matches(conn, selection))
    members["planned"] = members["planned"].astype(int)
    return members


def _nothing_matches(conn, selection: Selection) -> str:
    """Say which part of the selection matched nothing, listing what exists instead."""
    scope = [Sweep.name.in_(list(selection.sweeps))] if selection.sweeps else []
    base = (select(Config.env, SweepMember.label).select_from(SweepMember)
            .join(Sweep, Sweep.id == SweepMember.sweep_id).join(Config, Config.id == SweepMember.config_id)
            .where(*scope).distinct())
    rows = conn.execute(base).all()
    envs = sorted({env for env, _ in rows})
    where = f" in {Selection(selection.sweep).describe()}" if selection.sweeps else ""
    if not rows:
        return f"no configs{where}"
    if selection.env is not None and selection.env not in envs:
        return f"no configs for env {selection.env!r}{where}; envs: {', '.join(envs)}"
    labels = sorted({label for env, label in rows if selection.env in (None, env)})
    missing = [label for label in selection.labels if label not in labels]
    return f"no variant labelled {', '.join(map(repr, missing))}{where}; labels: {', '.join(labels)}"


def _runs(conn, selection: Selection) -> pd.DataFrame:
    # A job belongs to a membership when it runs that config with a seed below the membership's
    # run count: the same config may be shared by sweeps that asked for different numbers of runs.
    query = (select(Sweep.name.label("sweep"), Config.env, SweepMember.label, SweepMember.config_id,
                    Job.seed, Job.id.label("job_id"), Result.score, Result.diverged)
             .select_from(SweepMember)
             .join(Sweep, Sweep.id == SweepMember.sweep_id)
             .join(Config, Config.id == SweepMember.config_id)
             .join(Job, and_(Job.config_id == SweepMember.config_id, Job.seed < SweepMember.runs))
             .join(Result, Result.job_id == Job.id)
             .where(Job.state == "done", *_filters(selection)))
    runs = frame_of(conn.execute(query).all(),
                    columns=["sweep", "env", "label", "config_id", "seed", "job_id", "score", "diverged"])
    runs["score"] = pd.to_numeric(runs["score"], errors="coerce").astype(float)
    runs["diverged"] = runs["diverged"].fillna(False).astype(bool)
    runs["seed"] = runs["seed"].astype(int)
    runs["job_id"] = runs["job_id"].astype(int)
    return runs


# -- parsing ------------------------------------------------------------------------------------
def json_object(text: str | None) -> dict:
    """A JSON object stored as text (a sweep's scale or spec); {} for anything else."""
    try:
        value = json.loads(text or "{}")
    except (TypeError, ValueError):
        return {}
    return value if isinstance(value, dict) else {}


def _params_of(spec: str) -> dict[str, Any]:
    """A config's agent hyperparameters; list values become hashable tuples so they can be grouped."""
    try:
        data = json.loads(spec)
    except (TypeError, ValueError):
        raise DatabaseError("a config's spec in the database is not valid JSON") from None
    params = data.get("params", {}) if isinstance(data, dict) else {}
    return {key: _hashable(value) for key, value in params.items()}


def _hashable(value: Any) -> Any:
    if isinstance(value, list):
        return tuple(_hashable(v) for v in value)
    if isinstance(value, dict):
        return json.dumps(value, sort_keys=True)
    return value


def _label_order(sweep_specs: dict[str, str]) -> dict[tuple[str, str], int]:
    """Position of each label in its sweep definition (``experiments`` list), when it is readable.

    Tables then list variants in the order the sweep file wrote them, as the thesis' tables do;
    labels the definition does not mention sort after those, alphabetically.
    """
    order: dict[tuple[str, str], int] = {}
    for name, spec in sweep_specs.items():
        try:
            experiments = json.loads(spec).get("experiments", [])
        except (TypeError, ValueError, AttributeError):
            continue
        if not isinstance(experiments, list):
            continue
        for experiment in experiments:
            label = experiment.get("label") if isinstance(experiment, dict) else None
            if isinstance(label, str) and (name, label) not in order:
                order[(name, label)] = len(order)
    return order

