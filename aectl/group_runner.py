"""Several runs of one kind trained together: one stacked update per step for the whole group.

    build each member's Run as a single run builds it (same seed, same initial weights and streams)
    stack the members' agents, padded with idle copies to the engine's fixed width
    evaluate every member at step 0
    for t = 1 .. train_steps:
        one stacked forward: every member's exploratory action
        each member steps its own environment and stores its transition
        one stacked update, each member from a batch of its own replay buffer
        each member ends its episode, evaluates on schedule (its own evaluator, its own weights)

Members share nothing but the tensors' batch dimension: every random number a member draws comes
from its own generators, and its loss is a mean over its own batch. A member's numbers depend on
its configuration, its seed and the group's width, never on which runs share the group or where it
sits: the batched products compute each member's slice alike at any position, provided the width
is the same (tests/test_group_runner.py). The width is therefore fixed (``GROUP_WIDTH``); a smaller
group is padded with idle members, whose numbers are discarded. The results are not bitwise those
of aectl/runner.py, whose single-run products round differently; in distribution they are the same
(docs/performance.md).

A member that diverges ends there, as in a single run, while the others go on; its slot keeps
being computed and ignored. Checkpoints are per member and in a single run's format, so each
member resumes into any later group of the same width, beside runs at other steps: each member
keeps its own step count (Adam's too), and a member whose buffer does not yet hold a batch sits
out the update that the others take, its slices and generator put back as they were.
"""

from __future__ import annotations

import copy
import dataclasses
import functools
import json
import math
from typing import Any, Callable, Sequence

import numpy as np
import torch

from aectl.config import GROUP_WIDTH, RunConfig
from aectl.devices import resolve_device
from aectl.evaluator import EvaluationStopped
from aectl.group_evaluation import evaluate_together, evaluated_together
from aectl.run_result import Diverged, RunResult
from aectl.runner import Checkpoint, Run, RunInterrupted, flushing_denormals, restored_run
from aectl.stopwatch import Stopwatch
from agents.replay import Batch, StackedReplay
from agents.stacked import stacked_agent
from agents.stacked.registry import per_member_params

Member = tuple[Sequence[RunConfig], int]   # a run's configurations (the first trains) and seed


def group_kind(config: RunConfig) -> str:
    """What members of one group must share: the agent, the environment, the protocol and every
    parameter that is not per member (learning rates). Runs with equal kinds can share a group."""
    per_member = per_member_params(config.agent)
    shared = {k: v for k, v in dataclasses.asdict(config.agent_params()).items() if k not in per_member}
    return repr((config.agent, config.env, config.env_id, sorted(config.env_kwargs.items()),
                 sorted(config.protocol.items()), sorted(shared.items())))


@functools.lru_cache(maxsize=4096)
def kind_of_spec(spec: str) -> str | None:
    """``group_kind`` of a stored configuration (its JSON), or None for one this code cannot read.
    Cached: a worker looks up the same sweep's configurations at every group it claims."""
    try:
        return group_kind(RunConfig(**json.loads(spec)))
    except Exception:
        return None


class GroupRun:
    """Up to ``width`` runs of one kind between two steps, each at its own step."""

    def __init__(self, members: Sequence[Member], width: int | None = None,
                 states: Sequence[dict | None] | None = None,
                 on_progress: Callable[[int, int], None] | None = None, device: str = "cpu"):
        """``width``: the configurations' protocol ``group_width``, else GROUP_WIDTH; ``states``: a
        checkpoint state per member, or None (a state that cannot be restored is logged and that
        member starts from step 0, as a single run does); ``on_progress(t, T)``: called after each
        step with the first member's step; ``device``: where the stacked model computes ("cpu",
        "cuda", "cuda:1"; aectl/devices.py); the runs' agents, environments and replay buffers
        stay on the host, and a member's checkpoint is the same on any device."""
        if not members:
            raise ValueError("a group holds at least one run")
        width = width or members[0][0][0].protocol.get("group_width", GROUP_WIDTH)
        if len(members) > width:
            raise ValueError(f"a group holds 1 to {width} runs, got {len(members)}")
        kinds = {group_kind(configs[0]) for configs, _ in members}
        if len(kinds) != 1:
            raise ValueError("a group's runs must be of one kind (agent, environment, protocol and "
                             "every parameter but the learning rates)")
        self.width = width
        self.runs: list[Run] = []
        # Each member's torch generator: the global one's state after its run was built (or
        # restored), the stream its single run would go on drawing from.
        self.generators: list[torch.Generator] = []
        try:
            for k, ((configs, seed), state) in enumerate(zip(members, states or [None] * len(members))):
                run = restored_run(configs, seed, state, on_progress if k == 0 else None)
                self.runs.append(run)
                run.stopwatch = Stopwatch(share=len(members))  # charged its share of the group's time
                self.generators.append(generator_at(torch.get_rng_state()))
        except Exception:
            self.close()  # a run may be half-restored; none is handed out
            raise
        self.protocol = self.runs[0].protocol
        self.replay = StackedReplay([run.buffer for run in self.runs])
        agents = [run.agent for run in self.runs]
        idle = [copy.deepcopy(agents[-1]) for _ in range(width - len(agents))]
        idle_generators = [generator_at(self.generators[-1].get_state()) for _ in idle]
        stack = stacked_agent(agents + idle, self.generators + idle_generators)
        # Checked here, in the process that computes: a GPU's reproducible settings are per process.
        self.stack = stack.to(resolve_device(device))
        self.live = [not run.finished for run in self.runs]

    @property
    def steps(self) -> str:
        """The members' steps, for messages: "step 35", or "steps 35, 0" in a mixed group."""
        steps = [run.t for run in self.runs]
        return f"step {steps[0]}" if len(set(steps)) == 1 else f"steps {', '.join(map(str, steps))}"

    @property
    def results(self) -> list[list[RunResult]]:
        """Each member's results (one per configuration it evaluates), in the members' order."""
        return [run.results for run in self.runs]

    # -- the protocol ----------------------------------------------------------------------------
    def step(self) -> None:
        """Training step t + 1 of every live member."""
        live = [i for i, alive in enumerate(self.live) if alive]
        obs = self._padded([self.runs[i].obs for i in live], live)
        actions = self.stack.act(np.stack(obs).astype(np.float32))
        transitions: dict[int, tuple[np.ndarray, bool, bool]] = {}
        for i in live:
            transitions[i] = self._guarded(i, lambda run: run.take(actions[i]))
        learners = [i for i in live if self.live[i] and self.runs[i].ready_to_learn()]
        if learners:
            self._update(learners)
        for i in live:
            if self.live[i]:
                next_obs, terminated, truncated = transitions[i]
                self._guarded(i, lambda run: run.end_step(next_obs, terminated, truncated, evaluate=False))
        due = [i for i in live if self.live[i] and self.runs[i].evaluation_due()]
        if due:
            self._evaluate(due)
        for i in live:
            if self.live[i] and self.runs[i].finished:
                self.live[i] = False

    def evaluate_live(self) -> None:
        """Every live member evaluates now, off its schedule (aectl/costs.py times this)."""
        self._evaluate([i for i, alive in enumerate(self.live) if alive])

    def _evaluate(self, due: list[int]) -> None:
        """The members ``due`` evaluate: in one batch of episodes through the stack, the
        configurations it can evaluate so; the others with their run's own agent and evaluator."""
        runs = [self.runs[i] for i in due]
        together = evaluated_together(runs)
        if together:
            evaluate_together(together, due, self.stack, self.width, [run.t for run in runs])
        for k, i in enumerate(due):
            alone = [m for m in runs[k].evaluations.live() if all(m is not n for _, n in together)]
            if alone:
                self.stack.write_policy(i)
                self._guarded(i, lambda run: run.evaluations.evaluate(run.agent, run.t, run.should_stop,
                                                                      members=alone))

    def _update(self, learners: list[int]) -> None:
        """One stacked update; the live members that do not learn yet (a run that started beside
        resumed ones) come out of it as they went in."""
        stacked_batch = self.replay.sample(learners, self.width, self.protocol["batch_size"])
        stacked_batch = Batch(*(field.to(self.stack.device) for field in stacked_batch))
        recorded = [i for i in learners if self.runs[i].diagnostics_due(self.runs[i].t)]
        resting = [i for i, alive in enumerate(self.live) if alive and i not in learners]
        with flushing_denormals(), self.stack.unchanged(resting, self.generators):
            losses, noted = self.stack.update(stacked_batch, record=bool(recorded))
        # Read back once per update, not once per member: on a GPU each read waits for it.
        member_losses = losses.tolist()
        diagnostics = {name: value.tolist() for name, value in noted.items()}
        for i in learners:
            if not math.isfinite(member_losses[i]):
                self._diverge(i)
            elif i in recorded:
                self.runs[i].evaluations.noted(self.runs[i].t,
                                               {name: values[i] for name, values in diagnostics.items()})

    def _padded(self, items: list, members: list[int]) -> list:
        """``items`` of ``members`` placed at their slots of the full width; every other slot gets the
        first item (its computation is discarded)."""
        slots = [items[0]] * self.width
        for item, i in zip(items, members):
            slots[i] = item
        return slots

    def _guarded(self, i: int, phase: Callable[[Run], Any]) -> Any:
        """Run one phase of member i's step; a divergence ends that member, not the group."""
        try:
            return phase(self.runs[i])
        except Diverged:
            self._diverge(i)
        except (RuntimeError, ValueError):
            self.stack.write_back(i)  # the member's current weights, which its agent then checks
            if self.runs[i].agent.parameters_finite():
                raise
            self._diverge(i)
        return None

    def _diverge(self, i: int) -> None:
        self.runs[i].evaluations.diverge()
        self.live[i] = False

    def train(self, should_stop: Callable[[], bool] | None = None,
              checkpoints: Sequence[Checkpoint | None] | None = None) -> list[list[RunResult]]:
        """Run every member to its end; ``should_stop`` and ``checkpoints`` (one per member) as
        ``Run.train`` uses them, the periodic save due when the first member's checkpoint says so."""
        for run in self.runs:
            run.should_stop = should_stop
        try:
            for run in self.runs:
                if not run.started:
                    run.begin()
            while any(self.live):
                if should_stop and should_stop():
                    self.save(checkpoints)
                    raise RunInterrupted(f"stopped at {self.steps}")
                self.step()
                due = checkpoints and checkpoints[0] is not None and checkpoints[0].due()
                if due and any(self.live):
                    self.save(checkpoints)
        except EvaluationStopped:
            raise RunInterrupted(f"stopped during the evaluation at {self.steps}", saved=False) from None
        for run in self.runs:
            run.evaluations.charge(run.wall_time())
        return self.results

    # -- checkpoints -----------------------------------------------------------------------------
    def state_dicts(self) -> list[dict]:
        """Each member's state, in a single run's checkpoint format."""
        states = []
        outside = torch.get_rng_state()
        for i, run in enumerate(self.runs):
            self.stack.write_back(i)
            torch.set_rng_state(self.generators[i].get_state())  # the state a single run saves
            states.append(run.state_dict())
        torch.set_rng_state(outside)
        return states

    def save(self, checkpoints: Sequence[Checkpoint | None] | None) -> None:
        if not checkpoints:
            return
        for checkpoint, state in zip(checkpoints, self.state_dicts()):
            if checkpoint is not None:
                checkpoint.save(state)

    def close(self) -> None:
        for run in self.runs:
            run.close()

    def __enter__(self) -> "GroupRun":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def generator_at(state: torch.Tensor) -> torch.Generator:
    generator = torch.Generator()
    generator.set_state(state)
    return generator


def run_group(members: Sequence[Member], width: int | None = None, *,
              should_stop: Callable[[], bool] | None = None, device: str = "cpu") -> list[list[RunResult]]:
    """Train and evaluate ``members`` (each: its configurations and seed) as one group on
    ``device``; each member's results, in order. Every member must be of one kind (``group_kind``)."""
    with GroupRun(members, width, device=device) as group:
        return group.train(should_stop)


def run_one_in_group(configs: Sequence[RunConfig], seed: int, *,
                     should_stop: Callable[[], bool] | None = None,
                     on_progress: Callable[[int, int], None] | None = None,
                     checkpoint: Checkpoint | None = None, state: dict | None = None,
                     device: str = "cpu") -> list[RunResult]:
    """``aectl.runner.run_together`` for configurations whose protocol names a ``group_width``: the
    run trains alone in a group of that width (idle members beside it), so it gives the numbers it
    gives inside any group. A checkpoint that cannot be restored is ignored, as a single run
    ignores it."""
    with GroupRun([(configs, seed)], states=[state], on_progress=on_progress, device=device) as group:
        return group.train(should_stop, [checkpoint])[0]
