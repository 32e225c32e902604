"""Optimal Q for a group of runs (agents/optimal_q.py is the single run's, and reads the same).

    for every step, for every member at once:
        act: argmax over the grid of Q(s, .) + the member's OU noise
        y = r + gamma max over the grid of Q_target(s', .);  minimise the mean of (Q(s, a) - y)^2
        soft-update Q_target
    evaluate: argmax over the grid of Q(s, .), computed by the stack for every member

As in the single run, the grid is scored once per distinct state of a member (Bimodal has one).
The members' distinct states are scored one at a time, [S, 1, grid] per pass, as many passes as
the member with the most of them needs (the others repeat a state of theirs, discarded): every
pass has the same shape whoever the members are, so a member's values are its own.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np
import torch

from agents.optimal_q import OptimalQ
from agents.replay import Batch
from agents.stacked import networks
from agents.stacked.adam import StackedAdam
from agents.stacked.base import StackedAgent
from agents.stacked.parameters import StackedParameters
from agents.targets import next_values_whole_batch


class StackedOptimalQ(StackedAgent):
    per_member = ("expert_lr",)
    diagnostic_names = OptimalQ.diagnostic_names
    policy_stacks = ("q",)
    trained_stacks = ("q", "q_target", "optimizer")

    def __init__(self, members: Sequence[OptimalQ], generators: Sequence[torch.Generator] = ()):
        first = self.take_members(members)  # Optimal Q draws from numpy only: no torch generator is used
        self.grid = first.grid                     # [1, N, 1]
        self.q = StackedParameters([m.q for m in self.members])
        self.q_target = StackedParameters([m.q_target for m in self.members], requires_grad=False)
        self.optimizer = StackedAdam(self.q.all(), [m.optimizer for m in self.members])

    # -- the network, every member at once: inputs [S, B, ...] -------------------------------------
    def q_of_actions(self, p: StackedParameters, obs: torch.Tensor):
        """Q at states [S, B, obs_dim] as a function of actions [S, B, D] or [S, B, N, D]."""
        return networks.late_fusion_q(p, "head", networks.state_features(p, "state", obs), self.action_dim)

    @torch.no_grad()
    def grid_max(self, p: StackedParameters, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The maximum of Q(s, .) over the grid and its action, for states [S, B, obs_dim]:
        [S, B] and [S, B, 1]."""
        members = obs.shape[0]
        distinct, index = zip(*(torch.unique(states, dim=0, return_inverse=True) for states in obs))
        most = max(len(d) for d in distinct)
        padded = torch.stack([torch.cat([d, d[:1].expand(most - len(d), -1)]) for d in distinct])
        grid = self.grid.expand(members, 1, -1, -1)                           # [S, 1, N, 1]
        values, where = zip(*(self.q_of_actions(p, padded[:, u:u + 1])(grid).max(dim=-1)
                              for u in range(most)))
        best_values, best_at = torch.cat(values, dim=1), torch.cat(where, dim=1)   # [S, most]
        rows = torch.stack(index)                                                 # [S, B]
        return best_values.gather(1, rows), self.grid[0, best_at.gather(1, rows)]

    # -- acting ------------------------------------------------------------------------------------
    @torch.no_grad()
    def act(self, obs: np.ndarray) -> np.ndarray:
        """One exploratory action per member, from observations [S, obs_dim]."""
        greedy = self.grid_max(self.q, self.observed(obs))[1][:, 0]
        return self.with_ou_noise(greedy)

    @torch.no_grad()
    def evaluation_actions(self, obs: torch.Tensor) -> torch.Tensor:
        """The grid point of highest Q for every member, from observations [S, n, obs_dim]."""
        return self.grid_max(self.q, obs)[1]

    # -- learning ----------------------------------------------------------------------------------
    def update(self, batch: Batch, record: bool = False) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """One update of every member from its own batch (fields [S, B, ...]); returns each member's
        loss [S] and, when ``record``, its diagnostics (name -> [S])."""
        with torch.no_grad():
            next_values = next_values_whole_batch(batch, lambda s: self.grid_max(self.q_target, s)[0])
            target = batch.rewards + self.params.gamma * batch.not_done * next_values
        q = self.q_of_actions(self.q, batch.obs)(batch.actions)
        return networks.q_regression_step(q, target, self.optimizer, self.q, self.q_target, self.params.tau,
                                          record)
