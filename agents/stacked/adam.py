"""Adam over stacked parameters, with each member's own learning rate.

The arithmetic is ``torch.optim.Adam``'s (no weight decay, no AMSGrad), at step k:

    m <- beta1 m + (1 - beta1) g             v <- beta2 v + (1 - beta2) g^2
    p <- p - lr / (1 - beta1^k) * m / (sqrt(v) / sqrt(1 - beta2^k) + eps)

Each member has its own k: a run resumed from a checkpoint can share a group with runs that have
just started (aectl/group_runner.py). One call of the fused Adam kernel, with a learning rate of 1
and zeroed tensors in place of the parameters, leaves in those tensors each element's step
direction, -m_hat / (sqrt(v_hat) + eps), and updates m and v; each member's slice is then scaled by
its own learning rate and added to its weights: two passes over the weights besides the kernel's
one, where the same arithmetic written out takes eight. When the members' k are equal, as they are
in a group that started together, the kernel takes the whole stacks once; otherwise once for each
k, each member's slices taken from the call at its own k, so that an element is rounded the same
way whatever its neighbours' k (the kernel rounds an element by where it sits in a tensor). Its
state reads from and writes back into each member's ``torch.optim.Adam`` in that optimiser's own
format, so a member's checkpoint is a single run's.
"""

from __future__ import annotations

from typing import Sequence

import torch

from agents.stacked.parameters import StackedParameters, member_view, named_in_order, stacked
from agents.torch_internals import fused_adam_


class StackedAdam:
    def __init__(self, params: Sequence[torch.Tensor], optimizers: Sequence[torch.optim.Optimizer]):
        """``params``: the stacked parameters, in the order of each member's optimiser's parameter
        list; ``optimizers``: the members' own Adams, whose settings and state the stack takes."""
        group = optimizers[0].param_groups[0]
        self.params = list(params)
        self.beta1, self.beta2 = group["betas"]
        self.eps = group["eps"]
        self.lr = torch.tensor([o.param_groups[0]["lr"] for o in optimizers],
                               device=self.params[0].device).reshape(len(optimizers), 1, 1)
        self.exp_avgs = [torch.zeros_like(p) for p in self.params]
        self.exp_avg_sqs = [torch.zeros_like(p) for p in self.params]
        self.directions = [torch.zeros_like(p) for p in self.params]
        # Each member's step count k; its 0-d slices are the step tensors the kernel reads.
        self.steps = torch.tensor([self._load_member(member, optimizer)
                                   for member, optimizer in enumerate(optimizers)], dtype=torch.float32,
                                  device=self.params[0].device)

    @classmethod
    def of_stack(cls, stack: StackedParameters, module: torch.nn.Module,
                 optimizers: Sequence[torch.optim.Optimizer]) -> "StackedAdam":
        """Adam over the tensors of ``stack`` that the members' ``optimizers`` train, in their
        order; ``module``: a member's network (the one ``stack`` stacks), which names them."""
        names = named_in_order(module, optimizers[0].param_groups[0]["params"])
        return cls([stack[name] for name in names], optimizers)

    def zero_grad(self) -> None:
        for p in self.params:
            p.grad = None

    def descend(self, losses: torch.Tensor, inputs: Sequence[torch.Tensor] | None = None) -> None:
        """One step down the members' losses [S], summed (each member's gradient is its own loss's);
        ``inputs``: the stacked tensors to differentiate, when the losses reach others too."""
        self.zero_grad()
        losses.sum().backward(inputs=inputs)
        self.step()

    @torch.no_grad()
    def step(self) -> None:
        self.steps += 1
        for direction in self.directions:
            direction.zero_()
        grads = [p.grad for p in self.params]
        counts = sorted(set(self.steps.tolist()))   # in Python: torch's unique costs 70 us a step
        if len(counts) == 1:
            self._fused(self.directions, grads, self.exp_avgs, self.exp_avg_sqs, self.steps[0])
        else:
            # The kernel rounds an element alike only within the same whole tensor (its vector
            # lanes and scalar tail): one whole-stack call per step count, each member's slices
            # taken from the call at its own count.
            before = [[t.clone() for t in state] for state in (self.exp_avgs, self.exp_avg_sqs)]
            for count in counts:
                directions = [torch.zeros_like(p) for p in self.params]
                exp_avgs, exp_avg_sqs = ([t.clone() for t in state] for state in before)
                step = torch.tensor(count, device=self.steps.device)
                self._fused(directions, grads, exp_avgs, exp_avg_sqs, step)
                members = self.steps == count
                for mine, computed in zip((*self.directions, *self.exp_avgs, *self.exp_avg_sqs),
                                          (*directions, *exp_avgs, *exp_avg_sqs)):
                    mine[members] = computed[members]
        for p, direction in zip(self.params, self.directions):
            p.addcmul_(direction, self.lr)

    def _fused(self, directions, grads, exp_avgs, exp_avg_sqs, count: torch.Tensor) -> None:
        fused_adam_(directions, grads, exp_avgs, exp_avg_sqs, [], [count] * len(directions),
                    amsgrad=False, lr=1.0, beta1=self.beta1, beta2=self.beta2, weight_decay=0.0,
                    eps=self.eps, maximize=False, grad_scale=None, found_inf=None)

    def member_tensors(self) -> list[torch.Tensor]:
        """Every tensor of the state whose first dimension is the member (aectl/group_runner.py
        holds a member's slices while the group updates without it)."""
        return [*self.exp_avgs, *self.exp_avg_sqs, self.steps]

    # -- members' own optimisers -------------------------------------------------------------------
    def _member_params(self, optimizer: torch.optim.Optimizer) -> list[torch.Tensor]:
        params = optimizer.param_groups[0]["params"]
        if len(params) != len(self.params):
            raise ValueError("a member's optimiser trains other parameters than the stack's")
        return params

    @torch.no_grad()
    def _load_member(self, member: int, optimizer: torch.optim.Optimizer) -> float:
        """Take member ``member``'s moments from its optimiser (zeros before its first step, when
        Adam holds no state yet); returns its step count."""
        params = self._member_params(optimizer)
        states = [optimizer.state.get(p) for p in params]
        present = [state for state in states if state]
        if len(present) < len(states):
            return 0.0
        for m, v, state in zip(self.exp_avgs, self.exp_avg_sqs, present):
            m[member] = stacked([state["exp_avg"]])[0]
            v[member] = stacked([state["exp_avg_sq"]])[0]
        return float(present[0]["step"])

    @torch.no_grad()
    def write_member(self, member: int, optimizer: torch.optim.Optimizer) -> None:
        """Put member ``member``'s state into its optimiser, as ``torch.optim.Adam`` keeps it."""
        params = self._member_params(optimizer)
        if float(self.steps[member]) == 0:
            for p in params:
                optimizer.state.pop(p, None)
            return
        for p, m, v in zip(params, self.exp_avgs, self.exp_avg_sqs):
            # On the member's own device (the host), whichever device the stack is on.
            contiguous = torch.contiguous_format
            optimizer.state[p] = {
                "step": self.steps[member].to(p.device).clone(),
                "exp_avg": member_view(m, member, p).to(p.device).clone(memory_format=contiguous),
                "exp_avg_sq": member_view(v, member, p).to(p.device).clone(memory_format=contiguous)}
