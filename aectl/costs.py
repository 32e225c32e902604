"""What a sweep will cost on this machine, from short runs measured here.

    estimate(plan)       core-seconds of every job of a plan, by (label, agent, env) and in all
    CostCache            measured costs, kept in a JSON file so that a machine measures each kind once
                         (again when it was measured while other work kept the machine busy)

A run's cost is modelled as ``train_steps x step + evaluations x evaluation``: ``step`` is one
training step with its update (the agent acting, the environment stepping, one minibatch update),
``evaluation`` one evaluation of ``eval_episodes`` greedy episodes, both timed on this machine in a
short run of the configuration itself, with one torch thread as a worker uses (a configuration of
the group engine, protocol ``group_width``, in a full group of that width, each member charged its
share of the group's time, as a worker's full groups charge it). Evaluations that
step gymnasium environments one by one (MuJoCo) are modelled from a few greedy actions and
environment steps as episodes that all run to the time limit, because timing a whole one (10,000
greedy actions) would take seconds per kind of run. Configurations that differ only in numbers
that do not change the arithmetic (learning rates, discount, scales) are one kind and measured
once. The estimate is the time of one process on a free core: several processes on one machine
each run slower (how much depends on the machine), and runs that diverge end early.
"""

from __future__ import annotations

import dataclasses
import json
import os
import platform
import statistics
import tempfile
import time
from pathlib import Path
from typing import TYPE_CHECKING, Callable

from aectl import __version__
from aectl.build import code_fingerprint

if TYPE_CHECKING:  # at run time only measure() needs the runner, and imports it (and torch) itself
    from aectl.config import RunConfig

# Parameters that change values, never the amount of arithmetic of a step.
COST_FREE_PARAMS = ("gamma", "tau", "rho", "eval_action", "exploration")
COST_FREE_SUFFIXES = ("_lr", "_scale")

WARM_UP_UPDATES = 5          # updates before timing: first calls allocate and warm caches
TIMED_SECONDS = 0.1          # timing stops after this long ...
TIMED_STEPS = (5, 200)       # ... but never before the first number, nor after the second


# A probe timed while other work kept more than this share of the cores busy (1-minute load
# average per core) ran slower than the workers will: it is timed again once the machine is quieter.
BUSY_LOAD_PER_CORE = 0.5


def load_per_core() -> float | None:
    """The 1-minute load average per core, None where the system does not say."""
    try:
        return os.getloadavg()[0] / (os.cpu_count() or 1)
    except (AttributeError, OSError):
        return None


@dataclasses.dataclass(frozen=True)
class RunCost:
    step_s: float            # one training step with its update
    evaluation_s: float      # one evaluation (all its episodes)
    load: float | None = None  # load_per_core() when it was timed (None: not recorded)

    @property
    def timed_busy(self) -> bool:
        return self.load is not None and self.load > BUSY_LOAD_PER_CORE

    def training_seconds(self, protocol: dict) -> float:
        return protocol["train_steps"] * self.step_s

    def evaluation_seconds(self, protocol: dict) -> float:
        evaluations = protocol["train_steps"] // protocol["eval_every"] + 1   # step 0 included
        return evaluations * self.evaluation_s

    def run_seconds(self, protocol: dict) -> float:
        return self.training_seconds(protocol) + self.evaluation_seconds(protocol)


def cost_kind(config: RunConfig | dict) -> str:
    """The configuration (or its stored JSON form, as a dict) with what does not change its cost
    left out, as canonical JSON."""
    fields = config if isinstance(config, dict) else dataclasses.asdict(config)
    params = {name: value for name, value in fields["params"].items()
              if name not in COST_FREE_PARAMS and not name.endswith(COST_FREE_SUFFIXES)}
    protocol = {name: fields["protocol"][name] for name in ("batch_size", "eval_episodes", "group_width")
                if name in fields["protocol"]}
    return json.dumps([fields["agent"], fields["env_id"], fields["env_kwargs"], params, protocol],
                      sort_keys=True, separators=(",", ":"))


def measure(config: RunConfig) -> RunCost:
    """Time training steps and one evaluation of a short run of ``config`` (seed 0)."""
    import torch

    from aectl.run_result import Diverged
    from aectl.runner import Run

    batch = config.protocol["batch_size"]
    # Gradient ascent on Q stops once the actions settle, which on a barely trained Q they do at
    # once, while later in a run it takes most of its steps: time it taking every step.
    params = {**config.params, "ascent_tol": 0.0} if "ascent_tol" in config.params else config.params
    # Evaluations only where this function asks for one; a buffer no larger than the probe needs.
    probe = dataclasses.replace(config, params=params, protocol={
        **config.protocol, "train_steps": batch + WARM_UP_UPDATES + TIMED_STEPS[1] + 1, "eval_every": 10**9})
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    load = load_per_core()  # before the probe adds its own
    if probe.protocol.get("group_width"):
        try:
            return RunCost(*_group_seconds(probe, probe.protocol["group_width"]), load)
        finally:
            torch.set_num_threads(threads)
    run = Run(probe, seed=0)
    try:
        run.begin(evaluate=False)
        for _ in range(batch + WARM_UP_UPDATES):
            run.step()
        step_s = _seconds_per_step(run.step, TIMED_SECONDS)
        evaluation_s = _evaluation_seconds(run)
    except (Diverged, RuntimeError, ValueError) as error:
        # A setting that diverges within a few steps (non-finite numbers can also make an operation
        # fail, as in the runner) ends early: charge what it took per step so far.
        if not isinstance(error, Diverged) and run.agent.parameters_finite():
            raise
        step_s, evaluation_s = run.wall_time() / max(run.t, 1), 0.0
    finally:
        run.close()
        torch.set_num_threads(threads)
    return RunCost(step_s, evaluation_s, load)


def _seconds_per_step(step: Callable[[], None], budget_s: float,
                      going: Callable[[], bool] = lambda: True) -> float:
    """The mean time of ``step`` over TIMED_STEPS[0] to TIMED_STEPS[1] calls, stopping once
    ``budget_s`` has passed after the first number (or once ``going()`` is false)."""
    steps, started = 0, time.perf_counter()
    while going() and steps < TIMED_STEPS[1] and (steps < TIMED_STEPS[0]
                                                  or time.perf_counter() - started < budget_s):
        step()
        steps += 1
    return (time.perf_counter() - started) / max(steps, 1)


def _group_seconds(probe: RunConfig, width: int) -> tuple[float, float]:
    """One member's share of a training step and of an evaluation of a full group of ``probe``
    (seeds 0 .. width - 1); members that diverge end, as in a worker's group."""
    from aectl.evaluator import GymEpisodes
    from aectl.group_runner import GroupRun

    with GroupRun([([probe], seed) for seed in range(width)]) as group:
        for run in group.runs:
            run.begin(evaluate=False)
        for _ in range(probe.protocol["batch_size"] + WARM_UP_UPDATES):
            group.step()
        step_s = _seconds_per_step(group.step, TIMED_SECONDS * width, going=lambda: any(group.live)) / width
        if isinstance(group.runs[0].evaluate.episodes, GymEpisodes):
            return step_s, _evaluation_seconds(group.runs[0])   # evaluated member by member
        # The median of a few: one evaluation is milliseconds, which one pause of the process
        # can multiply (seen: 15 ms against 2 ms on a quiet machine).
        return step_s, statistics.median(_timed(group.evaluate_live) for _ in range(3)) / width


def _timed(work: Callable[[], None]) -> float:
    started = time.perf_counter()
    work()
    return time.perf_counter() - started


def _evaluation_seconds(run) -> float:
    """One evaluation of the run's agent: timed whole where episodes run batched (Bimodal, Pendulum:
    milliseconds), else modelled from a few steps, as every episode running to the time limit."""
    import numpy as np
    import torch

    from aectl.evaluator import GymEpisodes

    episodes = run.evaluate.episodes
    if not isinstance(episodes, GymEpisodes):
        started = time.perf_counter()
        run.evaluate(run.agent)
        return time.perf_counter() - started
    envs = episodes.envs
    length = envs[0].spec.max_episode_steps if envs[0].spec and envs[0].spec.max_episode_steps else 1000
    obs = torch.from_numpy(np.stack([env.reset(seed=i)[0] for i, env in enumerate(envs)]).astype(np.float32))
    calls, started = 0, time.perf_counter()
    while calls < TIMED_STEPS[0] or (calls < TIMED_STEPS[1]
                                     and time.perf_counter() - started < TIMED_SECONDS / 2):
        actions = run.agent.evaluation_action(obs).numpy()
        calls += 1
    greedy_s = (time.perf_counter() - started) / calls
    env, steps, started = envs[0], 0, time.perf_counter()
    while steps < TIMED_STEPS[0] or (steps < TIMED_STEPS[1]
                                     and time.perf_counter() - started < TIMED_SECONDS / 2):
        _, _, terminated, truncated, _ = env.step(actions[0])
        if terminated or truncated:
            env.reset()
        steps += 1
    env_step_s = (time.perf_counter() - started) / steps
    return length * (greedy_s + len(envs) * env_step_s)


def default_cache_path() -> Path:
    cache_home = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    root = os.environ.get("AECTL_CACHE_DIR") or Path(cache_home) / "aectl"
    return Path(root) / "run-costs.json"


def machine_key() -> str:
    """What a measurement is valid for: this host, its processor, this aectl (its version and its
    code: an editable install changes without a new version) and this torch."""
    from importlib import metadata

    # The installed distribution's version is torch.__version__, read without importing torch.
    return (f"{host_key()}|aectl {__version__} {code_fingerprint()}|torch {metadata.version('torch')}")


def host_key() -> str:
    return f"{platform.node()}|{platform.machine()}|{platform.processor()}|{os.cpu_count()}"


class CostCache:
    """Measured costs by kind, for this machine; a file that cannot be read is measured afresh."""

    def __init__(self, path: Path | None = None):
        self.path = path or default_cache_path()
        self.machine = machine_key()
        try:
            stored = json.loads(self.path.read_text())
            self.costs = {kind: RunCost(**cost) for kind, cost in stored.get(self.machine, {}).items()}
        except (OSError, ValueError, TypeError, AttributeError):
            self.costs = {}
        self.changed = False

    def get(self, config: RunConfig) -> RunCost:
        """The cost of ``config``'s kind, timed now if it is not cached, or was timed on a busy
        machine and this one is quiet now (timing it on a busy machine again would not help)."""
        kind = cost_kind(config)
        if self._needs_timing(kind):
            self.costs[kind] = measure(config)
            self.changed = True
        return self.costs[kind]

    def _needs_timing(self, kind: str) -> bool:
        if kind not in self.costs:
            return True
        cost = self.costs[kind]
        if cost.load is None or not cost.timed_busy:   # timed_busy: a load was recorded, and high
            return False
        # Quiet now, and by a margin: a load hovering around the threshold does not re-time every time.
        load = load_per_core()
        return load is not None and load <= min(BUSY_LOAD_PER_CORE, cost.load / 2)

    def untimed(self, configs) -> list[RunConfig]:
        """One configuration of each kind among ``configs`` that ``get`` would time."""
        kinds: dict[str, RunConfig] = {}
        for config in configs:
            kinds.setdefault(cost_kind(config), config)
        return [config for kind, config in kinds.items() if self._needs_timing(kind)]

    def missing(self, configs) -> int:
        return len(self.untimed(configs))

    @property
    def busy(self) -> int:
        """How many cached kinds were timed on a busy machine."""
        return sum(cost.timed_busy for cost in self.costs.values())

    def save(self) -> None:
        """Write the measurements back (best effort: an unwritable cache only means measuring again)."""
        if not self.changed:
            return
        try:
            stored = json.loads(self.path.read_text()) if self.path.exists() else {}
        except (OSError, ValueError):
            stored = {}
        stored = stored if isinstance(stored, dict) else {}
        # Measurements of this host with other code or another torch describe nothing that runs here now.
        host = host_key() + "|"
        stored = {key: value for key, value in stored.items() if not key.startswith(host)}
        stored[self.machine] = {kind: dataclasses.asdict(cost) for kind, cost in sorted(self.costs.items())}
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            # A temporary file of this process's own, renamed over the cache: two listings at once
            # never leave a half-written file, the last one's measurements win.
            with tempfile.NamedTemporaryFile("w", dir=self.path.parent, prefix=".run-costs-",
                                             delete=False) as file:
                file.write(json.dumps(stored, indent=1, sort_keys=True))
            os.replace(file.name, self.path)
        except OSError:
            pass
        self.changed = False


@dataclasses.dataclass(frozen=True)
class Estimate:
    core_seconds: float                             # every job once
    by_group: dict[tuple[str, str, str], float]     # (label, agent, env) -> core-seconds of its jobs

    def wall_seconds(self, procs: int) -> float:
        """Wall time with ``procs`` workers on as many free cores (a sweep's jobs are independent)."""
        return self.core_seconds / max(procs, 1)


def estimate(plan, cache: CostCache) -> Estimate:
    """Core-seconds of every job of ``plan`` (a sweeps.SweepPlan), measuring the kinds not yet cached.

    A configuration that two labels share (a variant two figures draw) runs once: each label's
    group counts it, the total counts it once, with the most runs any label asks of it. Likewise
    configurations that differ only in how they evaluate (sample vs mean action) train once, as a
    worker runs them (aectl.runner.run_together): the total counts their training once and each
    one's evaluations."""
    by_group: dict[tuple[str, str, str], float] = {}
    training: dict[str, float] = {}     # training key -> seconds of its training, most runs asked
    evaluation: dict[str, float] = {}   # config id -> seconds of its evaluations
    for member in plan.members:
        cost, protocol = cache.get(member.config), member.config.protocol
        trained = member.runs * cost.training_seconds(protocol)
        evaluated = member.runs * cost.evaluation_seconds(protocol)
        key = (member.label, member.config.agent, member.config.env)
        by_group[key] = by_group.get(key, 0.0) + trained + evaluated
        training_key = member.config.training_key()
        training[training_key] = max(training.get(training_key, 0.0), trained)
        evaluation[member.config_id] = max(evaluation.get(member.config_id, 0.0), evaluated)
    return Estimate(sum(training.values()) + sum(evaluation.values()), by_group)


def hours_text(seconds: float) -> str:
    """A duration as a person reads it: 40 s, 12 min, 3.4 h, 2.1 days."""
    if seconds < 90:
        return f"{seconds:.0f} s"
    if seconds < 90 * 60:
        return f"{seconds / 60:.0f} min"
    if seconds < 48 * 3600:
        return f"{seconds / 3600:.1f} h"
    return f"{seconds / 86400:.1f} days"
