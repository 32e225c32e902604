"""Actor-Expert with the Conditional Cross-Entropy Method (Algorithms 1, 2 and 4 of the thesis).

The Expert learns Q by Q-learning, using the Actor's greedy action as the maximiser in the target.
The Actor is a Gaussian mixture that CCEM moves toward high-valued actions: sample N actions per
state, keep the top ceil(rho N) by the Expert's value, and raise their log-likelihood.

    for every step:
        act: a ~ pi(.|s)                     (or greedy + OU noise, a variant)
        Expert: y = r + gamma Q_target(s', greedy pi(s'))      (greedy: heaviest component's mean)
                minimise (Q(s, a) - y)^2
                (variant: a PICNN Expert, concave in a, its Wz clipped to >= 0 after each step)
        Actor:  a_1..a_N ~ pi(.|s);  I = top ceil(rho N) of Q(s, a_i)
                maximise mean over I of log max(pi(a_i|s), 1e-30)
        soft-update Q_target

``update_actor`` is the Actor step as above, in autograd; by default it runs its fast path, the same
step with the gradient written out (agents/fast/ccem_actor_step.py, switched in agents/fast).
"""

from __future__ import annotations

import copy
import dataclasses
import math
from typing import Callable

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from agents import fast
from agents.ascent import ascend_q
from agents.base import Agent, obs_tensor
from agents.box import uniform_in_box
from agents.cem import elite_count, top_by_value
from agents.fast.ccem_actor_step import ccem_actor_step
from agents.mixture import GaussianMixture, MixturePolicyHead
from agents.networks import MEAN_INITS, LateFusionQ, StateLayer, adam, descend, soft_update
from agents.params import MOST_COMPONENTS, MOST_ITERATIONS, MOST_PER_STATE, AgentParams, param
from agents.picnn_network import PICNN_INIT_HELP, PICNNHead
from agents.registry import register
from agents.replay import Batch
from agents.targets import next_values_whole_batch

ACTOR_STD_SCALE = 1.0  # std = exp(tanh(.)) lies in [e^-1, e]


@dataclasses.dataclass(frozen=True)
class ActorExpertParams(AgentParams):
    actor_lr: float = param(1e-3, positive=True, help="Actor (policy) learning rate")
    expert_lr: float = param(1e-2, positive=True, help="Expert (action-value) learning rate")
    num_samples: int = param(30, low=1, high=MOST_PER_STATE, help="N: actions sampled per state for CCEM")
    rho: float = param(0.2, positive=True, high=1.0, help="quantile kept: h = ceil(rho N)")
    num_components: int = param(2, low=1, high=MOST_COMPONENTS,
                                help="mixture components: 2 bimodal, 1 unimodal")
    architecture: str = param("shared", choices=("shared", "separate"),
                              help="share the first layer between Actor and Expert, or not")
    expert: str = param("free", choices=("free", "picnn"),
                        help="Expert network: free late-fusion Q, or input-concave PICNN")
    exploration: str = param("sample", choices=("sample", "ou"),
                             help="sample from the Actor, or greedy action plus OU noise")
    uniform_fraction: float = param(0.0, low=0.0, high=1.0,
                                    help="share of CCEM samples replaced by uniform actions")
    ascent_for_target: bool = param(False, help="refine the target's greedy action by gradient ascent")
    ascent_for_eval: bool = param(False, evaluation=True,
                                  help="refine the evaluation action by gradient ascent")
    ascent_steps: int = param(10, low=1, high=MOST_ITERATIONS, help="most gradient-ascent steps on Q")
    ascent_lr: float = param(1e-2, positive=True, help="gradient-ascent step size")
    ascent_tol: float = param(1e-3, low=0.0, help="stop ascent when the mean relative change is below")
    mean_init: str = param("hidden", choices=MEAN_INITS,
                           help="the Actor's mean head: 'hidden' initialiser (the original's: components "
                                "start apart) or 'small' +-3e-3 (all start at the centre)")
    picnn_init: str = param("hidden", choices=MEAN_INITS, help=PICNN_INIT_HELP + "; expert='picnn' only")
    likelihood_floor: float = param(1e-30, low=0.0, high=1.0,
                                    help="CCEM fits log max(pi(a|s), floor), as the original's clipped "
                                         "density: elites below it give no gradient; 0: exact log pi")


class ActorExpertNetwork(nn.Module):
    """Actor branch (mixture) and Expert branch (late-fusion Q or PICNN), sharing the first layer or not."""

    def __init__(self, obs_dim: int, low: torch.Tensor, high: torch.Tensor, num_components: int,
                 shared: bool, expert: str = "free", mean_init: str = "hidden", picnn_init: str = "hidden"):
        super().__init__()
        self.actor_state = StateLayer(obs_dim)
        self.expert_state = self.actor_state if shared else StateLayer(obs_dim)
        self.actor = MixturePolicyHead(self.actor_state.out_dim, low, high, num_components,
                                       ACTOR_STD_SCALE, mean_init=mean_init)
        self.concave = expert == "picnn"
        self.expert: PICNNHead | LateFusionQ
        if self.concave:
            self.expert = PICNNHead(obs_dim, self.expert_state.out_dim, low, high, output_init=picnn_init)
        else:
            self.expert = LateFusionQ(self.expert_state.out_dim, low.numel())

    @property
    def shared(self) -> bool:
        return self.expert_state is self.actor_state

    def policy(self, obs: torch.Tensor) -> GaussianMixture:
        return self.actor(self.actor_state(obs))

    def greedy(self, obs: torch.Tensor) -> torch.Tensor:
        """The mean of the heaviest component, [B, D]."""
        return self.actor.greedy(self.actor_state(obs))

    def q(self, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        return self.q_given_features(obs, self.expert_state(obs), actions)

    def q_given_features(self, obs: torch.Tensor, features: torch.Tensor,
                         actions: torch.Tensor) -> torch.Tensor:
        """Q with the Expert's state features given, to score many actions per state for the cost of one."""
        if self.concave:  # the PICNN also feeds the raw state to its convex path
            return self.expert(obs, features, actions)
        return self.expert(features, actions)

    def q_of_actions(self, obs: torch.Tensor, features: torch.Tensor
                     ) -> Callable[[torch.Tensor], torch.Tensor]:
        """Q at these states as a function of the actions, for many calls: the late-fusion Expert
        computes its state part once (the PICNN's convex path mixes state and action at every layer)."""
        if isinstance(self.expert, PICNNHead):
            return lambda actions: self.expert(obs, features, actions)
        return self.expert.of_actions(features)

    def actor_parameters(self) -> list[nn.Parameter]:
        return [*self.actor_state.parameters(), *self.actor.parameters()]

    def expert_parameters(self) -> list[nn.Parameter]:
        return [*self.expert_state.parameters(), *self.expert.parameters()]


@register
class ActorExpert(Agent):
    key = "ae"
    name = "Actor-Expert"
    Params = ActorExpertParams
    params: ActorExpertParams
    diagnostic_names = ("q_loss", "actor_loss", "q_mean", "sample_q", "elite_q", "actor_std")
    checkpointed = ("net", "target", "actor_optimizer", "expert_optimizer", *Agent.checkpointed)

    def __init__(self, obs_space, action_space, params: ActorExpertParams, rng: np.random.Generator):
        super().__init__(obs_space, action_space, params, rng)
        self.net = ActorExpertNetwork(self.obs_dim, self.low, self.high, params.num_components,
                                      shared=params.architecture == "shared", expert=params.expert,
                                      mean_init=params.mean_init, picnn_init=params.picnn_init)
        self.target = copy.deepcopy(self.net).requires_grad_(False)
        # With a shared first layer both losses train it, each with its own learning rate.
        self.actor_optimizer = adam(self.net.actor_parameters(), params.actor_lr)
        self.expert_optimizer = adam(self.net.expert_parameters(), params.expert_lr)
        self.num_elites = elite_count(params.rho, params.num_samples)

    # -- acting ------------------------------------------------------------------------------------
    @torch.no_grad()
    def act(self, obs: np.ndarray) -> np.ndarray:
        s = obs_tensor(obs)
        if self.params.exploration == "ou":
            return self.with_ou_noise(self.net.greedy(s)[0])
        return self.net.policy(s).sample(1)[0, 0].numpy()

    @torch.no_grad()
    def evaluation_action(self, obs: torch.Tensor) -> torch.Tensor:
        action = self.net.greedy(obs)
        if self.params.ascent_for_eval:
            action = self.ascend_online_q(obs, action)
        return action

    def ascend_online_q(self, obs: torch.Tensor, actions: torch.Tensor,
                        features: torch.Tensor | None = None) -> torch.Tensor:
        """Gradient ascent on the online Q from ``actions`` ([B, D] or [B, N, D]) at states ``obs``."""
        return self.ascend_q_function(self.online_q_of_actions(obs, features), actions)

    def online_q_of_actions(self, obs: torch.Tensor, features: torch.Tensor | None = None
                            ) -> Callable[[torch.Tensor], torch.Tensor]:
        """The online Q at states ``obs`` as a function of the actions. Only the actions move in
        gradient ascent, so what depends on the states alone (the Expert's state features, the
        state part of its fused layer) is computed once, not every step."""
        with torch.no_grad():
            if features is None:
                features = self.net.expert_state(obs)
            return self.net.q_of_actions(obs, features)

    def ascend_q_function(self, q_of: Callable[[torch.Tensor], torch.Tensor],
                          actions: torch.Tensor) -> torch.Tensor:
        """Gradient ascent on ``q_of`` in the action box, with this agent's ascent settings."""
        p = self.params
        return ascend_q(q_of, actions, self.low, self.high, p.ascent_steps, p.ascent_lr, p.ascent_tol)

    # -- learning ----------------------------------------------------------------------------------
    def update(self, batch: Batch) -> float:
        expert_loss = self.update_expert(batch)
        actor_loss = self.update_actor(batch.obs)
        soft_update(self.target, self.net, self.params.tau)
        self.note(q_loss=expert_loss, actor_loss=actor_loss)
        return expert_loss + actor_loss

    def update_expert(self, batch: Batch) -> float:
        next_values = next_values_whole_batch(batch, self.target_value)
        target = batch.rewards + self.params.gamma * batch.not_done * next_values
        q = self.net.q(batch.obs, batch.actions)
        loss = F.mse_loss(q, target)
        descend(self.expert_optimizer, loss)
        self.note(q_mean=q)
        if isinstance(self.net.expert, PICNNHead):
            self.net.expert.project()
        return loss.item()

    def update_actor(self, obs: torch.Tensor) -> float:
        """Algorithm 2, the Actor's CCEM step: sample N actions per state from the Actor, keep the top
        ceil(rho N) by the Expert's Q, and raise their log-likelihood, log max(pi(a|s), floor)."""
        if fast.ENABLED:   # the same step, its gradient in closed form and its backward written out
            return ccem_actor_step(self, obs)
        features = self.net.actor_state(obs)
        policy = self.net.actor(features)
        with torch.no_grad():
            samples, elites, expert_features = self.rank_samples(obs, policy, features)
        loss = -floored(policy.log_prob(elites), self.params.likelihood_floor).mean()
        # The Actor's weights only (a shared first layer with them): the Expert's are not touched.
        descend(self.actor_optimizer, loss)
        self.note_ranking(obs, expert_features, samples, elites, policy)
        return loss.item()

    def rank_samples(self, obs: torch.Tensor, policy: GaussianMixture, features: torch.Tensor
                     ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """N samples per state from the Actor ``policy`` (a share of them uniform), their top ceil(rho N)
        by the online Expert, and the Expert's state features used to rank them; ``features``: the
        Actor's state features."""
        samples = self.add_uniform_samples(policy.sample(self.params.num_samples))
        # A shared first layer gives the Expert the features just computed for the Actor.
        expert_features = features if self.net.shared else self.net.expert_state(obs)
        return samples, self.empirical_distribution(obs, samples, expert_features), expert_features

    def note_ranking(self, obs: torch.Tensor, expert_features: torch.Tensor, samples: torch.Tensor,
                     elites: torch.Tensor, policy: GaussianMixture) -> None:
        if self.recording:   # scored as ranked: the Actor's step moved neither these features nor the Expert
            with torch.no_grad():
                self.note(sample_q=self.net.q_given_features(obs, expert_features, samples),
                          elite_q=self.net.q_given_features(obs, expert_features, elites),
                          actor_std=policy.stds)

    def target_value(self, next_obs: torch.Tensor) -> torch.Tensor:
        """Q_target(s', greedy action of the online Actor at s'), optionally improved by ascent."""
        with torch.no_grad():
            next_action = self.net.greedy(next_obs)
        if self.params.ascent_for_target:
            next_action = self.ascend_online_q(next_obs, next_action)
        with torch.no_grad():
            return self.target.q(next_obs, next_action)

    def add_uniform_samples(self, samples: torch.Tensor) -> torch.Tensor:
        """Replace the first ``uniform_fraction`` of each state's samples by uniform actions."""
        n_uniform = int(self.params.num_samples * self.params.uniform_fraction)
        if n_uniform:
            uniform = torch.rand_like(samples[:, :n_uniform])
            samples[:, :n_uniform] = uniform_in_box(uniform, self.low, self.high)
        return samples

    def empirical_distribution(self, obs: torch.Tensor, samples: torch.Tensor,
                               features: torch.Tensor | None = None) -> torch.Tensor:
        """Algorithm 2: the top ceil(rho N) of the samples [B, N, D] by the online Q, [B, h, D]
        (``features``: the Expert's state features at ``obs``, if already computed)."""
        if features is None:
            features = self.net.expert_state(obs)
        return top_by_value(self.net.q_given_features(obs, features, samples), samples, self.num_elites)


def floored(log_density: torch.Tensor, floor: float) -> torch.Tensor:
    """log max(pi, floor) from log pi (floor 0: log pi itself)."""
    return log_density.clamp_min(math.log(floor)) if floor > 0.0 else log_density
