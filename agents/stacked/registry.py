"""Which agents the group engine can stack, by agent key."""

from __future__ import annotations

from typing import Callable, Sequence

import torch

from agents.base import Agent
from agents.stacked.base import StackedAgent


def _classes() -> dict:
    # Imported on use: importing agents/ must not import the group engine.
    from agents.stacked.actor_critic import StackedActorCritic
    from agents.stacked.actor_expert import StackedActorExpert, StackedActorExpertPlus
    from agents.stacked.ddpg import StackedDDPG
    from agents.stacked.greedy_actor_critic import StackedGreedyActorCritic
    from agents.stacked.naf import StackedNAF
    from agents.stacked.optimal_q import StackedOptimalQ
    from agents.stacked.picnn import StackedPICNN
    from agents.stacked.qt_opt import StackedQTOpt
    from agents.stacked.soft_actor_critic import StackedSoftActorCritic
    from agents.stacked.sql import StackedSoftQLearning
    from agents.stacked.wire_fitting import StackedWireFitting
    return {"ac": StackedActorCritic, "ae": StackedActorExpert, "ae_plus": StackedActorExpertPlus,
            "ddpg": StackedDDPG, "greedy_ac": StackedGreedyActorCritic, "naf": StackedNAF,
            "optimal_q": StackedOptimalQ, "picnn": StackedPICNN, "qt_opt": StackedQTOpt,
            "sac": StackedSoftActorCritic, "sql": StackedSoftQLearning, "wire_fitting": StackedWireFitting}


def unstackable(agent_key: str) -> str | None:
    """Why the group engine cannot train runs of this agent, or None."""
    if agent_key not in _classes():
        return f"the group engine does not train {agent_key!r} yet (it trains {', '.join(_classes())})"
    return None


def per_member_params(agent_key: str) -> tuple[str, ...]:
    """The parameters the members of one group may differ in (none for an agent not stacked)."""
    stacked_class = _classes().get(agent_key)
    return stacked_class.per_member if stacked_class is not None else ()


def stacked_class(agent_key: str) -> type[StackedAgent]:
    """The stacked agent class of an agent key."""
    classes = _classes()
    if agent_key not in classes:
        raise ValueError(f"the group engine does not stack {agent_key!r} yet "
                         f"(it stacks {', '.join(classes)})")
    return classes[agent_key]


def stacked_agent(members: Sequence[Agent], generators: Sequence[torch.Generator]):
    """The stacked form of ``members``, agents of one key whose networks have the same shapes;
    ``generators``: each member's torch generator, for the agents that draw from torch."""
    keys = {member.key for member in members}
    if len(keys) != 1:
        raise ValueError(f"a group holds agents of one kind, got {', '.join(sorted(keys))}")
    build: Callable[..., StackedAgent] = stacked_class(keys.pop())   # each class: (members, generators)
    return build(list(members), list(generators))
