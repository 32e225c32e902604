"""A state-conditioned diagonal Gaussian mixture policy, in plain tensor operations.

For each state the head outputs K components: mean = tanh(.) scaled to the action box,
std = exp(s * tanh(.)) (so std lies in [e^-s, e^s]) and weights = softmax(tanh(.)), all three
read from one output layer. Sampling picks a component by weight, draws from it and clips to the
box; the greedy action is the mean of the heaviest component.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import nn
from torch.nn import functional as F

from agents.networks import HIDDEN, hidden_layer, output_layer

LOG_SQRT_2PI = 0.5 * math.log(2.0 * math.pi)


@dataclass
class GaussianMixture:
    """A batch of mixtures: weights [B, K], means and stds [B, K, D], box bounds [D].

    ``log_weights`` and ``log_stds``: given by a policy head that computes them on the way to the
    weights and stds (log_softmax, s tanh), they are used as they are, exact where the log of the
    rounded weights and stds is not, and two operations fewer in the log-likelihood.
    """

    weights: torch.Tensor
    means: torch.Tensor
    stds: torch.Tensor
    low: torch.Tensor
    high: torch.Tensor
    log_weights: torch.Tensor | None = None
    log_stds: torch.Tensor | None = None

    def log_std(self) -> torch.Tensor:
        """log sigma, [B, K, D]."""
        return torch.log(self.stds) if self.log_stds is None else self.log_stds

    def log_prob(self, actions: torch.Tensor) -> torch.Tensor:
        """log pi(a | s) for actions [B, N, D] (N actions per state), returning [B, N]:
        logsumexp over k of log w_k - sum over d of (z_d^2 / 2 + log sigma_kd), minus D log sqrt(2 pi),
        with z = (a - mu_k) / sigma_k."""
        _, per_component = self.per_component_log_probs(actions)
        return torch.logsumexp(per_component, dim=-1) - actions.shape[-1] * LOG_SQRT_2PI

    def per_component_log_probs(self, actions: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """z = (a - mu_k) / sigma_k [B, N, K, D] and log w_k + log N(a; mu_k, sigma_k) + D log sqrt(2 pi)
        [B, N, K], for actions [B, N, D]."""
        log_weights = torch.log(self.weights) if self.log_weights is None else self.log_weights
        z = (actions.unsqueeze(-2) - self.means.unsqueeze(-3)) / self.stds.unsqueeze(-3)   # [B, N, K, D]
        spread = torch.addcmul(self.log_std().unsqueeze(-3), z, z, value=0.5).sum(-1)      # [B, N, K]
        return z, log_weights.unsqueeze(-2) - spread

    @torch.no_grad()
    def fit_gradients(self, actions: torch.Tensor) -> tuple[torch.Tensor, list[torch.Tensor], list[torch.Tensor]]:
        """The loss L = -mean log pi(a | s) over the B N actions [B, N, D] (fixed targets), the
        tensors (means, log-stds, log-weights) and L's gradient with respect to each, in closed form:

            dL/d mu_k        = -1/(B N) sum_i r_ik z_ik / sigma_k
            dL/d log sigma_k = -1/(B N) sum_i r_ik (z_ik^2 - 1)
            dL/d log w_k     = -1/(B N) sum_i r_ik

        summed over the N actions a_i of each state, with z_ik = (a_i - mu_k) / sigma_k and r_ik the
        responsibility of component k for a_i (the softmax over k of the per-component
        log-likelihoods). Callers hand these to ``torch.autograd.backward``, which carries them back
        through the network: about a dozen element-wise operations without a graph take the place
        of the log-likelihood's graph, twice as many operations forward and backward, each costing
        mostly its own overhead at these sizes. Needs the head's log-stds and log-weights, the
        tensors the gradients are for.
        """
        if self.log_weights is None or self.log_stds is None:
            raise ValueError("fit_gradients: the mixture needs its log-weights and log-stds")
        z, per_component = self.per_component_log_probs(actions)
        # dL/d(per-component log-likelihood) = -r / (B N)
        d_per_component = torch.softmax(per_component, dim=-1).mul_(-1.0 / (actions.shape[0] * actions.shape[1]))
        dz = d_per_component.unsqueeze(-1) * z                                     # [B, N, K, D]
        d_log_weights = d_per_component.sum(1)                                     # [B, K]
        d_means = dz.sum(1).div_(self.stds)                                        # [B, K, D]
        d_log_stds = (dz * z).sum(1).sub_(d_log_weights.unsqueeze(-1))              # [B, K, D]
        loss = actions.shape[-1] * LOG_SQRT_2PI - torch.logsumexp(per_component, dim=-1).mean()
        return loss, [self.means, self.log_stds, self.log_weights], [d_means, d_log_stds, d_log_weights]

    def sample(self, n: int) -> torch.Tensor:
        """n actions per state, [B, n, D], clipped to the action box."""
        component = torch.multinomial(self.weights, n, replacement=True)        # [B, n]
        index = component.unsqueeze(-1).expand(-1, -1, self.means.shape[-1])  # [B, n, D]
        means = self.means.gather(1, index)
        stds = self.stds.gather(1, index)
        return torch.clamp(means + stds * torch.randn_like(means), self.low, self.high)

    def greedy(self) -> torch.Tensor:
        """The mean of the component with the highest weight, [B, D] (by log-weight where given:
        the same order, without ties that rounding the exponentials can make)."""
        heaviest = (self.weights if self.log_weights is None else self.log_weights).argmax(dim=-1)
        return self.means[torch.arange(self.means.shape[0]), heaviest]


class MixturePolicyHead(nn.Module):
    """features -> FC 200 -> ReLU -> FC (2KD + K) -> tanh -> the K means, log-stds and weight logits.

    The three heads are one output layer: one product and one tanh where three of each cost more
    than their arithmetic (their backward passes too), the same functions of the hidden layer.
    """

    def __init__(self, feature_dim: int, low: torch.Tensor, high: torch.Tensor,
                 num_components: int = 2, std_scale: float = 1.0, hidden: int = HIDDEN):
        super().__init__()
        self.k, self.d = num_components, low.numel()
        self.std_scale = std_scale
        self.register_buffer("low", low.clone())
        self.register_buffer("high", high.clone())
        self.register_buffer("center", (high + low) / 2)
        self.register_buffer("half_range", (high - low) / 2)
        self.fc = hidden_layer(feature_dim, hidden)
        self.out = output_layer(hidden, 2 * self.k * self.d + self.k)  # means | log-stds | logits
        self.split_sizes = [self.k * self.d, self.k * self.d, self.k]

    def forward(self, features: torch.Tensor) -> GaussianMixture:
        raw_means, raw_log_stds, logits = self.heads(features)
        log_stds = self.per_component(raw_log_stds if self.std_scale == 1.0 else self.std_scale * raw_log_stds)
        log_weights = torch.log_softmax(logits, dim=-1)
        return GaussianMixture(log_weights.exp(), self.to_box(self.per_component(raw_means)), log_stds.exp(),
                               self.low, self.high, log_weights, log_stds)

    def greedy(self, features: torch.Tensor) -> torch.Tensor:
        """``forward(features).greedy()`` without what it does not need: the largest logit is the
        largest weight (softmax keeps their order), and only the chosen mean is scaled to the box."""
        raw_means, _, logits = self.heads(features)
        chosen = self.per_component(raw_means)[torch.arange(logits.shape[0]), logits.argmax(dim=-1)]
        return self.to_box(chosen)

    # The layers are called through F.linear: nn.Module calls cost more than these small products.
    def heads(self, features: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """tanh of the output layer, split into raw means [.., KD], raw log-stds [.., KD], logits [.., K]."""
        h = F.relu(F.linear(features, self.fc.weight, self.fc.bias))
        return torch.tanh(F.linear(h, self.out.weight, self.out.bias)).split(self.split_sizes, dim=-1)

    def per_component(self, raw: torch.Tensor) -> torch.Tensor:
        """[.., K D] -> [.., K, D]."""
        return raw.view(raw.shape[:-1] + (self.k, self.d))

    def to_box(self, raw_means: torch.Tensor) -> torch.Tensor:
        """tanh outputs in [-1, 1] to means in the action box."""
        return self.center + self.half_range * raw_means
