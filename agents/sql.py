"""Soft Q-learning (Haarnoja, Tang, Abbeel and Levine 2017).

Soft Q-learning learns the soft action values of the entropy-regularised objective. Its policy is
the energy-based pi(a|s) proportional to exp(Q(s, a)) (temperature 1; the temperature is folded
into the reward scale), and an amortised sampler learns to draw from it by Stein variational
gradient descent (SVGD).

    Q: concat(s, a) -> 200 -> 200 -> 1;   sampler: concat(s, z) -> 200 -> 200 -> tanh * range,
    z ~ N(0, I)
    for every step:
        act: one sampler output + OU noise
        V(s') = logsumexp_i Q_target(s', a_i) - log 30 + sum_k log(high_k - low_k),
                a_1..a_30 ~ Uniform(action box)   (importance sampling with a uniform proposal)
        y = reward_scale * r + gamma V(s');  minimise 1/2 (Q(s, a) - y)^2
        SVGD: 30 sampler outputs per state; 15 held fixed (x_j), 15 updated (y_i)
            phi(y_i) = mean_j [k(x_j, y_i) grad log p(x_j) + grad_{x_j} k(x_j, y_i)]
            log p(a) = Q(s, a) + sum_k log(1 - u_k^2), u = the action's position in [-1, 1]
            k(x, y) = exp(-||x - y||^2 / h),  h = median ||x_j - y_i||^2 / log 15   (>= 1e-3)
            move the sampler's y_i along phi: ascend sum_i y_i . phi(y_i), phi held fixed
        soft-update Q_target
    evaluate: one sampler output (stochastic)

The log(1 - u^2) term (as in Haarnoja et al.'s SVGD sampler) is the tanh squashing correction; it
also keeps the particles off the box's faces. The study's code applies it to the action in the box's
units instead (docs/departures.md). ``sampler_init = "hidden"`` initialises the sampler's output
layer as the study's code did, like a hidden layer, so each run's sampler starts at its own place in
the box; "small" starts every run's at the centre.
"""

from __future__ import annotations

import copy
import dataclasses
import math

import numpy as np
import torch
from torch.nn import functional as F

from agents import fast
from agents.base import Agent, obs_tensor
from agents.box import center_and_half_range, from_box, squash_to_box, uniform_in_box
from agents.fast.soft_q_gradient import log_density_gradient as fast_log_density_gradient
from agents.networks import MEAN_INITS, adam, descend, init_means, mlp, soft_update
from agents.params import MOST_PER_STATE, AgentParams, ParamError, param
from agents.registry import register
from agents.replay import Batch

SQUASH_EPS = 1e-6          # inside log(1 - u^2)
MIN_BANDWIDTH = 1e-3       # the RBF kernel's bandwidth never falls below this


@dataclasses.dataclass(frozen=True)
class SoftQParams(AgentParams):
    actor_lr: float = param(1e-3, positive=True, high=1.0, help="sampler learning rate")
    expert_lr: float = param(1e-2, positive=True, high=1.0, help="soft action-value learning rate")
    reward_scale: float = param(1.0, positive=True,
                                help="rewards times this: 1 / temperature (1, 10, 100, 1000)")
    value_particles: int = param(30, low=1, high=MOST_PER_STATE,
                                 help="uniform actions in the soft-value estimate")
    svgd_particles: int = param(30, low=2, high=MOST_PER_STATE,
                                help="sampler outputs per state in the SVGD update")
    svgd_updated_fraction: float = param(0.5, positive=True, high=1.0,
                                         help="share of SVGD particles moved; the rest are held fixed")
    # "hidden", the original's, by measurement too: at Table A.1's setting (policy 5e-5, Q 1e-1,
    # reward scale 1000), 30 runs ended at the global / local peak / elsewhere in 0.73 / 0.27 / 0
    # (score 0.967 +- 0.044), against 0.27 / 0.37 / 0.37 (0.531 +- 0.035) with "small".
    sampler_init: str = param("hidden", choices=MEAN_INITS,
                              help="the sampler's output layer: 'small' +-3e-3, or 'hidden' initialiser "
                                   "(the original's)")

    def __post_init__(self):
        updated = int(self.svgd_particles * self.svgd_updated_fraction)
        if not 1 <= updated < self.svgd_particles:
            raise ParamError(f"sql: svgd_particles * svgd_updated_fraction must leave at least one "
                             f"updated and one fixed particle, got {updated} of {self.svgd_particles}")


def soft_value(q_of, uniform: torch.Tensor, low: torch.Tensor, high: torch.Tensor) -> torch.Tensor:
    """log of the integral of exp(Q(s, a)) over the action box, by uniform importance sampling.

    ``uniform``: draws in [0, 1) [B, N, D], N per state; ``q_of`` maps actions [B, N, D] to values
    [B, N]. With a_i ~ Uniform(box) of volume |A|, mean_i exp(Q(s, a_i)) |A| is unbiased for the
    integral; its log is the soft value. (Leading dimensions before B: a group's members.)
    """
    actions = uniform_in_box(uniform, low, high)
    log_volume = torch.log(high - low).sum()
    return torch.logsumexp(q_of(actions), dim=-1) - math.log(uniform.shape[-2]) + log_volume


def rbf_kernel(xs: torch.Tensor, ys: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """k(x_j, y_i) [B, Kx, Ky] and its gradient in x_j [B, Kx, Ky, D], median-heuristic bandwidth
    (leading dimensions before B: a group's members)."""
    diff = xs.unsqueeze(-2) - ys.unsqueeze(-3)                                  # [B, Kx, Ky, D]
    dist_sq = (diff ** 2).sum(-1)
    median = dist_sq.flatten(-2).median(dim=-1).values                           # [B]
    bandwidth = (median / math.log(xs.shape[-2])).clamp(min=MIN_BANDWIDTH)[..., None, None]
    kernel = torch.exp(-dist_sq / bandwidth)
    return kernel, -2.0 * diff / bandwidth.unsqueeze(-1) * kernel.unsqueeze(-1)


def stein_direction(grad_log_p: torch.Tensor, fixed: torch.Tensor, updated: torch.Tensor) -> torch.Tensor:
    """Stein variational direction phi at the updated particles [B, Ky, D], from the fixed ones
    [B, Kx, D] and the gradient of log p there (leading dimensions before B: a group's members)."""
    kernel, kernel_grad = rbf_kernel(fixed, updated.detach())
    attraction = kernel.unsqueeze(-1) * grad_log_p.unsqueeze(-2)             # [B, Kx, Ky, D]
    return (attraction + kernel_grad).mean(dim=-3)


@register
class SoftQLearning(Agent):
    key = "sql"
    name = "Soft Q-learning"
    Params = SoftQParams
    params: SoftQParams
    diagnostic_names = ("q_loss", "sampler_loss", "q_mean")
    checkpointed = ("q_net", "q_target", "sampler", "q_optimizer", "sampler_optimizer", *Agent.checkpointed)
    fixed = (*Agent.fixed, "center", "half_range")

    def __init__(self, obs_space, action_space, params: SoftQParams, rng: np.random.Generator):
        super().__init__(obs_space, action_space, params, rng)
        self.q_net = mlp(self.obs_dim + self.action_dim, 1)
        self.q_target = copy.deepcopy(self.q_net).requires_grad_(False)
        self.sampler = mlp(self.obs_dim + self.action_dim, self.action_dim)
        output = self.sampler[-1]
        assert isinstance(output, torch.nn.Linear)
        init_means(output, self.action_dim, params.sampler_init)
        self.q_optimizer = adam(self.q_net.parameters(), params.expert_lr)
        self.sampler_optimizer = adam(self.sampler.parameters(), params.actor_lr)
        self.center, self.half_range = center_and_half_range(self.low, self.high)
        self.num_updated = int(params.svgd_particles * params.svgd_updated_fraction)

    # -- networks ------------------------------------------------------------------------------------
    @staticmethod
    def q_inputs(obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """concat(s, a) for actions [B, D], or [B, N, D] (each state repeated for its N actions)."""
        if actions.dim() == 3:
            obs = obs.unsqueeze(1).expand(-1, actions.shape[1], -1)
        return torch.cat([obs, actions], -1)

    @classmethod
    def q_value(cls, net, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """Q(s, a) for actions [B, D] -> [B], or [B, N, D] -> [B, N]."""
        return net(cls.q_inputs(obs, actions)).squeeze(-1)

    def sample(self, obs: torch.Tensor, n: int | None = None) -> torch.Tensor:
        """Sampler outputs: one per state [B, D], or n per state [B, n, D]."""
        if n is not None:
            obs = obs.unsqueeze(1).expand(-1, n, -1)
        return self.squash(obs, torch.randn(*obs.shape[:-1], self.action_dim))

    def squash(self, obs: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
        """The sampler's action for noise z at states obs (the same leading shape)."""
        return squash_to_box(self.sampler(torch.cat([obs, z], -1)), self.center, self.half_range)

    # -- acting ------------------------------------------------------------------------------------
    @torch.no_grad()
    def act(self, obs: np.ndarray) -> np.ndarray:
        return self.with_ou_noise(self.sample(obs_tensor(obs))[0])

    @torch.no_grad()
    def evaluation_action(self, obs: torch.Tensor) -> torch.Tensor:
        return self.sample(obs)

    # -- learning ----------------------------------------------------------------------------------
    def update(self, batch: Batch) -> float:
        q_loss = self.update_q(batch)
        sampler_loss = self.update_sampler(batch.obs)
        soft_update(self.q_target, self.q_net, self.params.tau)
        self.note(q_loss=q_loss, sampler_loss=sampler_loss)
        return q_loss + sampler_loss

    def update_q(self, batch: Batch) -> float:
        p = self.params
        with torch.no_grad():
            # Drawn whether or not the soft value is needed, so that the random stream goes on alike.
            uniform = torch.rand(batch.obs.shape[0], p.value_particles, self.action_dim)
            if batch.not_done.any():
                next_v = soft_value(lambda a: self.q_value(self.q_target, batch.next_obs, a),
                                    uniform, self.low, self.high)
            else:
                # No transition bootstraps (every Bimodal step ends its episode): the soft value
                # would be multiplied by 0.
                next_v = torch.zeros_like(batch.rewards)
            target = p.reward_scale * batch.rewards + p.gamma * batch.not_done * next_v
        q = self.q_value(self.q_net, batch.obs, batch.actions)
        loss = 0.5 * F.mse_loss(q, target)
        descend(self.q_optimizer, loss)
        self.note(q_mean=q)
        return loss.item()

    def update_sampler(self, obs: torch.Tensor) -> float:
        k = self.num_updated
        states = obs.unsqueeze(1).expand(-1, self.params.svgd_particles, -1)
        z = torch.randn(*states.shape[:-1], self.action_dim)   # one draw for all the particles
        # Only the updated particles need the sampler's gradient: the fixed ones run without a
        # graph, so the backward pass covers half the rows (the same particles, bit for bit).
        updated = self.squash(states[:, :k], z[:, :k])
        with torch.no_grad():
            fixed = self.squash(states[:, k:], z[:, k:])
        direction = self.svgd_direction(obs, fixed, updated)
        # The sampler's gradient is -phi at each updated particle: descend -sum y_i . phi(y_i).
        loss = -(updated * direction).sum(-1).mean()
        descend(self.sampler_optimizer, loss)
        return loss.item()

    def log_density(self, obs: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        """log p(a) = Q(s, a) + sum_k log(1 - u_k^2 + eps) (unnormalised) at the particles x [B, K, D]."""
        unit = from_box(x, self.center, self.half_range)
        return self.q_value(self.q_net, obs, x) + torch.log(1 - unit ** 2 + SQUASH_EPS).sum(-1)

    def log_density_gradient(self, obs: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        """d log p(a) / da at the particles x [B, K, D]."""
        if fast.ENABLED:   # the same gradient written out without a graph, bit for bit
            return fast_log_density_gradient(self.q_net, self.q_inputs(obs, x), x, self.center,
                                             self.half_range, SQUASH_EPS)
        with torch.enable_grad():
            particles = x.detach().requires_grad_(True)
            (grad,) = torch.autograd.grad(self.log_density(obs, particles).sum(), particles)
        return grad

    def svgd_direction(self, obs: torch.Tensor, fixed: torch.Tensor, updated: torch.Tensor) -> torch.Tensor:
        """Stein variational direction phi at the updated particles [B, Ky, D], from the fixed ones."""
        return stein_direction(self.log_density_gradient(obs, fixed), fixed, updated)
