"""Greedy Actor-Critic for a group of runs (agents/greedy_actor_critic.py is the single run's, and
reads the same).

    for every step, for every member at once:
        act: a ~ pi(.|s) from the member's own generator
        Critic:   a' ~ pi(.|s');  y = r + gamma Q_target(s', a');  minimise the mean of (Q(s, a) - y)^2
        soft-update Q_target
        a_1..a_N ~ pi_proposal(.|s);  I = top ceil(rho N) of Q(s, a_i)
        Actor:    maximise the mean over I of log pi(a_i|s)
        Proposal: maximise the mean over I of log pi_proposal(a_i|s) + entropy_scale * H(pi_proposal(.|s))
    evaluate: the Actor's mean, computed by the stack for every member

Each member draws from its own torch generator, in the shapes and order its single run draws them.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np
import torch

from agents.cem import top_by_value
from agents.greedy_actor_critic import GreedyActorCritic, gaussian_entropy
from agents.mixture import GaussianMixture
from agents.replay import Batch
from agents.stacked import networks
from agents.stacked.adam import StackedAdam
from agents.stacked.base import StackedAgent
from agents.stacked.networks import member_means
from agents.stacked.parameters import StackedParameters
from agents.torch_internals import foreach_lerp_


class StackedGreedyActorCritic(StackedAgent):
    per_member = ("actor_lr", "critic_lr")
    diagnostic_names = GreedyActorCritic.diagnostic_names
    policy_stacks = ("actor",)
    trained_stacks = ("actor", "proposal", "critic", "critic_target", "actor_optimizer",
                      "proposal_optimizer", "critic_optimizer")

    def __init__(self, members: Sequence[GreedyActorCritic], generators: Sequence[torch.Generator]):
        first = self.take_members(members, generators)
        self.num_elites = first.num_elites
        self.head = first.actor.head   # reads a policy from its output layer (the proposal's alike)
        self.actor = StackedParameters([m.actor for m in self.members])
        self.proposal = StackedParameters([m.proposal for m in self.members])
        self.critic = StackedParameters([m.critic for m in self.members])
        self.critic_target = StackedParameters([m.critic_target for m in self.members], requires_grad=False)
        self.actor_optimizer = StackedAdam(self.actor.all(), [m.actor_optimizer for m in self.members])
        self.proposal_optimizer = StackedAdam(self.proposal.all(),
                                              [m.proposal_optimizer for m in self.members])
        self.critic_optimizer = StackedAdam(self.critic.all(), [m.critic_optimizer for m in self.members])

    # -- the networks, every member at once: inputs [S, B, ...] ------------------------------------
    def outputs(self, p: StackedParameters, obs: torch.Tensor) -> torch.Tensor:
        return networks.mixture_outputs(p, "head", networks.state_features(p, "state", obs))

    def policy(self, p: StackedParameters, obs: torch.Tensor) -> GaussianMixture:
        """The Actor's or the proposal's policy (``p``) at states [S, B, obs_dim]."""
        return self.head.mixture(self.outputs(p, obs))

    def q(self, p: StackedParameters, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """The critic (or its target, ``p``) at actions [S, B, D] or [S, B, N, D]."""
        features = networks.state_features(p, "state", obs)
        return networks.late_fusion_q(p, "head", features, self.action_dim)(actions)

    # -- acting ------------------------------------------------------------------------------------
    @torch.no_grad()
    def act(self, obs: np.ndarray) -> np.ndarray:
        """One action per member sampled from its Actor, from observations [S, obs_dim]."""
        policy = self.policy(self.actor, self.observed(obs))
        return self.on_host(networks.sample(policy, 1, self.generators)[:, 0, 0])

    @torch.no_grad()
    def evaluation_actions(self, obs: torch.Tensor) -> torch.Tensor:
        """The Actor's mean of every member, from observations [S, n, obs_dim]."""
        return networks.greedy(self.head, self.outputs(self.actor, obs))

    # -- learning ----------------------------------------------------------------------------------
    def update(self, batch: Batch, record: bool = False) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """One update of every member from its own batch (fields [S, B, ...]); returns each member's
        summed losses [S] and, when ``record``, its diagnostics (name -> [S])."""
        noted: dict[str, torch.Tensor] = {}
        critic_losses = self.update_critic(batch, noted)
        foreach_lerp_(self.critic_target.all(), self.critic.all(), self.params.tau)
        elites = self.top_actions(batch.obs, noted)
        actor_losses = self.update_actor(batch.obs, elites, noted)
        proposal_losses = self.update_proposal(batch.obs, elites)
        total = critic_losses + actor_losses + proposal_losses
        if not record:
            return total, {}
        return total, {"q_loss": critic_losses, "actor_loss": actor_losses,
                       "proposal_loss": proposal_losses, **noted}

    def update_critic(self, batch: Batch, noted: dict[str, torch.Tensor]) -> torch.Tensor:
        with torch.no_grad():
            next_policy = self.policy(self.actor, batch.next_obs)
            next_action = networks.sample(next_policy, 1, self.generators)[:, :, 0]
            next_q = self.q(self.critic_target, batch.next_obs, next_action)
            target = batch.rewards + self.params.gamma * batch.not_done * next_q
        q = self.q(self.critic, batch.obs, batch.actions)
        losses = (q - target).pow(2).mean(dim=1)   # each member's own mean squared error
        self.critic_optimizer.descend(losses)
        noted["q_mean"] = member_means(q)
        return losses.detach()

    @torch.no_grad()
    def top_actions(self, obs: torch.Tensor, noted: dict[str, torch.Tensor]) -> torch.Tensor:
        """Each member's proposal's N samples per state, kept where its critic ranks them top:
        [S, B, h, D]."""
        samples = networks.sample(self.policy(self.proposal, obs), self.params.num_samples, self.generators)
        values = self.q(self.critic, obs, samples)
        noted.update(sample_q=member_means(values),
                     elite_q=member_means(values.topk(self.num_elites, dim=-1).values))
        return top_by_value(values, samples, self.num_elites)

    def update_actor(self, obs: torch.Tensor, elites: torch.Tensor, noted: dict[str, torch.Tensor]
                     ) -> torch.Tensor:
        policy = self.policy(self.actor, obs)
        losses = -policy.log_prob(elites).mean(dim=(1, 2))
        self.actor_optimizer.descend(losses, inputs=self.actor.all())
        noted["actor_std"] = member_means(policy.stds)
        return losses.detach()

    def update_proposal(self, obs: torch.Tensor, elites: torch.Tensor) -> torch.Tensor:
        policy = self.policy(self.proposal, obs)
        bonus = self.params.entropy_scale * gaussian_entropy(policy)                    # [S, B]
        losses = -(policy.log_prob(elites).mean(dim=-1) + bonus).mean(dim=1)
        self.proposal_optimizer.descend(losses, inputs=self.proposal.all())
        return losses.detach()
