"""The configurations one run evaluates: its own and its evaluation variants, each with its evaluator
and its result.

Variants differ from the run's configuration only in evaluation-only parameters
(``config.evaluation_variants()``). The run trains once and evaluates every configuration its own
way; each gets the result a run of its own would give, bit for bit, because training never depends
on how a run evaluates (aectl/evaluator.py). A configuration whose evaluation diverges stops there,
as its own run would; the others go on. What training produces (steps, episodes, diagnostics) is
recorded for every configuration still running.
"""

from __future__ import annotations

import dataclasses
from typing import Callable, Sequence

from aectl.config import RunConfig
from aectl.evaluator import Evaluator
from aectl.run_result import Diverged, RunResult
from agents.base import Agent
from agents.params import AgentParams


def check_variants(config: RunConfig, variants: Sequence[RunConfig]) -> None:
    """ValueError for a variant that would not train as ``config`` does."""
    allowed = config.evaluation_variants()
    for variant in variants:
        if variant not in allowed:
            raise ValueError(f"config {variant.config_id} does not train as {config.config_id} does")


@dataclasses.dataclass
class Evaluated:
    """One configuration's share of a run: its parameters, its evaluator and its result."""

    config: RunConfig
    params: AgentParams
    evaluate: Evaluator
    result: RunResult


class Evaluations:
    def __init__(self, configs: Sequence[RunConfig], seed: int):
        self.members = [Evaluated(c, c.agent_params(), Evaluator(c, seed), RunResult.empty())
                        for c in configs]

    @property
    def results(self) -> list[RunResult]:
        return [member.result for member in self.members]

    def live(self) -> list[Evaluated]:
        """The configurations whose run is still going (not diverged)."""
        return [member for member in self.members if not member.result.diverged]

    def evaluate(self, agent: Agent, step: int, should_stop: Callable[[], bool] | None = None,
                 members: Sequence[Evaluated] | None = None) -> None:
        """Every live configuration's evaluation of ``agent`` at training step ``step`` (of those
        among ``members``, if given)."""
        for member in self.live():
            if members is not None and member not in members:
                continue
            try:
                with agent.evaluating_as(member.params):
                    mean, std = member.evaluate(agent, should_stop)
            except Diverged:
                member.result.diverged = True
                continue
            member.result.eval_steps.append(step)
            member.result.eval_means.append(mean)
            member.result.eval_stds.append(std)

    def took_step(self, t: int) -> None:
        for member in self.live():
            member.result.steps = t

    def ended_episode(self, episode_return: float, length: int) -> None:
        for member in self.live():
            member.result.episode_returns.append(episode_return)
            member.result.episode_lengths.append(length)

    def noted(self, t: int, diagnostics: dict[str, float]) -> None:
        for member in self.live():
            member.result.diagnostics.extend([t, name, value] for name, value in diagnostics.items())

    def diverge(self) -> None:
        """Training diverged: every configuration still running ends here."""
        for member in self.live():
            member.result.diverged = True

    def charge(self, wall_time: float) -> None:
        """Each configuration is charged its share of the time of their shared training, so that a
        sweep's wall times still add up to the time its workers spent."""
        for member in self.members:
            member.result.wall_time = wall_time / len(self.members)

    def close(self) -> None:
        for member in self.members:
            member.evaluate.close()
