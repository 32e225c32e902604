"""The cross-entropy method's parts: the elite count, the elites, and a mixture fitted to them.

Actor-Expert's Conditional CEM, Greedy Actor-Critic and QT-Opt rank sampled actions by Q and keep
the top h; QT-Opt fits a diagonal Gaussian mixture to them by EM (the learning agents fit a policy
instead, by gradient steps on the elites' log-likelihood).
"""

from __future__ import annotations

import math

import torch
from torch.nn import functional as F

from agents.mixture import GaussianMixture

VARIANCE_BOUNDS = (math.exp(-2.0), math.exp(2.0))  # std in [e^-1, e], as Actor-Expert's actor
EM_STEPS = 5            # from the farthest-point start, 6 elites settle in two or three steps
MIN_COUNT = 1e-10       # keeps an empty component's statistics finite
LOG_2PI = math.log(2.0 * math.pi)
PRODUCT_ROUNDING = 1e-9  # far above the float error of rho N, far below any step of rho N itself


def elite_count(rho: float, n: int) -> int:
    """h = ceil(rho N), at least 1, with rho N as written in decimal: rho's binary value can put the
    product just above a whole number (0.07 * 100 = 7.000000000000001), where ceil(rho N) is 7."""
    return max(1, math.ceil(rho * n - PRODUCT_ROUNDING))


def top_by_value(values: torch.Tensor, samples: torch.Tensor, h: int) -> torch.Tensor:
    """The h samples of highest value for each state: values [..., B, N], samples [..., B, N, D] ->
    [..., B, h, D] (the leading dimensions: a group's members, agents/stacked/)."""
    index = values.topk(h, dim=-1).indices
    return samples.gather(-2, index.unsqueeze(-1).expand(*index.shape, samples.shape[-1]))


def fit_diagonal_mixture(points: torch.Tensor, num_components: int, low: torch.Tensor,
                         high: torch.Tensor, em_steps: int = EM_STEPS) -> GaussianMixture:
    """EM for a diagonal Gaussian mixture, for every state at once: points [B, M, D].

    Initialised like k-means++ but without chance: the first centre is the first point (the best
    elite), each next centre the point farthest from the centres so far, and every point starts in
    its nearest centre's component. Then ``em_steps`` rounds of E and M steps. Means are clipped to
    the box, variances to ``VARIANCE_BOUNDS``.
    """
    centres = points[:, :1]
    for _ in range(1, num_components):
        nearest = squared_distances(points, centres).min(-1).values          # [B, M]
        farthest = points.gather(1, nearest.argmax(1).view(-1, 1, 1).expand(-1, 1, points.shape[-1]))
        centres = torch.cat([centres, farthest], dim=1)
    nearest_centre = squared_distances(points, centres).argmin(-1)          # [B, M]
    responsibilities = F.one_hot(nearest_centre, num_components).to(points.dtype)
    weights, means, variances = m_step(points, responsibilities, low, high)
    for _ in range(em_steps):
        responsibilities = e_step(points, weights, means, variances)
        weights, means, variances = m_step(points, responsibilities, low, high)
    return GaussianMixture(weights, means, variances.sqrt(), low, high)


def squared_distances(points: torch.Tensor, centres: torch.Tensor) -> torch.Tensor:
    """[B, M, D] and [B, K, D] -> [B, M, K]."""
    return ((points.unsqueeze(2) - centres.unsqueeze(1)) ** 2).sum(-1)


def e_step(points: torch.Tensor, weights: torch.Tensor, means: torch.Tensor, variances: torch.Tensor
           ) -> torch.Tensor:
    """Responsibilities [B, M, K]: each component's posterior probability for each point."""
    x, mu, var = points.unsqueeze(2), means.unsqueeze(1), variances.unsqueeze(1)  # [B, M|1, K|1, D]
    log_density = -0.5 * ((x - mu) ** 2 / var + torch.log(var) + LOG_2PI).sum(-1)   # [B, M, K]
    return torch.softmax(log_density + torch.log(weights).unsqueeze(1), dim=-1)


def m_step(points: torch.Tensor, responsibilities: torch.Tensor, low: torch.Tensor, high: torch.Tensor
           ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Weights [B, K], means and variances [B, K, D] from responsibilities, within the bounds."""
    counts = responsibilities.sum(1) + MIN_COUNT                                   # [B, K]
    r = responsibilities.unsqueeze(-1)                                             # [B, M, K, 1]
    means = (r * points.unsqueeze(2)).sum(1) / counts.unsqueeze(-1)                # [B, K, D]
    variances = (r * (points.unsqueeze(2) - means.unsqueeze(1)) ** 2).sum(1) / counts.unsqueeze(-1)
    weights = counts / counts.sum(-1, keepdim=True)
    means = torch.maximum(torch.minimum(means, high), low)
    variances = variances.clamp(*VARIANCE_BOUNDS)
    return weights, means, variances
