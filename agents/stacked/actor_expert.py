"""Actor-Expert and Actor-Expert+ for a group of runs (agents/actor_expert.py and
agents/actor_expert_plus.py are the single run's, and read the same).

    for every step, for every member at once:
        act: a ~ pi(.|s) from the member's own generator   (or greedy + the member's OU noise)
        Expert: y = r + gamma Q_target(s', greedy pi(s'));   minimise the mean of (Q(s, a) - y)^2
        Actor:  a_1..a_N ~ pi(.|s);  I = top ceil(rho N) of Q(s, a_i)
                (Actor-Expert+: each a_i first climbs Q by gradient ascent)
                maximise the mean over I of log max(pi(a_i|s), floor)
        soft-update Q_target

Every random draw of a member (the component, the Gaussian noise, a uniform share of the samples)
comes from its own torch generator, in the shapes and order its single run draws them. The Expert
is either network of the single run: the free late-fusion Q or the input-concave PICNN (its
non-negative weights clipped after every Expert step).
"""

from __future__ import annotations

from typing import Callable, Sequence

import numpy as np
import torch

from agents.actor_expert import ActorExpert, floored
from agents.ascent import ascend_q
from agents.box import uniform_in_box
from agents.cem import top_by_value
from agents.mixture import GaussianMixture
from agents.picnn_network import PICNNHead
from agents.replay import Batch
from agents.stacked import networks
from agents.stacked.adam import StackedAdam
from agents.stacked.base import StackedAgent
from agents.stacked.networks import member_means
from agents.stacked.parameters import StackedParameters, named_in_order
from agents.targets import next_values_whole_batch
from agents.torch_internals import foreach_lerp_


class StackedActorExpert(StackedAgent):
    per_member = ("actor_lr", "expert_lr")
    diagnostic_names = ActorExpert.diagnostic_names
    policy_stacks = ("net",)
    trained_stacks = ("net", "target", "actor_optimizer", "expert_optimizer")

    def __init__(self, members: Sequence[ActorExpert], generators: Sequence[torch.Generator]):
        first = self.take_members(members, generators)
        self.num_elites = first.num_elites
        self.head = first.net.actor   # reads the mixture from its output layer, for any batch shape
        self.shared = first.net.shared
        self.picnn = first.net.expert if isinstance(first.net.expert, PICNNHead) else None
        self.net = StackedParameters([m.net for m in self.members])
        self.target = StackedParameters([m.target for m in self.members], requires_grad=False)
        self.actor_params = [self.net[n] for n in named_in_order(first.net, first.net.actor_parameters())]
        self.actor_optimizer = StackedAdam.of_stack(
            self.net, first.net, [m.actor_optimizer for m in self.members])
        self.expert_optimizer = StackedAdam.of_stack(
            self.net, first.net, [m.expert_optimizer for m in self.members])

    # -- the networks, every member at once: inputs [S, B, ...] ------------------------------------
    def actor_features(self, p: StackedParameters, obs: torch.Tensor) -> torch.Tensor:
        return networks.state_features(p, "actor_state", obs)

    def expert_features(self, p: StackedParameters, obs: torch.Tensor,
                        actor_features: torch.Tensor | None = None) -> torch.Tensor:
        """The Expert's state features; with a shared first layer, the Actor's (given or computed)."""
        if self.shared:
            return self.actor_features(p, obs) if actor_features is None else actor_features
        return networks.state_features(p, "expert_state", obs)

    def policy(self, p: StackedParameters, features: torch.Tensor) -> GaussianMixture:
        return self.head.mixture(networks.mixture_outputs(p, "actor", features))

    def greedy(self, p: StackedParameters, obs: torch.Tensor) -> torch.Tensor:
        """The mean of each state's heaviest component, [S, B, D]."""
        return networks.greedy(self.head, networks.mixture_outputs(p, "actor", self.actor_features(p, obs)))

    def q_of_actions(self, p: StackedParameters, obs: torch.Tensor, features: torch.Tensor
                     ) -> Callable[[torch.Tensor], torch.Tensor]:
        """Q at states [S, B, obs_dim] with Expert features [S, B, F] as a function of the actions."""
        if self.picnn is not None:  # the PICNN also feeds the raw state to its convex path
            return networks.picnn_q(p, "expert", obs, features, self.picnn)
        return networks.late_fusion_q(p, "expert", features, self.action_dim)

    # -- random draws, each member's from its own generator ----------------------------------------
    def sample(self, policy: GaussianMixture, n: int) -> torch.Tensor:
        return networks.sample(policy, n, self.generators)

    def add_uniform_samples(self, samples: torch.Tensor) -> torch.Tensor:
        """Replace the first ``uniform_fraction`` of each state's samples by uniform actions."""
        n_uniform = int(self.params.num_samples * self.params.uniform_fraction)
        if n_uniform:
            uniform = networks.member_draws(torch.rand, self.generators, *samples[0, :, :n_uniform].shape,
                                            device=self.device)
            samples[:, :, :n_uniform] = uniform_in_box(uniform, self.low, self.high)
        return samples

    # -- acting ------------------------------------------------------------------------------------
    @torch.no_grad()
    def act(self, obs: np.ndarray) -> np.ndarray:
        """One exploratory action per member, from observations [S, obs_dim]."""
        s = self.observed(obs)
        if self.params.exploration == "ou":
            greedy = self.greedy(self.net, s)[:, 0]
            return self.with_ou_noise(greedy)
        policy = self.policy(self.net, self.actor_features(self.net, s))
        return self.on_host(self.sample(policy, 1)[:, 0, 0])

    @torch.no_grad()
    def evaluation_actions(self, obs: torch.Tensor) -> torch.Tensor:
        """The greedy action of every member, from observations [S, n, obs_dim]; with
        ``ascent_for_eval``, improved by gradient ascent on the online Q."""
        action = self.greedy(self.net, obs)
        if self.params.ascent_for_eval:
            online = self.q_of_actions(self.net, obs, self.expert_features(self.net, obs))
            action = self.ascend(online, action)
        return action

    # -- learning ----------------------------------------------------------------------------------
    def update(self, batch: Batch, record: bool = False) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """One update of every member from its own batch (fields [S, B, ...]); returns each member's
        summed losses [S] and, when ``record``, its diagnostics (name -> [S])."""
        noted: dict[str, torch.Tensor] = {}
        expert_losses = self.update_expert(batch, noted)
        actor_losses = self.update_actor(batch.obs, noted if record else None)
        foreach_lerp_(self.target.all(), self.net.all(), self.params.tau)
        if not record:
            return expert_losses + actor_losses, {}
        return expert_losses + actor_losses, {"q_loss": expert_losses, "actor_loss": actor_losses, **noted}

    def update_expert(self, batch: Batch, noted: dict[str, torch.Tensor]) -> torch.Tensor:
        next_values = next_values_whole_batch(batch, self.target_value)
        target = batch.rewards + self.params.gamma * batch.not_done * next_values
        q = self.q_of_actions(self.net, batch.obs, self.expert_features(self.net, batch.obs))(batch.actions)
        losses = (q - target).pow(2).mean(dim=1)   # each member's own mean squared error
        self.expert_optimizer.descend(losses)
        if self.picnn is not None:
            networks.project_picnn(self.net, "expert")
        noted["q_mean"] = member_means(q)
        return losses.detach()

    def update_actor(self, obs: torch.Tensor, noted: dict[str, torch.Tensor] | None) -> torch.Tensor:
        """The CCEM step of every member: sample N actions per state, keep the top ceil(rho N) by the
        Expert's Q, raise their log-likelihood."""
        features = self.actor_features(self.net, obs)
        policy = self.policy(self.net, features)
        with torch.no_grad():
            samples = self.add_uniform_samples(self.sample(policy, self.params.num_samples))
            expert_features = self.expert_features(self.net, obs, features)
            q_of = self.q_of_actions(self.net, obs, expert_features)
            elites = self.empirical_distribution(q_of, samples)
        log_likelihood = floored(policy.log_prob(elites), self.params.likelihood_floor)
        losses = -log_likelihood.mean(dim=(1, 2))
        self.actor_optimizer.descend(losses, inputs=self.actor_params)
        if noted is not None:   # scored as ranked: the Actor's step moved neither the features nor Q
            with torch.no_grad():
                noted.update(sample_q=member_means(q_of(samples)), elite_q=member_means(q_of(elites)),
                             actor_std=member_means(policy.stds))
        return losses.detach()

    def empirical_distribution(self, q_of: Callable[[torch.Tensor], torch.Tensor],
                               samples: torch.Tensor) -> torch.Tensor:
        """The top ceil(rho N) of each state's samples [S, B, N, D] by Q, [S, B, h, D]."""
        return top_by_value(q_of(samples), samples, self.num_elites)

    def target_value(self, next_obs: torch.Tensor) -> torch.Tensor:
        """Q_target(s', greedy action of the online Actor at s'), optionally improved by ascent."""
        with torch.no_grad():
            next_action = self.greedy(self.net, next_obs)
        if self.params.ascent_for_target:
            with torch.no_grad():
                online = self.q_of_actions(self.net, next_obs, self.expert_features(self.net, next_obs))
            next_action = self.ascend(online, next_action)
        with torch.no_grad():
            target_q = self.q_of_actions(self.target, next_obs, self.expert_features(self.target, next_obs))
            return target_q(next_action)

    def ascend(self, q_of: Callable[[torch.Tensor], torch.Tensor], actions: torch.Tensor) -> torch.Tensor:
        """Gradient ascent on ``q_of`` in the box; each action stops on its own, so a member's
        actions climb as in its single run whatever its neighbours do."""
        p = self.params
        return ascend_q(q_of, actions, self.low, self.high, p.ascent_steps, p.ascent_lr, p.ascent_tol)


class StackedActorExpertPlus(StackedActorExpert):
    def empirical_distribution(self, q_of: Callable[[torch.Tensor], torch.Tensor],
                               samples: torch.Tensor) -> torch.Tensor:
        """Algorithm 3: improve every sample by gradient ascent on Q, then keep the top quantile."""
        improved = self.ascend(q_of, samples)
        return top_by_value(q_of(improved), improved, self.num_elites)

