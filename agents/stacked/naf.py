"""NAF for a group of runs (agents/naf.py is the single run's, and reads the same).

    for every step, for every member at once:
        act: a ~ N(mu(s), scale * (L L^T)^-1) from the member's own generator, clipped to the box
        y = r + gamma V_target(s');  minimise the mean of (Q(s, a) - y)^2,  Q = V + A
        soft-update the target network
    evaluate: mu(s), computed by the stack for every member
"""

from __future__ import annotations

from typing import Sequence

import numpy as np
import torch
from torch.nn import functional as F

from agents.box import squash_to_box
from agents.naf import LOG_DIAGONAL_BOUND, NAF, advantage
from agents.replay import Batch
from agents.stacked import networks
from agents.stacked.adam import StackedAdam
from agents.stacked.base import StackedAgent
from agents.stacked.networks import member_draws
from agents.stacked.parameters import StackedParameters, linear
from agents.targets import next_values_whole_batch


class StackedNAF(StackedAgent):
    per_member = ("expert_lr",)
    diagnostic_names = NAF.diagnostic_names
    policy_stacks = ("net",)
    trained_stacks = ("net", "target", "optimizer")

    def __init__(self, members: Sequence[NAF], generators: Sequence[torch.Generator]):
        first = self.take_members(members, generators)
        self.center, self.half_range = first.net.center, first.net.half_range
        self.below_diagonal = first.net.below_diagonal
        self.net = StackedParameters([m.net for m in self.members])
        self.target = StackedParameters([m.target for m in self.members], requires_grad=False)
        self.optimizer = StackedAdam(self.net.all(), [m.optimizer for m in self.members])

    # -- the network, every member at once: inputs [S, B, ...] -------------------------------------
    def forward(self, p: StackedParameters, obs: torch.Tensor
                ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """mu [S, B, D], V [S, B] and the lower-triangular L [S, B, D, D]."""
        features = networks.state_features(p, "shared", obs)
        mu = squash_to_box(linear(F.relu(linear(features, p, "mu_hidden"), inplace=True), p, "mu_out"),
                           self.center, self.half_range)
        v = linear(F.relu(linear(features, p, "v_hidden"), inplace=True), p, "v_out").squeeze(-1)
        entries = linear(features, p, "l_out")
        d = self.action_dim
        lower = torch.diag_embed(torch.exp(entries[..., :d].clamp(-LOG_DIAGONAL_BOUND, LOG_DIAGONAL_BOUND)))
        rows, cols = self.below_diagonal
        lower[..., rows, cols] = entries[..., d:]
        return mu, v, lower

    # -- acting ------------------------------------------------------------------------------------
    @torch.no_grad()
    def act(self, obs: np.ndarray) -> np.ndarray:
        """One exploratory action per member, from observations [S, obs_dim]."""
        mu, _, lower = self.forward(self.net, self.observed(obs))
        z = member_draws(torch.randn, self.generators, *mu.shape[1:], device=self.device).unsqueeze(-1)
        noise = torch.linalg.solve_triangular(lower.transpose(-1, -2), z, upper=True).squeeze(-1)
        action = mu + self.params.exploration_scale ** 0.5 * noise
        return self.on_host(torch.maximum(torch.minimum(action, self.high), self.low)[:, 0])

    @torch.no_grad()
    def evaluation_actions(self, obs: torch.Tensor) -> torch.Tensor:
        """mu(s) of every member, from observations [S, n, obs_dim]."""
        return self.forward(self.net, obs)[0]

    # -- learning ----------------------------------------------------------------------------------
    def update(self, batch: Batch, record: bool = False) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """One update of every member from its own batch (fields [S, B, ...]); returns each member's
        loss [S] and, when ``record``, its diagnostics (name -> [S])."""
        with torch.no_grad():
            next_values = next_values_whole_batch(batch, lambda s: self.forward(self.target, s)[1])
            target = batch.rewards + self.params.gamma * batch.not_done * next_values
        mu, v, lower = self.forward(self.net, batch.obs)
        q = v + advantage(batch.actions, mu, lower)
        return networks.q_regression_step(q, target, self.optimizer, self.net, self.target, self.params.tau,
                                          record)
