"""Which agents the group engine can stack, by agent key."""

from __future__ import annotations

from typing import Sequence

import torch

from agents.base import Agent


def _classes() -> dict:
    # Imported on use: importing agents/ must not import the group engine.
    from agents.stacked.ddpg import StackedDDPG
    from agents.stacked.soft_actor_critic import StackedSoftActorCritic
    return {"ddpg": StackedDDPG, "sac": StackedSoftActorCritic}


def stackable(agent_key: str) -> bool:
    return agent_key in _classes()


def stackable_agents() -> list[str]:
    return list(_classes())


def per_member_params(agent_key: str) -> tuple[str, ...]:
    """The parameters the members of one group may differ in (none for an agent not stacked)."""
    stacked_class = _classes().get(agent_key)
    return stacked_class.per_member if stacked_class is not None else ()


def stacked_agent(members: Sequence[Agent], generators: Sequence[torch.Generator]):
    """The stacked form of ``members``, agents of one key whose networks have the same shapes;
    ``generators``: each member's torch generator, for the agents that draw from torch."""
    keys = {member.key for member in members}
    if len(keys) != 1:
        raise ValueError(f"a group holds agents of one kind, got {', '.join(sorted(keys))}")
    key = keys.pop()
    classes = _classes()
    if key not in classes:
        raise ValueError(f"the group engine does not stack {key!r} yet (it stacks {', '.join(classes)})")
    return classes[key](list(members), list(generators))
