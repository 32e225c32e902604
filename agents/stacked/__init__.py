"""Agents of the group engine: the networks of S runs of one kind stacked into one set of tensors.

A group trains S runs of the same agent, environment and network shapes (any learning rates and
seeds) together. Each member is first built as the agent of its own run (agents/), by the same
code and from the same seed, so its initial weights and random streams are that run's; the
stacked agent then holds member s's weights in slice s of [S, in, out] tensors, and one batched
product (``torch.baddbmm``) computes a layer for every member. Each member's loss is its own
mean over its own batch, and the losses are summed for one backward pass, so no member's
gradient depends on another's numbers.

``write_back`` copies each member's slice into its agent again (networks, targets and Adam's
state, as ``torch.optim.Adam`` keeps it), so that a member is checkpointed, evaluated and
recorded by the code that serves single runs. aectl/group_runner.py drives the groups.
"""

from agents.stacked.registry import stacked_agent, unstackable

__all__ = ["stacked_agent", "unstackable"]
