"""The speed-ups change no number: each fast path is checked bit for bit against the plain one.

See docs/performance.md for what each optimisation buys; no test here is timed.
"""

import copy
import functools

import gymnasium as gym
import numpy as np
import pytest
import torch
from torch.nn import functional as F

from aectl.config import RunConfig
from aectl.evaluator import Evaluator, GymEpisodes, evaluation_actions, evaluation_episodes
from aectl.runner import Run, flushing_denormals, run
from agents.ascent import ascend_q
from agents.fast.input_gradients import mlp_input_gradient
from agents.mixture import MixturePolicyHead
from agents.networks import FusedAdam, LateFusionQ, mlp, soft_update
from agents.replay import Batch, ReplayBuffer, StackedReplay
from agents.stacked import stacked_agent
from agents.stacked.networks import late_fusion_q
from agents.stacked.parameters import StackedParameters
from envs.batched_episodes import batched_episodes
from envs.bimodal_episodes import BimodalEpisodes
from envs.pendulum_episodes import PendulumEpisodes
from envs.vector_pendulum import VectorPendulum


def bits(x: np.ndarray) -> bytes:
    return np.ascontiguousarray(x).tobytes()


# -- environments ---------------------------------------------------------------------------------
def test_vector_pendulum_is_gymnasium_pendulum_step_by_step():
    n, seeds = 6, [0, 1, 2, 12345, 2**31, 7]
    envs = [gym.make("Pendulum-v1") for _ in range(n)]
    vector = VectorPendulum(n)
    rng = np.random.default_rng(0)
    for episode in range(3):  # later episodes continue each generator, as reset(seed=None) does
        episode_seeds = seeds if episode == 0 else [None] * n
        expected = np.array([env.reset(seed=s)[0] for env, s in zip(envs, episode_seeds)])
        assert bits(vector.reset(episode_seeds)) == bits(expected)
        for t in range(200):
            # Small, large and out-of-range torques: the clip, the speed limit and the cost all act.
            actions = (rng.standard_normal((n, 1)) * [0.3, 2.0, 9.0][t % 3]).astype(np.float32)
            steps = [env.step(a) for env, a in zip(envs, actions)]
            obs, rewards, done = vector.step(actions)
            assert bits(obs) == bits(np.array([s[0] for s in steps]))
            assert bits(rewards) == bits(np.array([s[1] for s in steps], dtype=np.float64))
            assert all(s[3] == done and not s[2] for s in steps)
        assert done


class LinearGreedy:
    """A fixed random policy, deterministic or drawing from torch's generator, batched like an agent's.

    Each row (episode) gets its own offset, so that the episodes take different actions even on
    Bimodal's single state, some of them outside the box (the environment must clip them)."""

    def __init__(self, obs_dim, action_dim, scale, noisy=False):
        generator = torch.Generator().manual_seed(3)
        self.w = torch.randn(action_dim, obs_dim, generator=generator) * scale
        self.noisy, self.calls = noisy, []

    def __call__(self, obs):
        self.calls.append(tuple(obs.shape))
        offsets = torch.linspace(-3.0, 3.0, obs.shape[0]).unsqueeze(-1)
        action = torch.tanh(obs @ self.w.T) * 2.5 + offsets
        return action + torch.randn_like(action) if self.noisy else action


@pytest.mark.parametrize("env, fast_type", [("Pendulum", PendulumEpisodes), ("Bimodal", BimodalEpisodes)])
@pytest.mark.parametrize("noisy", [False, True])
def test_batched_evaluation_equals_one_gymnasium_env_per_episode(env, fast_type, noisy):
    config = RunConfig.build("ae", env, protocol={"eval_episodes": 5})
    fast, plain = evaluation_episodes(config, 5), GymEpisodes(config, 5)
    assert type(fast) is fast_type
    obs_dim = 3 if env == "Pendulum" else 1
    greedy_fast, greedy_plain = LinearGreedy(obs_dim, 1, 1.5, noisy), LinearGreedy(obs_dim, 1, 1.5, noisy)
    seeds = [11, 22, 33, 44, 55]
    for evaluation in range(3):
        torch.manual_seed(evaluation)
        returns_fast = fast.run(functools.partial(evaluation_actions, greedy_fast), seeds)
        torch.manual_seed(evaluation)
        returns_plain = plain.run(functools.partial(evaluation_actions, greedy_plain), seeds)
        assert bits(returns_fast) == bits(returns_plain)
        assert fast.generator_states() == plain.generator_states()
        seeds = [None] * 5
    assert greedy_fast.calls == greedy_plain.calls  # the same batches reach the agent
    assert len(set(returns_fast.tolist())) > 1


def test_bimodal_returns_are_the_environments_rewards_for_many_actions():
    # The reward squares a scalar, which can differ from an array square in the last bit (about
    # one action in a thousand): thousands of actions make sure the shortcut computes it as the env.
    actions = torch.linspace(-2.5, 2.5, 4001).unsqueeze(-1)
    episodes = BimodalEpisodes(len(actions), -2.0, 2.0)
    returns = episodes.run(lambda obs: actions.numpy(), [None] * len(actions))
    env = gym.make("aectl/Bimodal-v0")
    env.reset(seed=0)
    assert bits(returns) == bits(np.array([0.0 + env.step(a.numpy())[1] for a in actions]))


def test_evaluator_state_is_interchangeable_between_the_batched_and_the_plain_episodes():
    config = RunConfig.build("ae", "Pendulum", protocol={"eval_episodes": 3})
    agent = type("Agent", (), {"evaluation_action": LinearGreedy(3, 1, 1.0)})()
    first = Evaluator(config, seed=4)
    first(agent)
    state = copy.deepcopy(first.state_dict())
    expected = first(agent)
    resumed = Evaluator(config, seed=4)
    resumed.episodes = GymEpisodes(config, 3)  # a checkpoint written by one kind is read by the other
    resumed.load_state_dict(state)
    assert resumed(agent) == expected
    assert resumed.state_dict() == first.state_dict()


def test_other_environments_and_settings_keep_gymnasium_episodes():
    def episodes(env, **env_kwargs):
        return evaluation_episodes(RunConfig.build("ae", env, env_kwargs=env_kwargs), 2)
    assert type(episodes("Pendulum")) is PendulumEpisodes
    assert type(episodes("Pendulum", g=9.81)) is GymEpisodes
    assert type(episodes("Pendulum", max_episode_steps=50)) is GymEpisodes
    narrow = episodes("Bimodal", action_bound=1.0)  # the bound is the clip of the batched episodes
    assert type(narrow) is BimodalEpisodes and (narrow.low, narrow.high) == (-1.0, 1.0)
    assert batched_episodes("Hopper-v5", {}, 2) is None


# -- networks and optimisers ------------------------------------------------------------------------
def reference_late_fusion(q: LateFusionQ, features, actions):
    """The plain formulation: the weight sliced twice, out of place."""
    w_state, w_action = q.fuse.weight[:, : q.feature_dim], q.fuse.weight[:, q.feature_dim:]
    state_part = F.linear(features, w_state, q.fuse.bias)
    if actions.dim() == features.dim() + 1:
        state_part = state_part.unsqueeze(-2)
    return q.out(F.relu(state_part + F.linear(actions, w_action))).squeeze(-1)


@pytest.mark.parametrize("action_dim", [1, 6])
@pytest.mark.parametrize("actions_shape", [(16,), (16, 30), (1, 40)])
def test_late_fusion_values_and_gradients_are_those_of_the_plain_formulation(action_dim, actions_shape):
    torch.manual_seed(0)
    q = LateFusionQ(200, action_dim)
    features = torch.randn(16, 200).relu()
    actions = torch.randn(*actions_shape, action_dim)
    with torch.no_grad():
        assert torch.equal(q(features, actions), reference_late_fusion(q, features, actions))
    grads = []
    for forward in (q.forward, lambda f, a: reference_late_fusion(q, f, a)):
        q.zero_grad()
        a = actions.clone().requires_grad_(True)
        (forward(features, a) ** 2).sum().backward()
        grads.append([a.grad] + [p.grad.clone() for p in q.parameters()])
    assert all(torch.equal(x, y) for x, y in zip(*grads))


def test_mlp_forward_is_the_sequential_one():
    torch.manual_seed(0)
    net = mlp(5, 3)
    x = torch.randn(7, 4, 5)
    assert torch.equal(net(x), torch.nn.Sequential.forward(net, x))


def test_soft_update_is_lerp_per_parameter_and_survives_load_state_dict():
    torch.manual_seed(0)
    online, target = mlp(3, 2), mlp(3, 2)
    expected = copy.deepcopy(target)
    for step in range(3):
        soft_update(target, online, 0.01)
        with torch.no_grad():
            for t, o in zip(expected.parameters(), online.parameters()):
                t.lerp_(o, 0.01)
            for p in online.parameters():
                p.add_(0.1)
        if step == 1:  # restoring copies into the same tensors: the gathered lists stay right
            target.load_state_dict(expected.state_dict())
    assert all(torch.equal(a, b) for a, b in zip(target.parameters(), expected.parameters()))


def test_fused_adam_steps_and_state_are_torch_adams():
    torch.manual_seed(0)
    nets = [mlp(3, 2), None]
    nets[1] = copy.deepcopy(nets[0])
    ours = FusedAdam(nets[0].parameters(), lr=1e-2)
    theirs = torch.optim.Adam(nets[1].parameters(), lr=1e-2, fused=True)
    x = torch.randn(8, 3)
    for step in range(6):
        for net, optimizer in zip(nets, (ours, theirs)):
            optimizer.zero_grad(set_to_none=True)
            # Some steps leave the output layer without a gradient: its state must not move.
            (net[:2](x).sum() if step % 3 == 2 else net(x).pow(2).sum()).backward()
            optimizer.step()
        if step == 3:  # a checkpoint round trip in the middle
            ours.load_state_dict(copy.deepcopy(theirs.state_dict()))
    assert all(torch.equal(a, b) for a, b in zip(nets[0].parameters(), nets[1].parameters()))
    ours_state, theirs_state = ours.state_dict(), theirs.state_dict()
    assert ours_state["param_groups"] == theirs_state["param_groups"]
    for i, state in theirs_state["state"].items():
        assert state.keys() == ours_state["state"][i].keys()
        assert all(torch.equal(state[k], ours_state["state"][i][k]) for k in state)


def test_mixture_greedy_is_the_heaviest_mean_of_the_full_forward():
    torch.manual_seed(0)
    head = MixturePolicyHead(200, -2 * torch.ones(2), 2 * torch.ones(2), num_components=3)
    features = torch.randn(9, 200)
    assert torch.equal(head.greedy(features), head(features).greedy())


# -- replay and the run -----------------------------------------------------------------------------
def test_replay_buffer_stores_float32_as_torch_did():
    buffer = ReplayBuffer(4, 2, 1, np.random.default_rng(0))
    rng = np.random.default_rng(1)
    rows = [(rng.standard_normal(2), rng.standard_normal(1).astype(np.float32), float(rng.standard_normal()),
             rng.standard_normal(2), bool(i % 2)) for i in range(6)]
    for row in rows:
        buffer.add(*row)
    kept = rows[2:]  # the ring overwrote the first two
    order = [4, 5, 2, 3]  # where each transition sits
    expected_obs = torch.stack([torch.as_tensor(kept[i - 2][0], dtype=torch.float32) for i in order])
    assert torch.equal(buffer.obs, expected_obs)
    assert torch.equal(buffer.rewards, torch.tensor([kept[i - 2][2] for i in order], dtype=torch.float32))
    batch = buffer.sample(50)
    assert batch.obs.dtype == torch.float32 and batch.obs.is_contiguous()
    twin = ReplayBuffer(4, 2, 1, np.random.default_rng(0))
    twin.load_state_dict(buffer.state_dict())
    assert all(torch.equal(a, b) for a, b in zip(twin.sample(50), buffer.sample(50)))


def test_a_groups_stacked_replay_samples_what_each_buffer_samples_alone():
    def filled(seed: int, steps: int) -> ReplayBuffer:
        buffer = ReplayBuffer(5, 3, 2, np.random.default_rng(seed))
        rng = np.random.default_rng(100 + seed)
        for i in range(steps):   # members at different fills, one of them wrapped round its ring
            buffer.add(rng.standard_normal(3), rng.standard_normal(2), float(rng.standard_normal()),
                       rng.standard_normal(3), bool(i % 3 == 0))
        return buffer
    alone = [filled(seed, steps) for seed, steps in enumerate([7, 2, 4])]
    grouped = [filled(seed, steps) for seed, steps in enumerate([7, 2, 4])]
    replay = StackedReplay(grouped)
    for rounds in range(3):
        batch = replay.sample([0, 2], width=4, batch_size=6)
        expected = [alone[0].sample(6), alone[0], alone[2].sample(6), alone[0]]
        expected[1] = expected[3] = expected[0]   # the slots of no learner take the first's batch
        for field, stacked in zip(Batch._fields, batch):
            assert bits(stacked.numpy()) == bits(torch.stack([getattr(b, field) for b in expected]).numpy())
        for buffer, twin in zip(alone, grouped):   # each buffer goes on storing and drawing alike
            row = (np.full(3, rounds), np.ones(2), 1.0, np.zeros(3), False)
            buffer.add(*row)
            twin.add(*row)
    for buffer, twin in zip(alone, grouped):
        assert all(torch.equal(a, b) for a, b in zip(buffer.state_dict().values(), twin.state_dict().values())
                   if isinstance(a, torch.Tensor))
        assert buffer.rng.bit_generator.state == twin.rng.bit_generator.state


def test_a_stacks_ou_exploration_is_each_members_own():
    config = RunConfig.build("ddpg", "Pendulum")
    members = [Run(config, seed).agent for seed in range(3)]
    twins = copy.deepcopy(members)
    stack = stacked_agent(members, [torch.Generator() for _ in members])
    greedy = torch.tensor([[0.5], [-1.9], [1.99]])   # near and inside the box's faces
    for _ in range(5):
        expected = np.stack([twin.with_ou_noise(action) for twin, action in zip(twins, greedy)])
        assert bits(stack.with_ou_noise(greedy)) == bits(expected)


def test_the_stacks_late_fusion_ranking_without_a_graph_is_the_forward_with_one():
    config = RunConfig.build("ae", "Pendulum")
    members = [Run(config, seed).agent for seed in range(2)]
    stack = stacked_agent(members, [torch.Generator() for _ in members])
    obs, actions = torch.randn(2, 4, 3), 2 * torch.rand(2, 4, 30, 1) - 1
    q_of = stack.q_of_actions(stack.net, obs, stack.expert_features(stack.net, obs))
    with torch.no_grad():
        ranked = q_of(actions)   # summed, rectified and weighed in place
    assert torch.equal(ranked, q_of(actions).detach())


def test_runs_leave_denormal_flushing_off():
    protocol = {"train_steps": 40, "eval_every": 20, "eval_episodes": 2}
    run(RunConfig.build("ddpg", "Bimodal", protocol=protocol), 0)
    tiny = torch.tensor([1e-39])
    assert (tiny * 1.0).item() != 0.0  # subnormals survive outside the updates
    with flushing_denormals():
        assert (tiny * 1.0).item() == 0.0
    assert (tiny * 1.0).item() != 0.0


def test_late_fusion_of_actions_is_the_forward_at_fixed_states():
    torch.manual_seed(3)
    q, features = LateFusionQ(200, 2), torch.randn(32, 200)
    actions = [torch.rand(32, 10, 2) * 4 - 2 for _ in range(3)]
    of_actions = q.of_actions(features)
    for a in actions:                                   # the state part computed once serves every call
        assert torch.equal(of_actions(a), q(features, a))
        a_var, b_var = a.clone().requires_grad_(True), a.clone().requires_grad_(True)
        (g_fast,) = torch.autograd.grad(of_actions(a_var).sum(), a_var)
        (g_plain,) = torch.autograd.grad(q(features, b_var).sum(), b_var)
        assert torch.equal(g_fast, g_plain)



@pytest.mark.parametrize("action_dim, shape", [(1, (32, 30)), (6, (32, 30)), (1, (32,)), (6, (32,))])
def test_late_fusion_action_gradient_is_autograds(action_dim, shape):
    torch.manual_seed(4)
    q = LateFusionQ(200, action_dim)
    q.fuse.weight.data *= 3        # many pre-activations on both sides of 0 (the ReLU's mask)
    features, actions = torch.relu(torch.randn(shape[0], 200)), torch.rand(*shape, action_dim) * 4 - 2
    actions.view(-1, action_dim)[0] = float("nan")     # NaN passes through both the same way
    values = q.of_actions(features)
    a_var = actions.clone().requires_grad_(True)
    (expected,) = torch.autograd.grad(values(a_var).sum(), a_var)
    assert bits(values.action_gradient(actions).numpy()) == bits(expected.numpy())


@pytest.mark.parametrize("action_dim", [1, 6])
def test_gradient_ascent_with_the_late_fusion_gradient_is_ascent_with_autograds(action_dim):
    torch.manual_seed(5)
    q, features = LateFusionQ(200, action_dim), torch.relu(torch.randn(32, 200))
    q.fuse.weight.data *= 3
    low, high = -torch.ones(action_dim), torch.ones(action_dim)
    start = torch.rand(32, 30, action_dim) * 2 - 1
    values = q.of_actions(features)
    fast = ascend_q(values, start, low, high, steps=10, lr=0.1, tol=1e-4)
    # A plain function: no gradient of its own.
    plain = ascend_q(lambda a: values(a), start, low, high, steps=10, lr=0.1, tol=1e-4)
    assert not torch.equal(fast, start) and bits(fast.numpy()) == bits(plain.numpy())


def stacked_late_fusion(action_dim: int, members: int = 3):
    """The stacked late-fusion values of ``members`` heads at 32 states each, and their head."""
    heads = []
    for _ in range(members):
        head = LateFusionQ(200, action_dim)
        head.fuse.weight.data *= 3    # many pre-activations on both sides of 0 (the ReLU's mask)
        heads.append(torch.nn.ModuleDict({"head": head}))
    p = StackedParameters(heads)
    features = torch.relu(torch.randn(members, 32, 200))
    return late_fusion_q(p, "head", features, action_dim)


@pytest.mark.parametrize("action_dim, shape", [(1, (32, 30)), (6, (32, 30)), (1, (32,)), (6, (32,))])
def test_the_stacks_late_fusion_action_gradient_is_autograds(action_dim, shape):
    """Actor-Expert+'s ascent in a group takes the stack's dQ/da: autograd's numbers, bit for bit."""
    torch.manual_seed(7)
    values = stacked_late_fusion(action_dim)
    actions = torch.rand(3, *shape, action_dim) * 4 - 2
    actions.view(-1, action_dim)[0] = float("nan")     # NaN passes through both the same way
    a_var = actions.clone().requires_grad_(True)
    (expected,) = torch.autograd.grad(values(a_var).sum(), a_var)
    assert bits(values.action_gradient(actions).numpy()) == bits(expected.numpy())


@pytest.mark.parametrize("action_dim", [1, 6])
def test_a_stacks_gradient_ascent_is_ascent_with_autograds(action_dim):
    torch.manual_seed(8)
    values = stacked_late_fusion(action_dim)
    low, high = -torch.ones(action_dim), torch.ones(action_dim)
    start = torch.rand(3, 32, 30, action_dim) * 2 - 1
    fast = ascend_q(values, start, low, high, steps=10, lr=0.1, tol=1e-4)
    plain = ascend_q(lambda a: values(a), start, low, high, steps=10, lr=0.1, tol=1e-4)   # autograd's
    assert not torch.equal(fast, start) and bits(fast.numpy()) == bits(plain.numpy())


@pytest.mark.parametrize("shape", [(32, 15), (32,)])
def test_mlp_input_gradient_is_autograds(shape):
    torch.manual_seed(6)
    net = mlp(4, 1)
    inputs = torch.randn(*shape, 4) * 3
    inputs.view(-1, 4)[0, 1] = float("nan")
    x = inputs.clone().requires_grad_(True)
    (expected,) = torch.autograd.grad(net(x).sum(), x)
    assert bits(mlp_input_gradient(net, inputs).numpy()) == bits(expected.numpy())
    with pytest.raises(ValueError, match="single output"):
        mlp_input_gradient(mlp(4, 2), inputs)


def sql_agent(seed=7):
    from agents.sql import SoftQLearning, SoftQParams
    torch.manual_seed(seed)
    box = gym.spaces.Box(-2.0, 2.0, shape=(2,))
    return SoftQLearning(gym.spaces.Box(-1.0, 1.0, shape=(3,)), box, SoftQParams(), np.random.default_rng(0))


def test_soft_q_log_density_gradient_is_autograds():
    from agents.sql import SQUASH_EPS
    agent, obs = sql_agent(), torch.randn(32, 3)
    particles = torch.rand(32, 15, 2) * 3.8 - 1.9
    x = particles.clone().requires_grad_(True)
    unit = (x - agent.center) / agent.half_range
    log_p = agent.q_value(agent.q_net, obs, x) + torch.log(1 - unit ** 2 + SQUASH_EPS).sum(-1)
    (expected,) = torch.autograd.grad(log_p.sum(), x)
    assert bits(agent.log_density_gradient(obs, particles).numpy()) == bits(expected.numpy())


def test_soft_q_sampler_update_moves_as_one_pass_over_all_particles():
    """The updated and the fixed particles run the sampler apart (only the former with a graph):
    the particles are bitwise those of one pass over all of them, and the sampler's gradients
    are those of the one-pass update up to the order of the sums in its backward pass."""
    fast, plain, obs = sql_agent(), sql_agent(), torch.randn(32, 3)
    torch.manual_seed(8)
    with torch.no_grad():
        expected_particles = plain.sample(obs, 30)
    seen = {}
    svgd_direction = fast.svgd_direction
    fast.svgd_direction = lambda o, fixed, updated: (seen.update(fixed=fixed, updated=updated)
                                                     or svgd_direction(o, fixed, updated))
    fast.sampler_optimizer.step = lambda: None     # keep the gradients, leave the weights
    torch.manual_seed(8)
    fast.update_sampler(obs)
    k = fast.num_updated
    assert bits(seen["updated"].detach().numpy()) == bits(expected_particles[:, :k].numpy())
    assert bits(seen["fixed"].numpy()) == bits(expected_particles[:, k:].numpy())
    # The one-pass update, written out: every particle through the sampler with a graph.
    torch.manual_seed(8)
    particles = plain.sample(obs, 30)
    direction = plain.svgd_direction(obs, particles[:, k:].detach(), particles[:, :k])
    (-(particles[:, :k] * direction).sum(-1).mean()).backward()
    for p_fast, p_plain in zip(fast.sampler.parameters(), plain.sampler.parameters()):
        assert not torch.equal(p_plain.grad, torch.zeros_like(p_plain.grad))
        assert (p_fast.grad - p_plain.grad).abs().max() <= 1e-5 * p_plain.grad.abs().max()

MALLOC_SCRIPT = """
import ctypes, ctypes.util, sys, torch
import aectl.memory
class MallInfo2(ctypes.Structure):
    _fields_ = [(name, ctypes.c_size_t) for name in ("arena", "ordblks", "smblks", "hblks", "hblkhd",
                                                     "usmblks", "fsmblks", "uordblks", "fordblks",
                                                     "keepcost")]
try:
    mallinfo2 = ctypes.CDLL(ctypes.util.find_library("c")).mallinfo2
except (OSError, AttributeError):
    print("unsupported"); raise SystemExit
mallinfo2.restype = MallInfo2
if sys.argv[1] == "keep" and not aectl.memory.keep_freed_memory():
    print("unsupported"); raise SystemExit
before = mallinfo2()
x = torch.ones(5_000_000)                              # 20 MB
during = mallinfo2()
del x
after = mallinfo2()
print(during.hblks - before.hblks, after.arena - before.arena)
"""


def test_freed_tensor_memory_stays_in_the_heap_for_reuse():
    import subprocess
    import sys

    seen = {}
    for mode in ("default", "keep"):
        out = subprocess.run([sys.executable, "-c", MALLOC_SCRIPT, mode], capture_output=True, text=True,
                             check=True).stdout.split()
        if out == ["unsupported"]:
            pytest.skip("not glibc: malloc thresholds cannot be set")
        seen[mode] = tuple(map(int, out))
    mapped, _ = seen["default"]
    assert mapped == 1                  # glibc's default: a block this large is mapped (unmapped when freed)
    mapped, heap_growth = seen["keep"]
    assert mapped == 0                  # kept: it comes from the heap ...
    # ... which keeps it after it is freed, for the next update (nearly all of the 20 MB: free space
    # the heap already held at its top is reused, 36 KB in one run).
    assert heap_growth >= 19_000_000
