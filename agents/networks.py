"""Network pieces every agent builds from, with the study's initialisation.

All networks are two hidden layers of 200 ReLU units. Hidden weights are uniform in
+-sqrt(3 / fan_in); output layers are uniform in +-3e-3, so that initial action values and policy
heads start near zero.

Hidden biases are uniform in +-sqrt(3 / width), as the study's original code initialised them
(its variance-scaling initialiser applied to a bias vector takes the vector's length as fan-in).
They are not zero on purpose: the Bimodal state is exactly 0, so with zero biases every layer that
sees only the state outputs relu(0) = 0, its gradient is 0, and a policy could move only through
its output biases. With zero biases DDPG and SAC end near a = 0 on Bimodal in most seeds, against
the study's findings (docs/design.md).

Speed. With batches of 32 and 200 units every tensor operation is tiny, so a step costs what
PyTorch spends *around* the arithmetic: module calls, autograd nodes, optimiser bookkeeping. The
helpers here keep that small without changing a single number: forward passes call ``F.linear`` on
the layers' weights, the late-fusion layer splits its weight with one ``split`` (whose backward is
one ``cat``, where two slices cost two zero-filled full-size gradients and an addition), the soft
update is one foreach call over parameter lists gathered once, and ``adam`` is fused Adam with a
lean ``step``. See docs/performance.md.
"""

from __future__ import annotations

import math
import weakref

import torch
from torch import nn
from torch.nn import functional as F

from agents.fast.input_gradients import late_fusion_action_gradient
from agents.torch_internals import foreach_add_, foreach_lerp_, fused_adam_, mark_step_unwrapped

HIDDEN = 200
OUTPUT_INIT = 3e-3


def hidden_layer(in_dim: int, out_dim: int = HIDDEN) -> nn.Linear:
    layer = nn.Linear(in_dim, out_dim)
    variance_scaling_(layer.weight, layer.bias)
    return layer


@torch.no_grad()
def variance_scaling_(weight: torch.Tensor, bias: torch.Tensor) -> None:
    """The study's hidden-layer initialiser, in place: weights [out, in] uniform in +-sqrt(3 / in),
    biases [out] uniform in +-sqrt(3 / out) (its initialiser takes a vector's length as its fan-in).
    Also the original's initialiser of the policies' mean heads, given those rows of an output layer."""
    bound = math.sqrt(3.0 / weight.shape[1])
    nn.init.uniform_(weight, -bound, bound)
    bias_bound = math.sqrt(3.0 / bias.shape[0])
    nn.init.uniform_(bias, -bias_bound, bias_bound)


def output_layer(in_dim: int, out_dim: int) -> nn.Linear:
    layer = nn.Linear(in_dim, out_dim)
    nn.init.uniform_(layer.weight, -OUTPUT_INIT, OUTPUT_INIT)
    nn.init.uniform_(layer.bias, -OUTPUT_INIT, OUTPUT_INIT)
    return layer


MEAN_INITS = ("hidden", "small")


def check_init(name: str, value: str) -> None:
    """Refuse an initialiser that is not one of MEAN_INITS, naming the parameter that gave it
    (parameter parsing refuses one first; this guards the networks built directly)."""
    if value not in MEAN_INITS:
        raise ValueError(f"{name} must be one of {', '.join(MEAN_INITS)}, got {value!r}")


def init_means(out: nn.Linear, rows: int, mean_init: str) -> None:
    """Initialise the first ``rows`` outputs of a policy's output layer, its means.

    "small": as every output layer, +-3e-3, so that every component starts at the box's centre.
    "hidden": as the study's code initialised its mean heads, like a hidden layer (weights +-sqrt(3 /
    fan-in), biases +-sqrt(3 / rows)): the components start apart, placed by the biases where the
    state features are constant (Bimodal's state is 0). Drawn after the whole layer, so that "small"
    draws nothing of its own: the layer and the random stream after it are those of an output layer
    without means.
    """
    check_init("mean_init", mean_init)
    if mean_init == "hidden":
        variance_scaling_(out.weight[:rows], out.bias[:rows])


class StateLayer(nn.Module):
    """The first layer, state -> FC 200 -> ReLU, which Actor-Expert's two branches may share."""

    def __init__(self, obs_dim: int, hidden: int = HIDDEN):
        super().__init__()
        self.fc = hidden_layer(obs_dim, hidden)
        self.out_dim = hidden

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return F.relu(F.linear(obs, self.fc.weight, self.fc.bias))


class LateFusionQ(nn.Module):
    """Q(s, a) with the action joining late: concat(features(s), a) -> FC 200 -> ReLU -> 1.

    ``actions`` may carry a sample dimension, [B, N, action_dim], to score N actions per state. The
    concat layer is computed as W_s f + W_a a + b, so the state part W_s f runs once per state and is
    broadcast over the N actions instead of being recomputed N times.
    """

    def __init__(self, feature_dim: int, action_dim: int, hidden: int = HIDDEN):
        super().__init__()
        self.feature_dim = feature_dim
        self.fuse = hidden_layer(feature_dim + action_dim, hidden)
        self.out = output_layer(hidden, 1)
        self.split_sizes = [feature_dim, action_dim]

    def forward(self, features: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        w_state, w_action = self.fuse.weight.split(self.split_sizes, dim=1)
        return self.fused(F.linear(features, w_state, self.fuse.bias), w_action, actions)

    def of_actions(self, features: torch.Tensor) -> "ActionValues":
        """Q at these states as a function of the actions alone, for callers that evaluate it many
        times at the same states (gradient ascent): the state part is computed once, not per call."""
        return ActionValues(self, features)

    def fused(self, state_part: torch.Tensor, w_action: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """relu(W_s f + b + W_a a) -> 1, from the state part W_s f + b."""
        pre_activation = self.pre_activation(state_part, w_action, actions)
        # Without gradients the pre-activation is a buffer of this call's own: rectify it in place.
        hidden = F.relu(pre_activation) if torch.is_grad_enabled() else pre_activation.relu_()
        return F.linear(hidden, self.out.weight, self.out.bias).squeeze(-1)

    @staticmethod
    def pre_activation(state_part: torch.Tensor, w_action: torch.Tensor, actions: torch.Tensor
                       ) -> torch.Tensor:
        """W_s f + b + W_a a from the state part, broadcast over a sample dimension of ``actions``."""
        action_part = F.linear(actions, w_action)
        per_state = actions.dim() == state_part.dim() + 1
        if per_state:
            state_part = state_part.unsqueeze(-2)
        same_states = action_part.shape[:-1 - per_state] == state_part.shape[:-1 - per_state]
        if not torch.is_grad_enabled() and same_states:
            # Nothing differentiates through this: add in place, sparing a buffer of [B, N, 200]
            # (addition commutes bit for bit, so the values are the same).
            return action_part.add_(state_part)
        return state_part + action_part


class ActionValues:
    """Q(s, a) of a late-fusion head at fixed states, as a function of the actions [B, D] or [B, N, D].

    The state part W_s f + b is computed once. ``action_gradient`` gives dQ/da without building a
    graph (agents/fast/input_gradients.py), the gradient ascent's fast path.
    """

    def __init__(self, head: LateFusionQ, features: torch.Tensor):
        self.head = head
        w_state, self.w_action = head.fuse.weight.split(head.split_sizes, dim=1)
        self.state_part = F.linear(features, w_state, head.fuse.bias)

    def __call__(self, actions: torch.Tensor) -> torch.Tensor:
        return self.head.fused(self.state_part, self.w_action, actions)

    def action_gradient(self, actions: torch.Tensor) -> torch.Tensor:
        """dQ(s, a)/da for every action, shaped as ``actions``."""
        return late_fusion_action_gradient(self, actions)


class StateActionQ(nn.Module):
    """The complete late-fusion action-value network: state -> FC 200 -> concat(a) -> FC 200 -> 1."""

    def __init__(self, obs_dim: int, action_dim: int, hidden: int = HIDDEN):
        super().__init__()
        self.state = StateLayer(obs_dim, hidden)
        self.head = LateFusionQ(hidden, action_dim, hidden)

    def forward(self, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        return self.head(self.state(obs), actions)


class MLP(nn.Sequential):
    """Linear and ReLU layers in sequence, run with F.linear and F.relu instead of module calls."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        for layer in self:
            x = F.linear(x, layer.weight, layer.bias) if isinstance(layer, nn.Linear) else F.relu(x)
        return x


def mlp(in_dim: int, out_dim: int, hidden: tuple[int, ...] = (HIDDEN, HIDDEN)) -> nn.Sequential:
    """A ReLU MLP with hidden layers and a small-initialised linear output."""
    layers: list[nn.Module] = []
    width = in_dim
    for size in hidden:
        layers += [hidden_layer(width, size), nn.ReLU()]
        width = size
    layers.append(output_layer(width, out_dim))
    return MLP(*layers)


# target module -> (online module, target's parameters, online's parameters). Parameters are
# updated in place (optimiser steps, load_state_dict), so lists gathered once stay valid; walking
# the module trees on every update cost more than the averaging itself.
_SOFT_UPDATE_PAIRS: "weakref.WeakKeyDictionary[nn.Module, tuple]" = weakref.WeakKeyDictionary()


@torch.no_grad()
def soft_update(target: nn.Module, online: nn.Module, tau: float) -> None:
    """Polyak averaging: target <- (1 - tau) * target + tau * online (bitwise ``lerp_`` per tensor)."""
    pair = _SOFT_UPDATE_PAIRS.get(target)
    if pair is None or pair[0] is not online:
        targets, onlines = list(target.parameters()), list(online.parameters())
        if len(targets) != len(onlines):
            raise ValueError("soft_update: target and online networks have different parameters")
        pair = _SOFT_UPDATE_PAIRS[target] = (online, targets, onlines)
    foreach_lerp_(pair[1], pair[2], tau)


class FusedAdam(torch.optim.Adam):
    """``torch.optim.Adam(fused=True)`` with a lean ``step`` and ``zero_grad``.

    The step makes exactly the calls Adam's own fused path makes for CPU float32 parameters (one
    foreach increment of the step counters, one fused Adam kernel per group, state created
    lazily in the same order and format), so results and ``state_dict`` are bitwise those of
    ``torch.optim.Adam``. It leaves out what costs more than the arithmetic at these sizes: the
    hooks, profiler ranges, per-call checks and grouping by device (agents/torch_internals.py).
    Any setting beyond plain Adam falls back to the library's step.
    """

    def __init__(self, params, lr: float):
        super().__init__(params, lr=lr, fused=True)

    def _plain(self, group: dict) -> bool:
        return not (group["amsgrad"] or group["maximize"] or group["decoupled_weight_decay"]
                    or group["capturable"] or group["differentiable"] or torch.is_tensor(group["lr"]))

    def step(self, closure=None):
        if closure is not None or not all(self._plain(g) for g in self.param_groups):
            return super().step(closure)
        with torch.no_grad():
            self._fused_step()
        return None

    def _fused_step(self) -> None:
        for group in self.param_groups:
            params, grads, exp_avgs, exp_avg_sqs, steps = [], [], [], [], []
            for p in group["params"]:
                grad = p.grad
                if grad is None:
                    continue
                state = self.state[p]
                if not state:
                    state["step"] = torch.zeros((), dtype=torch.float32, device=p.device)
                    state["exp_avg"] = torch.zeros_like(p, memory_format=torch.preserve_format)
                    state["exp_avg_sq"] = torch.zeros_like(p, memory_format=torch.preserve_format)
                params.append(p)
                grads.append(grad)
                exp_avgs.append(state["exp_avg"])
                exp_avg_sqs.append(state["exp_avg_sq"])
                steps.append(state["step"])
            if not params:
                continue
            beta1, beta2 = group["betas"]
            foreach_add_(steps, 1)
            fused_adam_(params, grads, exp_avgs, exp_avg_sqs, [], steps, amsgrad=False,
                        lr=group["lr"], beta1=beta1, beta2=beta2,
                        weight_decay=group["weight_decay"], eps=group["eps"], maximize=False,
                        grad_scale=None, found_inf=None)

    def zero_grad(self, set_to_none: bool = True) -> None:
        if not set_to_none:
            return super().zero_grad(set_to_none)
        for group in self.param_groups:
            for p in group["params"]:
                p.grad = None


# torch.optim's wrapper of every optimiser's step (profiling, hooks) is part of what the lean step saves.
mark_step_unwrapped(FusedAdam)


def adam(params, lr: float) -> torch.optim.Adam:
    """Adam as every agent of the study uses it: the fused kernel, the fastest on CPU."""
    return FusedAdam(params, lr)


def descend(optimizer: torch.optim.Optimizer, loss: torch.Tensor, inputs=None) -> None:
    """One step of ``optimizer`` down ``loss`` (callers read the loss themselves, if they need it).

    Only the optimiser's own gradients are cleared: every caller builds a loss that reaches no other
    optimiser's weights, or names the weights it trains in ``inputs`` (then gradients flow through
    other networks without accumulating in them)."""
    optimizer.zero_grad(set_to_none=True)
    loss.backward(inputs=inputs)
    optimizer.step()

