"""What every stacked agent shares: putting a member's slice back into its own agent."""

from __future__ import annotations

from typing import ClassVar


class StackedAgent:
    """A stacked agent names its stacks (StackedParameters and StackedAdam, each with
    ``write_member``) by the attribute names its members' agents use for the same networks and
    optimisers; ``members`` are those agents."""

    members: list
    # The stacks an evaluation needs (the policy), and every stack a checkpoint needs.
    policy_stacks: ClassVar[tuple[str, ...]] = ()
    trained_stacks: ClassVar[tuple[str, ...]] = ()

    def write_policy(self, member: int) -> None:
        """Member ``member``'s current policy into its agent (enough to evaluate it)."""
        self._write(member, self.policy_stacks)

    def write_back(self, member: int) -> None:
        """Member ``member``'s whole training state into its agent (networks and optimisers)."""
        self._write(member, self.trained_stacks)

    def _write(self, member: int, names: tuple[str, ...]) -> None:
        agent = self.members[member]
        for name in names:
            getattr(self, name).write_member(member, getattr(agent, name))
