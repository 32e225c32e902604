"""QT-Opt for a group of runs (agents/qt_opt.py is the single run's, and reads the same).

    for every step, for every member at once:
        act: a ~ CEM(s) on the online Q              (or CEM argmax + the member's OU noise)
        y = r + gamma Q_target(s', CEM argmax at s' of the online Q)
        minimise the mean of (Q(s, a) - y)^2
        soft-update Q_target

CEM searches every member's Q at once: uniform actions [S, B, N, D], the top h by Q, a mixture
fitted to them by EM for each of the S x B states, the next N actions drawn from it. Each member
draws from its own torch generator, in the shapes and order its single run draws them, with one
exception: the target's search runs on a member's whole batch whenever any of its transitions
bootstraps (its single run searches at the bootstrapping rows only; ``bootstrapped_values``).
The evaluation's search draws from each member's evaluation generator, as its own evaluator's.
"""

from __future__ import annotations

from typing import Callable, Sequence

import numpy as np
import torch

from agents.box import uniform_in_box
from agents.cem import fit_diagonal_mixture, top_by_value
from agents.mixture import GaussianMixture
from agents.qt_opt import QTOpt
from agents.replay import Batch
from agents.stacked import networks
from agents.stacked.adam import StackedAdam
from agents.stacked.base import StackedAgent
from agents.stacked.networks import member_draws
from agents.stacked.parameters import StackedParameters


class StackedQTOpt(StackedAgent):
    per_member = ("expert_lr",)
    diagnostic_names = QTOpt.diagnostic_names
    policy_stacks = ("q",)
    trained_stacks = ("q", "q_target", "optimizer")

    def __init__(self, members: Sequence[QTOpt], generators: Sequence[torch.Generator]):
        self.take_members(members, generators)
        self.q = StackedParameters([m.q for m in self.members])
        self.q_target = StackedParameters([m.q_target for m in self.members], requires_grad=False)
        self.optimizer = StackedAdam(self.q.all(), [m.optimizer for m in self.members])
        # Draws for a member whose batch does not bootstrap: computed beside the others, discarded.
        self.discarded_draws = torch.Generator().manual_seed(0)

    @staticmethod
    def evaluation_draws(params) -> bool:
        return True   # the evaluation searches by CEM, which samples: sampled_evaluation_actions

    # -- the network, every member at once: inputs [S, B, ...] -------------------------------------
    def q_of_actions(self, p: StackedParameters, obs: torch.Tensor) -> Callable[[torch.Tensor], torch.Tensor]:
        """Q at states [S, B, obs_dim] as a function of actions [S, B, D] or [S, B, N, D]."""
        return networks.late_fusion_q(p, "head", networks.state_features(p, "state", obs), self.action_dim)

    # -- the cross-entropy method, every member at once ---------------------------------------------
    def search(self, obs: torch.Tensor, generators: Sequence[torch.Generator]) -> GaussianMixture:
        """CEM on the online Q at every state of ``obs`` [S, B, obs_dim]; the last mixture, with
        weights [S, B, K] and means and stds [S, B, K, D]."""
        p, q_of = self.params, self.q_of_actions(self.q, obs)
        uniform = member_draws(torch.rand, generators, obs.shape[1], p.num_samples, self.action_dim,
                               device=self.device)
        samples = uniform_in_box(uniform, self.low, self.high)
        for iteration in range(p.cem_iterations):
            mixture = self.fit(top_by_value(q_of(samples), samples, p.num_elites))
            if iteration + 1 < p.cem_iterations:
                samples = networks.sample(mixture, p.num_samples, generators)
        return mixture

    def fit(self, elites: torch.Tensor) -> GaussianMixture:
        """The mixture EM fits to each state's elites [S, B, h, D], as for S x B states of one run."""
        members, states, h, dim = elites.shape
        k = self.params.num_components
        flat = fit_diagonal_mixture(elites.reshape(members * states, h, dim), k, self.low, self.high)
        return GaussianMixture(flat.weights.view(members, states, k),
                               flat.means.view(members, states, k, dim),
                               flat.stds.view(members, states, k, dim), self.low, self.high)

    @staticmethod
    def heaviest_mean(mixture: GaussianMixture) -> torch.Tensor:
        """The CEM argmax: the mean of each state's heaviest component, [S, B, D]."""
        index = mixture.weights.argmax(dim=-1)[..., None, None].expand(-1, -1, 1, mixture.means.shape[-1])
        return mixture.means.gather(2, index).squeeze(2)

    # -- acting ------------------------------------------------------------------------------------
    @torch.no_grad()
    def act(self, obs: np.ndarray) -> np.ndarray:
        """One exploratory action per member, from observations [S, obs_dim]."""
        mixture = self.search(self.observed(obs), self.generators)
        if self.params.exploration == "ou":
            greedy = self.heaviest_mean(mixture)[:, 0]
            return self.with_ou_noise(greedy)
        return self.on_host(networks.sample(mixture, 1, self.generators)[:, 0, 0])

    @torch.no_grad()
    def sampled_evaluation_actions(self, obs: torch.Tensor, generators: Sequence[torch.Generator]
                                   ) -> torch.Tensor:
        """The CEM argmax at every state of every member, [S, n, D], from observations
        [S, n, obs_dim], each member's search drawn from its slot of ``generators``."""
        return self.heaviest_mean(self.search(obs, generators))

    # -- learning ----------------------------------------------------------------------------------
    def update(self, batch: Batch, record: bool = False) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """One update of every member from its own batch (fields [S, B, ...]); returns each member's
        loss [S] and, when ``record``, its diagnostics (name -> [S])."""
        with torch.no_grad():
            next_values = networks.bootstrapped_values(batch, self.generators, self.discarded_draws,
                                                       self.target_value)
            target = batch.rewards + self.params.gamma * next_values
        q = self.q_of_actions(self.q, batch.obs)(batch.actions)
        return networks.q_regression_step(q, target, self.optimizer, self.q, self.q_target, self.params.tau,
                                          record)

    def target_value(self, next_obs: torch.Tensor, generators: Sequence[torch.Generator]) -> torch.Tensor:
        """Q_target(s', CEM argmax of the online Q at s'), [S, B]."""
        best = self.heaviest_mean(self.search(next_obs, generators))
        return self.q_of_actions(self.q_target, next_obs)(best)
