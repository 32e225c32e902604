"""Wire-fitting (Baird and Klopf 1993; Gaskett et al. 1999): Q interpolated between control points.

For every state the network outputs m control points ("wires"): actions a_i(s) and values q_i(s).
Q(s, a) interpolates between them with inverse-distance weights that also favour high values, so
the maximum of Q over actions is always attained at the best control point: the maximisation is
free, at the price of restricting Q to what m points can express.

    a_i = tanh(.) * action range,  q_i = linear(.),  i = 1..m     (state -> 200 -> 200 -> wires)
    w_i(s, a) = 1 / (||a - a_i||^2 + c_i (max_j q_j - q_i) + 1e-5),  c_i = sigmoid(learned)
    Q(s, a) = sum_i w_i q_i / sum_i w_i
    for every step:
        act: a_best(s) + OU noise,  a_best = a_i of the largest q_i
        y = r + gamma max_i q_i(s')                       (from the target network)
        minimise (Q(s, a) - y)^2
        soft-update the target network
    evaluate: a_best(s)

m = 100 control points on Bimodal and 1000 elsewhere. The control points must start spread over
the action box, or they move together. ``head_init`` = "uniform" (the default) initialises both
heads as the original code did: weights uniform in +-1, biases 0; the hidden features (never 0 here,
their biases are not) times such weights place the points all over the box, many of them in tanh's
saturated ends, and give the values a spread of several units. "spread" is this code's earlier
choice: the action head like a hidden layer with biases uniform in +-1 (tanh(+-1) covers 76% of the
box), the value head +-3e-3.
"""

from __future__ import annotations

import copy
import dataclasses

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from agents.base import Agent, obs_tensor
from agents.box import register_box, to_box
from agents.networks import HIDDEN, adam, descend, hidden_layer, output_layer, soft_update
from agents.params import MOST_PER_STATE, AgentParams, param
from agents.registry import register
from agents.replay import Batch
from agents.targets import next_values_whole_batch

SMOOTHING_EPS = 1e-5     # keeps a weight finite at a control point
SMOOTHING_INIT = 3e-3    # learned smoothing logits start near 0, c_i near 1/2
POINT_BIAS_INIT = 1.0     # "spread": the biases place the control points over the box at any state
HEAD_WEIGHT_INIT = 1.0    # "uniform": the original's +-1 weights of both heads


@dataclasses.dataclass(frozen=True)
class WireFittingParams(AgentParams):
    expert_lr: float = param(1e-2, positive=True, high=1.0, help="action-value learning rate")
    num_points: int = param(1000, low=1, high=MOST_PER_STATE, help="m: control points (wires) per state")
    head_init: str = param("uniform", choices=("uniform", "spread"),
                           help="both heads' weights +-1, biases 0 (the original's), or the action head "
                                "like a hidden layer with +-1 biases and the value head +-3e-3")


class WireFittingNetwork(nn.Module):
    """state -> FC 200 -> FC 200 -> m control points (a_i, q_i), and the interpolated Q."""

    center: torch.Tensor       # buffers: the box (agents/box.py)
    half_range: torch.Tensor

    def __init__(self, obs_dim: int, low: torch.Tensor, high: torch.Tensor, num_points: int,
                 head_init: str = "uniform"):
        super().__init__()
        self.m, self.d = num_points, low.numel()
        register_box(self, low, high)
        self.body = nn.Sequential(hidden_layer(obs_dim), nn.ReLU(), hidden_layer(HIDDEN), nn.ReLU())
        if head_init == "uniform":
            self.point_actions = nn.Linear(HIDDEN, num_points * self.d)
            self.point_values = nn.Linear(HIDDEN, num_points)
            for head in (self.point_actions, self.point_values):
                nn.init.uniform_(head.weight, -HEAD_WEIGHT_INIT, HEAD_WEIGHT_INIT)
                nn.init.zeros_(head.bias)
        else:
            self.point_actions = hidden_layer(HIDDEN, num_points * self.d)
            nn.init.uniform_(self.point_actions.bias, -POINT_BIAS_INIT, POINT_BIAS_INIT)
            self.point_values = output_layer(HIDDEN, num_points)
        smoothing = torch.empty(num_points).uniform_(-SMOOTHING_INIT, SMOOTHING_INIT)
        self.smoothing_logits = nn.Parameter(smoothing)

    def wires(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Control-point actions [B, m, D] and values [B, m]."""
        h = self.body(obs)
        unit = torch.tanh(self.point_actions(h)).view(-1, self.m, self.d)
        actions = to_box(unit, self.center, self.half_range)
        return actions, self.point_values(h)

    def best_action(self, obs: torch.Tensor) -> torch.Tensor:
        actions, values = self.wires(obs)
        best = values.argmax(dim=1)
        return actions[torch.arange(actions.shape[0]), best]

    def max_q(self, obs: torch.Tensor) -> torch.Tensor:
        return self.wires(obs)[1].max(dim=1).values

    def forward(self, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """Q(s, a) for actions [B, D], returning [B]."""
        return interpolate(*self.wires(obs), torch.sigmoid(self.smoothing_logits), actions)


def interpolate(point_actions: torch.Tensor, point_values: torch.Tensor, smoothing: torch.Tensor,
                actions: torch.Tensor) -> torch.Tensor:
    """The wire-fitting interpolation: point actions [..., B, m, D], values [..., B, m], c [m] (or
    [..., 1, m]), actions [..., B, D], returning [..., B] (the leading dimensions: a group's members,
    agents/stacked/)."""
    distance = ((actions.unsqueeze(-2) - point_actions) ** 2).sum(-1)                # [..., B, m]
    value_gap = point_values.max(dim=-1, keepdim=True).values - point_values         # >= 0
    weights = 1.0 / (distance + smoothing * value_gap + SMOOTHING_EPS)
    return (weights * point_values).sum(-1) / weights.sum(-1)


@register
class WireFitting(Agent):
    key = "wire_fitting"
    name = "Wire-fitting"
    Params = WireFittingParams
    params: WireFittingParams
    diagnostic_names = ("q_loss", "q_mean")
    checkpointed = ("net", "target", "optimizer", *Agent.checkpointed)

    @classmethod
    def env_defaults(cls, env: str) -> dict:
        return {"num_points": 100} if env == "Bimodal" else {}

    def __init__(self, obs_space, action_space, params: WireFittingParams, rng: np.random.Generator):
        super().__init__(obs_space, action_space, params, rng)
        self.net = WireFittingNetwork(self.obs_dim, self.low, self.high, params.num_points, params.head_init)
        self.target = copy.deepcopy(self.net).requires_grad_(False)
        self.optimizer = adam(self.net.parameters(), params.expert_lr)

    # -- acting ------------------------------------------------------------------------------------
    @torch.no_grad()
    def act(self, obs: np.ndarray) -> np.ndarray:
        return self.with_ou_noise(self.net.best_action(obs_tensor(obs))[0])

    @torch.no_grad()
    def evaluation_action(self, obs: torch.Tensor) -> torch.Tensor:
        return self.net.best_action(obs)

    # -- learning ----------------------------------------------------------------------------------
    def update(self, batch: Batch) -> float:
        with torch.no_grad():
            next_values = next_values_whole_batch(batch, self.target.max_q)
            target = batch.rewards + self.params.gamma * batch.not_done * next_values
        q = self.net(batch.obs, batch.actions)
        loss = F.mse_loss(q, target)
        descend(self.optimizer, loss)
        soft_update(self.target, self.net, self.params.tau)
        self.note(q_loss=loss, q_mean=q)
        return loss.item()
