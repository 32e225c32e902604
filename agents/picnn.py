"""PICNN (Amos, Xu and Kolter 2017): Q-learning with an action-value concave in the action.

The network (agents/picnn_network.py) outputs an energy convex in the action; Q is its negative.
A concave Q has a single maximum, which the bundle entropy method finds from any start, but a
concave Q cannot represent two separated good actions: on Bimodal it must trade one peak off
against the other.

    Q(s, a) = -E(s, a),  E convex in a   (Wz >= 0, projected after every update)
    argmax(net, s): bundle entropy on net from a uniformly random action, 5 iterations,
                    in box coordinates x = (a - low) / (high - low) kept in [0.03, 0.97]
    for every step:
        act: argmax(Q, s) + OU noise
        y = r + gamma Q_target(s', argmax(Q_target, s'))
        minimise (Q(s, a) - y)^2, then clip Wz to >= 0
        soft-update Q_target
    evaluate: argmax(Q, s)

The target's maximiser is searched on the target network itself, as the original implementation
did. For 1-D actions each bundle step is solved exactly; for more dimensions a barrier method
solves it, which is much slower (see docs/agents.md).
"""

from __future__ import annotations

import copy
import dataclasses

import numpy as np
import torch
from torch.nn import functional as F

from agents.base import Agent, obs_tensor
from agents.networks import MEAN_INITS, adam, descend, soft_update
from agents.params import MOST_ITERATIONS, AgentParams, param
from agents.picnn_network import PICNN, PICNN_INIT_HELP
from agents.registry import register
from agents.replay import Batch
from agents.targets import next_values_live_rows


@dataclasses.dataclass(frozen=True)
class PICNNParams(AgentParams):
    expert_lr: float = param(1e-2, positive=True, high=1.0, help="action-value learning rate")
    bundle_iters: int = param(5, low=1, high=MOST_ITERATIONS,
                              help="bundle entropy iterations per maximisation")
    picnn_init: str = param("hidden", choices=MEAN_INITS, help=PICNN_INIT_HELP)


@register
class PICNNAgent(Agent):
    key = "picnn"
    name = "PICNN"
    Params = PICNNParams
    diagnostic_names = ("q_loss", "q_mean")
    checkpointed = ("q", "q_target", "optimizer", *Agent.checkpointed)
    params: PICNNParams

    def __init__(self, obs_space, action_space, params: PICNNParams, rng: np.random.Generator):
        super().__init__(obs_space, action_space, params, rng)
        self.q = PICNN(self.obs_dim, self.low, self.high, output_init=params.picnn_init)
        self.q_target = copy.deepcopy(self.q).requires_grad_(False)
        self.optimizer = adam(self.q.parameters(), params.expert_lr)

    # -- acting ------------------------------------------------------------------------------------
    @torch.no_grad()
    def act(self, obs: np.ndarray) -> np.ndarray:
        return self.with_ou_noise(self.argmax_q(obs_tensor(obs))[0])

    @torch.no_grad()
    def argmax_q(self, obs: torch.Tensor) -> torch.Tensor:
        """The (approximate) maximiser of the concave Q at each state, by bundle entropy."""
        return self.q.argmax(obs, self.params.bundle_iters)

    def evaluation_action(self, obs: torch.Tensor) -> torch.Tensor:
        return self.argmax_q(obs)

    # -- learning ----------------------------------------------------------------------------------
    def update(self, batch: Batch) -> float:
        with torch.no_grad():
            next_q = next_values_live_rows(
                batch, lambda s: self.q_target(s, self.q_target.argmax(s, self.params.bundle_iters)))
            target = batch.rewards + self.params.gamma * next_q
        q = self.q(batch.obs, batch.actions)
        loss = F.mse_loss(q, target)
        descend(self.optimizer, loss)
        self.q.project()
        soft_update(self.q_target, self.q, self.params.tau)
        self.note(q_loss=loss, q_mean=q)
        return loss.item()
