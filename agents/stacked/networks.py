"""Network pieces of the stacked agents, every member at once (agents/networks.py and
agents/mixture.py are the single run's): inputs [S, B, ...], parameters ``StackedParameters``
named as the members' modules name them, each piece under its module's prefix."""

from __future__ import annotations

from typing import Callable, Sequence

import torch
from torch.nn import functional as F

from agents.mixture import GaussianMixture, MixturePolicyHead
from agents.stacked.parameters import StackedParameters, linear


def state_features(p: StackedParameters, prefix: str, obs: torch.Tensor) -> torch.Tensor:
    """A ``StateLayer``: state -> FC 200 -> ReLU."""
    return F.relu(linear(obs, p, prefix + ".fc"))


def late_fusion_q(p: StackedParameters, prefix: str, features: torch.Tensor, action_dim: int
                  ) -> Callable[[torch.Tensor], torch.Tensor]:
    """A ``LateFusionQ`` at states with features [S, B, F], as a function of actions [S, B, D] or
    [S, B, N, D], giving [S, B] or [S, B, N]: the fused layer's state part W_s f + b is computed
    once and broadcast over the N actions of each state."""
    w_state, w_action = p[prefix + ".fuse.weight"].split([features.shape[-1], action_dim], dim=1)
    state_part = torch.baddbmm(p[prefix + ".fuse.bias"], features, w_state)    # [S, B, 200]

    def q(actions: torch.Tensor) -> torch.Tensor:
        members = actions.shape[0]
        rows = actions.reshape(members, -1, action_dim)
        # One action dimension: an outer product, a third of a batched product's time.
        action_part = rows * w_action if action_dim == 1 else torch.bmm(rows, w_action)
        per_state = state_part.unsqueeze(-2) if actions.dim() == 4 else state_part
        hidden = F.relu(action_part.view(*actions.shape[:-1], -1) + per_state)
        values = linear(hidden.view(members, -1, hidden.shape[-1]), p, prefix + ".out")
        return values.view(actions.shape[:-1])
    return q


def mixture_outputs(p: StackedParameters, prefix: str, features: torch.Tensor) -> torch.Tensor:
    """A ``MixturePolicyHead``'s hidden and output layers: the tanh outputs [S, B, 2KD + K]."""
    return torch.tanh(linear(F.relu(linear(features, p, prefix + ".fc")), p, prefix + ".out"))


def greedy(head: MixturePolicyHead, outputs: torch.Tensor) -> torch.Tensor:
    """The mean of each state's heaviest component, [S, B, D], from the tanh outputs of ``head``
    (any member's head: it only reads the outputs' layout and the box)."""
    raw_means, _, logits = outputs.split(head.split_sizes, dim=-1)
    heaviest = logits.argmax(dim=-1)[..., None, None].expand(-1, -1, 1, head.d)
    return head.to_box(head.per_component(raw_means).gather(2, heaviest).squeeze(2))


def member_draws(draw: Callable[..., torch.Tensor], generators: Sequence[torch.Generator],
                 *shape: int) -> torch.Tensor:
    """``draw(shape, generator=g)`` (``torch.rand``, ``torch.randn``) for every member from its own
    generator, stacked: [S, *shape]."""
    return torch.stack([draw(shape, generator=g) for g in generators])


def sample(policy: GaussianMixture, n: int, generators: Sequence[torch.Generator]) -> torch.Tensor:
    """n actions per state from every member's mixture (weights [S, B, K]), [S, B, n, D], clipped
    to the box. Each member draws its components, then its noise, from its own generator, as
    ``GaussianMixture.sample`` draws them from torch's."""
    components = torch.stack([torch.multinomial(weights, n, replacement=True, generator=g)
                              for weights, g in zip(policy.weights, generators)])
    batch, dim = policy.weights.shape[1], policy.means.shape[-1]
    noise = member_draws(torch.randn, generators, batch, n, dim)
    index = components.unsqueeze(-1).expand(-1, -1, -1, dim)
    means, stds = policy.means.gather(2, index), policy.stds.gather(2, index)
    return torch.clamp(means + stds * noise, policy.low, policy.high)


def member_means(values: torch.Tensor) -> torch.Tensor:
    """Each member's mean over all of its elements, in float64, as a diagnostic is recorded."""
    return values.detach().flatten(1).mean(dim=1, dtype=torch.float64)
