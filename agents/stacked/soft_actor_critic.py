"""Soft Actor-Critic for a group of runs (agents/soft_actor_critic.py is the single run's).

    for every step, for every member at once:
        act: a = squash(m(s) + sigma(s) eps), eps ~ N(0, I) from the member's own generator
        sample a~ = squash(m(s) + sigma(s) eps) with fresh noise, differentiable in the policy
        Policy: minimise the mean of log pi(a~|s) - Q(s, a~)
        Q:      y_Q = c r + gamma V_target(s');   minimise the mean of 1/2 (Q(s, a) - y_Q)^2
        V:      y_V = Q(s, a~) - log pi(a~|s);     minimise the mean of 1/2 (V(s) - y_V)^2
        soft-update V_target

Each member's noise is drawn from its own torch generator, in the shapes and order its single run
draws them, so a member takes its single run's noise. The stack evaluates both ways: by the
squashed mean, or by a sampled action whose noise comes from each member's evaluation generator.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np
import torch
from torch.nn import functional as F

from agents.box import squash_to_box
from agents.replay import Batch
from agents.soft_actor_critic import SoftActorCritic, squashed_log_prob
from agents.stacked.adam import StackedAdam
from agents.stacked.base import StackedAgent
from agents.stacked.networks import member_draws
from agents.stacked.parameters import StackedParameters, linear
from agents.torch_internals import foreach_lerp_


class StackedSoftActorCritic(StackedAgent):
    per_member = ("actor_lr", "critic_lr")
    diagnostic_names = SoftActorCritic.diagnostic_names
    policy_stacks = ("policy",)
    trained_stacks = ("policy", "q", "v", "v_target", "policy_optimizer", "value_optimizer")

    def __init__(self, members: Sequence[SoftActorCritic], generators: Sequence[torch.Generator]):
        first = self.take_members(members, generators)
        self.center, self.half_range = first.policy.center, first.policy.half_range
        self.policy = StackedParameters([m.policy for m in self.members])
        self.q = StackedParameters([m.q for m in self.members])
        self.v = StackedParameters([m.v for m in self.members])
        self.v_target = StackedParameters([m.v_target for m in self.members], requires_grad=False)
        self.policy_optimizer = StackedAdam(self.policy.all(), [m.policy_optimizer for m in self.members])
        # The value optimiser's parameters: Q's then V's, each in its module's order, as the agent's.
        self.value_optimizer = StackedAdam([*self.q.all(), *self.v.all()],
                                           [m.value_optimizer for m in self.members])

    @staticmethod
    def evaluation_draws(params) -> bool:
        return params.eval_action == "sample"

    # -- the networks, every member at once: inputs [S, B, ...] ------------------------------------
    def mean_and_log_std(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        p = self.policy
        hidden = F.relu(linear(F.relu(linear(obs, p, "state.fc"), inplace=True), p, "hidden"), inplace=True)
        return linear(hidden, p, "mean"), self.params.log_std_scale * torch.tanh(linear(hidden, p, "log_std"))

    def noise(self, rows: int, generators: Sequence[torch.Generator] | None = None) -> torch.Tensor:
        """Standard normal noise [S, rows, D], each member's from its own generator (or from its
        slot of ``generators``)."""
        return member_draws(torch.randn, self.generators if generators is None else generators,
                            rows, self.action_dim, device=self.device)

    def rsample(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        mean, log_std = self.mean_and_log_std(obs)
        u = mean + log_std.exp() * self.noise(obs.shape[1])
        return squash_to_box(u, self.center, self.half_range), squashed_log_prob(u, mean, log_std,
                                                                                 self.half_range)

    def q_value(self, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        features = F.relu(linear(obs, self.q, "state.fc"), inplace=True)
        hidden = F.relu(linear(torch.cat([features, actions], dim=-1), self.q, "head.fuse"), inplace=True)
        return linear(hidden, self.q, "head.out").squeeze(-1)

    @staticmethod
    def value(p: StackedParameters, obs: torch.Tensor) -> torch.Tensor:
        hidden = F.relu(linear(F.relu(linear(obs, p, "0"), inplace=True), p, "2"), inplace=True)
        return linear(hidden, p, "4").squeeze(-1)

    # -- acting ------------------------------------------------------------------------------------
    @torch.no_grad()
    def act(self, obs: np.ndarray) -> np.ndarray:
        """One sampled action per member, from observations [S, obs_dim]."""
        mean, log_std = self.mean_and_log_std(self.observed(obs))
        u = mean + log_std.exp() * self.noise(1)
        return self.on_host(squash_to_box(u, self.center, self.half_range)[:, 0])

    @torch.no_grad()
    def evaluation_actions(self, obs: torch.Tensor) -> torch.Tensor:
        """The squashed mean of every member (only for ``eval_action = "mean"``)."""
        return squash_to_box(self.mean_and_log_std(obs)[0], self.center, self.half_range)

    @torch.no_grad()
    def sampled_evaluation_actions(self, obs: torch.Tensor, generators: Sequence[torch.Generator]
                                   ) -> torch.Tensor:
        """One sampled action per state of every member, [S, n, D], from observations [S, n, obs_dim]
        and each slot's evaluation generator (only for ``eval_action = "sample"``)."""
        mean, log_std = self.mean_and_log_std(obs)
        return squash_to_box(mean + log_std.exp() * self.noise(obs.shape[1], generators),
                             self.center, self.half_range)

    # -- learning ----------------------------------------------------------------------------------
    def update(self, batch: Batch, record: bool = False) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        p = self.params
        action, log_prob = self.rsample(batch.obs)
        q_of_policy = self.q_value(batch.obs, action)

        policy_losses = (log_prob - q_of_policy).mean(dim=1)
        self.policy_optimizer.descend(policy_losses, inputs=self.policy.all())

        # Both value targets come from the same sample, taken before the policy step.
        with torch.no_grad():
            next_v = self.value(self.v_target, batch.next_obs)
            q_target = p.reward_scale * batch.rewards + p.gamma * batch.not_done * next_v
            v_target = q_of_policy - log_prob
        q = self.q_value(batch.obs, batch.actions)
        q_losses = 0.5 * (q - q_target).pow(2).mean(dim=1)
        v_losses = 0.5 * (self.value(self.v, batch.obs) - v_target).pow(2).mean(dim=1)
        self.value_optimizer.descend(q_losses + v_losses)

        foreach_lerp_(self.v_target.all(), self.v.all(), p.tau)
        noted = {}
        if record:
            noted = {"q_loss": q_losses.detach(), "v_loss": v_losses.detach(),
                     "actor_loss": policy_losses.detach(), "q_mean": q.detach().mean(dim=1),
                     "entropy": -log_prob.detach().mean(dim=1)}
        return (policy_losses + q_losses + v_losses).detach(), noted
