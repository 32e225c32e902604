"""The Q-learning baselines and the Actor-Expert variants: their mathematics, learning, and presets.

Each agent's defining mathematics is checked on functions whose answer is known; every agent then
runs short Bimodal and Pendulum runs through the runner at its best setting from Tables A.1 / A.2,
and its Bimodal run must bring Q nearer its targets; QT-Opt and Optimal Q must end on one of
Bimodal's peaks; every preset of these figures must expand into configurations that all build.
"""

from __future__ import annotations

import itertools
import math
import tomllib
from pathlib import Path

import numpy as np
import pytest
import torch
from gymnasium import spaces

from aectl.config import RunConfig
from aectl.runner import Run, run
from agents.actor_expert import ActorExpert
from agents.base import IncompatibleEnvironment
from agents.cem import fit_diagonal_mixture
from agents.naf import NAF
from agents.optimal_q import OptimalQ
from agents.params import ParamError, parse_params
from agents.picnn import PICNNAgent
from agents.picnn_network import BUNDLE_BOUNDS, PICNN, bundle_entropy, minimise_bundle_model, negative_entropy
from agents.qt_opt import QTOptParams, cross_entropy_search
from agents.replay import Batch
from agents.sql import SoftQLearning, rbf_kernel, soft_value
from agents.wire_fitting import WireFittingNetwork, interpolate
from envs.bimodal import bimodal_reward
from value_targets import q_and_target

torch.set_num_threads(1)

PRESETS = Path(__file__).resolve().parents[1] / "aectl" / "presets"
LOW, HIGH = torch.tensor([-2.0]), torch.tensor([2.0])
PENDULUM_OBS = spaces.Box(-8.0, 8.0, shape=(3,), dtype=np.float32)
UNIT_ACTION = spaces.Box(-2.0, 2.0, shape=(1,), dtype=np.float32)


def random_batch(obs_dim: int, action_dim: int, size: int = 32, bound: float = 2.0) -> Batch:
    obs = torch.randn(size, obs_dim)
    actions = (torch.rand(size, action_dim) * 2 - 1) * bound
    return Batch(obs, actions, torch.randn(size), torch.randn(size, obs_dim), torch.ones(size))


def build_agent(cls, obs_space, action_space, **params):
    parsed = parse_params(cls.Params, params, owner=cls.key)
    return cls(obs_space, action_space, parsed, np.random.default_rng(0))


# -- QT-Opt ------------------------------------------------------------------------------------------
def test_cem_finds_the_global_maximum_of_the_bimodal_reward():
    torch.manual_seed(0)

    def reward_as_q(actions: torch.Tensor) -> torch.Tensor:
        return torch.as_tensor(bimodal_reward(actions[..., 0].numpy()), dtype=torch.float32)

    greedy = cross_entropy_search(reward_as_q, 200, LOW, HIGH, QTOptParams()).greedy()[:, 0]
    at_global = (greedy - 1.0).abs() < 0.1
    assert at_global.float().mean() >= 0.95, greedy[~at_global]


def test_mixture_fit_separates_two_clusters_and_respects_bounds():
    torch.manual_seed(0)
    points = torch.cat([torch.full((1, 4, 1), -1.5), torch.full((1, 2, 1), 1.9)], 1)
    points = points + 0.05 * torch.randn_like(points)
    mixture = fit_diagonal_mixture(points, 2, LOW, HIGH)
    means = mixture.means[0, :, 0].sort().values
    assert torch.allclose(means, torch.tensor([-1.5, 1.9]), atol=0.1)
    assert torch.allclose(mixture.weights[0].sort().values, torch.tensor([1 / 3, 2 / 3]), atol=1e-3)
    # Tight clusters: the variance floor e^-2 holds; a far point: the means stay inside the box.
    assert torch.allclose(mixture.stds, torch.full_like(mixture.stds, math.exp(-1.0)))
    outside = fit_diagonal_mixture(torch.full((1, 6, 1), 5.0), 1, LOW, HIGH)
    assert outside.means.item() == 2.0


# -- Wire-fitting ------------------------------------------------------------------------------------
def test_wire_fitting_interpolates_its_control_points_and_peaks_at_the_best_one():
    torch.manual_seed(0)
    points = torch.tensor([[-1.5], [-0.5], [0.4], [1.2]]).unsqueeze(0)      # [1, 4, 1]
    values = torch.tensor([[0.3, -0.2, 1.1, 0.7]])
    grid = torch.linspace(-2, 2, 4001).unsqueeze(-1)

    def q(actions, smoothing):
        n = actions.shape[0]
        return interpolate(points.expand(n, -1, -1), values.expand(n, -1), smoothing, actions)

    # With vanishing smoothing every control point is interpolated exactly: Q(a_i) = q_i.
    assert torch.allclose(q(points[0], torch.full((4,), 1e-12)), values[0], atol=1e-4)
    # With any smoothing the best point still is, and the maximum of Q is there, no higher.
    smoothing = torch.sigmoid(torch.randn(4))
    assert torch.allclose(q(points[0, 2:3], smoothing), values[0, 2:3], atol=1e-4)
    over_grid = q(grid, smoothing)
    assert over_grid.max() <= values.max() + 1e-6
    assert abs(grid[over_grid.argmax(), 0].item() - 0.4) < 1e-3


def test_wire_fitting_network_best_action_is_the_highest_control_point():
    torch.manual_seed(0)
    net = WireFittingNetwork(3, LOW, HIGH, num_points=50)
    obs = torch.randn(5, 3)
    actions, values = net.wires(obs)
    best = net.best_action(obs)
    assert torch.equal(best, actions[torch.arange(5), values.argmax(1)])
    # Exact only in the limit: a neighbouring wire a few hundredths away with an almost equal value
    # keeps a weight of order 1e2 against the best wire's 1e5.
    assert torch.allclose(net(obs, best), net.max_q(obs), atol=1e-3)
    assert actions.min() >= -2.0 and actions.max() <= 2.0
    assert actions.std() > 0.3   # the control points start spread over the box


# -- NAF ---------------------------------------------------------------------------------------------
def test_naf_q_peaks_at_mu_with_value_v():
    torch.manual_seed(0)
    agent = build_agent(NAF, spaces.Box(-1, 1, shape=(4,)), spaces.Box(-2, 2, shape=(3,)))
    with torch.no_grad():
        agent.net.l_out.weight.normal_(0, 0.5)   # a non-trivial L(s)
        agent.net.l_out.bias.normal_(0, 0.5)
    obs = torch.randn(16, 4)
    mu, v, lower = agent.net(obs)
    assert torch.allclose(agent.net.q(obs, mu), v)
    for _ in range(10):
        elsewhere = mu + 0.3 * torch.randn_like(mu)
        assert (agent.net.q(obs, elsewhere) < v).all()
    assert torch.equal(agent.evaluation_action(obs), mu.detach())
    assert torch.allclose(lower, torch.tril(lower))


def test_naf_exploration_covariance_is_scale_times_inverse_curvature():
    torch.manual_seed(0)
    agent = build_agent(NAF, spaces.Box(-1, 1, shape=(2,)), spaces.Box(-50, 50, shape=(2,)),
                        exploration_scale=0.3)
    with torch.no_grad():   # L = [[2, 0], [0.7, 0.5]] at every state
        agent.net.l_out.weight.zero_()
        agent.net.l_out.bias.copy_(torch.tensor([math.log(2.0), math.log(0.5), 0.7]))
    obs = np.zeros(2, dtype=np.float32)
    samples = np.array([agent.act(obs) for _ in range(3000)])
    lower = np.array([[2.0, 0.0], [0.7, 0.5]])
    expected = 0.3 * np.linalg.inv(lower @ lower.T)
    assert np.allclose(np.cov(samples.T), expected, rtol=0.1, atol=0.02)


# -- PICNN -------------------------------------------------------------------------------------------
def assert_concave_in_action(q_of, obs: torch.Tensor, low: torch.Tensor, high: torch.Tensor,
                             chords: int = 200):
    """Random chords: Q(s, t a + (1 - t) b) >= t Q(s, a) + (1 - t) Q(s, b)."""
    d = low.numel()
    s = obs[torch.randint(0, obs.shape[0], (chords,))]
    a = low + (high - low) * torch.rand(chords, d)
    b = low + (high - low) * torch.rand(chords, d)
    t = torch.rand(chords, 1)
    with torch.no_grad():
        gap = q_of(s, t * a + (1 - t) * b) - (t[:, 0] * q_of(s, a) + (1 - t[:, 0]) * q_of(s, b))
    assert gap.min() >= -1e-4, gap.min()
    return gap


@pytest.mark.parametrize("action_dim", [1, 2])
def test_picnn_stays_concave_in_the_action_after_updates(action_dim):
    torch.manual_seed(action_dim)
    action_space = spaces.Box(-2, 2, shape=(action_dim,))
    agent = build_agent(PICNNAgent, PENDULUM_OBS, action_space, expert_lr=0.05, bundle_iters=2)
    for _ in range(5):
        agent.update(random_batch(3, action_dim))
    assert agent.q.head.z1.weight.min() >= 0 and agent.q.head.z2.weight.min() >= 0
    obs = torch.randn(20, 3)
    assert_concave_in_action(agent.q, obs, agent.low, agent.high)
    # The chord check can fail: without the projection the network is not concave.
    with torch.no_grad():
        agent.q.head.z1.weight.normal_(0, 1.0)
        agent.q.head.z2.weight.normal_(0, 1.0)
    with pytest.raises(AssertionError):
        assert_concave_in_action(agent.q, obs, agent.low, agent.high, chords=2000)


def test_bundle_entropy_finds_the_maximum_of_a_known_concave_function():
    torch.manual_seed(0)
    # Q(x) = -(f(x) + entropy term), f convex with its minimum near 0.8: the maximiser is known.
    centres = torch.rand(64, 1) * 0.8 + 0.1

    def f(x):
        return 20 * ((x - centres) ** 2).sum(-1) + 3 * x.sum(-1)

    grid = torch.linspace(1e-4, 1 - 1e-4, 100001).unsqueeze(0).unsqueeze(-1)   # [1, G, 1]
    energy = 20 * (grid - centres.unsqueeze(1)) ** 2 + 3 * grid + negative_entropy(grid).unsqueeze(-1)
    best = grid[0, energy[..., 0].argmin(1), 0]
    start = torch.rand(64, 1)
    assert (bundle_entropy(f, start, 20)[:, 0] - best).abs().max() < 1e-3
    assert (bundle_entropy(f, start, 5)[:, 0] - best).abs().max() < 0.06   # the study's 5 iterations


@pytest.mark.parametrize("dims", [1, 2])
def test_bundle_step_is_the_exact_minimiser_of_the_bundle_model(dims):
    torch.manual_seed(dims)
    cuts, heights = torch.randn(8, 4, dims) * 5, torch.randn(8, 4)
    x = minimise_bundle_model(cuts, heights).double()
    axis = torch.linspace(1e-4, 1 - 1e-4, 2001 if dims == 1 else 301, dtype=torch.float64)
    grid = axis.unsqueeze(-1) if dims == 1 else torch.cartesian_prod(axis, axis)

    def model(points, i):
        cut_values = points @ cuts[i].double().T + heights[i].double()
        return cut_values.max(-1).values + negative_entropy(points)

    for i in range(8):
        assert model(x[i : i + 1], i).item() <= model(grid, i).min().item() + 1e-6


def test_picnn_argmax_reaches_the_networks_maximum():
    torch.manual_seed(3)
    net = PICNN(3, LOW, HIGH)
    obs = torch.randn(16, 3)
    # The search keeps to x in BUNDLE_BOUNDS of the box, where a steep f can put the maximum.
    inner = [float(net.head.from_unit(torch.tensor(x))) for x in BUNDLE_BOUNDS]
    grid = torch.linspace(*inner, 2001).view(1, -1, 1).expand(16, -1, -1)
    with torch.no_grad():
        best = net(obs, grid).max(1).values
        found = net(obs, net.argmax(obs, iterations=20))
    assert (best - found).max() < 1e-3 * best.abs().max().clamp(min=1.0)


def test_picnn_first_maximiser_starts_anywhere_or_at_the_centre():
    """'hidden' (the original's, the default): the layers into f start like hidden layers, so f
    has a slope in a and each seed's first greedy action on Bimodal lies at its own place in the
    box; 'small': f starts near 0, Q is the entropy term alone and every seed's maximiser is the
    centre. The same holds for Actor-Expert's PICNN Expert, which builds the same head."""
    assert PICNNAgent.Params().picnn_init == "hidden"
    assert ActorExpert.Params().picnn_init == "hidden"
    box, state = spaces.Box(-2, 2, shape=(1,)), torch.zeros(1, 1)
    greedy = {}
    for init in ("hidden", "small"):
        actions = []
        for seed in range(16):
            torch.manual_seed(seed)
            agent = build_agent(PICNNAgent, spaces.Box(-1, 1, shape=(1,)), box, picnn_init=init)
            actions.append(float(agent.q.argmax(state, iterations=20)))
        greedy[init] = np.array(actions)
    assert np.abs(greedy["small"]).max() < 0.05
    assert (greedy["hidden"] < -0.5).any() and (greedy["hidden"] > 0.5).any()
    torch.manual_seed(0)
    expert = build_agent(ActorExpert, spaces.Box(-1, 1, shape=(1,)), box, expert="picnn",
                         picnn_init="small").net.expert
    assert expert.u2_out.bias.abs().max() <= 3e-3 and expert.y2.weight.abs().max() <= 3e-3
    with pytest.raises(ParamError, match="picnn_init"):
        build_agent(PICNNAgent, spaces.Box(-1, 1, shape=(1,)), box, picnn_init="wide")
    with pytest.raises(ValueError, match="output_init must be one of hidden, small"):
        PICNN(1, torch.tensor([-2.0]), torch.tensor([2.0]), output_init="wide")


# -- Soft Q-learning ---------------------------------------------------------------------------------
def test_sql_soft_value_matches_the_integral_of_exp_q():
    torch.manual_seed(0)

    def q_of(a):
        return 3.0 * torch.as_tensor(bimodal_reward(a[..., 0].numpy()), dtype=torch.float32)

    axis = np.linspace(-2, 2, 400001)
    exact = math.log(np.trapezoid(np.exp(3.0 * bimodal_reward(axis)), axis))
    assert abs(soft_value(q_of, torch.rand(1, 200_000, 1), LOW, HIGH).item() - exact) < 0.01
    # With the study's 30 particles the estimate of the integral itself is unbiased.
    small = soft_value(q_of, torch.rand(4000, 30, 1), LOW, HIGH)
    assert abs(math.log(torch.exp(small.double()).mean().item()) - exact) < 0.03


def test_svgd_kernel_uses_the_median_heuristic():
    torch.manual_seed(0)
    xs, ys = torch.randn(2, 15, 3), torch.randn(2, 15, 3)
    kernel, grad = rbf_kernel(xs, ys)
    dist = ((xs.unsqueeze(2) - ys.unsqueeze(1)) ** 2).sum(-1)
    h = dist.flatten(1).median(1).values / math.log(15)
    assert torch.allclose(kernel, torch.exp(-dist / h.view(-1, 1, 1)))
    x = xs.clone().requires_grad_(True)   # the analytic gradient in x is autograd's
    (auto,) = torch.autograd.grad(torch.exp(-((x.unsqueeze(2) - ys.unsqueeze(1)) ** 2).sum(-1)
                                            / h.view(-1, 1, 1)).sum(), x)
    assert torch.allclose(grad.sum(2), auto, atol=1e-5)


def test_sql_sampler_moves_toward_a_high_value_action(monkeypatch):
    from agents import fast
    torch.manual_seed(0)
    agent = build_agent(SoftQLearning, spaces.Box(-1, 1, shape=(1,)), UNIT_ACTION, actor_lr=1e-2)
    # A known Q(s, a) = -20 (a - 1)^2 in place of the network (its gradient is what SVGD uses), in
    # the readable log-density gradient; train the sampler alone.
    monkeypatch.setattr(fast, "ENABLED", False)
    agent.q_value = lambda net, obs, a: -20.0 * ((a - 1.0) ** 2).sum(-1)
    obs = torch.zeros(32, 1)
    for _ in range(150):
        agent.update_sampler(obs)
    samples = agent.sample(obs, 30).detach()
    assert abs(samples.mean().item() - 1.0) < 0.15
    assert 0.05 < samples.std().item() < 0.5   # spread like exp(Q): std 1/sqrt(40) = 0.16


def test_sql_sampler_starts_small_or_like_a_hidden_layer():
    """'hidden' (the original's, the default): the output bias spreads each seed's sampler outputs
    over the box; 'small': the +-3e-3 output layer, every seed's outputs near the box's centre."""
    assert SoftQLearning.Params().sampler_init == "hidden"
    box = spaces.Box(-2, 2, shape=(1,))
    centres, spreads = {}, {}
    for init in ("hidden", "small"):
        starts, widths = [], []
        for seed in range(8):
            torch.manual_seed(seed)
            agent = build_agent(SoftQLearning, spaces.Box(-1, 1, shape=(1,)), box, sampler_init=init)
            with torch.no_grad():
                samples = agent.sample(torch.zeros(1, 1), 30)
            starts.append(float(samples.mean()))
            widths.append(float(samples.std()))
        centres[init], spreads[init] = np.array(starts), np.array(widths)
    assert np.abs(centres["small"]).max() < 0.05 and spreads["small"].max() < 0.05
    assert np.abs(centres["hidden"]).max() > 0.5 and np.ptp(centres["hidden"]) > 1.0
    with pytest.raises(ParamError, match="sampler_init"):
        build_agent(SoftQLearning, spaces.Box(-1, 1, shape=(1,)), box, sampler_init="wide")


# -- Optimal Q ---------------------------------------------------------------------------------------
def test_optimal_q_grid_argmax_matches_brute_force():
    torch.manual_seed(0)
    agent = build_agent(OptimalQ, PENDULUM_OBS, UNIT_ACTION)
    assert agent.grid.shape[1] == 4001
    distinct = torch.randn(5, 3)
    obs = distinct[torch.tensor([0, 1, 1, 2, 3, 4, 4, 0])]   # repeated states share one search
    values, actions = agent.grid_max(agent.q, obs)
    for i in range(obs.shape[0]):
        grid = torch.arange(-2000, 2001, dtype=torch.float64).div(1000).float().unsqueeze(-1)
        with torch.no_grad():
            brute = agent.q(obs[i].expand(grid.shape[0], -1), grid)
        assert torch.isclose(values[i], brute.max(), atol=1e-6)
        assert abs(actions[i, 0].item() - grid[brute.argmax(), 0].item()) < 1e-6


def test_optimal_q_is_refused_for_multidimensional_actions():
    with pytest.raises(IncompatibleEnvironment, match="1-D actions only"):
        RunConfig.build("optimal_q", "HalfCheetah")


@pytest.mark.parametrize("agent, params", [
    ("naf", {"exploration_scale": 0.0}),
    ("qt_opt", {"num_elites": 65}),
    ("qt_opt", {"exploration": "epsilon"}),
    ("sql", {"reward_scale": -10.0}),
    ("sql", {"svgd_particles": 2, "svgd_updated_fraction": 1.0}),
    ("picnn", {"bundle_iters": 0}),
    ("optimal_q", {"grid_spacing": 0.0}),
    ("wire_fitting", {"num_points": 0}),
    ("ae", {"expert": "convex"}),
    ("wire_fitting", {"expert_lr": 2.0}),
])
def test_bad_parameter_values_are_refused(agent, params):
    with pytest.raises(ParamError):
        RunConfig.build(agent, "Bimodal", params)


# -- Actor-Expert variants ---------------------------------------------------------------------------
def test_actor_expert_ou_exploration_is_greedy_plus_the_episode_noise():
    torch.manual_seed(0)
    agent = build_agent(ActorExpert, PENDULUM_OBS, UNIT_ACTION, exploration="ou")
    obs = np.array([0.3, -0.2, 1.0], dtype=np.float32)
    agent.start_episode()
    for _ in range(3):
        action = agent.act(obs)
        greedy = agent.evaluation_action(torch.as_tensor(obs).unsqueeze(0))[0].numpy()
        assert np.allclose(action, np.clip(greedy + agent.ou.x, -2, 2), atol=1e-6)
    assert not np.allclose(agent.ou.x, 0.0)


def test_actor_expert_uniform_sampling_replaces_a_fifth_of_the_samples():
    torch.manual_seed(0)
    agent = build_agent(ActorExpert, PENDULUM_OBS, UNIT_ACTION, uniform_fraction=0.2)
    samples = torch.zeros(4, 30, 1)   # a stand-in for actor samples, all at 0
    mixed = agent.add_uniform_samples(samples.clone())
    replaced = (mixed != 0).any(-1)
    assert replaced[:, :6].all() and not replaced[:, 6:].any()
    assert mixed.abs().max() <= 2.0 and mixed[:, :6].std() > 0.5


def test_actor_expert_ascent_for_evaluation_raises_q():
    torch.manual_seed(0)
    plain = build_agent(ActorExpert, PENDULUM_OBS, UNIT_ACTION)
    ascent = build_agent(ActorExpert, PENDULUM_OBS, UNIT_ACTION, ascent_for_eval=True, ascent_lr=0.05)
    ascent.net.load_state_dict(plain.net.state_dict())
    for _ in range(20):
        batch = random_batch(3, 1)
        plain.update(batch)
    ascent.net.load_state_dict(plain.net.state_dict())
    obs = torch.randn(64, 3)
    mean_action, improved = plain.evaluation_action(obs), ascent.evaluation_action(obs)
    with torch.no_grad():
        gain = plain.net.q(obs, improved) - plain.net.q(obs, mean_action)
    assert gain.min() >= -1e-6 and gain.mean() > 0
    assert not torch.equal(mean_action, improved)


def test_actor_expert_with_picnn_expert_keeps_it_concave():
    torch.manual_seed(0)
    agent = build_agent(ActorExpert, PENDULUM_OBS, UNIT_ACTION, expert="picnn", expert_lr=0.05)
    for _ in range(5):
        agent.update(random_batch(3, 1))
    assert agent.net.expert.z1.weight.min() >= 0 and agent.net.expert.z2.weight.min() >= 0
    assert_concave_in_action(agent.net.q, torch.randn(20, 3), agent.low, agent.high)


# -- learning through the runner ---------------------------------------------------------------------
# Each agent at its best setting of Table A.1 (Bimodal) and Table A.2 (Pendulum); Wire-fitting and
# Optimal Q, absent from Table A.2, run on Pendulum at the Bimodal learning rate, Optimal Q with a
# 10x coarser grid there to keep this file fast (its full grid costs ~70 ms per Pendulum update).
BEST = {
    "qt_opt": ({"expert_lr": 1e-1}, {"expert_lr": 5e-3}),
    "wire_fitting": ({"expert_lr": 1e-1, "num_points": 100}, {"expert_lr": 1e-1}),
    "naf": ({"expert_lr": 1e-2, "exploration_scale": 0.1}, {"expert_lr": 1e-3, "exploration_scale": 1.0}),
    "picnn": ({"expert_lr": 5e-2}, {"expert_lr": 5e-3}),
    "sql": ({"actor_lr": 5e-5, "expert_lr": 1e-1, "reward_scale": 1000.0},
            {"actor_lr": 5e-3, "expert_lr": 1e-1, "reward_scale": 100.0}),
    "optimal_q": ({"expert_lr": 1e-1}, {"expert_lr": 1e-1, "grid_spacing": 1e-2}),
}
AE_VARIANTS = {
    "ae-ou": {"exploration": "ou", "actor_lr": 5e-3, "expert_lr": 5e-2},
    "ae-picnn": {"expert": "picnn", "architecture": "separate", "actor_lr": 1e-3, "expert_lr": 1e-2},
    "ae-uniform": {"uniform_fraction": 0.2, "actor_lr": 5e-3, "expert_lr": 5e-2},
    "ae-ascent": {"ascent_for_target": True, "ascent_for_eval": True, "actor_lr": 5e-3, "expert_lr": 5e-2},
}
SHORT_BIMODAL = {"train_steps": 100, "eval_every": 25, "eval_episodes": 5}
SHORT_PENDULUM = {"train_steps": 200, "eval_every": 100, "eval_episodes": 1}   # one episode


def assert_recorded(result, protocol):
    assert not result.diverged and result.steps == protocol["train_steps"]
    assert result.eval_steps == list(range(0, protocol["train_steps"] + 1, protocol["eval_every"]))
    assert len(result.eval_means) == len(result.eval_stds) == len(result.eval_steps)
    assert all(math.isfinite(x) for x in result.eval_means)
    assert sum(result.episode_lengths) <= protocol["train_steps"] and result.episode_returns


def trained_on_bimodal(agent: str, params: dict):
    """A short Bimodal run's result, and how far Q is from its targets on the run's own first 64
    transitions before and after training (mean squared error, the agent's own update's Q and
    target: every Bimodal transition is terminal, so the target is the scaled reward)."""
    config = RunConfig.build(agent, "Bimodal", params, protocol=SHORT_BIMODAL)
    with Run(config, seed=0) as untrained:
        initial = untrained.agent
    with Run(config, seed=0) as trained:
        result = trained.train()
        buffer = trained.buffer
        transitions = Batch(buffer.obs[:64], buffer.actions[:64], buffer.rewards[:64], buffer.next_obs[:64],
                            buffer.not_done[:64])
        errors = []
        for learner in (initial, trained.agent):
            q, target = q_and_target(learner, transitions)
            errors.append(float(((q - target) ** 2).mean()))
    assert not transitions.not_done.any()
    return result, errors


def assert_learned(errors, factor: float = 0.6):
    """Training cut Q's squared error to its targets below ``factor`` times the untrained agent's
    (measured at these settings: 0.11 to 0.44 times)."""
    before, after = errors
    assert after < factor * before, errors


@pytest.mark.slow
@pytest.mark.parametrize("agent", sorted(BEST))
def test_agent_runs_on_bimodal_and_pendulum(agent):
    bimodal_params, pendulum_params = BEST[agent]
    result, errors = trained_on_bimodal(agent, bimodal_params)
    assert_recorded(result, SHORT_BIMODAL)
    assert len(result.episode_returns) == SHORT_BIMODAL["train_steps"]   # one step per episode
    assert_learned(errors)
    result = run(RunConfig.build(agent, "Pendulum", pendulum_params, protocol=SHORT_PENDULUM), seed=0)
    assert_recorded(result, SHORT_PENDULUM)


@pytest.mark.slow
@pytest.mark.parametrize("variant", sorted(AE_VARIANTS))
def test_actor_expert_variant_runs_on_bimodal(variant):
    result, errors = trained_on_bimodal("ae", AE_VARIANTS[variant])
    assert_recorded(result, SHORT_BIMODAL)
    # A concave Expert cannot fit both of Bimodal's peaks: it comes less near (measured: 0.86).
    assert_learned(errors, 0.95 if variant == "ae-picnn" else 0.6)


@pytest.mark.slow
def test_actor_expert_ascent_variant_runs_on_pendulum():
    params = {"ascent_for_target": True, "ascent_for_eval": True, "actor_lr": 5e-4, "expert_lr": 1e-2}
    result = run(RunConfig.build("ae", "Pendulum", params, protocol=SHORT_PENDULUM), seed=0)
    assert_recorded(result, SHORT_PENDULUM)


@pytest.mark.slow
@pytest.mark.parametrize("agent", ["qt_opt", "optimal_q"])
def test_search_based_agents_settle_on_a_bimodal_peak(agent):
    protocol = {"train_steps": 750, "eval_every": 250, "eval_episodes": 10}
    config = RunConfig.build(agent, "Bimodal", BEST[agent][0], protocol=protocol)
    finals = [run(config, seed).final for seed in (0, 1, 2)]
    assert sum(final >= 0.9 for final in finals) >= 2, finals


def test_runs_are_reproducible():
    config = RunConfig.build("picnn", "Bimodal", BEST["picnn"][0],
                             protocol={"train_steps": 40, "eval_every": 20})
    first, second = run(config, seed=3), run(config, seed=3)
    assert first.eval_means == second.eval_means and first.episode_returns == second.episode_returns


# -- presets -----------------------------------------------------------------------------------------
# name -> (configurations, runs) as the thesis ran them: full grids, 30 runs.
GRID = 7
PRESET_SIZES = {
    "bimodal-qlearning": 4 * GRID * GRID + 2 * GRID + GRID + 3 * GRID + GRID + 4 * GRID * GRID,
    "bimodal-exploration": 3 * GRID * GRID + 3 * GRID,
    "bimodal-expert-lr": 3 * GRID * GRID + GRID + GRID + 3 * GRID + GRID + GRID + 4 * GRID * GRID,
    "pendulum-qlearning": 2 * GRID * GRID + GRID + GRID + 3 * GRID + 4 * GRID * GRID,
    "pendulum-better-action": 4 * GRID * GRID,
    "pendulum-uniform-sampling": 2 * GRID * GRID,
}


def expand(experiment: dict) -> list[dict]:
    """The sweep format's rule: every list-valued parameter is swept, as a Cartesian product."""
    params = experiment.get("params", {})
    swept = {k: v for k, v in params.items() if isinstance(v, list)}
    fixed = {k: v for k, v in params.items() if not isinstance(v, list)}
    return [{**fixed, **dict(zip(swept, values))} for values in itertools.product(*swept.values())]


@pytest.mark.parametrize("preset", sorted(PRESET_SIZES))
def test_preset_expands_into_valid_configurations(preset):
    data = tomllib.loads((PRESETS / f"{preset}.toml").read_text())
    assert data["name"] == preset and data["runs"] == 30 and data["description"]
    labels = [e["label"] for e in data["experiments"]]
    assert len(labels) == len(set(labels))
    ids = set()
    for experiment in data["experiments"]:
        for params in expand(experiment):
            config = RunConfig.build(experiment["agent"], experiment["env"], params,
                                     experiment.get("env_kwargs"), experiment.get("protocol"),
                                     experiment.get("env_id"))
            ids.add(config.config_id)
    assert len(ids) == PRESET_SIZES[preset]


def test_wire_fitting_heads_start_as_the_original_or_spread():
    """'uniform' (the original's): both heads' weights in +-1, biases 0, so that the points cover
    the box even at Bimodal's constant state; 'spread': the action head's biases place them."""
    torch.manual_seed(0)
    net = WireFittingNetwork(1, LOW, HIGH, num_points=100)
    for head in (net.point_actions, net.point_values):
        assert head.weight.abs().max() <= 1.0 and head.weight.abs().max() > 0.9
        assert torch.equal(head.bias, torch.zeros_like(head.bias))
    actions, values = net.wires(torch.zeros(1, 1))
    assert actions.min() < -1.0 and actions.max() > 1.0 and values.std() > 0.2   # "spread": ~1e-3
    torch.manual_seed(0)
    spread = WireFittingNetwork(1, LOW, HIGH, num_points=100, head_init="spread")
    assert spread.point_actions.bias.abs().max() > 0.9 and spread.point_values.weight.abs().max() <= 3e-3
    with pytest.raises(ParamError, match="head_init"):
        parse_params(get_agent_params("wire_fitting"), {"head_init": "zeros"})


def get_agent_params(key: str):
    from agents.registry import get_agent
    return get_agent(key).Params
