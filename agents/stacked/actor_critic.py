"""Actor-Critic for a group of runs (agents/actor_critic.py is the single run's, and reads the same).

    for every step, for every member at once:
        act: a ~ pi(.|s) from the member's own generator
        Critic: a' ~ pi(.|s');  y = r + gamma Q_target(s', a');  minimise the mean of (Q(s, a) - y)^2
        Actor:  a_1..a_N ~ pi(.|s);  A = Q(s, a_1) - (1/N) sum_i Q(s, a_i)
                maximise the mean of A * log pi(a_1|s)
        soft-update Q_target

Each member draws its components and noise from its own torch generator, in the shapes and order
its single run draws them. The stack evaluates both ways: by the heaviest component's mean, or by
a sampled action drawn from each member's evaluation generator as its run's evaluator draws it.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np
import torch

from agents.actor_critic import ActorCritic, sample_advantages
from agents.mixture import GaussianMixture
from agents.replay import Batch
from agents.stacked import networks
from agents.stacked.adam import StackedAdam
from agents.stacked.base import StackedAgent
from agents.stacked.networks import member_means
from agents.stacked.parameters import StackedParameters
from agents.torch_internals import foreach_lerp_


class StackedActorCritic(StackedAgent):
    per_member = ("actor_lr", "critic_lr")
    diagnostic_names = ActorCritic.diagnostic_names
    policy_stacks = ("actor",)
    trained_stacks = ("actor", "critic", "critic_target", "actor_optimizer", "critic_optimizer")

    def __init__(self, members: Sequence[ActorCritic], generators: Sequence[torch.Generator]):
        first = self.take_members(members, generators)
        self.head = first.actor.head   # reads the mixture from its output layer, for any batch shape
        self.actor = StackedParameters([m.actor for m in self.members])
        self.critic = StackedParameters([m.critic for m in self.members])
        self.critic_target = StackedParameters([m.critic_target for m in self.members], requires_grad=False)
        self.actor_optimizer = StackedAdam(self.actor.all(), [m.actor_optimizer for m in self.members])
        self.critic_optimizer = StackedAdam(self.critic.all(), [m.critic_optimizer for m in self.members])

    @staticmethod
    def evaluation_draws(params) -> bool:
        return params.eval_action == "sample"

    # -- the networks, every member at once: inputs [S, B, ...] ------------------------------------
    def outputs(self, obs: torch.Tensor) -> torch.Tensor:
        return networks.mixture_outputs(self.actor, "head", networks.state_features(self.actor, "state", obs))

    def policy(self, obs: torch.Tensor) -> GaussianMixture:
        return self.head.mixture(self.outputs(obs))

    def q(self, p: StackedParameters, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """The critic (or its target, ``p``) at actions [S, B, D] or [S, B, N, D]."""
        features = networks.state_features(p, "state", obs)
        return networks.late_fusion_q(p, "head", features, self.action_dim)(actions)

    # -- acting ------------------------------------------------------------------------------------
    @torch.no_grad()
    def act(self, obs: np.ndarray) -> np.ndarray:
        """One sampled action per member, from observations [S, obs_dim]."""
        policy = self.policy(self.observed(obs))
        return self.on_host(networks.sample(policy, 1, self.generators)[:, 0, 0])

    @torch.no_grad()
    def evaluation_actions(self, obs: torch.Tensor) -> torch.Tensor:
        """The heaviest component's mean of every member (only for ``eval_action = "mean"``)."""
        return networks.greedy(self.head, self.outputs(obs))

    @torch.no_grad()
    def sampled_evaluation_actions(self, obs: torch.Tensor, generators: Sequence[torch.Generator]
                                   ) -> torch.Tensor:
        """One sampled action per state of every member, [S, n, D], from observations [S, n, obs_dim]
        and each slot's evaluation generator (only for ``eval_action = "sample"``)."""
        return networks.sample(self.policy(obs), 1, generators)[:, :, 0]

    # -- learning ----------------------------------------------------------------------------------
    def update(self, batch: Batch, record: bool = False) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """One update of every member from its own batch (fields [S, B, ...]); returns each member's
        summed losses [S] and, when ``record``, its diagnostics (name -> [S])."""
        critic_losses, q = self.update_critic(batch)
        actor_losses, policy = self.update_actor(batch.obs)
        foreach_lerp_(self.critic_target.all(), self.critic.all(), self.params.tau)
        noted = {}
        if record:
            noted = {"q_loss": critic_losses, "actor_loss": actor_losses, "q_mean": member_means(q),
                     "actor_std": member_means(policy.stds)}
        return critic_losses + actor_losses, noted

    def update_critic(self, batch: Batch) -> tuple[torch.Tensor, torch.Tensor]:
        with torch.no_grad():
            next_action = networks.sample(self.policy(batch.next_obs), 1, self.generators)[:, :, 0]
            next_q = self.q(self.critic_target, batch.next_obs, next_action)
            target = batch.rewards + self.params.gamma * batch.not_done * next_q
        q = self.q(self.critic, batch.obs, batch.actions)
        losses = (q - target).pow(2).mean(dim=1)   # each member's own mean squared error
        self.critic_optimizer.descend(losses)
        return losses.detach(), q.detach()

    def update_actor(self, obs: torch.Tensor) -> tuple[torch.Tensor, GaussianMixture]:
        policy = self.policy(obs)
        with torch.no_grad():
            actions = networks.sample(policy, self.params.num_samples, self.generators)   # [S, B, N, D]
            advantage = sample_advantages(self.q(self.critic, obs, actions))[..., 0]
        # The first sample is the action whose likelihood moves; all N form its baseline.
        log_prob = policy.log_prob(actions[:, :, :1])[..., 0]
        losses = -(advantage * log_prob).mean(dim=1)
        self.actor_optimizer.descend(losses, inputs=self.actor.all())
        return losses.detach(), policy
