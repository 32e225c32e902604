"""Sweeps: a TOML file (or a preset of the study) expanded into run configurations and jobs.

    load_sweep("bimodal-ae")       preset name or path -> SweepSpec (structure checked, one-line errors)
    plan_sweep(spec, runs=3)       every list in params / env_kwargs swept as a Cartesian product (thinned
                                   by grid_stride); every RunConfig built and validated before anything
                                   touches a database
    create_sweep(engine, plan)     sweep, configs, members and jobs inserted idempotently, in one
                                   transaction: creating twice adds nothing, a larger grid or more runs
                                   adds only the new jobs, a config shared by two sweeps shares its jobs
    list_sweeps / show_sweep       what `aectl sweep list|show` print (`aectl status` counts in aectl.queue)

Errors name the file and the key: ``sweep.toml: experiments[2].params.actor_lr: ...`` (experiments
are counted from 0, as in the file's order).
"""

from __future__ import annotations

import dataclasses
import difflib
import itertools
import json
import math
import re
import tomllib
from collections import defaultdict
from pathlib import Path
from typing import Any, Callable

from sqlalchemy import func, insert, select, update
from sqlalchemy.engine import Engine

from aectl import queue
from aectl.config import DEFAULT_RUNS, GROUP_WIDTH, USER_ERRORS, ConfigError, RunConfig, protocol_setting
from aectl.db import Config, Job, Result, Sweep, SweepMember, db_now, init_schema
from agents.params import ParamError, param_fields, parse_params
from agents.registry import get_agent
from agents.stacked import unstackable
from envs.factory import UnknownEnvironment, resolve

PRESETS_DIR = Path(__file__).parent / "presets"
FALLBACK_RUNS = 10  # an environment the study does not list (a gymnasium id used directly)
# Jobs a sweep may expand to unless told otherwise (--job-limit): about nine times the whole thesis
# (115,470), and still a few minutes and a few gigabytes of memory to plan.
DEFAULT_JOB_LIMIT = 1_000_000

TOP_KEYS = ("name", "description", "runs", "experiments", "include")
EXPERIMENT_KEYS = ("label", "agent", "env", "runs", "env_id", "env_kwargs", "params", "protocol")
NAME_PATTERN = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._+-]{0,199}$")


class SweepError(ConfigError):
    """A sweep file (or a request about a sweep) that cannot be used; the message names where."""


# -- the parsed file -----------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class Experiment:
    label: str
    agent: str
    env: str
    runs: int | None               # None: the sweep's runs, else the environment's default
    env_id: str | None
    env_kwargs: dict[str, Any]     # a list value is swept
    params: dict[str, Any]         # a list value is swept
    protocol: dict[str, int]
    where: str                     # "file.toml: experiments[i]", for messages

    @property
    def grid_size(self) -> int:
        return math.prod(len(v) for v in [*self.params.values(), *self.env_kwargs.values()]
                         if isinstance(v, list))


@dataclasses.dataclass(frozen=True)
class SweepSpec:
    name: str
    description: str
    source: str                    # preset name, or the path as given
    runs: int | None
    experiments: tuple[Experiment, ...]
    document: dict                 # the file as parsed, stored with the sweep


@dataclasses.dataclass(frozen=True)
class Member:
    """One configuration of a sweep under one label, with how many seeds it runs."""

    label: str
    config: RunConfig
    config_id: str
    runs: int


@dataclasses.dataclass(frozen=True)
class SweepPlan:
    name: str
    spec: SweepSpec
    # overrides: {"runs": .., "train_steps": .., "grid_stride": .., "diagnostics_every": ..}
    scale: dict
    members: tuple[Member, ...]

    @property
    def configs(self) -> dict[str, RunConfig]:
        return {m.config_id: m.config for m in self.members}

    def job_keys(self) -> set[tuple[str, int]]:
        return {(m.config_id, seed) for m in self.members for seed in range(m.runs)}

    def groups(self) -> list[dict]:
        """Per (label, agent, env): configurations, runs and jobs, in the file's order."""
        groups: dict[tuple, dict] = {}
        for m in self.members:
            key = (m.label, m.config.agent, m.config.env)
            group = groups.setdefault(key, {"label": m.label, "agent": m.config.agent,
                                            "env": m.config.env, "configs": 0, "runs": 0, "jobs": 0})
            group["configs"] += 1
            group["runs"] = max(group["runs"], m.runs)
            group["jobs"] += m.runs
        return list(groups.values())


# -- finding and reading a sweep file ------------------------------------------------------------
def preset_names() -> list[str]:
    return sorted(p.stem for p in PRESETS_DIR.glob("*.toml"))


def resolve_source(source: str | Path) -> tuple[Path, str]:
    """(path, how to name it in messages) for a preset name or a file path."""
    path = Path(source)
    if path.is_file():
        return path, str(source)
    preset = PRESETS_DIR / f"{source}.toml"
    if isinstance(source, str) and "/" not in source and preset.is_file():
        return preset, f"{source}.toml"
    if path.suffix == ".toml" or "/" in str(source):
        raise SweepError(f"{source}: no such file")
    names = preset_names()
    # Case first (Bimodal-AE), then spelling (bimodl-ae): the nearest preset is what was meant.
    close = [n for n in names if n.lower() == str(source).lower()] or difflib.get_close_matches(
        str(source).lower(), names, n=1, cutoff=0.6)
    if close:
        raise SweepError(f"{source!r} is neither a sweep file nor a preset; did you mean {close[0]}? "
                         "(`aectl sweep list --presets` lists them all)")
    raise SweepError(f"{source!r} is neither a sweep file nor a preset (presets: {', '.join(names)})")


def load_sweep(source: str | Path, *, included_by: str | None = None) -> SweepSpec:
    """Read and check a sweep file or preset; raises SweepError naming the file and the key.

    ``included_by``: the file whose ``include`` names this one; such a file may not include others
    (one level deep), which is checked before it is parsed, so a file including itself is refused.
    """
    path, shown = resolve_source(source)
    try:
        document = tomllib.loads(path.read_text(encoding="utf-8"))
    except tomllib.TOMLDecodeError as error:
        raise SweepError(f"{shown}: not valid TOML: {' '.join(str(error).split())}") from None
    except (OSError, UnicodeDecodeError) as error:
        raise SweepError(f"{shown}: cannot read: {error}") from None
    if included_by is not None and "include" in document:
        raise SweepError(f"{included_by}: {shown!r} includes other sweeps itself; include those directly")
    is_preset = path.parent.resolve() == PRESETS_DIR.resolve()
    return parse_sweep(document, shown, default_name=path.stem,
                       source=path.stem if is_preset else str(source))


def parse_sweep(document: dict, shown: str, default_name: str, source: str = "") -> SweepSpec:
    """Check the structure of a parsed sweep file (types, known keys, lists) and name every problem."""
    _known_keys(document, TOP_KEYS, shown)
    name = document.get("name", default_name)
    if not isinstance(name, str) or not NAME_PATTERN.match(name):
        raise SweepError(f"{shown}: name: must be letters, digits and . _ + - (starting with a letter "
                         f"or digit), got {name!r}")
    description = document.get("description", "")
    if not isinstance(description, str):
        raise SweepError(f"{shown}: description: must be a string")
    runs = _positive_int(document.get("runs"), f"{shown}: runs")
    included = _included(document.get("include", []), shown)
    raw_experiments = document.get("experiments", [] if included else None)
    if not isinstance(raw_experiments, list) or not (raw_experiments or included):
        raise SweepError(f"{shown}: experiments: at least one [[experiments]] table is needed")
    experiments = tuple(_parse_experiment(raw, f"{shown}: experiments[{i}]")
                        for i, raw in enumerate(raw_experiments))
    if included:
        # A whole study as one sweep: the included files' experiments follow this file's own, each
        # keeping the runs its file asked for; the stored definition lists them all (report order).
        experiments += tuple(dataclasses.replace(e, runs=e.runs or spec.runs) for spec in included
                             for e in spec.experiments)
        document = {**document, "experiments": raw_experiments + [
            raw for spec in included for raw in spec.document["experiments"]]}
    _check_labels(experiments)
    return SweepSpec(name, description, source or shown, runs, experiments, document)


def _included(names, shown: str) -> list[SweepSpec]:
    """The sweeps an ``include = [...]`` list names (presets or files), one level deep."""
    if not isinstance(names, list) or not all(isinstance(n, str) for n in names):
        raise SweepError(f"{shown}: include: must be a list of preset names or sweep files")
    return [load_sweep(name, included_by=f"{shown}: include[{i}]") for i, name in enumerate(names)]


def _parse_experiment(raw: Any, where: str) -> Experiment:
    if not isinstance(raw, dict):
        raise SweepError(f"{where}: must be a table ([[experiments]])")
    _known_keys(raw, EXPERIMENT_KEYS, where)
    agent = _required_string(raw, "agent", where)
    env = _required_string(raw, "env", where)
    env_id = _string(raw, "env_id", where)
    try:
        agent_cls = get_agent(agent)
    except USER_ERRORS as error:
        raise SweepError(f"{where}.agent: {error}") from None
    try:
        resolve(env, env_id)
    except USER_ERRORS as error:
        raise SweepError(f"{where}.env: {error}") from None
    label = _string(raw, "label", where) or agent_cls.name
    runs = _positive_int(raw.get("runs"), f"{where}.runs")
    params = _grid(raw.get("params", {}), f"{where}.params", tables_allowed=False)
    env_kwargs = _grid(raw.get("env_kwargs", {}), f"{where}.env_kwargs", tables_allowed=True)
    protocol = raw.get("protocol", {})
    if not isinstance(protocol, dict):
        raise SweepError(f"{where}.protocol: must be a table")
    for key, value in protocol.items():
        try:
            protocol_setting(key, value)
        except USER_ERRORS as error:
            raise SweepError(f"{where}.protocol.{key}: {error}") from None
    _check_param_values(agent_cls, agent, env, params, f"{where}.params")
    return Experiment(label, agent, env, runs, env_id, env_kwargs, params, dict(protocol), where)


def _check_param_values(agent_cls, agent: str, env: str, params: dict, where: str) -> None:
    """Check every value of every hyperparameter on its own, so the error names the exact key."""
    fields = param_fields(agent_cls.Params)
    defaults = agent_cls.env_defaults(env)
    for key, values in params.items():
        if key not in fields:
            try:
                parse_params(agent_cls.Params, {key: None}, owner=agent)
            except ParamError as error:  # the registry's message, with its "did you mean"
                raise SweepError(f"{where}.{key}: {error}") from None
        for i, value in enumerate(values if isinstance(values, list) else [values]):
            try:
                parse_params(agent_cls.Params, {**defaults, key: value}, owner=agent)
            except ParamError as error:
                at = f"{where}.{key}[{i}]" if isinstance(values, list) else f"{where}.{key}"
                raise SweepError(f"{at}: {error}") from None


def _check_labels(experiments: tuple[Experiment, ...]) -> None:
    # Reports group runs by (env, label): one label must mean one agent in an environment.
    seen: dict[tuple[str, str], Experiment] = {}
    for experiment in experiments:
        first = seen.setdefault((experiment.env, experiment.label), experiment)
        if first.agent != experiment.agent:
            raise SweepError(f"{experiment.where}.label: {experiment.label!r} already names agent "
                             f"{first.agent} on {experiment.env} in {first.where.split(': ')[-1]}")


def _known_keys(table: dict, known: tuple[str, ...], where: str) -> None:
    for key in table:
        if key not in known:
            close = difflib.get_close_matches(key, known, n=1)
            hint = f" (did you mean {close[0]!r}?)" if close else ""
            raise SweepError(f"{where}: unknown key {key!r}{hint}; known: {', '.join(known)}")


def _string(table: dict, key: str, where: str) -> str | None:
    value = table.get(key)
    if value is None:
        return None
    if not isinstance(value, str) or not value.strip():
        raise SweepError(f"{where}.{key}: must be a non-empty string, got {value!r}")
    return value


def _required_string(table: dict, key: str, where: str) -> str:
    value = _string(table, key, where)
    if value is None:
        raise SweepError(f"{where}: missing {key!r}")
    return value


def _positive_int(value: Any, where: str) -> int | None:
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise SweepError(f"{where}: must be a positive integer, got {value!r}")
    return value


def _grid(table: Any, where: str, tables_allowed: bool) -> dict[str, Any]:
    """A table whose list values are swept; lists must be non-empty, flat and without repeats."""
    if not isinstance(table, dict):
        raise SweepError(f"{where}: must be a table")
    for key, value in table.items():
        if isinstance(value, list):
            if not value:
                raise SweepError(f"{where}.{key}: an empty list sweeps nothing; give at least one value")
            for i, item in enumerate(value):
                if isinstance(item, (list, dict)):
                    raise SweepError(f"{where}.{key}[{i}]: a swept value must be a single value")
                if item in value[:i]:
                    raise SweepError(f"{where}.{key}[{i}]: {item!r} appears twice")
        elif isinstance(value, dict) and not tables_allowed:
            raise SweepError(f"{where}.{key}: must be a value or a list of values, not a table")
    return dict(table)


# -- expansion -----------------------------------------------------------------------------------
def expand_grid(table: dict[str, Any]) -> list[dict[str, Any]]:
    """Every combination of the list values (Cartesian product, first key varying slowest)."""
    axes = [(key, value if isinstance(value, list) else [value]) for key, value in table.items()]
    return [dict(zip([k for k, _ in axes], combo)) for combo in itertools.product(*[v for _, v in axes])]


def coarsen(table: dict[str, Any], stride: int | None) -> dict[str, Any]:
    """Every swept list thinned to its values 0, k, 2k, ... (the first value is always kept).

    On the study's grids of 1-5 steps (1e-3, 5e-3, 1e-2, ...) a stride of 2 keeps the powers of
    ten: 4 of 7 values, 16 of 49 settings of a two-parameter grid.
    """
    if not stride or stride == 1:
        return table
    return {key: value[::stride] if isinstance(value, list) else value for key, value in table.items()}


def _seeds(spec: SweepSpec, experiment: Experiment, runs: int | None) -> int:
    return runs or experiment.runs or spec.runs or DEFAULT_RUNS.get(experiment.env, FALLBACK_RUNS)


def count_jobs(spec: SweepSpec, *, runs: int | None = None, grid_stride: int | None = None) -> int:
    """The jobs the sweep expands to, at most (a setting reached twice is one), counted without
    expanding anything: settings times runs, per experiment."""
    return sum(math.prod(len(value) for value in [*coarsen(e.params, grid_stride).values(),
                                                  *coarsen(e.env_kwargs, grid_stride).values()]
                         if isinstance(value, list)) * _seeds(spec, e, runs)
               for e in spec.experiments)


def plan_sweep(spec: SweepSpec, *, runs: int | None = None, train_steps: int | None = None,
               grid_stride: int | None = None, name: str | None = None,
               diagnostics_every: int | None = None, group_width: int | None = None,
               job_limit: int | None = DEFAULT_JOB_LIMIT,
               progress: Callable[[int, int], None] | None = None) -> SweepPlan:
    """Build and validate every RunConfig of the sweep; nothing is written anywhere.

    ``runs`` replaces every experiment's number of runs; ``train_steps`` replaces every experiment's
    training length (which makes new configurations: the protocol is part of a config's identity);
    ``grid_stride`` keeps every k-th value of each swept list (see ``coarsen``);
    ``diagnostics_every`` has every run record its training diagnostics every that many steps
    (new configurations too: they record what the others do not, and train bit for bit the same);
    ``group_width`` is the width of the groups every run trains in (None: ``GROUP_WIDTH``, the
    build's; 0: every run alone, with aectl/runner.py), a part of each configuration (a run's
    numbers depend on the engine); an experiment whose protocol names its own keeps it unless
    ``group_width`` is given.
    A sweep of more than ``job_limit`` jobs (None: no limit) is refused before it is expanded: a
    grid of 10^9 settings would otherwise fill the memory long before it reached a database.
    ``progress(done, total)`` is called after each configuration is built (a large sweep takes a while).
    """
    runs = _positive_int(runs, "--runs")
    train_steps = _positive_int(train_steps, "--train-steps")
    grid_stride = _positive_int(grid_stride, "--grid-stride")
    diagnostics_every = _positive_int(diagnostics_every, "--diagnostics-every")
    if group_width is not None and (isinstance(group_width, bool) or not isinstance(group_width, int)
                                    or group_width < 0):
        raise SweepError(f"--group-width: must be 0 (every run alone) or a positive integer, "
                         f"got {group_width!r}")
    width = GROUP_WIDTH if group_width is None else group_width
    if name is not None and not NAME_PATTERN.match(name):
        raise SweepError(f"--name: must be letters, digits and . _ + -, got {name!r}")
    if job_limit is not None:
        jobs = count_jobs(spec, runs=runs, grid_stride=grid_stride)
        if jobs > job_limit:
            raise SweepError(f"{spec.source}: the sweep expands to up to {jobs:,} jobs, more than the limit "
                             f"of {job_limit:,}; pass --job-limit {jobs} to create it anyway, or make it "
                             "smaller (--runs, --grid-stride, fewer values)")
    members: dict[tuple[str, str], Member] = {}
    total = sum(len(expand_grid(coarsen(experiment.env_kwargs, grid_stride)))
                * len(expand_grid(coarsen(experiment.params, grid_stride)))
                for experiment in spec.experiments)
    built = 0
    for experiment in spec.experiments:
        protocol = dict(experiment.protocol)
        if train_steps is not None:
            protocol["train_steps"] = train_steps
        if diagnostics_every is not None:
            protocol["diagnostics_every"] = diagnostics_every
        if group_width is not None or "group_width" not in protocol:
            protocol["group_width"] = width if unstackable(experiment.agent) is None else 0
        seeds = _seeds(spec, experiment, runs)
        for env_kwargs in expand_grid(coarsen(experiment.env_kwargs, grid_stride)):
            for params in expand_grid(coarsen(experiment.params, grid_stride)):
                try:
                    config = RunConfig.build(experiment.agent, experiment.env, params, env_kwargs,
                                             protocol, experiment.env_id)
                except USER_ERRORS as error:
                    part = ".env_kwargs" if isinstance(error, UnknownEnvironment) and env_kwargs else ""
                    raise SweepError(f"{experiment.where}{part}: {error} (at "
                                     f"{_describe(params, env_kwargs)})") from None
                built += 1
                if progress is not None:
                    progress(built, total)
                member = Member(experiment.label, config, config.config_id, seeds)
                # The same config twice under one label (1 and 1.0, say) is one member with the most runs.
                key = (member.label, member.config_id)
                if key not in members or members[key].runs < seeds:
                    members[key] = member
    # A stride of 1 is the grid as defined: it is not a scale, and must not make a second sweep.
    # Runs trained alone record no group width, as every sweep before the group engine.
    scale = {key: value for key, value in (("runs", runs), ("train_steps", train_steps),
                                           ("diagnostics_every", diagnostics_every),
                                           ("group_width", width),
                                           ("grid_stride", grid_stride if grid_stride != 1 else None))
             if value}
    return SweepPlan(name or spec.name, spec, scale, tuple(members.values()))


def _describe(params: dict, env_kwargs: dict) -> str:
    items = [f"{k}={v!r}" for k, v in {**params, **env_kwargs}.items()]
    return ", ".join(items) or "defaults"


# -- writing -------------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class CreateSummary:
    name: str
    created: bool                 # the sweep row is new
    configs: int
    new_configs: int
    jobs: int
    new_jobs: int
    new_members: int


def create_sweep(engine: Engine, plan: SweepPlan | SweepSpec, *, runs: int | None = None,
                 train_steps: int | None = None, grid_stride: int | None = None,
                 name: str | None = None) -> CreateSummary:
    """Insert the sweep and whatever of it is missing, in one transaction (creates the schema if needed)."""
    if isinstance(plan, SweepSpec):
        plan = plan_sweep(plan, runs=runs, train_steps=train_steps, grid_stride=grid_stride, name=name)
    init_schema(engine)
    with queue.write_transaction(engine) as conn:
        now = conn.execute(select(db_now())).scalar_one()
        sweep_id, created = _upsert_sweep(conn, plan, now)
        configs = plan.configs
        known_configs = _existing(conn, Config.id, Config.id, list(configs))
        _insert_ignoring_duplicates(conn, Config, [
            {"id": cid, "agent": c.agent, "env": c.env, "spec": c.canonical_json()}
            for cid, c in configs.items() if cid not in known_configs])

        old_members = {(row.config_id, row.label): row.runs for row in conn.execute(
            select(SweepMember.config_id, SweepMember.label, SweepMember.runs)
            .where(SweepMember.sweep_id == sweep_id))}
        new_members = [m for m in plan.members if (m.config_id, m.label) not in old_members]
        _insert_ignoring_duplicates(conn, SweepMember, [
            {"sweep_id": sweep_id, "config_id": m.config_id, "label": m.label, "runs": m.runs}
            for m in new_members])
        for m in plan.members:  # more runs than before: extend, never shrink
            if old_members.get((m.config_id, m.label), m.runs) < m.runs:
                conn.execute(update(SweepMember).where(
                    SweepMember.sweep_id == sweep_id, SweepMember.config_id == m.config_id,
                    SweepMember.label == m.label).values(runs=m.runs))

        wanted = plan.job_keys()
        existing_jobs: set[tuple] = set()
        for part in queue.chunks(list(configs)):
            existing_jobs.update(map(tuple, conn.execute(select(Job.config_id, Job.seed)
                                              .where(Job.config_id.in_(part)))))
        missing = sorted(wanted - existing_jobs, key=lambda key: (key[1], key[0]))
        _insert_ignoring_duplicates(conn, Job, [
            {"config_id": cid, "seed": seed, "state": "pending", "attempts": 0, "created_at": now}
            for cid, seed in missing])
    return CreateSummary(plan.name, created, len(configs), len(configs) - len(known_configs),
                         len(wanted), len(missing), len(new_members))


def preview_sweep(engine: Engine, plan: SweepPlan) -> CreateSummary:
    """What create_sweep would add, read without writing (for --dry-run)."""
    configs = list(plan.configs)
    wanted = plan.job_keys()
    with engine.connect() as conn:
        created = conn.execute(select(Sweep.id).where(Sweep.name == plan.name)).first() is None
        known_configs = _existing(conn, Config.id, Config.id, configs)
        existing_jobs: set[tuple] = set()
        for part in queue.chunks(configs):
            existing_jobs.update(map(tuple, conn.execute(select(Job.config_id, Job.seed)
                                              .where(Job.config_id.in_(part)))))
        old_members = set() if created else set(map(tuple, conn.execute(
            select(SweepMember.config_id, SweepMember.label).join(Sweep, Sweep.id == SweepMember.sweep_id)
            .where(Sweep.name == plan.name))))
    return CreateSummary(plan.name, created, len(configs), len(set(configs) - known_configs), len(wanted),
                         len(wanted - existing_jobs),
                         len({(m.config_id, m.label) for m in plan.members} - old_members))


def _upsert_sweep(conn, plan: SweepPlan, now: float) -> tuple[int, bool]:
    scale = json.dumps(plan.scale, sort_keys=True)
    row = conn.execute(select(Sweep.id, Sweep.scale).where(Sweep.name == plan.name)).first()
    fields = {"description": plan.spec.description, "source": plan.spec.source,
              "spec": json.dumps(plan.spec.document, sort_keys=True)}
    if row is None:
        _insert_ignoring_duplicates(conn, Sweep, [{"name": plan.name, "scale": scale,
                                                   "created_at": now, **fields}])
        sweep_id = conn.execute(select(Sweep.id).where(Sweep.name == plan.name)).scalar_one()
        return sweep_id, True
    if json.loads(row.scale) != plan.scale:
        raise SweepError(f"sweep {plan.name!r} already exists with scale {_scale_text(json.loads(row.scale))}"
                         f", not {_scale_text(plan.scale)}; give a new --name to keep them apart")
    conn.execute(update(Sweep).where(Sweep.id == row.id).values(**fields))
    return row.id, False


def _scale_text(scale: dict) -> str:
    return ", ".join(f"{k}={v}" for k, v in sorted(scale.items())) or "as defined"


def _existing(conn, column, key_column, keys: list) -> set:
    found = set()
    for part in queue.chunks(keys):
        found.update(conn.execute(select(column).where(key_column.in_(part))).scalars())
    return found


def _insert_ignoring_duplicates(conn, model, rows: list[dict]) -> None:
    """Insert rows; a row another creator inserted meanwhile (same key) is skipped, not an error."""
    if not rows:
        return
    table = model.__table__
    if conn.dialect.name in ("sqlite", "postgresql"):
        dialect = __import__(f"sqlalchemy.dialects.{conn.dialect.name}", fromlist=["insert"])
        statement = dialect.insert(table).on_conflict_do_nothing()
    else:
        statement = insert(table)
    for part in queue.chunks(rows, 2000):
        conn.execute(statement, part)


# -- reading -------------------------------------------------------------------------------------
def get_sweep(conn, name: str):
    row = conn.execute(select(Sweep.__table__).where(Sweep.name == name)).first()
    if row is None:
        names = conn.execute(select(Sweep.name).order_by(Sweep.name)).scalars().all()
        known = f"; sweeps in this database: {', '.join(names)}" if names else "; the database has no sweeps"
        raise SweepError(f"no sweep named {name!r}{known}")
    return row


def list_sweeps(engine: Engine) -> list[dict]:
    """Every sweep with its size and job counts by state (a job shared by two labels counts once)."""
    with engine.connect() as conn:
        sweeps = conn.execute(select(Sweep.__table__).order_by(Sweep.created_at, Sweep.id)).all()
        rows = []
        for sweep in sweeps:
            counts = queue.state_counts(conn, sweep.name)
            configs = conn.execute(select(func.count(func.distinct(SweepMember.config_id)))
                                   .where(SweepMember.sweep_id == sweep.id)).scalar_one()
            diverged = _diverged(conn, sweep.name)
            rows.append({"name": sweep.name, "description": sweep.description, "source": sweep.source,
                         "scale": json.loads(sweep.scale), "created_at": sweep.created_at,
                         "configs": configs, "jobs": sum(counts.values()), **counts,
                         "diverged": diverged})
    return rows


def _diverged(conn, sweep: str) -> int:
    return conn.execute(select(func.count()).select_from(Result).join(Job, Job.id == Result.job_id)
                        .where(Result.diverged, queue.in_sweep(Job.__table__, sweep))).scalar_one()


def show_sweep(engine: Engine, name: str) -> dict:
    """A sweep's definition, totals and per-variant breakdown, with the parameters each variant sweeps."""
    with engine.connect() as conn:
        sweep = get_sweep(conn, name)
        members = conn.execute(select(SweepMember.label, Config.env, Config.spec)
                               .join(Config, Config.id == SweepMember.config_id)
                               .where(SweepMember.sweep_id == sweep.id)).all()
        counts = queue.state_counts(conn, name)
        diverged = _diverged(conn, name)
        total_configs = len({spec for _, _, spec in members})
    values: dict[tuple[str, str], dict[str, set]] = defaultdict(lambda: defaultdict(set))
    for label, env, spec in members:
        config = json.loads(spec)
        for key, value in {**config["params"], **config["env_kwargs"]}.items():
            values[(env, label)][key].add(json.dumps(value, sort_keys=True))
    groups = queue.group_counts(engine, name)
    for group in groups:
        swept = values[(group["env"], group["label"])]
        group["swept"] = {key: len(v) for key, v in swept.items() if len(v) > 1}
    return {"name": sweep.name, "description": sweep.description, "source": sweep.source,
            "scale": json.loads(sweep.scale), "created_at": sweep.created_at,
            "configs": total_configs, "jobs": sum(counts.values()), **counts, "diverged": diverged,
            "agents": sorted({g["agent"] for g in groups}), "envs": sorted({g["env"] for g in groups}),
            "labels": sorted({g["label"] for g in groups}), "groups": groups}
