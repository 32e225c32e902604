"""What every stacked agent shares: putting a member's slice back into its own agent, and keeping a
member's slice as it is through an update."""

from __future__ import annotations

import contextlib
import dataclasses
from typing import Any, ClassVar, Iterator, Sequence

import numpy as np
import torch

from agents.params import evaluation_choices


class StackedAgent:
    """A stacked agent names its stacks (StackedParameters and StackedAdam, each with
    ``write_member``) by the attribute names its members' agents use for the same networks and
    optimisers; ``members`` are those agents."""

    members: list
    params: Any   # the first member's parameters: every member's but the learning rates
    # The stacks an evaluation needs (the policy), and every stack a checkpoint needs.
    policy_stacks: ClassVar[tuple[str, ...]] = ()
    trained_stacks: ClassVar[tuple[str, ...]] = ()

    @staticmethod
    def evaluation_draws(params) -> bool:
        """Whether this configuration's evaluation draws random numbers (a sampled action, or a
        search from random starts): the stack then evaluates it by ``sampled_evaluation_actions``,
        each member's draws from its own evaluation generator; otherwise by
        ``evaluation_actions``, deterministically. An agent whose evaluation draws says so."""
        return False

    def evaluation_params(self, params):
        """The stack's parameters evaluating as ``params`` does: its own (every member's but the
        learning rates) with ``params``' evaluation-only fields, as ``Agent.evaluating_as`` takes
        them for a single run (one training serves several ways of evaluating)."""
        return dataclasses.replace(self.params, **{name: getattr(params, name)
                                                   for name in evaluation_choices(type(params))})

    @contextlib.contextmanager
    def evaluating_with(self, params) -> Iterator[None]:
        """Every member evaluates with ``params`` (from ``evaluation_params``) inside the block."""
        trained_with, self.params = self.params, params
        try:
            yield
        finally:
            self.params = trained_with

    def with_ou_noise(self, greedy: torch.Tensor) -> np.ndarray:
        """Every member's greedy action [S, D] plus its episode's OU noise, clipped to the box, as
        ``Agent.with_ou_noise`` gives each: one draw per member from its own process, then the
        sum and the clip for all members at once (element by element, so the same numbers)."""
        return self.members[0].noisy_in_box(greedy, np.stack([member.ou.sample() for member in self.members]))

    def write_policy(self, member: int) -> None:
        """Member ``member``'s current policy into its agent (enough to evaluate it)."""
        self._write(member, self.policy_stacks)

    def write_back(self, member: int) -> None:
        """Member ``member``'s whole training state into its agent (networks and optimisers)."""
        self._write(member, self.trained_stacks)

    @contextlib.contextmanager
    def unchanged(self, members: Sequence[int], generators: Sequence[torch.Generator]) -> Iterator[None]:
        """Members ``members``' slices of every trained stack (networks, targets, optimiser state)
        and their ``generators`` (one per slot) as they were before the block: an update computes
        every slot, and a member that does not learn yet must come out of it untouched."""
        if not members:   # every live member learns: the common case, nothing to keep
            yield
            return
        tensors = [t for name in self.trained_stacks for t in getattr(self, name).member_tensors()]
        kept = [(i, [t[i].clone() for t in tensors], generators[i].get_state()) for i in members]
        try:
            yield
        finally:
            with torch.no_grad():
                for i, slices, stream in kept:
                    for t, before in zip(tensors, slices):
                        t[i].copy_(before)
                    generators[i].set_state(stream)

    def _write(self, member: int, names: tuple[str, ...]) -> None:
        agent = self.members[member]
        for name in names:
            getattr(self, name).write_member(member, getattr(agent, name))
