"""What the runner needs from an agent, and what every agent gets for free.

An agent is built from the environment's spaces, its hyperparameters and the run's numpy generator
(torch's global generator is seeded by the runner). The runner calls ``start_episode`` at every
episode start, ``act`` for one exploratory action, ``update`` once per step with a replay batch,
and ``greedy`` with a batch of states when it evaluates.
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

    def greedy(self, obs: torch.Tensor) -> torch.Tensor:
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
                  if getattr(params, f.name) != getattr(self.params, f.name) and f.name not in evaluation_only]
        if type(params) is not type(self.params) or differ:
            raise ValueError(f"{self.key}: cannot evaluate as an agent trained differently ({', '.join(differ)})")
        trained_with, self.params = self.params, params
        try:
            yield
        finally:
            self.params = trained_with

    # -- diagnostics (agents/diagnostics.py) -----------------------------------------------------
    @contextlib.contextmanager
    def recording_diagnostics(self) -> Iterator[dict[str, float]]:
        """Collect what the updates inside the block ``note``; yields the dict they fill."""
        self._noted = noted = {}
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
        noisy = action.detach().numpy().astype(np.float64) + self.ou.sample()
        return np.clip(noisy, self.low.numpy(), self.high.numpy()).astype(np.float32)

    def parameters_finite(self) -> bool:
        """False once any network weight is NaN or infinite (the run has diverged)."""
        return all(bool(torch.isfinite(p).all()) for module in vars(self).values()
                   if isinstance(module, torch.nn.Module) for p in module.parameters())

    def state_dict(self) -> dict:
        """Everything that changes during training, for checkpoints: networks, optimisers, the OU
        noise and the agent's generator. An agent that keeps other changing state (a counter, a
        schedule) extends both methods, or a resumed run would not match an uninterrupted one."""
        state = {name: value.state_dict() for name, value in vars(self).items()
                 if isinstance(value, (torch.nn.Module, torch.optim.Optimizer))}
        state["ou"] = self.ou.state_dict()
        state["rng"] = self.rng.bit_generator.state
        return state

    def load_state_dict(self, state: dict) -> None:
        for name, value in vars(self).items():
            if isinstance(value, (torch.nn.Module, torch.optim.Optimizer)):
                value.load_state_dict(state[name])
        self.rng.bit_generator.state = state["rng"]
        self.ou.load_state_dict(state["ou"])  # after the agent's: the two may share one generator


def obs_tensor(obs: np.ndarray) -> torch.Tensor:
    """One observation as a float32 batch of one."""
    return torch.as_tensor(np.asarray(obs, dtype=np.float32)).unsqueeze(0)
