"""Which sweeps hold a catalogue figure's series: matched by config identity, not by name.

A series (``QT-Opt`` of Figure 6.1, say) is defined by an experiment of one of its presets: an
agent, an environment, a grid and the settings held fixed. A sweep holds the series when, under
any label, it holds the configurations that experiment plans at the sweep's own scale (its
``--train-steps`` and ``--grid-stride`` enter the configurations): the same config ids, hence the
same agent, environment and every setting, whichever preset or file the sweep was made from.
README's ``bimodal-ae-study`` thus serves the two Actor-Expert series of Figure 6.1, and a sweep
file of one's own serves a series whenever it runs the same experiment.

A sweep that holds only some of a series' settings is a candidate too (the figure then says
which settings are missing), and one that holds more draws only the series' own settings. Of
several candidates for a series the best is, in this order: the one holding more of its settings;
the one whose scale serves more of the figure's series (a figure drawn at one scale rather than a
mix); one made from (or named like) a preset of the series, then one whose file includes such a
preset (``thesis``, ``bimodal-chapter``); the label the catalogue lists first; more runs per
setting; the sweep's name. Two candidates still tied at different scales are different
experiments: the series is left out and the figure asks for ``--sweep``.

Planning a preset's experiment builds its configurations (agents' defaults filled in), so this
module reads the sweep definitions of ``aectl.sweeps``; it never writes anything.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Iterable

from sqlalchemy import func, select
from sqlalchemy.engine import Engine

from aectl.config import GROUP_WIDTH
from aectl.db import Config, Sweep, SweepMember
from aectl.reports.data import ReportError, json_object

# What of a sweep's scale changes its configurations (``runs`` only adds seeds).
# The scale settings that make other configurations (and so other config ids) of a preset's
# experiment; --runs does not.
IDENTITY_SCALE = ("train_steps", "grid_stride", "group_width")


@dataclasses.dataclass(frozen=True)
class Definition:
    """One preset experiment that defines a series in one environment."""

    preset: str
    label: str
    env: str
    alternative: int          # position of the label among the series' labels (lower: preferred)


@dataclasses.dataclass(frozen=True)
class Holding:
    """What one sweep holds under one label in one environment."""

    sweep: str
    env: str
    label: str
    configs: frozenset[str]
    runs: int                 # the most runs the sweep asks of any of these configurations


@dataclasses.dataclass(frozen=True)
class Match:
    """A holding chosen for a series: the series' settings it holds, and how many the series has."""

    sweep: str
    env: str
    label: str
    configs: frozenset[str]
    expected: int
    definition: Definition

    @property
    def key(self) -> tuple[str, str, str]:
        return (self.sweep, self.env, self.label)


@dataclasses.dataclass
class SweepInfo:
    name: str
    source: str
    scale: dict
    includes: frozenset[str]

    @property
    def identity_scale(self) -> tuple:
        return tuple(self.scale.get(key) for key in IDENTITY_SCALE)


@dataclasses.dataclass
class Matches:
    """For a figure: the match of each (env, series index), and what could not be matched."""

    found: dict[tuple[str, int], Match]
    absent: list[tuple[str, int]]                 # no sweep holds any of the series' settings
    ambiguous: dict[tuple[str, int], list[str]]   # tied sweeps at different scales
    sweeps: dict[str, SweepInfo]


@functools.lru_cache(maxsize=None)
def _preset(name: str):
    from aectl.sweeps import load_sweep

    return load_sweep(name)


def definitions(series, env: str) -> list[Definition]:
    """The preset experiments that define a series in one environment, preferred first."""
    found = []
    for alternative, label in enumerate(series.labels):
        for preset in series.presets:
            if any(e.env == env and e.label == label for e in _preset(preset).experiments):
                found.append(Definition(preset, label, env, alternative))
    return found


@functools.lru_cache(maxsize=None)
def planned_configs(definition: Definition, train_steps: int | None, grid_stride: int | None,
                    group_width: int | None = None) -> frozenset[str]:
    """The config ids a definition's experiment plans at a sweep's scale (a scale naming no group
    width is a sweep of runs trained alone)."""
    from aectl.sweeps import plan_sweep

    spec = _preset(definition.preset)
    experiment = next(e for e in spec.experiments if e.env == definition.env and e.label == definition.label)
    plan = plan_sweep(dataclasses.replace(spec, experiments=(experiment,)), train_steps=train_steps,
                      grid_stride=grid_stride, group_width=group_width or 0)
    return frozenset(member.config_id for member in plan.members)


def read_holdings(engine: Engine, envs: Iterable[str]) -> tuple[dict[str, SweepInfo], list[Holding]]:
    """Every sweep, and what each holds under each label in the given environments."""
    with engine.connect() as conn:
        sweep_rows = conn.execute(select(Sweep.name, Sweep.source, Sweep.scale, Sweep.spec)).all()
        rows = conn.execute(
            select(Sweep.name, Config.env, SweepMember.label, SweepMember.config_id,
                   func.max(SweepMember.runs))
            .select_from(SweepMember).join(Sweep, Sweep.id == SweepMember.sweep_id)
            .join(Config, Config.id == SweepMember.config_id)
            .where(Config.env.in_(list(envs)))
            .group_by(Sweep.name, Config.env, SweepMember.label, SweepMember.config_id)).all()
    sweeps = {name: SweepInfo(name, source or "", json_object(scale), frozenset(_included(spec)))
              for name, source, scale, spec in sweep_rows}
    grouped: dict[tuple[str, str, str], tuple[set, list]] = {}
    for sweep, env, label, config_id, runs in rows:
        configs, counts = grouped.setdefault((sweep, env, label), (set(), []))
        configs.add(config_id)
        counts.append(int(runs))
    holdings = [Holding(sweep, env, label, frozenset(configs), max(counts))
                for (sweep, env, label), (configs, counts) in sorted(grouped.items())]
    return sweeps, holdings


def match_series(engine: Engine, figure, restrict: tuple[str, ...] = ()) -> Matches:
    """Choose, for every (panel env, series) of a figure, the holding that serves it best."""
    sweeps, holdings = read_holdings(engine, figure.envs)
    unknown = [name for name in restrict if name not in sweeps]
    if unknown:
        raise ReportError(f"no sweep named {', '.join(map(repr, unknown))}; "
                          f"known: {', '.join(sorted(sweeps)) or 'none'}")
    if restrict:
        holdings = [h for h in holdings if h.sweep in restrict]
    by_config: dict[tuple[str, str], list[Holding]] = {}
    for holding in holdings:
        for config_id in holding.configs:
            by_config.setdefault((holding.env, config_id), []).append(holding)
    # Only the scales of sweeps holding something in a panel's environment need planning there.
    scales = {env: sorted({sweeps[h.sweep].identity_scale for h in holdings if h.env == env}, key=repr)
              for env in figure.envs}

    candidates: dict[tuple[str, int], list[tuple[Match, Holding]]] = {}
    for env in figure.envs:
        for index, series in enumerate(figure.series):
            found = candidates.setdefault((env, index), [])
            for definition in definitions(series, env):
                for scale in scales[env]:
                    expected = planned_configs(definition, *scale)
                    holders = {h for c in expected for h in by_config.get((env, c), ())
                               if sweeps[h.sweep].identity_scale == scale}
                    for holding in sorted(holders, key=lambda h: (h.sweep, h.label)):
                        found.append((Match(holding.sweep, env, holding.label, holding.configs & expected,
                                            len(expected), definition), holding))

    # A scale's votes: how many of the figure's series some sweep at that scale holds whole.
    votes: dict[tuple, int] = {}
    for found in candidates.values():
        for scale in {sweeps[m.sweep].identity_scale for m, _ in found if len(m.configs) == m.expected}:
            votes[scale] = votes.get(scale, 0) + 1

    matches = Matches({}, [], {}, sweeps)
    for (env, index), found in candidates.items():
        if not found:
            matches.absent.append((env, index))
            continue
        series = figure.series[index]

        def rank(item):
            match, holding = item
            info = sweeps[match.sweep]
            origin = 0 if restrict else _origin_rank(series.presets, info)
            return ((-len(match.configs) / match.expected, -votes.get(info.identity_scale, 0), origin),
                    (match.definition.alternative, -holding.runs, match.sweep, match.label))

        found.sort(key=rank)
        best, best_rank = found[0][0], rank(found[0])[0]
        best_scale = sweeps[best.sweep].identity_scale
        rivals = sorted({m.sweep for m, h in found
                         if rank((m, h))[0] == best_rank and sweeps[m.sweep].identity_scale != best_scale}
                        | {best.sweep})
        if len(rivals) > 1:
            matches.ambiguous[(env, index)] = rivals
        else:
            matches.found[(env, index)] = best
    return matches


def _origin_rank(presets: tuple[str, ...], info: SweepInfo) -> int:
    """0: made from or named like one of the presets; 1: its file includes one; 2: neither."""
    if presets and ({info.source, info.name} & set(presets)):
        return 0
    if info.includes & set(presets):
        return 1
    return 2


def _included(spec_text: str | None) -> list[str]:
    """The presets or files a stored sweep definition names in its ``include`` list."""
    include = json_object(spec_text).get("include", [])
    return [name for name in include if isinstance(name, str)] if isinstance(include, list) else []


def create_command(preset: str, scale: dict, taken: Iterable[str]) -> str:
    """The command that creates a preset's sweep at a scale, with a free name when its own is taken."""
    flags = "".join(f" --{key.replace('_', '-')} {scale[key]}"
                    for key in ("runs", "train_steps", "grid_stride") if scale.get(key))
    width = scale.get("group_width", 0)
    if width != GROUP_WIDTH:
        flags += f" --group-width {width}"
    taken = set(taken)
    name = ""
    if preset in taken:
        suffix = 2
        while f"{preset}-{suffix}" in taken:
            suffix += 1
        name = f" --name {preset}-{suffix}"
    return f"aectl sweep create {preset}{flags}{name}"
