"""One run's configuration: agent, environment, hyperparameters and protocol, with identity.

``RunConfig.build`` fills every default (the agent's, the environment's protocol) and validates
everything, so that two spellings of the same experiment become the same canonical JSON and hence
the same config id: the first 16 hex digits of its SHA-256. Nothing else (no grid position, no
Python ``hash``) enters a config's identity.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import itertools
import json
import math
from typing import Any

from agents.base import IncompatibleEnvironment
from agents.params import ParamError, evaluation_choices, parse_params
from agents.registry import UnknownAgent, get_agent
from agents.stacked import unstackable
from envs.checks import probe
from envs.factory import UnknownEnvironment, resolve


class ConfigError(ValueError):
    """A configuration that cannot run: what is wrong, in one line."""


# Every error a user's sweep can cause; the CLI turns each into one line and a non-zero exit.
USER_ERRORS = (ConfigError, ParamError, UnknownAgent, UnknownEnvironment, IncompatibleEnvironment)

# The study's protocol per environment (EXPERIMENTS.md section 1): training steps, evaluation
# interval, evaluation episodes, and the number of runs (seeds) a thesis sweep uses.
ENV_PROTOCOLS: dict[str, dict[str, int]] = {
    "Bimodal": {"train_steps": 750, "eval_every": 5, "eval_episodes": 10},
    "Pendulum": {"train_steps": 10_000, "eval_every": 100, "eval_episodes": 10},
    "HalfCheetah": {"train_steps": 1_000_000, "eval_every": 5_000, "eval_episodes": 10},
    "Hopper": {"train_steps": 1_000_000, "eval_every": 5_000, "eval_episodes": 10},
    "Ant": {"train_steps": 1_000_000, "eval_every": 5_000, "eval_episodes": 10},
}
DEFAULT_RUNS = {"Bimodal": 30, "Pendulum": 30, "HalfCheetah": 10, "Hopper": 10, "Ant": 10}
PROTOCOL_DEFAULTS = {"train_steps": 10_000, "eval_every": 100, "eval_episodes": 10,
                     "batch_size": 32, "buffer_size": 1_000_000}
# Settings that are off (0) unless given, and then absent from the protocol, so a configuration
# that does not use them has the id it would have without them. diagnostics_every: record the
# agent's training diagnostics every N steps (docs/reports.md#training-diagnostics-and-tensorboard).
# group_width: train with the group engine at this width (aectl/group_runner.py), whose numbers
# depend on the width; runs of one kind then share a group. A configuration built directly trains
# alone unless it names one; `aectl sweep create` gives every configuration GROUP_WIDTH.
OPTIONAL_PROTOCOL = ("diagnostics_every", "group_width")
# The width every group computes (padded with idle members), a constant of the build: batched
# products round a member's numbers the same at any position only at one width.
GROUP_WIDTH = 8


# The largest value of each protocol setting: beyond these a run cannot end in any useful time, or
# allocates more than a machine has (evaluation episodes are built side by side; the replay buffer is
# allocated whole, up to the training length).
PROTOCOL_LIMITS = {"train_steps": 10**9, "eval_every": 10**9, "eval_episodes": 10_000,
                   "batch_size": 100_000, "buffer_size": 10**8, "diagnostics_every": 10**9,
                   "group_width": 1024}


def protocol_setting(key: str, value: Any) -> int:
    """One protocol setting checked on its own: a known key, a whole number from 1 (from 0, off, for
    an optional setting) to its limit."""
    optional = key in OPTIONAL_PROTOCOL
    if key not in PROTOCOL_DEFAULTS and not optional:
        known = ", ".join((*PROTOCOL_DEFAULTS, *OPTIONAL_PROTOCOL))
        raise ConfigError(f"unknown protocol setting {key!r} (known: {known})")
    if (isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value)
            or int(value) != value or value < (0 if optional else 1)):
        kind = "a non-negative integer (0: off)" if optional else "a positive integer"
        raise ConfigError(f"protocol setting {key} must be {kind}, got {value!r}")
    if value > PROTOCOL_LIMITS[key]:
        raise ConfigError(f"protocol setting {key} must be at most {PROTOCOL_LIMITS[key]:,}, got {value!r}")
    return int(value)


def protocol_for(env: str, overrides: dict[str, Any] | None = None) -> dict[str, int]:
    protocol = {**PROTOCOL_DEFAULTS, **ENV_PROTOCOLS.get(env, {})}
    for key, value in (overrides or {}).items():
        value = protocol_setting(key, value)
        if key in OPTIONAL_PROTOCOL and value == 0:
            protocol.pop(key, None)
        else:
            protocol[key] = value
    if protocol["batch_size"] >= protocol["train_steps"]:
        # Updates start once the buffer holds more than one batch: such a run would never train.
        raise ConfigError(f"protocol batch_size ({protocol['batch_size']}) must be smaller than train_steps "
                          f"({protocol['train_steps']}), or the run never makes an update")
    return protocol


@functools.lru_cache(maxsize=64)
def _spaces(env: str, env_id: str, env_kwargs_json: str):
    """Once per distinct environment: built, reset and stepped (envs/checks.py), then its spaces."""
    return probe(env, env_id, json.loads(env_kwargs_json))


@dataclasses.dataclass(frozen=True)
class RunConfig:
    agent: str
    env: str
    env_id: str
    env_kwargs: dict
    params: dict
    protocol: dict

    @classmethod
    def build(cls, agent: str, env: str, params: dict | None = None, env_kwargs: dict | None = None,
              protocol: dict | None = None, env_id: str | None = None) -> "RunConfig":
        """Validate and complete a configuration; raises one of USER_ERRORS with a clear message."""
        agent_cls = get_agent(agent)
        gym_id = resolve(env, env_id)
        env_kwargs = dict(env_kwargs or {})
        raw = {**agent_cls.env_defaults(env), **(params or {})}
        parsed = parse_params(agent_cls.Params, raw, owner=agent)
        obs_space, action_space = _spaces(env, gym_id, json.dumps(env_kwargs, sort_keys=True))
        agent_cls.check_environment(obs_space, action_space, parsed)
        checked_protocol = protocol_for(env, protocol)
        if checked_protocol.get("group_width") and (reason := unstackable(agent)) is not None:
            raise ConfigError(f"protocol group_width: {reason}")
        return cls(agent, env, gym_id, env_kwargs, dataclasses.asdict(parsed), checked_protocol)

    @classmethod
    def from_dict(cls, data: dict) -> "RunConfig":
        return cls.build(data["agent"], data["env"], data.get("params"), data.get("env_kwargs"),
                         data.get("protocol"), data.get("env_id"))

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    def canonical_json(self) -> str:
        return json.dumps(self.to_dict(), sort_keys=True, separators=(",", ":"))

    @property
    def config_id(self) -> str:
        return hashlib.sha256(self.canonical_json().encode()).hexdigest()[:16]

    def agent_params(self):
        return parse_params(get_agent(self.agent).Params, self.params, owner=self.agent)

    def training_key(self) -> str:
        """Canonical JSON of what decides training: the configuration without its evaluation-only
        parameters. Configurations with the same key can share one training (evaluation_variants)."""
        evaluation_only = evaluation_choices(get_agent(self.agent).Params)
        params = {name: value for name, value in self.params.items() if name not in evaluation_only}
        return json.dumps({**self.to_dict(), "params": params}, sort_keys=True, separators=(",", ":"))

    def evaluation_variants(self) -> list["RunConfig"]:
        """The other configurations that train exactly as this one and differ only in how they
        evaluate (evaluation-only parameters, such as eval_action); a run can train once for all.

        Built from this configuration's stored form (no defaults re-filled), so the ids match the
        configurations a sweep made with the same code.
        """
        choices = evaluation_choices(get_agent(self.agent).Params)
        names = [name for name in choices if name in self.params]
        variants = []
        for values in itertools.product(*(choices[name] for name in names)):
            params = {**self.params, **dict(zip(names, values))}
            if params != self.params:
                variants.append(dataclasses.replace(self, params=params))
        return variants
