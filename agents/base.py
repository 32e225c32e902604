"""What the runner needs from an agent, and what every agent gets for free.

An agent is built from the environment's spaces, its hyperparameters and the run's numpy generator
(torch's global generator is seeded by the runner). The runner calls ``start_episode`` at every
episode start, ``act`` for one exploratory action, ``update`` once per step with a replay batch,
and ``evaluation_action`` with a batch of states when it evaluates.
"""

from __future__ import annotations

import contextlib
import dataclasses
from typing import ClassVar, Iterator

import numpy as np
import torch
from gymnasium import spaces

from agents.diagnostics import DESCRIPTIONS, diagnostic_value
from agents.noise import OUNoise
from agents.params import AgentParams, evaluation_choices
from agents.replay import Batch


class IncompatibleEnvironment(ValueError):
    """The agent cannot act in this environment (for example a grid argmax over a 6-D action)."""


class Agent:
    key: ClassVar[str]
    name: ClassVar[str]
    Params: ClassVar[type[AgentParams]] = AgentParams
    # What ``note`` may report about an update (agents/diagnostics.py); the runner asks for them.
    diagnostic_names: ClassVar[tuple[str, ...]] = ()
    # What a checkpoint holds (``state_dict``), by attribute name: every network, target network
    # and optimiser the agent trains, then the base's OU noise and generator; a name may hold a
    # list, tuple or dict of them, and a tensor or array of learning state. The test
    # tests/test_checkpoint_contents.py fails for an attribute that holds a tensor, array,
    # module, optimiser or generator and is neither here nor in ``fixed``.
    checkpointed: ClassVar[tuple[str, ...]] = ("ou", "rng")
    # Attributes holding tensors that training never changes (the action box, a grid of actions):
    # left out of checkpoints, the agent builds them again from its spaces and parameters.
    fixed: ClassVar[tuple[str, ...]] = ("low", "high")
    _noted: dict[str, float] | None = None   # the values of the update being recorded, if any

    def __init__(self, obs_space: spaces.Box, action_space: spaces.Box, params: AgentParams,
                 rng: np.random.Generator):
        self.params = params
        self.rng = rng
        self.obs_dim = int(np.prod(obs_space.shape))
        self.action_dim = int(np.prod(action_space.shape))
        self.low = torch.as_tensor(action_space.low, dtype=torch.float32)
        self.high = torch.as_tensor(action_space.high, dtype=torch.float32)
        self.ou = OUNoise(self.action_dim, rng)

    # -- what the runner calls -------------------------------------------------------------------
    @classmethod
    def check_environment(cls, obs_space: spaces.Space, action_space: spaces.Space,
                          params: AgentParams) -> None:
        """Raise IncompatibleEnvironment if this agent cannot run here. Default: any Box actions."""
        if not isinstance(action_space, spaces.Box) or not isinstance(obs_space, spaces.Box):
            raise IncompatibleEnvironment(f"{cls.key} needs continuous (Box) observations and actions")

    @classmethod
    def env_defaults(cls, env: str) -> dict:
        """Hyperparameter defaults that depend on the environment (the study uses a few)."""
        return {}

    def start_episode(self) -> None:
        self.ou.reset()

    def act(self, obs: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def evaluation_action(self, obs: torch.Tensor) -> torch.Tensor:
        """The actions the evaluation takes at a batch of states: greedy for most agents, a sample of
        the policy for those evaluated by sampling (``eval_action = "sample"``, Soft Q-learning)."""
        raise NotImplementedError

    def update(self, batch: Batch) -> float:
        """One gradient update; returns the sum of its losses so the runner can spot divergence."""
        raise NotImplementedError

    @contextlib.contextmanager
    def evaluating_as(self, params: AgentParams) -> Iterator[None]:
        """Evaluate as the agent built with ``params`` would: parameters that differ from this
        agent's only in evaluation-only fields (``param(evaluation=True)``), which the agent reads
        when it evaluates, so one training serves several ways of evaluating."""
        evaluation_only = evaluation_choices(type(self.params))
        differ = [f.name for f in dataclasses.fields(params)
                  if getattr(params, f.name) != getattr(self.params, f.name)
                  and f.name not in evaluation_only]
        if type(params) is not type(self.params) or differ:
            raise ValueError(f"{self.key}: cannot evaluate as an agent trained differently "
                             f"({', '.join(differ)})")
        trained_with, self.params = self.params, params
        try:
            yield
        finally:
            self.params = trained_with

    # -- diagnostics (agents/diagnostics.py) -----------------------------------------------------
    @contextlib.contextmanager
    def recording_diagnostics(self) -> Iterator[dict[str, float]]:
        """Collect what the updates inside the block ``note``; yields the dict they fill."""
        noted: dict[str, float] = {}
        self._noted = noted
        try:
            yield noted
        finally:
            self._noted = None

    @property
    def recording(self) -> bool:
        """True inside ``recording_diagnostics``: a value that costs operations is computed only then."""
        return self._noted is not None

    def note(self, **values) -> None:
        """Report values of the update under way, while it is recorded; otherwise do nothing."""
        if self._noted is None:
            return
        for name, value in values.items():
            if name not in self.diagnostic_names or name not in DESCRIPTIONS:
                raise ValueError(f"{self.key}: diagnostic {name!r} is not among its diagnostic_names")
            self._noted[name] = diagnostic_value(value)

    # -- helpers shared by agents ----------------------------------------------------------------
    def clip(self, actions: torch.Tensor) -> torch.Tensor:
        return torch.maximum(torch.minimum(actions, self.high), self.low)

    def with_ou_noise(self, action: torch.Tensor) -> np.ndarray:
        """A greedy action plus the episode's OU noise, clipped to the action box."""
        return self.noisy_in_box(action, self.ou.sample())

    def noisy_in_box(self, actions: torch.Tensor, noise: np.ndarray) -> np.ndarray:
        """Greedy actions (any leading shape) plus exploration noise in float64, clipped to the
        action box, as float32: element by element, so a group's rows get each member's numbers."""
        noisy = actions.detach().cpu().numpy().astype(np.float64) + noise
        return np.clip(noisy, self.low.numpy(), self.high.numpy()).astype(np.float32)

    def parameters_finite(self) -> bool:
        """False once any network weight is NaN or infinite (the run has diverged)."""
        return all(bool(torch.isfinite(p).all()) for name in self.checkpointed
                   for module in _leaves(getattr(self, name))
                   if isinstance(module, torch.nn.Module) for p in module.parameters())

    def state_dict(self) -> dict:
        """Everything that changes during training, for checkpoints: the state of each attribute
        that ``checkpointed`` names, under its name. An agent that keeps other changing state (a
        counter, a schedule) names it there if it is a tensor or array, or else extends both
        methods, or a resumed run would not match an uninterrupted one."""
        return {name: _state_of(getattr(self, name)) for name in self.checkpointed}

    def load_state_dict(self, state: dict) -> None:
        # The OU noise shares the agent's generator: both positions were taken at the same moment,
        # so whichever of the two loads last restores the same one.
        for name in self.checkpointed:
            _load_state(getattr(self, name), state[name])


def _leaves(value) -> Iterator:
    """The objects a checkpointed attribute holds, through lists, tuples and dicts."""
    if isinstance(value, (list, tuple)):
        for item in value:
            yield from _leaves(item)
    elif isinstance(value, dict):
        for item in value.values():
            yield from _leaves(item)
    else:
        yield value


def _state_of(value):
    """A checkpointed attribute's state: a generator's position, a copy of a tensor or array, the
    state dict of anything else (module, optimiser, OU noise), in lists and dicts shaped as the
    attribute's."""
    if isinstance(value, np.random.Generator):
        return value.bit_generator.state
    if isinstance(value, torch.Generator):
        return value.get_state()
    if isinstance(value, torch.Tensor):
        return value.detach().clone()
    if isinstance(value, np.ndarray):
        return value.copy()
    if isinstance(value, (list, tuple)):
        return [_state_of(item) for item in value]
    if isinstance(value, dict):
        return {key: _state_of(item) for key, item in value.items()}
    return value.state_dict()


def _load_state(value, state) -> None:
    """Restore what ``_state_of(value)`` returned into ``value``, in place."""
    if isinstance(value, np.random.Generator):
        value.bit_generator.state = state
    elif isinstance(value, torch.Generator):
        value.set_state(state)
    elif isinstance(value, torch.Tensor):
        with torch.no_grad():
            value.copy_(state)
    elif isinstance(value, np.ndarray):
        value[...] = state
    elif isinstance(value, (list, tuple)):
        if len(value) != len(state):
            raise ValueError(f"checkpoint holds {len(state)} items where the agent has {len(value)}")
        for item, item_state in zip(value, state):
            _load_state(item, item_state)
    elif isinstance(value, dict):
        for key, item in value.items():
            _load_state(item, state[key])
    else:
        value.load_state_dict(state)


def obs_tensor(obs: np.ndarray) -> torch.Tensor:
    """One observation as a float32 batch of one."""
    return torch.as_tensor(np.asarray(obs, dtype=np.float32)).unsqueeze(0)
