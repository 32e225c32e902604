"""What every stacked agent shares: its device, putting a member's slice back into its own agent,
and keeping a member's slice as it is through an update.

A stack is built on the host from its members' agents, then moved whole to its device (``to``):
the agents, their generators, replay buffers and environments stay on the host. What crosses
between them is small and crosses once per call: observations in (``observed``), actions out
(``on_host``), random draws in (``networks.member_draws``: each member's generator draws on the
host, as its single run draws, and the stacked draw is moved). On the host nothing moves
(``Tensor.to`` returns the tensor itself), so the CPU's numbers are those of a stack never moved.
"""

from __future__ import annotations

import contextlib
import copy
import dataclasses
from typing import Any, ClassVar, Iterator, Sequence

import numpy as np
import torch
from torch import nn

from agents.params import evaluation_choices


class StackedAgent:
    """A stacked agent names its stacks (StackedParameters and StackedAdam, each with
    ``write_member``) by the attribute names its members' agents use for the same networks and
    optimisers; ``members`` are those agents."""

    members: list
    generators: list
    params: Any   # the first member's parameters: every member's but the learning rates
    action_dim: int
    low: torch.Tensor
    high: torch.Tensor
    # The stacks an evaluation needs (the policy), and every stack a checkpoint needs.
    policy_stacks: ClassVar[tuple[str, ...]] = ()
    trained_stacks: ClassVar[tuple[str, ...]] = ()
    device = torch.device("cpu")   # where the stacks and the computation are (``to``)

    def take_members(self, members: Sequence, generators: Sequence[torch.Generator] = ()):
        """Keep the members' agents and their torch generators (none for an agent that draws from
        numpy only); returns the first member, whose settings are every member's: its parameters
        but the learning rates, the action box and the action's dimension."""
        self.members, self.generators = list(members), list(generators)
        first = self.members[0]
        self.params, self.action_dim = first.params, first.action_dim
        self.low, self.high = first.low, first.high
        return first

    def to(self, device: torch.device | str) -> "StackedAgent":
        """This stack, moved to ``device``: every tensor it holds (stacks, optimiser state, the
        box and other constants), each moved once, so that tensors shared by several of its
        parts (a stack's parameters and the optimiser that trains them) stay one tensor. The
        members' own agents stay on the host; a module read for its layout (a mixture head) is
        moved as a copy. On the host it changes nothing."""
        device = torch.device(device)
        if device != self.device:
            moved: dict[int, Any] = {}
            for name, value in list(vars(self).items()):
                if name not in ("members", "generators"):
                    setattr(self, name, _moved(value, device, moved))
            self.device = device
        return self

    def observed(self, obs: np.ndarray) -> torch.Tensor:
        """Every member's observation [S, obs_dim] as the stack's input [S, 1, obs_dim]."""
        return torch.from_numpy(obs).to(self.device).unsqueeze(1)

    @staticmethod
    def on_host(actions: torch.Tensor) -> np.ndarray:
        """Actions computed by the stack, as the environments take them."""
        return actions.cpu().numpy()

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


def _moved(value: Any, device: torch.device, moved: dict[int, Any]) -> Any:
    """``value`` with every tensor in it on ``device``; ``moved`` maps each tensor already moved
    (by id) to its copy, so a tensor reached twice is moved once. A leaf that requires gradients
    stays a leaf that requires them."""
    if id(value) in moved:
        return moved[id(value)]
    if isinstance(value, torch.Tensor):
        result: Any = value.detach().to(device).requires_grad_(value.requires_grad)
    elif isinstance(value, nn.Module):
        result = copy.deepcopy(value).to(device)
    elif isinstance(value, list):
        result = [_moved(item, device, moved) for item in value]
    elif isinstance(value, tuple):   # a plain tuple, or a named one (rebuilt field by field)
        items = [_moved(item, device, moved) for item in value]
        result = type(value)(*items) if hasattr(value, "_fields") else tuple(items)
    elif isinstance(value, dict):
        result = {key: _moved(item, device, moved) for key, item in value.items()}
    elif hasattr(value, "__dict__") and type(value).__module__.startswith("agents.stacked"):
        result = copy.copy(value)   # a stack (StackedParameters, StackedAdam): its tensors moved
        for name, item in list(vars(value).items()):
            setattr(result, name, _moved(item, device, moved))
    else:
        return value   # numbers, strings, parameters' dataclasses: the same on every device
    moved[id(value)] = result
    return result
