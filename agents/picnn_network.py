"""A partially input-convex action-value network (Amos, Xu and Kolter 2017) and its maximiser.

The network outputs an energy E(s, a) that is convex in the action a for every state s, and
Q(s, a) = -E(s, a) is therefore concave in a: one maximum, which the bundle entropy method finds.
Used by the PICNN agent and by Actor-Expert with an input-concave Expert.

    u1 = the state layer's features, relu(W s + b)       the state path: unconstrained
    u2 = W u1 + b                                         (linear, as originally implemented)
    z1 = relu(Wy0 (a * (Wyu0 s + byu0)) + Wu0 s + b0)
    z2 = relu(Wz1 (z1 * relu(Wzu1 u1 + bzu1)) + Wy1 (a * (Wyu1 u1 + byu1)) + Wu1 u1 + b1)
    f  = Wz2 (z2 * relu(Wzu2 u2 + bzu2)) + Wy2 (a * (Wyu2 u2 + byu2)) + Wu2 u2 + b2
    E  = f + sum_k [x_k log x_k + (1 - x_k) log(1 - x_k)],   x = (a - low) / (high - low)

f is convex in a because z1 is a relu of an affine function of a, and each later layer adds an
affine function of a to a combination of the previous z with weights Wz >= 0 (projected after
every update) and gates relu(.) >= 0; relu is convex and non-decreasing. The entropy term (as in
the original implementation) is convex and keeps the maximiser strictly inside the box.

Initialisation: weights uniform in +-sqrt(3 / fan_in), non-negative ones in [0, sqrt(3 / fan_in)],
biases uniform in +-sqrt(3 / width), as in the original implementation, rather than 0: at an
all-zero state (Bimodal's), zero biases would leave every relu of the convex path exactly at 0,
without gradient, and f linear in a. The layers into the scalar f get the same initialiser
(``output_init = "hidden"``, the original's): f then starts with a slope in a of order 1, so each
run's first maximiser lies at its own place in the box. ``output_init = "small"`` gives those
layers +-3e-3 ([0, 3e-3]): f starts near 0, Q is the entropy term alone, and every run's first
maximiser is the centre of the box.
"""

from __future__ import annotations

import math
from typing import Callable

import torch
from torch import nn
from torch.nn import functional as F

from agents.networks import HIDDEN, OUTPUT_INIT, StateLayer, check_init

PICNN_INIT_HELP = ("the layers into the convex output f: 'hidden' initialiser (the original's: each run's "
                   "first maximiser at its own place in the box) or 'small' +-3e-3 (at the centre)")
ENTROPY_CLIP = 1e-4            # x is clipped to [1e-4, 1 - 1e-4] inside the entropy term
BUNDLE_BOUNDS = (0.03, 0.97)   # bundle-entropy iterates stay this far inside the box
# Barrier method for the bundle subproblem's dual (actions of more than one dimension).
DUAL_STEPS = 40
BARRIER_START, BARRIER_DECAY = 1.0, 0.5
FRACTION_TO_BOUNDARY = 0.99
LINE_SEARCH_STEPS, LINE_SEARCH_SHRINK, ARMIJO = 12, 0.5, 0.25
RIDGE = 1e-9                  # keeps the Newton system solvable where sigmoid saturates


def picnn_layer(in_dim: int, out_dim: int, bias: bool = True, *, small: bool = False,
                non_negative: bool = False) -> nn.Linear:
    """A layer initialised like a hidden layer, or (``small``) within +-3e-3."""
    layer = nn.Linear(in_dim, out_dim, bias=bias)
    bound = OUTPUT_INIT if small else math.sqrt(3.0 / in_dim)
    nn.init.uniform_(layer.weight, 0.0 if non_negative else -bound, bound)
    if bias:
        bias_bound = OUTPUT_INIT if small else math.sqrt(3.0 / out_dim)
        nn.init.uniform_(layer.bias, -bias_bound, bias_bound)
    return layer


class PICNNHead(nn.Module):
    """Everything after the first state layer: (s, u1, a) -> Q(s, a), concave in a."""

    low: torch.Tensor     # buffers: the action box, for mapping actions to [0, 1]^D and back
    range: torch.Tensor

    def __init__(self, obs_dim: int, feature_dim: int, low: torch.Tensor, high: torch.Tensor,
                 hidden: int = HIDDEN, output_init: str = "hidden"):
        super().__init__()
        check_init("output_init", output_init)
        small = output_init == "small"
        d = low.numel()
        self.register_buffer("low", low.clone())
        self.register_buffer("range", high - low)
        self.u2 = picnn_layer(feature_dim, hidden)
        # into z1: the action and the raw state
        self.y0_gate, self.y0 = picnn_layer(obs_dim, d), picnn_layer(d, hidden, bias=False)
        self.u0 = picnn_layer(obs_dim, hidden)
        # into z2
        self.z1_gate = picnn_layer(feature_dim, hidden)
        self.z1 = picnn_layer(hidden, hidden, bias=False, non_negative=True)
        self.y1_gate, self.y1 = picnn_layer(feature_dim, d), picnn_layer(d, hidden, bias=False)
        self.u1 = picnn_layer(feature_dim, hidden)
        # into f
        self.z2_gate = picnn_layer(hidden, hidden)
        self.z2 = picnn_layer(hidden, 1, bias=False, small=small, non_negative=True)
        self.y2_gate, self.y2 = picnn_layer(hidden, d), picnn_layer(d, 1, bias=False, small=small)
        self.u2_out = picnn_layer(hidden, 1, small=small)

    def convex_part(self, obs: torch.Tensor, features: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """f(s, a), convex in a; actions [B, D] -> [B], or [B, N, D] (N per state) -> [B, N]."""
        # State terms are computed once per state and broadcast over a state's N actions.
        per_action = (lambda t: t.unsqueeze(-2)) if actions.dim() == obs.dim() + 1 else (lambda t: t)
        u1, u2 = features, self.u2(features)
        z1 = F.relu(self.y0(actions * per_action(self.y0_gate(obs))) + per_action(self.u0(obs)))
        z2 = F.relu(self.z1(z1 * per_action(F.relu(self.z1_gate(u1))))
                    + self.y1(actions * per_action(self.y1_gate(u1))) + per_action(self.u1(u1)))
        f = (self.z2(z2 * per_action(F.relu(self.z2_gate(u2))))
             + self.y2(actions * per_action(self.y2_gate(u2))) + per_action(self.u2_out(u2)))
        return f.squeeze(-1)

    def to_unit(self, actions: torch.Tensor) -> torch.Tensor:
        return (actions - self.low) / self.range

    def from_unit(self, x: torch.Tensor) -> torch.Tensor:
        return self.low + self.range * x

    def forward(self, obs: torch.Tensor, features: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """Q(s, a) = -(f(s, a) + negative entropy of the action's position in the box)."""
        return -(self.convex_part(obs, features, actions) + negative_entropy(self.to_unit(actions)))

    @torch.no_grad()
    def project(self) -> None:
        """Clip the weights that must stay non-negative (Wz) back to >= 0 after an update."""
        self.z1.weight.clamp_(min=0.0)
        self.z2.weight.clamp_(min=0.0)


def negative_entropy(x: torch.Tensor) -> torch.Tensor:
    x = x.clamp(ENTROPY_CLIP, 1.0 - ENTROPY_CLIP)
    return (x * torch.log(x) + (1 - x) * torch.log(1 - x)).sum(-1)


class PICNN(nn.Module):
    """The complete network: state -> FC 200 (u1) -> PICNN head."""

    def __init__(self, obs_dim: int, low: torch.Tensor, high: torch.Tensor, output_init: str = "hidden"):
        super().__init__()
        self.state = StateLayer(obs_dim)
        self.head = PICNNHead(obs_dim, self.state.out_dim, low, high, output_init=output_init)

    def forward(self, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        return self.head(obs, self.state(obs), actions)

    def project(self) -> None:
        self.head.project()

    def argmax(self, obs: torch.Tensor, iterations: int) -> torch.Tensor:
        """Bundle entropy from a uniformly random action: the (approximate) maximiser of Q(s, .)."""
        features = self.state(obs).detach()
        start = torch.rand(obs.shape[0], self.head.low.numel())
        x = bundle_entropy(lambda x: self.head.convex_part(obs, features, self.head.from_unit(x)),
                           start, iterations)
        return self.head.from_unit(x)


def bundle_entropy(convex_of: Callable[[torch.Tensor], torch.Tensor], start: torch.Tensor,
                   iterations: int) -> torch.Tensor:
    """Minimise F(x) = f(x) + sum_k [x_k log x_k + (1 - x_k) log(1 - x_k)] over x in [0, 1]^D, per state.

    ``convex_of`` maps x [B, D] to f(x) [B], convex in each row. Every iteration adds the tangent
    plane of f at the current x to a bundle of lower bounds, f(x) >= max_i (g_i . x + h_i), and
    moves x to the minimiser of that bundle model plus the entropy term.
    """
    x = start.clamp(*BUNDLE_BOUNDS)
    slopes, offsets = [], []
    for _ in range(iterations):
        with torch.enable_grad():
            x_var = x.detach().requires_grad_(True)
            f = convex_of(x_var)
            (g,) = torch.autograd.grad(f.sum(), x_var)
        slopes.append(g)
        offsets.append(f.detach() - (g * x).sum(-1))
        x = minimise_bundle_model(torch.stack(slopes, 1), torch.stack(offsets, 1)).clamp(*BUNDLE_BOUNDS)
    return x


def minimise_bundle_model(cuts: torch.Tensor, heights: torch.Tensor) -> torch.Tensor:
    """argmin over x in (0, 1)^D of max_i (g_i . x + h_i) + sum_k [x_k log x_k + (1 - x_k) log(1 - x_k)].

    cuts G [B, n, D], heights h [B, n] -> x [B, D]. One-dimensional actions have an exact answer
    found by enumeration; otherwise the problem's dual is solved over the simplex.
    """
    if cuts.shape[-1] == 1:
        return minimise_bundle_model_1d(cuts[..., 0], heights)
    weights = solve_bundle_dual(cuts, heights)
    return torch.sigmoid(-(weights.unsqueeze(-1) * cuts).sum(1))


def minimise_bundle_model_1d(slopes: torch.Tensor, heights: torch.Tensor) -> torch.Tensor:
    """The 1-D case exactly: slopes and heights [B, n] -> x [B, 1].

    The model is convex and piecewise smooth, so its minimiser is either the stationary point
    sigmoid(-g_i) of one line's piece or a kink where two lines cross. Evaluate the model at all
    of these candidates and keep the lowest.
    """
    stationary = torch.sigmoid(-slopes)                                               # [B, n]
    slope_gap = slopes.unsqueeze(-1) - slopes.unsqueeze(-2)                           # [B, n, n]
    # Lines i and j cross where g_i x + h_i = g_j x + h_j.
    crossing = (heights.unsqueeze(-2) - heights.unsqueeze(-1)) / slope_gap
    crossing = torch.where(slope_gap.abs() > 1e-12, crossing, torch.full_like(crossing, 0.5))
    candidates = torch.cat([stationary, crossing.flatten(1)], 1).clamp(ENTROPY_CLIP, 1 - ENTROPY_CLIP)
    model = (candidates.unsqueeze(-1) * slopes.unsqueeze(1) + heights.unsqueeze(1)).max(-1).values
    value = model + negative_entropy(candidates.unsqueeze(-1))
    return candidates.gather(1, value.argmin(1, keepdim=True))


def solve_bundle_dual(cuts: torch.Tensor, heights: torch.Tensor, steps: int = DUAL_STEPS) -> torch.Tensor:
    """argmin over the simplex of  phi(lam) = -c . lam + sum_k softplus((G^T lam)_k),  c = G 1 + h.

    This is the dual of the bundle model's minimisation; its solution gives x = sigmoid(-G^T lam).
    G = cuts [B, n, D], h = heights [B, n]. Solved for all states at once by a barrier method:
    damped Newton steps on phi - mu sum log lam within the plane sum(lam) = 1, with a
    backtracking line search done for all candidate step lengths at once, and mu shrinking
    geometrically.
    """
    batch, n, _ = cuts.shape
    if n == 1:
        return torch.ones(batch, 1, device=cuts.device)
    g = cuts.double()
    c = g.sum(-1) + heights.double()
    c = c - c.max(-1, keepdim=True).values       # a constant shift of c does not move the argmin
    lam = torch.full((batch, n), 1.0 / n, dtype=torch.float64, device=g.device)
    ones = torch.ones(batch, n, 1, dtype=torch.float64, device=g.device)
    fractions = LINE_SEARCH_SHRINK ** torch.arange(LINE_SEARCH_STEPS, dtype=torch.float64, device=g.device)

    def barrier_objective(candidates: torch.Tensor, barrier: float) -> torch.Tensor:
        """phi - barrier * sum log lam, for candidates [B, J, n] -> [B, J]."""
        t = (candidates.unsqueeze(-1) * g.unsqueeze(1)).sum(-2)                 # [B, J, D]
        return (-(c.unsqueeze(1) * candidates).sum(-1) + F.softplus(t).sum(-1)
                - barrier * torch.log(candidates).sum(-1))

    barrier = BARRIER_START
    for _ in range(steps):
        s = torch.sigmoid((lam.unsqueeze(-1) * g).sum(1))                       # [B, D]
        grad = -c + (g * s.unsqueeze(1)).sum(-1) - barrier / lam                # [B, n]
        curvature = (g * (s * (1 - s)).unsqueeze(1)) @ g.transpose(1, 2)         # [B, n, n]
        hess = curvature + torch.diag_embed(barrier / lam ** 2 + RIDGE)
        solved = torch.linalg.solve(hess, torch.cat([grad.unsqueeze(-1), ones], -1))
        h_grad, h_ones = solved[..., 0], solved[..., 1]
        # Newton direction on the plane sum(lam) = 1: d = -H^-1 (grad + nu 1) with 1 . d = 0.
        nu = -h_grad.sum(-1, keepdim=True) / h_ones.sum(-1, keepdim=True)
        direction = -(h_grad + nu * h_ones)
        room = torch.where(direction < 0, -lam / direction, torch.full_like(lam, math.inf))
        longest = (FRACTION_TO_BOUNDARY * room.min(-1, keepdim=True).values).clamp(max=1.0)  # [B, 1]
        lengths = longest * fractions                                            # [B, J]
        trial = lam.unsqueeze(1) + lengths.unsqueeze(-1) * direction.unsqueeze(1)   # [B, J, n]
        decrease = (grad * direction).sum(-1, keepdim=True)                      # < 0
        current = barrier_objective(lam.unsqueeze(1), barrier)                  # [B, 1]
        accepted = barrier_objective(trial, barrier) <= current + ARMIJO * lengths * decrease
        first = torch.where(accepted.any(-1), accepted.float().argmax(-1), LINE_SEARCH_STEPS - 1)
        lam = trial[torch.arange(batch, device=g.device), first]
        lam = lam / lam.sum(-1, keepdim=True)    # round-off drifts off the plane when H is ill-conditioned
        barrier *= BARRIER_DECAY
    return lam.float()
