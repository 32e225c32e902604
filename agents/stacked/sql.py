"""Soft Q-learning for a group of runs (agents/sql.py is the single run's, and reads the same).

    for every step, for every member at once:
        act: one sampler output + the member's OU noise
        V(s') = logsumexp_i Q_target(s', a_i) - log N + log |A|,  a_i ~ Uniform(action box)
        y = reward_scale * r + gamma V(s');  minimise the mean of 1/2 (Q(s, a) - y)^2
        SVGD: move half of each state's sampler outputs along the Stein direction of the other half
        soft-update Q_target

Each member's uniform actions and sampler noise come from its own torch generator, in the shapes
and order its single run draws them. The evaluation samples one sampler output per state, its
noise from each member's evaluation generator, as the member's own evaluator draws it.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np
import torch
from torch.nn import functional as F

from agents.box import from_box, squash_to_box
from agents.replay import Batch
from agents.sql import SQUASH_EPS, SoftQLearning, soft_value, stein_direction
from agents.stacked.adam import StackedAdam
from agents.stacked.base import StackedAgent
from agents.stacked.networks import member_draws, member_means
from agents.stacked.parameters import StackedParameters, linear
from agents.torch_internals import foreach_lerp_


class StackedSoftQLearning(StackedAgent):
    per_member = ("actor_lr", "expert_lr")
    diagnostic_names = SoftQLearning.diagnostic_names
    policy_stacks = ("sampler",)
    trained_stacks = ("q_net", "q_target", "sampler", "q_optimizer", "sampler_optimizer")

    def __init__(self, members: Sequence[SoftQLearning], generators: Sequence[torch.Generator]):
        first = self.take_members(members, generators)
        self.center, self.half_range = first.center, first.half_range
        self.num_updated = first.num_updated
        self.q_net = StackedParameters([m.q_net for m in self.members])
        self.q_target = StackedParameters([m.q_target for m in self.members], requires_grad=False)
        self.sampler = StackedParameters([m.sampler for m in self.members])
        self.q_optimizer = StackedAdam(self.q_net.all(), [m.q_optimizer for m in self.members])
        self.sampler_optimizer = StackedAdam(self.sampler.all(), [m.sampler_optimizer for m in self.members])

    @staticmethod
    def evaluation_draws(params) -> bool:
        return True   # a sampled action: sampled_evaluation_actions

    # -- the networks, every member at once: inputs [S, B, ...] or [S, B, N, ...] ------------------
    @staticmethod
    def mlp(p: StackedParameters, x: torch.Tensor) -> torch.Tensor:
        """FC 200 -> ReLU -> FC 200 -> ReLU -> FC, as ``agents.networks.mlp`` numbers its layers."""
        rows = x.reshape(x.shape[0], -1, x.shape[-1])
        hidden = F.relu(linear(F.relu(linear(rows, p, "0"), inplace=True), p, "2"), inplace=True)
        out = linear(hidden, p, "4")
        return out.view(*x.shape[:-1], -1)

    def q_value(self, p: StackedParameters, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """Q(s, a) for actions [S, B, D] -> [S, B], or [S, B, N, D] -> [S, B, N]."""
        if actions.dim() == 4:
            obs = obs.unsqueeze(2).expand(-1, -1, actions.shape[2], -1)
        return self.mlp(p, torch.cat([obs, actions], -1)).squeeze(-1)

    def squash(self, obs: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
        return squash_to_box(self.mlp(self.sampler, torch.cat([obs, z], -1)), self.center, self.half_range)

    # -- acting ------------------------------------------------------------------------------------
    @torch.no_grad()
    def act(self, obs: np.ndarray) -> np.ndarray:
        """One sampler output per member plus its OU noise, from observations [S, obs_dim]."""
        states = self.observed(obs)
        noise = member_draws(torch.randn, self.generators, 1, self.action_dim, device=self.device)
        actions = self.squash(states, noise)[:, 0]
        return self.with_ou_noise(actions)

    @torch.no_grad()
    def sampled_evaluation_actions(self, obs: torch.Tensor, generators: Sequence[torch.Generator]
                                   ) -> torch.Tensor:
        """One sampler output per state of every member, [S, n, D], from observations [S, n, obs_dim]
        and each slot's evaluation generator."""
        noise = member_draws(torch.randn, generators, obs.shape[1], self.action_dim, device=self.device)
        return self.squash(obs, noise)

    # -- learning ----------------------------------------------------------------------------------
    def update(self, batch: Batch, record: bool = False) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """One update of every member from its own batch (fields [S, B, ...]); returns each member's
        summed losses [S] and, when ``record``, its diagnostics (name -> [S])."""
        q_losses, q = self.update_q(batch)
        sampler_losses = self.update_sampler(batch.obs)
        foreach_lerp_(self.q_target.all(), self.q_net.all(), self.params.tau)
        noted = {}
        if record:
            noted = {"q_loss": q_losses, "sampler_loss": sampler_losses, "q_mean": member_means(q)}
        return q_losses + sampler_losses, noted

    def update_q(self, batch: Batch) -> tuple[torch.Tensor, torch.Tensor]:
        p = self.params
        with torch.no_grad():
            uniform = member_draws(torch.rand, self.generators,
                                   batch.obs.shape[1], p.value_particles, self.action_dim, device=self.device)
            if batch.not_done.any():
                next_v = soft_value(lambda a: self.q_value(self.q_target, batch.next_obs, a),
                                    uniform, self.low, self.high)
            else:   # no transition bootstraps: the soft value would be multiplied by 0
                next_v = torch.zeros_like(batch.rewards)
            target = p.reward_scale * batch.rewards + p.gamma * batch.not_done * next_v
        q = self.q_value(self.q_net, batch.obs, batch.actions)
        losses = 0.5 * (q - target).pow(2).mean(dim=1)   # each member's own mean squared error, halved
        self.q_optimizer.descend(losses)
        return losses.detach(), q.detach()

    def update_sampler(self, obs: torch.Tensor) -> torch.Tensor:
        k = self.num_updated
        states = obs.unsqueeze(2).expand(-1, -1, self.params.svgd_particles, -1)
        z = member_draws(torch.randn, self.generators,
                         obs.shape[1], self.params.svgd_particles, self.action_dim, device=self.device)
        updated = self.squash(states[:, :, :k], z[:, :, :k])
        with torch.no_grad():
            fixed = self.squash(states[:, :, k:], z[:, :, k:])
        direction = stein_direction(self.log_density_gradient(obs, fixed), fixed, updated)
        # The sampler's gradient is -phi at each updated particle: descend -sum y_i . phi(y_i).
        losses = -(updated * direction).sum(-1).mean(dim=(1, 2))
        self.sampler_optimizer.descend(losses, inputs=self.sampler.all())
        return losses.detach()

    def log_density_gradient(self, obs: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        """d/da of log p(a) = Q(s, a) + sum_k log(1 - u_k^2 + eps) at the particles x [S, B, K, D]."""
        with torch.enable_grad():
            particles = x.detach().requires_grad_(True)
            unit = from_box(particles, self.center, self.half_range)
            log_p = self.q_value(self.q_net, obs, particles) + torch.log(1 - unit ** 2 + SQUASH_EPS).sum(-1)
            (grad,) = torch.autograd.grad(log_p.sum(), particles)
        return grad
