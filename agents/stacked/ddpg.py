"""DDPG for a group of runs (agents/ddpg.py is the single run's, and reads the same).

    for every step, for every member at once:
        act: mu(s) + the member's OU noise, clipped to the box
        Critic: y = r + gamma Q_target(s', mu_target(s'));  minimise the mean of (Q(s, a) - y)^2
        Actor:  maximise the mean of Q(s, mu(s)), dQ/da passed back through mu only
        soft-update the whole target network
"""

from __future__ import annotations

from typing import Sequence

import numpy as np
import torch
from torch.nn import functional as F

from agents.box import squash_to_box
from agents.ddpg import DDPG
from agents.replay import Batch
from agents.stacked.adam import StackedAdam
from agents.stacked.base import StackedAgent
from agents.stacked.parameters import StackedParameters, linear
from agents.torch_internals import foreach_lerp_


class StackedDDPG(StackedAgent):
    # Parameters members of a group may differ in; every other one is the group's.
    per_member = ("actor_lr", "critic_lr")
    diagnostic_names = DDPG.diagnostic_names
    policy_stacks = ("net",)
    trained_stacks = ("net", "target", "actor_optimizer", "critic_optimizer")

    def __init__(self, members: Sequence[DDPG], generators: Sequence[torch.Generator] = ()):
        first = self.take_members(members)  # DDPG draws from numpy only: no torch generator is used
        self.gamma, self.tau = first.params.gamma, first.params.tau
        self.center, self.half_range = first.net.center, first.net.half_range
        self.net = StackedParameters([m.net for m in self.members])
        self.target = StackedParameters([m.target for m in self.members], requires_grad=False)
        self.actor_params = self.net.under("shared", "actor_hidden", "actor_out")
        self.actor_optimizer = StackedAdam.of_stack(
            self.net, first.net, [m.actor_optimizer for m in self.members])
        self.critic_optimizer = StackedAdam.of_stack(
            self.net, first.net, [m.critic_optimizer for m in self.members])

    # -- the network, every member at once: inputs [S, B, ...] -------------------------------------
    @staticmethod
    def features(p: StackedParameters, obs: torch.Tensor) -> torch.Tensor:
        return F.relu(linear(obs, p, "shared.fc"), inplace=True)

    def policy(self, p: StackedParameters, features: torch.Tensor) -> torch.Tensor:
        hidden = F.relu(linear(features, p, "actor_hidden"), inplace=True)
        return squash_to_box(linear(hidden, p, "actor_out"), self.center, self.half_range)

    @staticmethod
    def q(p: StackedParameters, features: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """concat(features, a) -> FC 200 -> ReLU -> 1, as [S, B]."""
        hidden = F.relu(linear(torch.cat([features, actions], dim=-1), p, "critic.fuse"), inplace=True)
        return linear(hidden, p, "critic.out").squeeze(-1)

    # -- acting ------------------------------------------------------------------------------------
    @torch.no_grad()
    def act(self, obs: np.ndarray) -> np.ndarray:
        """One exploratory action per member, from observations [S, obs_dim]."""
        greedy = self.policy(self.net, self.features(self.net, self.observed(obs)))[:, 0]
        return self.with_ou_noise(greedy)

    @torch.no_grad()
    def evaluation_actions(self, obs: torch.Tensor) -> torch.Tensor:
        """mu(s) of every member, from observations [S, n, obs_dim]."""
        return self.policy(self.net, self.features(self.net, obs))

    # -- learning ----------------------------------------------------------------------------------
    def update(self, batch: Batch, record: bool = False) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """One update of every member from its own batch (fields [S, B, ...]); returns each member's
        summed losses [S] and, when ``record``, its diagnostics (name -> [S])."""
        q_loss, q_mean = self.update_critic(batch)
        actor_loss = self.update_actor(batch.obs)
        foreach_lerp_(self.target.all(), self.net.all(), self.tau)
        noted = {"q_loss": q_loss, "actor_loss": actor_loss, "q_mean": q_mean} if record else {}
        return q_loss + actor_loss, noted

    def update_critic(self, batch: Batch) -> tuple[torch.Tensor, torch.Tensor]:
        with torch.no_grad():
            next_features = self.features(self.target, batch.next_obs)
            next_values = self.q(self.target, next_features, self.policy(self.target, next_features))
            target = batch.rewards + self.gamma * batch.not_done * next_values
        q = self.q(self.net, self.features(self.net, batch.obs), batch.actions)
        losses = (q - target).pow(2).mean(dim=1)  # each member's own mean squared error
        self.critic_optimizer.descend(losses)
        return losses.detach(), q.detach().mean(dim=1)

    def update_actor(self, obs: torch.Tensor) -> torch.Tensor:
        features = self.features(self.net, obs)
        # Detached features in Q: the shared layer learns from the actor only through mu(s).
        losses = -self.q(self.net, features.detach(), self.policy(self.net, features)).mean(dim=1)
        self.actor_optimizer.descend(losses, inputs=self.actor_params)
        return losses.detach()
