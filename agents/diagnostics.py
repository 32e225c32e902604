"""Training diagnostics: values an agent reports about one update, when a run asks for them.

An agent declares the names it reports (``Agent.diagnostic_names``, all from ``DESCRIPTIONS``, so
that the same quantity has the same name in every agent and TensorBoard overlays them) and calls
``Agent.note(name=value, ...)`` in its update. Outside the updates a run records, ``note`` returns
at once: nothing is computed and nothing is drawn from a generator, so a run records diagnostics
or not with the same training, bit for bit. While recording, a tensor is reduced to the mean of
its elements (in float64, detached from any graph) at the moment it is noted, so later in-place
operations of the update cannot change what was recorded.
"""

from __future__ import annotations

import torch

DESCRIPTIONS = {
    "q_loss": "loss of the action-value network (Critic, Expert or Q) on the batch",
    "v_loss": "loss of the state-value network on the batch (Soft Actor-Critic)",
    "actor_loss": "loss of the policy (Actor) step",
    "proposal_loss": "loss of the proposal policy's step (Greedy Actor-Critic)",
    "sampler_loss": "loss of the SVGD sampler's step (Soft Q-learning)",
    "q_mean": "mean Q(s, a) of the batch's states and stored actions, before the step",
    "sample_q": "mean Q of the actions the policy sampled for the CCEM step",
    "elite_q": "mean Q of the elites: the top quantile of those samples, which the Actor fits",
    "actor_std": "mean standard deviation of the policy's components (batch, components, action dims)",
    "entropy": "the policy's entropy estimated on the batch: -mean log pi(a|s) of its sampled actions",
}


def diagnostic_value(value) -> float:
    """A noted value as one float: a tensor's mean over all its elements, or the number itself."""
    if isinstance(value, torch.Tensor):
        return float(value.detach().mean(dtype=torch.float64))
    return float(value)
