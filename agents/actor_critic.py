"""Actor-Critic, off-policy with experience replay (Section 5.2.2 of the thesis).

The critic learns Q of the current policy by Sarsa, with the next action drawn from the policy
instead of taken in the environment. The actor follows the likelihood-ratio policy gradient with a
baseline: the value of a state is estimated by the mean of Q over actions sampled from the policy.

    for every step:
        act: a ~ pi(.|s)
        Critic: a' ~ pi(.|s');  y = r + gamma Q_target(s', a')
                minimise (Q(s, a) - y)^2
        Actor:  a_1..a_N ~ pi(.|s)                         (N = 30)
                A = Q(s, a_1) - (1/N) sum_i Q(s, a_i)       (baseline: mean over the N samples)
                maximise A * log pi(a_1|s)
        soft-update Q_target
    evaluate: a ~ pi(.|s) (thesis default), or the mean of the heaviest component (Chapter 9)

Actor and critic are separate 200-200 networks. The actor is the Gaussian mixture of Actor-Expert
with a wider std bound, e^-2 to e^2, which the thesis found Actor-Critic needs on Bimodal.
"""

from __future__ import annotations

import copy
import dataclasses

import numpy as np
import torch
from torch.nn import functional as F

from agents.base import Agent, obs_tensor
from agents.mixture_actor import MixtureActor
from agents.networks import MEAN_INITS, StateActionQ, adam, descend, soft_update
from agents.params import MOST_COMPONENTS, MOST_PER_STATE, AgentParams, param
from agents.registry import register
from agents.replay import Batch

ACTOR_STD_SCALE = 2.0  # std = exp(2 tanh(.)) lies in [e^-2, e^2]


@dataclasses.dataclass(frozen=True)
class ActorCriticParams(AgentParams):
    actor_lr: float = param(1e-3, positive=True, high=1.0, help="actor (policy) learning rate")
    critic_lr: float = param(1e-2, positive=True, high=1.0, help="critic (action-value) learning rate")
    num_samples: int = param(30, low=1, high=MOST_PER_STATE,
                             help="N: actions sampled per state for the baseline")
    num_components: int = param(2, low=1, high=MOST_COMPONENTS,
                                help="mixture components: 2 bimodal, 1 unimodal")
    eval_action: str = param("sample", choices=("sample", "mean"), evaluation=True,
                             help="evaluate with a sampled action, or the heaviest component's mean")
    mean_init: str = param("hidden", choices=MEAN_INITS,
                           help="the actor's mean head: 'hidden' initialiser (the original's: components "
                                "start apart) or 'small' +-3e-3 (all start at the centre)")


def sample_advantages(q_values: torch.Tensor) -> torch.Tensor:
    """Q of each of N sampled actions minus their mean, [..., B, N] -> [..., B, N] (sums to 0 per
    state; the leading dimensions: a group's members, agents/stacked/)."""
    return q_values - q_values.mean(dim=-1, keepdim=True)


@register
class ActorCritic(Agent):
    key = "ac"
    name = "Actor-Critic"
    Params = ActorCriticParams
    params: ActorCriticParams
    diagnostic_names = ("q_loss", "actor_loss", "q_mean", "actor_std")
    checkpointed = ("actor", "critic", "critic_target", "actor_optimizer", "critic_optimizer",
                    *Agent.checkpointed)

    def __init__(self, obs_space, action_space, params: ActorCriticParams, rng: np.random.Generator):
        super().__init__(obs_space, action_space, params, rng)
        self.actor = MixtureActor(self.obs_dim, self.low, self.high, params.num_components,
                                  ACTOR_STD_SCALE, params.mean_init)
        self.critic = StateActionQ(self.obs_dim, self.action_dim)
        self.critic_target = copy.deepcopy(self.critic).requires_grad_(False)
        self.actor_optimizer = adam(self.actor.parameters(), params.actor_lr)
        self.critic_optimizer = adam(self.critic.parameters(), params.critic_lr)

    # -- acting ------------------------------------------------------------------------------------
    @torch.no_grad()
    def act(self, obs: np.ndarray) -> np.ndarray:
        return self.actor(obs_tensor(obs)).sample(1)[0, 0].numpy()

    @torch.no_grad()
    def evaluation_action(self, obs: torch.Tensor) -> torch.Tensor:
        policy = self.actor(obs)
        if self.params.eval_action == "mean":
            return policy.greedy()
        return policy.sample(1)[:, 0]

    # -- learning ----------------------------------------------------------------------------------
    def update(self, batch: Batch) -> float:
        critic_loss = self.update_critic(batch)
        actor_loss = self.update_actor(batch.obs)
        soft_update(self.critic_target, self.critic, self.params.tau)
        self.note(q_loss=critic_loss, actor_loss=actor_loss)
        return critic_loss + actor_loss

    def update_critic(self, batch: Batch) -> float:
        with torch.no_grad():
            next_action = self.actor(batch.next_obs).sample(1)[:, 0]  # Sarsa: a' ~ pi, not taken
            next_q = self.critic_target(batch.next_obs, next_action)
            target = batch.rewards + self.params.gamma * batch.not_done * next_q
        q = self.critic(batch.obs, batch.actions)
        loss = F.mse_loss(q, target)
        descend(self.critic_optimizer, loss)
        self.note(q_mean=q)
        return loss.item()

    def update_actor(self, obs: torch.Tensor) -> float:
        policy = self.actor(obs)
        with torch.no_grad():
            actions = policy.sample(self.params.num_samples)              # [B, N, D]
            advantage = sample_advantages(self.critic(obs, actions))[:, 0]
        # The first sample is the action whose likelihood moves; all N form its baseline.
        log_prob = policy.log_prob(actions[:, :1])[:, 0]
        loss = -(advantage * log_prob).mean()
        descend(self.actor_optimizer, loss)
        self.note(actor_std=policy.stds)
        return loss.item()
