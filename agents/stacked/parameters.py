"""The parameters of S copies of one network, stacked, and the batched layer they compute.

A linear layer's weight, [out, in] in ``nn.Linear``, is stacked as [S, in, out] and its bias as
[S, 1, out], so that ``baddbmm(bias, x, weight)`` computes x W^T + b for every member at once from
inputs x of [S, B, in]. Members are stacked from, and written back into, modules of identical
structure; names are the modules' parameter names ("shared.fc.weight").

A layer of 5 or more outputs is stacked with zero columns up to a multiple of 4, and ``linear``
drops them from its result. The batched product rounds a member's slice the same at every position
in the batch for 1 to 4 outputs and for multiples of 4, but not always for the other widths at small
batches (5 to 7 outputs, one state: a mixture head acting); the zero columns get zero gradients, so
Adam leaves them at zero.
"""

from __future__ import annotations

from typing import Iterable, Sequence

import torch
from torch import nn
from torch.nn import functional as F


def padded_width(outputs: int) -> int:
    """The stacked width of a layer of ``outputs`` outputs: up to 4 as it is, else a multiple of 4."""
    return outputs if outputs <= 4 else -(-outputs // 4) * 4


def stacked(tensors: Sequence[torch.Tensor]) -> torch.Tensor:
    """Members' tensors as one: a weight [out, in] -> [S, in, out'], a bias [out] -> [S, 1, out'],
    out' = ``padded_width(out)`` (zeros beyond out)."""
    if tensors[0].dim() == 2:
        stack = torch.stack([t.detach().t() for t in tensors])
    elif tensors[0].dim() == 1:
        stack = torch.stack([t.detach() for t in tensors]).unsqueeze(1)
    else:
        raise ValueError(f"cannot stack a tensor of shape {tuple(tensors[0].shape)}")
    outputs = stack.shape[-1]
    return F.pad(stack, (0, padded_width(outputs) - outputs)).contiguous()


def member_view(stack: torch.Tensor, member: int, like: torch.Tensor) -> torch.Tensor:
    """Member ``member``'s slice of ``stack`` in the shape of the module's own tensor ``like``."""
    outputs = like.shape[0]
    part = stack[member][..., :outputs]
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
        # Each layer's own number of outputs, which ``linear`` returns.
        self.outputs = {name: named[0][name].shape[0] for name in names}

    def __getitem__(self, name: str) -> torch.Tensor:
        return self.tensors[name]

    def under(self, *prefixes: str) -> list[torch.Tensor]:
        """The stacked parameters of the sub-modules ``prefixes``, in the modules' order."""
        return [self.tensors[n] for n in self.names if any(n.startswith(p + ".") for p in prefixes)]

    def all(self) -> list[torch.Tensor]:
        return [self.tensors[n] for n in self.names]

    def member_tensors(self) -> list[torch.Tensor]:
        """The stacks whose first dimension is the member: every parameter."""
        return self.all()

    @torch.no_grad()
    def write_member(self, member: int, module: nn.Module) -> None:
        """Copy member ``member``'s slice into ``module``'s own parameters."""
        for name, parameter in module.named_parameters():
            parameter.copy_(member_view(self.tensors[name], member, parameter))


def linear(x: torch.Tensor, parameters: StackedParameters, layer: str, overwrite: bool = False
           ) -> torch.Tensor:
    """The layer named ``layer`` for every member: x [S, ..., in] -> [S, ..., out] (a layer made
    without a bias, as the PICNN's, adds none). ``overwrite``: x is a temporary of the caller's,
    outside any graph, which a one-output layer may weigh in place.

    The output is a fresh tensor that no operation keeps for its backward pass, so a caller may
    rectify it in place (``F.relu(..., inplace=True)``: the same numbers and gradients, one pass
    over memory fewer)."""
    weight, bias = parameters[layer + ".weight"], parameters.tensors.get(layer + ".bias")
    outputs = parameters.outputs[layer + ".weight"]
    rows = x if x.dim() == 3 else x.reshape(x.shape[0], -1, x.shape[-1])
    if outputs == 1:
        # One output column (a value head): products and a sum along each row, forward and
        # backward faster than a batched product of one column from 10 rows up (5 to 7 times at
        # the 960 rows of a ranking of sampled actions), and a row's bits are its own.
        weighed = rows.mul_(weight.transpose(1, 2)) if overwrite else rows * weight.transpose(1, 2)
        y = weighed.sum(-1, keepdim=True)
        y = y if bias is None else y + bias
    else:
        y = torch.bmm(rows, weight) if bias is None else torch.baddbmm(bias, rows, weight)
        y = y if y.shape[-1] == outputs else y[..., :outputs]
    return y if x.dim() == 3 else y.reshape(*x.shape[:-1], outputs)


def named_in_order(module: nn.Module, parameters: Iterable[nn.Parameter]) -> list[str]:
    """The names, in ``module``, of ``parameters`` (an optimiser's list), in the list's order."""
    names = {id(p): n for n, p in module.named_parameters()}
    return [names[id(p)] for p in parameters]
