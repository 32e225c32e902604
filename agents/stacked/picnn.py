"""PICNN for a group of runs (agents/picnn.py is the single run's, and reads the same).

    for every step, for every member at once:
        act: argmax(Q, s) + the member's OU noise
        y = r + gamma Q_target(s', argmax(Q_target, s'))
        minimise the mean of (Q(s, a) - y)^2, then clip every member's Wz to >= 0
        soft-update Q_target

argmax is bundle entropy from a uniformly random action, run for the S x B states of the group
as for S x B states of one run: each state's cuts and model are its own. Each member's starts
come from its own torch generator; the target's search follows ``bootstrapped_values``. The
evaluation's starts come from each member's evaluation generator, as its own evaluator's.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np
import torch

from agents.picnn import PICNNAgent
from agents.picnn_network import bundle_entropy
from agents.replay import Batch
from agents.stacked import networks
from agents.stacked.adam import StackedAdam
from agents.stacked.base import StackedAgent
from agents.stacked.networks import member_draws
from agents.stacked.parameters import StackedParameters


class StackedPICNN(StackedAgent):
    per_member = ("expert_lr",)
    diagnostic_names = PICNNAgent.diagnostic_names
    policy_stacks = ("q",)
    trained_stacks = ("q", "q_target", "optimizer")

    def __init__(self, members: Sequence[PICNNAgent], generators: Sequence[torch.Generator]):
        first = self.take_members(members, generators)
        self.head = first.q.head   # any member's: the box, for the action's place in it
        self.q = StackedParameters([m.q for m in self.members])
        self.q_target = StackedParameters([m.q_target for m in self.members], requires_grad=False)
        self.optimizer = StackedAdam(self.q.all(), [m.optimizer for m in self.members])
        self.discarded_draws = torch.Generator().manual_seed(0)

    @staticmethod
    def evaluation_draws(params) -> bool:
        return True   # bundle entropy starts at a random action: sampled_evaluation_actions

    # -- the network, every member at once: inputs [S, B, ...] -------------------------------------
    def q_value(self, p: StackedParameters, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """Q(s, a) = -(f(s, a) + the negative entropy of a's place in the box), [S, B]."""
        features = networks.state_features(p, "state", obs)
        return networks.picnn_q(p, "head", obs, features, self.head)(actions)

    def argmax(self, p: StackedParameters, obs: torch.Tensor, generators: Sequence[torch.Generator]
               ) -> torch.Tensor:
        """Bundle entropy on each member's network from a uniformly random action, [S, B, D]."""
        members, states = obs.shape[:2]
        features = networks.state_features(p, "state", obs).detach()
        convex = networks.picnn_convex_part(p, "head", obs, features)

        def convex_of(x: torch.Tensor) -> torch.Tensor:   # [S x B, D] -> [S x B]
            return convex(self.head.from_unit(x.view(members, states, -1))).reshape(-1)

        start = member_draws(torch.rand, generators, states, self.action_dim, device=self.device)
        x = bundle_entropy(convex_of, start.reshape(members * states, -1), self.params.bundle_iters)
        return self.head.from_unit(x).view(members, states, -1)

    # -- acting ------------------------------------------------------------------------------------
    @torch.no_grad()
    def act(self, obs: np.ndarray) -> np.ndarray:
        """One exploratory action per member, from observations [S, obs_dim]."""
        greedy = self.argmax(self.q, self.observed(obs), self.generators)[:, 0]
        return self.with_ou_noise(greedy)

    @torch.no_grad()
    def sampled_evaluation_actions(self, obs: torch.Tensor, generators: Sequence[torch.Generator]
                                   ) -> torch.Tensor:
        """argmax(Q, s) at every state of every member, [S, n, D], from observations [S, n, obs_dim],
        each member's starts drawn from its slot of ``generators``."""
        return self.argmax(self.q, obs, generators)

    # -- learning ----------------------------------------------------------------------------------
    def update(self, batch: Batch, record: bool = False) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """One update of every member from its own batch (fields [S, B, ...]); returns each member's
        loss [S] and, when ``record``, its diagnostics (name -> [S])."""
        with torch.no_grad():
            next_values = networks.bootstrapped_values(batch, self.generators, self.discarded_draws,
                                                       self.target_value)
            target = batch.rewards + self.params.gamma * next_values
        q = self.q_value(self.q, batch.obs, batch.actions)
        return networks.q_regression_step(q, target, self.optimizer, self.q, self.q_target, self.params.tau,
                                          record, after_step=lambda: networks.project_picnn(self.q, "head"))

    def target_value(self, next_obs: torch.Tensor, generators: Sequence[torch.Generator]) -> torch.Tensor:
        """Q_target(s', argmax of Q_target at s'), searched on the target network as the single run does."""
        return self.q_value(self.q_target, next_obs, self.argmax(self.q_target, next_obs, generators))
