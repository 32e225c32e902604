"""The parameters of S copies of one network, stacked, and the batched layer they compute.

A linear layer's weight, [out, in] in ``nn.Linear``, is stacked as [S, in, out] and its bias as
[S, 1, out], so that ``baddbmm(bias, x, weight)`` computes x W^T + b for every member at once from
inputs x of [S, B, in]. Members are stacked from, and written back into, modules of identical
structure; names are the modules' parameter names ("shared.fc.weight").
"""

from __future__ import annotations

from typing import Iterable, Sequence

import torch
from torch import nn


def stacked(tensors: Sequence[torch.Tensor]) -> torch.Tensor:
    """Members' tensors as one: a weight [out, in] -> [S, in, out], a bias [out] -> [S, 1, out]."""
    if tensors[0].dim() == 2:
        return torch.stack([t.detach().t() for t in tensors]).contiguous()
    if tensors[0].dim() == 1:
        return torch.stack([t.detach() for t in tensors]).unsqueeze(1).contiguous()
    raise ValueError(f"cannot stack a tensor of shape {tuple(tensors[0].shape)}")


def member_view(stack: torch.Tensor, member: int, like: torch.Tensor) -> torch.Tensor:
    """Member ``member``'s slice of ``stack`` in the shape of the module's own tensor ``like``."""
    part = stack[member]
    return part.t() if like.dim() == 2 else part.reshape(like.shape)


class StackedParameters:
    """The parameters of ``modules`` (one per member, of one structure), stacked by name."""

    def __init__(self, modules: Sequence[nn.Module], requires_grad: bool = True):
        named = [dict(module.named_parameters()) for module in modules]
        names = list(named[0])
        for other in named[1:]:
            if list(other) != names or any(other[n].shape != named[0][n].shape for n in names):
                raise ValueError("a group's networks must have the same parameters and shapes")
        self.names = names
        self.tensors = {name: stacked([member[name] for member in named]).requires_grad_(requires_grad)
                        for name in names}

    def __getitem__(self, name: str) -> torch.Tensor:
        return self.tensors[name]

    def under(self, *prefixes: str) -> list[torch.Tensor]:
        """The stacked parameters of the sub-modules ``prefixes``, in the modules' order."""
        return [self.tensors[n] for n in self.names if any(n.startswith(p + ".") for p in prefixes)]

    def all(self) -> list[torch.Tensor]:
        return [self.tensors[n] for n in self.names]

    @torch.no_grad()
    def write_member(self, member: int, module: nn.Module) -> None:
        """Copy member ``member``'s slice into ``module``'s own parameters."""
        for name, parameter in module.named_parameters():
            parameter.copy_(member_view(self.tensors[name], member, parameter))


def linear(x: torch.Tensor, parameters: StackedParameters, layer: str) -> torch.Tensor:
    """The layer named ``layer`` for every member: x [S, B, in] -> [S, B, out]."""
    return torch.baddbmm(parameters[layer + ".bias"], x, parameters[layer + ".weight"])


def named_in_order(module: nn.Module, parameters: Iterable[nn.Parameter]) -> list[str]:
    """The names, in ``module``, of ``parameters`` (an optimiser's list), in the list's order."""
    names = {id(p): n for n, p in module.named_parameters()}
    return [names[id(p)] for p in parameters]
