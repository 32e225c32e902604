"""Gradient ascent on an action-value function over actions, within the action box.

Used by Actor-Expert+ to improve its sampled actions (Algorithm 3) and by the "better maximizing
action" variants to refine the actor's greedy action. Each action stops on its own once a step moves
it by at most ``tol`` (mean absolute change relative to the action range). ``q_of`` may bring its
own ``action_gradient`` (the late-fusion Expert's, agents.networks.ActionValues), computed without
a graph, which it uses where the fast paths are on (agents.fast); otherwise autograd's.
"""

from __future__ import annotations

from typing import Callable

import torch

from agents import fast
from agents.box import center_and_half_range


def ascend_q(q_of: Callable[[torch.Tensor], torch.Tensor], actions: torch.Tensor,
             low: torch.Tensor, high: torch.Tensor, steps: int = 10, lr: float = 1e-2,
             tol: float = 1e-3) -> torch.Tensor:
    """Up to ``steps`` steps of a <- clip(a + lr * dQ/da); returns detached improved actions."""
    half_range = center_and_half_range(low, high)[1]
    a = actions.detach().clone()
    active = torch.ones(a.shape[:-1], dtype=torch.bool, device=a.device)
    gradient = (getattr(q_of, "action_gradient", None) if fast.ENABLED else None) or (
        lambda actions: autograd_gradient(q_of, actions))
    for _ in range(steps):
        grad = gradient(a)
        with torch.no_grad():
            stepped = torch.maximum(torch.minimum(a + lr * grad, high), low)
            stepped = torch.where(active.unsqueeze(-1), stepped, a)
            moved = ((stepped - a).abs() / half_range).mean(-1)
            a = stepped
            active &= moved > tol
        if not active.any():
            break
    return a


def autograd_gradient(q_of: Callable[[torch.Tensor], torch.Tensor], actions: torch.Tensor) -> torch.Tensor:
    """dQ/da of each action, as the gradient of the sum of the values."""
    with torch.enable_grad():
        a_var = actions.detach().requires_grad_(True)  # a view: the caller's tensor gets no grad
        (grad,) = torch.autograd.grad(q_of(a_var).sum(), a_var)
    return grad
