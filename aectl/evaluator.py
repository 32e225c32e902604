"""One configuration's evaluations: greedy episodes in environments of their own, with their own seeds.

Every episode has its own seed, derived from the run's, used at its first reset; later evaluations
continue each episode's generator. An environment that can step all episodes at once provides
that beside itself (envs/batched_episodes.py: the Bimodal bandit, Pendulum-v1 with its default
settings), with bitwise the returns and generator states of one gymnasium environment per episode
(tests/test_performance_invariants.py); every other environment runs ``GymEpisodes``. Checkpoints
store the same state whichever way the episodes run.
"""

from __future__ import annotations

import functools
from typing import Callable

import numpy as np
import torch

from aectl.checkpoint import generator_state
from aectl.config import RunConfig
from aectl.run_result import Diverged, finite
from agents.base import Agent
from envs.batched_episodes import batched_episodes
from envs.episodes import Act, Episodes
from envs.factory import make_env

# Independent random streams derived from one run seed (the runner derives the others).
EVAL_STREAM, EVAL_ACTION_STREAM = 3, 4

EvaluationPolicy = Callable[[torch.Tensor], torch.Tensor]


class EvaluationStopped(Exception):
    """An evaluation episode was cut short because the run was asked to stop."""


def evaluation_actions(policy: EvaluationPolicy, obs: np.ndarray) -> np.ndarray:
    """The policy's actions for a batch of observations; Diverged if any is not finite."""
    actions = policy(torch.from_numpy(obs)).numpy()
    if not finite(actions):
        raise Diverged("non-finite evaluation action")
    return actions


class Evaluator:
    """Runs ``eval_episodes`` greedy episodes side by side, one batched forward pass per step.

    An agent evaluated by sampling its policy draws from torch's generator. The evaluator keeps a
    generator state of its own for that and swaps it in for each evaluation, so that how a run
    evaluates never moves the random numbers its training draws: a run evaluated by its policy's
    mean and one evaluated by sampling train identically, which is what lets one training serve
    both (aectl/evaluations.py).
    """

    def __init__(self, config: RunConfig, seed: int):
        n = config.protocol["eval_episodes"]
        seeds = np.random.SeedSequence([seed, EVAL_STREAM]).generate_state(n)
        self.seeds: list[int | None] = [int(s) for s in seeds]  # used at the first reset only
        self.episodes = evaluation_episodes(config, n)
        action_seed = int(np.random.SeedSequence([seed, EVAL_ACTION_STREAM]).generate_state(1)[0])
        self.action_rng = torch.Generator().manual_seed(action_seed).get_state()

    def __call__(self, agent: Agent, should_stop: Callable[[], bool] | None = None) -> tuple[float, float]:
        seeds, self.seeds = self.seeds, [None] * len(self.seeds)
        training_rng = torch.get_rng_state()
        torch.set_rng_state(self.action_rng)
        try:
            policy = functools.partial(evaluation_actions, agent.evaluation_action)
            returns = self.episodes.run(policy, seeds, should_stop)
        finally:
            self.action_rng = torch.get_rng_state()
            torch.set_rng_state(training_rng)
        if not finite(returns):
            raise Diverged("non-finite evaluation return")
        return float(returns.mean()), float(returns.std())

    def action_generator(self) -> torch.Generator:
        """A generator at this evaluator's action stream, for a sampled evaluation drawn outside
        it (a group's, aectl/group_evaluation.py), whose state ``action_rng`` then takes back."""
        return torch.Generator().set_state(self.action_rng)

    def state_dict(self) -> dict:
        # Every evaluation starts with a reset, so the episodes' generators are all that carries over.
        return {"seeds": list(self.seeds), "rngs": self.episodes.generator_states(),
                "action_rng": self.action_rng.numpy().tobytes()}

    def load_state_dict(self, state: dict) -> None:
        self.seeds = list(state["seeds"])
        self.episodes.load_generator_states(state["rngs"])
        self.action_rng = torch.frombuffer(bytearray(state["action_rng"]), dtype=torch.uint8)

    def close(self) -> None:
        self.episodes.close()


class GymEpisodes:
    """Any environment: one gymnasium environment per episode, stepped one by one.

    The only evaluation whose length the environment decides (a MuJoCo episode is up to 1,000 steps,
    another gymnasium environment's may be longer): ``should_stop`` is polled at every step, so a
    signal ends the run within one step here too.
    """

    def __init__(self, config: RunConfig, n: int):
        self.envs = [make_env(config.env, env_id=config.env_id, **config.env_kwargs) for _ in range(n)]

    def run(self, act: Act, seeds: list[int | None],
            should_stop: Callable[[], bool] | None = None) -> np.ndarray:
        observations = [env.reset(seed=seed)[0] for env, seed in zip(self.envs, seeds)]
        returns = np.zeros(len(self.envs))
        active = list(range(len(self.envs)))
        obs = np.asarray(observations, dtype=np.float32)
        while active:
            if should_stop is not None and should_stop():
                raise EvaluationStopped()
            actions = act(obs[active])
            still_active = []
            for action, i in zip(actions, active):
                next_obs, reward, terminated, truncated, _ = self.envs[i].step(action)
                returns[i] += reward
                obs[i] = next_obs
                if not (terminated or truncated):
                    still_active.append(i)
            active = still_active
        return returns

    def generator_states(self) -> list:
        return [generator_state(env.unwrapped._np_random) for env in self.envs]

    def load_generator_states(self, states: list) -> None:
        for env, rng in zip(self.envs, states, strict=True):
            if rng is not None:
                env.unwrapped.np_random.bit_generator.state = rng

    def close(self) -> None:
        for env in self.envs:
            env.close()


def evaluation_episodes(config: RunConfig, n: int) -> Episodes:
    """The fastest exact way to run ``n`` evaluation episodes of this configuration's environment."""
    batched = batched_episodes(config.env_id, config.env_kwargs, n)
    return batched if batched is not None else GymEpisodes(config, n)
