"""Wire-fitting for a group of runs (agents/wire_fitting.py is the single run's, and reads the same).

    for every step, for every member at once:
        act: a_best(s) + the member's OU noise
        y = r + gamma max_i q_i(s') of the target network;  minimise the mean of (Q(s, a) - y)^2
        soft-update the target network
    evaluate: a_best(s), computed by the stack for every member
"""

from __future__ import annotations

from typing import Sequence

import numpy as np
import torch
from torch.nn import functional as F

from agents.box import to_box
from agents.replay import Batch
from agents.stacked import networks
from agents.stacked.adam import StackedAdam
from agents.stacked.base import StackedAgent
from agents.stacked.parameters import StackedParameters, linear
from agents.targets import next_values_whole_batch
from agents.wire_fitting import WireFitting, interpolate


class StackedWireFitting(StackedAgent):
    per_member = ("expert_lr",)
    diagnostic_names = WireFitting.diagnostic_names
    policy_stacks = ("net",)
    trained_stacks = ("net", "target", "optimizer")

    def __init__(self, members: Sequence[WireFitting], generators: Sequence[torch.Generator] = ()):
        first = self.take_members(members)  # Wire-fitting draws from numpy only: no torch generator is used
        self.center, self.half_range = first.net.center, first.net.half_range
        self.net = StackedParameters([m.net for m in self.members])
        self.target = StackedParameters([m.target for m in self.members], requires_grad=False)
        self.optimizer = StackedAdam(self.net.all(), [m.optimizer for m in self.members])

    # -- the network, every member at once: inputs [S, B, ...] -------------------------------------
    def wires(self, p: StackedParameters, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Control-point actions [S, B, m, D] and values [S, B, m]."""
        h = F.relu(linear(F.relu(linear(obs, p, "body.0"), inplace=True), p, "body.2"), inplace=True)
        unit = torch.tanh(linear(h, p, "point_actions")).view(*obs.shape[:2], -1, self.action_dim)
        return to_box(unit, self.center, self.half_range), linear(h, p, "point_values")

    def best_action(self, p: StackedParameters, obs: torch.Tensor) -> torch.Tensor:
        """The control point of highest value at each state, [S, B, D]."""
        actions, values = self.wires(p, obs)
        best = values.argmax(dim=-1)[..., None, None].expand(-1, -1, 1, self.action_dim)
        return actions.gather(2, best).squeeze(2)

    def target_max_q(self, next_obs: torch.Tensor) -> torch.Tensor:
        """max_i q_i(s') of the target network, [S, B]: Q's maximum is at its best control point."""
        return self.wires(self.target, next_obs)[1].max(dim=-1).values

    # -- acting ------------------------------------------------------------------------------------
    @torch.no_grad()
    def act(self, obs: np.ndarray) -> np.ndarray:
        """One exploratory action per member, from observations [S, obs_dim]."""
        greedy = self.best_action(self.net, self.observed(obs))[:, 0]
        return self.with_ou_noise(greedy)

    @torch.no_grad()
    def evaluation_actions(self, obs: torch.Tensor) -> torch.Tensor:
        """a_best(s) of every member, from observations [S, n, obs_dim]."""
        return self.best_action(self.net, obs)

    # -- learning ----------------------------------------------------------------------------------
    def update(self, batch: Batch, record: bool = False) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """One update of every member from its own batch (fields [S, B, ...]); returns each member's
        loss [S] and, when ``record``, its diagnostics (name -> [S])."""
        with torch.no_grad():
            next_values = next_values_whole_batch(batch, self.target_max_q)
            target = batch.rewards + self.params.gamma * batch.not_done * next_values
        smoothing = torch.sigmoid(self.net["smoothing_logits"])           # [S, 1, m]
        q = interpolate(*self.wires(self.net, batch.obs), smoothing, batch.actions)
        return networks.q_regression_step(q, target, self.optimizer, self.net, self.target, self.params.tau,
                                          record)
