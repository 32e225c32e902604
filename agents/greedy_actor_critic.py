"""Greedy Actor-Critic (Neumann, Lim, Joseph, Pan, White and White, ICLR 2023).

Beyond the thesis: GreedyAC is the published successor of the thesis' Conditional Cross-Entropy
Method. Where Actor-Expert samples candidate actions from the Actor itself, GreedyAC draws them
from a second policy, the proposal, that is trained on the same top actions but with an entropy
bonus, so it concentrates more slowly than the Actor and keeps the search broad. Its critic learns
Q of the Actor (a Sarsa-style target with a' ~ Actor), not Q*.

    for every step:
        act: a ~ pi(.|s)
        Critic:   a' ~ pi(.|s');  y = r + gamma Q_target(s', a');  minimise (Q(s, a) - y)^2
        a_1..a_N ~ pi_proposal(.|s);  I = top ceil(rho N) of Q(s, a_i)      (N = 30, rho = 0.1)
        Actor:    maximise mean over I of log pi(a_i|s)
        Proposal: maximise mean over I of log pi_proposal(a_i|s) + entropy_scale * H(pi_proposal(.|s))
        soft-update Q_target
    evaluate: the Actor's mean

Taken from the authors' code (github.com/samuelfneumann/GreedyAC): N = 30 and rho = 0.1; both
policies are Gaussians with a tanh-bounded mean whose samples are clipped to the action box; the
proposal starts as a copy of the Actor; Actor and proposal share one learning rate; the entropy
scale is swept over {1e-3, 1e-2, 0.1, 1, 10} with no single default (we take 0.01).

Our choices, where the study's conventions or exactness differ:
- networks and initialisation are this study's (200-200) rather than the authors' (64-64); the std
  is bounded as Actor-Expert's, in [e^-1, e] (``std_scale`` = 1), where the authors clip it at 1000.
  A wide bound lets a policy whose tanh-bounded mean sits at the edge of the box answer elites on
  the other side by widening instead of moving: with [e^-2, e^2] on Pendulum (Table A.2's
  Actor-Critic setting) seed 0 hovered near -1500 and ended at -1282 after 10,000 steps; with
  [e^-1, e] it passed -250 by step 2500;
- the proposal's entropy is the closed form of its Gaussian, sum_k log sigma_k + const. The authors'
  code estimates it from one sample in a way whose gradient is -grad log pi(a|s) at a fixed sample,
  which is zero in expectation, so there the bonus does nearly nothing; the closed form gives the
  objective's true gradient.
- the learning rates are the study's actor_lr and critic_lr (the authors set the actor's as a
  multiple of the critic's).
"""

from __future__ import annotations

import copy
import dataclasses
import math

import numpy as np
import torch
from torch.nn import functional as F

from agents.base import Agent, obs_tensor
from agents.cem import elite_count, top_by_value
from agents.mixture import GaussianMixture
from agents.mixture_actor import MixtureActor
from agents.networks import StateActionQ, adam, descend, soft_update
from agents.params import MOST_PER_STATE, AgentParams, param
from agents.registry import register
from agents.replay import Batch


@dataclasses.dataclass(frozen=True)
class GreedyActorCriticParams(AgentParams):
    actor_lr: float = param(1e-3, positive=True, high=1.0, help="actor and proposal learning rate")
    critic_lr: float = param(1e-2, positive=True, high=1.0, help="critic (action-value) learning rate")
    num_samples: int = param(30, low=1, high=MOST_PER_STATE,
                             help="N: actions drawn from the proposal per state")
    rho: float = param(0.1, positive=True, high=1.0, help="quantile kept: h = ceil(rho N)")
    entropy_scale: float = param(0.01, low=0.0, help="weight of the proposal's entropy bonus")
    std_scale: float = param(1.0, positive=True, high=5.0,
                             help="both policies' std = exp(s tanh(.)) lies in [e^-s, e^s]")


def gaussian_entropy(policy: GaussianMixture) -> torch.Tensor:
    """Entropy of a one-component policy, [..., B]: sum_k log sigma_k + D/2 log(2 pi e)."""
    log_stds = policy.log_std()[..., 0, :]
    return log_stds.sum(-1) + 0.5 * log_stds.shape[-1] * math.log(2 * math.pi * math.e)


@register
class GreedyActorCritic(Agent):
    key = "greedy_ac"
    name = "Greedy Actor-Critic"
    Params = GreedyActorCriticParams
    params: GreedyActorCriticParams
    diagnostic_names = ("q_loss", "actor_loss", "proposal_loss", "q_mean", "sample_q", "elite_q", "actor_std")
    checkpointed = ("actor", "proposal", "critic", "critic_target", "actor_optimizer", "proposal_optimizer",
                    "critic_optimizer", *Agent.checkpointed)

    def __init__(self, obs_space, action_space, params: GreedyActorCriticParams,
                 rng: np.random.Generator):
        super().__init__(obs_space, action_space, params, rng)
        self.actor = MixtureActor(self.obs_dim, self.low, self.high, 1, params.std_scale)
        self.proposal = copy.deepcopy(self.actor)
        self.critic = StateActionQ(self.obs_dim, self.action_dim)
        self.critic_target = copy.deepcopy(self.critic).requires_grad_(False)
        self.actor_optimizer = adam(self.actor.parameters(), params.actor_lr)
        self.proposal_optimizer = adam(self.proposal.parameters(), params.actor_lr)
        self.critic_optimizer = adam(self.critic.parameters(), params.critic_lr)
        self.num_elites = elite_count(params.rho, params.num_samples)

    # -- acting ------------------------------------------------------------------------------------
    @torch.no_grad()
    def act(self, obs: np.ndarray) -> np.ndarray:
        return self.actor(obs_tensor(obs)).sample(1)[0, 0].numpy()

    @torch.no_grad()
    def evaluation_action(self, obs: torch.Tensor) -> torch.Tensor:
        return self.actor(obs).greedy()

    # -- learning ----------------------------------------------------------------------------------
    def update(self, batch: Batch) -> float:
        critic_loss = self.update_critic(batch)
        soft_update(self.critic_target, self.critic, self.params.tau)
        elites = self.top_actions(batch.obs)
        actor_loss = self.update_actor(batch.obs, elites)
        proposal_loss = self.update_proposal(batch.obs, elites)
        self.note(q_loss=critic_loss, actor_loss=actor_loss, proposal_loss=proposal_loss)
        return critic_loss + actor_loss + proposal_loss

    def update_critic(self, batch: Batch) -> float:
        with torch.no_grad():
            next_action = self.actor(batch.next_obs).sample(1)[:, 0]
            next_q = self.critic_target(batch.next_obs, next_action)
            target = batch.rewards + self.params.gamma * batch.not_done * next_q
        q = self.critic(batch.obs, batch.actions)
        loss = F.mse_loss(q, target)
        descend(self.critic_optimizer, loss)
        self.note(q_mean=q)
        return loss.item()

    @torch.no_grad()
    def top_actions(self, obs: torch.Tensor) -> torch.Tensor:
        """The proposal's N samples per state, kept where the critic ranks them top: [B, h, D]."""
        samples = self.proposal(obs).sample(self.params.num_samples)
        values = self.critic(obs, samples)
        if self.recording:
            self.note(sample_q=values, elite_q=values.topk(self.num_elites, dim=1).values)
        return top_by_value(values, samples, self.num_elites)

    def update_actor(self, obs: torch.Tensor, elites: torch.Tensor) -> float:
        policy = self.actor(obs)
        loss = -policy.log_prob(elites).mean()
        descend(self.actor_optimizer, loss)
        self.note(actor_std=policy.stds)
        return loss.item()

    def update_proposal(self, obs: torch.Tensor, elites: torch.Tensor) -> float:
        policy = self.proposal(obs)
        bonus = self.params.entropy_scale * gaussian_entropy(policy)
        loss = -(policy.log_prob(elites).mean(1) + bonus).mean()
        descend(self.proposal_optimizer, loss)
        return loss.item()
