"""The group engine on a device other than the host's (``aectl worker --device``, aectl/devices.py).

This machine has no GPU, so what a GPU would catch is caught here another way. On a GPU the
stack's tensors are on the GPU while every tensor created without a device is made on the host,
and the two cannot be combined. Here the stack stays on the host and torch's default device is
set to "meta" (tensors without storage) while the group trains: a tensor made without naming the
stack's device then lands on the meta device and the first operation that combines it with the
stack's tensors fails, as it would on a GPU. The tests marked ``cuda`` run where a GPU is present.
"""

from __future__ import annotations

import contextlib
from typing import Iterator

import pytest
import torch

from aectl.config import GROUP_WIDTH, RunConfig
from aectl.devices import describe_device, resolve_device
from aectl.group_runner import GroupRun, run_group
from agents.ascent import ascend_q
from agents.picnn_network import solve_bundle_dual
from agents.stacked.adam import StackedAdam
from agents.stacked.parameters import StackedParameters

SHORT = {"train_steps": 40, "eval_every": 20, "batch_size": 8, "diagnostics_every": 10}
PENDULUM = {**SHORT, "eval_episodes": 2}
CUDA = torch.cuda.is_available()

# (agent, environment, parameters, evaluation variants' parameters): every branch of every
# stacked agent, on both environments whose episodes the group steps together.
CASES = [
    ("ae", "Bimodal", {}, []),
    ("ae", "Bimodal", {"architecture": "separate", "exploration": "ou", "uniform_fraction": 0.2,
                       "ascent_for_target": True}, []),
    ("ae", "Bimodal", {"expert": "picnn", "architecture": "separate"}, []),
    ("ae", "Bimodal", {"ascent_for_eval": True}, []),
    ("ae_plus", "Bimodal", {}, []),
    ("qt_opt", "Bimodal", {}, []),
    ("qt_opt", "Bimodal", {"exploration": "ou"}, []),
    ("picnn", "Bimodal", {}, []),
    ("naf", "Bimodal", {}, []),
    ("wire_fitting", "Bimodal", {}, []),
    ("optimal_q", "Bimodal", {}, []),
    ("sql", "Bimodal", {}, []),
    ("ac", "Bimodal", {"eval_action": "sample"}, [{"eval_action": "mean"}]),
    ("ddpg", "Bimodal", {}, []),
    ("sac", "Bimodal", {"eval_action": "sample"}, [{"eval_action": "mean"}]),
    ("greedy_ac", "Bimodal", {}, []),
    ("ddpg", "Pendulum", {}, []),
    ("ae", "Pendulum", {}, []),
]


def case_id(case) -> str:
    agent, env, params, variants = case
    return "-".join([agent, env.lower(), *(f"{k}={v}" for k, v in params.items()),
                     *(f"+{v}" for variant in variants for v in variant.values())])


def members(agent: str, env: str, params: dict, variants: list[dict]) -> list:
    """Two runs of one kind: seeds 0 and 1, the second at twice the first's first learning rate."""
    protocol = PENDULUM if env == "Pendulum" else SHORT
    runs = []
    for seed in (0, 1):
        lr = {"actor_lr": 2e-3} if seed and agent not in ("qt_opt", "picnn", "naf", "wire_fitting",
                                                          "optimal_q") else {}
        configs = [RunConfig.build(agent, env, {**params, **lr, **extra}, protocol=protocol)
                   for extra in [{}, *variants]]
        runs.append((configs, seed))
    return runs


def comparable(results) -> list:
    return [(r.eval_steps, r.eval_means, r.episode_returns, r.diagnostics, r.diverged)
            for member in results for r in member]


def tensors_in(value) -> Iterator[torch.Tensor]:
    """Every tensor in nested dicts, lists and tuples."""
    if isinstance(value, torch.Tensor):
        yield value
    elif isinstance(value, dict):
        for item in value.values():
            yield from tensors_in(item)
    elif isinstance(value, (list, tuple)):
        for item in value:
            yield from tensors_in(item)


@contextlib.contextmanager
def default_device(name: str) -> Iterator[None]:
    torch.set_default_device(name)
    try:
        yield
    finally:
        torch.set_default_device(None)


@pytest.mark.parametrize("case", CASES, ids=case_id)
def test_a_group_makes_every_tensor_on_its_stacks_device(case):
    """A group trains, evaluates, records diagnostics and writes a checkpoint with torch's default
    device elsewhere than its stack: no tensor of a step is made on the default device, the
    checkpoint holds host tensors only, and the numbers are those of the same group trained
    without the trap."""
    expected = run_group(members(*case))
    with GroupRun(members(*case), device="cpu") as group:
        for run in group.runs:
            run.begin()   # a run's own set-up (its agent, its first evaluation) is the host's
        with default_device("meta"):
            while any(group.live):
                group.step()
                if group.runs[0].t == 25:
                    states = group.state_dicts()   # a checkpoint: each member written back
        results = group.results
    assert [state["t"] for state in states] == [25, 25]
    assert {t.device.type for t in tensors_in(states)} == {"cpu"}   # a checkpoint is the host's
    assert comparable(results) == comparable(expected)
    assert all(r.eval_steps == [0, 20, 40] for member in results for r in member)   # it evaluated


def test_functions_shared_with_the_stack_make_tensors_on_their_inputs_device():
    """The bundle method's dual with several cuts (actions of two or more dimensions, which the
    study's batched environments do not have) and gradient ascent make their tensors beside
    their inputs."""
    generator = torch.Generator().manual_seed(0)
    cuts = torch.randn(5, 3, 2, generator=generator)
    heights = torch.randn(5, 3, generator=generator)
    expected = solve_bundle_dual(cuts, heights)
    low, high = torch.tensor([-1.0, -1.0]), torch.tensor([1.0, 1.0])
    actions = torch.rand(5, 2, generator=generator)
    climbed = ascend_q(lambda a: -(a ** 2).sum(-1), actions, low, high, steps=3, lr=0.1)
    with default_device("meta"):
        assert torch.equal(solve_bundle_dual(cuts, heights), expected)
        assert torch.equal(ascend_q(lambda a: -(a ** 2).sum(-1), actions, low, high, steps=3, lr=0.1),
                           climbed)


def test_a_stack_moves_whole_and_keeps_shared_tensors_shared():
    """``StackedAgent.to``: every tensor of the stack on the new device, an optimiser's parameters
    still the very tensors of the stack it trains (else it would train a copy), leaves that
    require gradients still such leaves; the members' own agents stay where they were."""
    configs, seed = members("ae", "Bimodal", {}, [])[0]
    with GroupRun([(configs, seed)]) as group:
        stack = group.stack.to("meta")
        assert stack.device == torch.device("meta")
        for name in ("net", "target"):
            parameters = getattr(stack, name)
            assert isinstance(parameters, StackedParameters)
            assert all(t.device.type == "meta" for t in parameters.all())
        assert all(t.is_leaf and t.requires_grad for t in stack.net.all())
        for name in ("actor_optimizer", "expert_optimizer"):
            optimizer = getattr(stack, name)
            assert isinstance(optimizer, StackedAdam)
            assert all(any(p is t for t in stack.net.all()) for p in optimizer.params)
            assert all(t.device.type == "meta" for t in optimizer.member_tensors())
        assert all(any(p is t for t in stack.net.all()) for p in stack.actor_params)
        assert stack.low.device.type == stack.high.device.type == "meta"
        assert next(stack.head.parameters()).device.type == "meta"   # a copy of a member's head
        assert all(next(m.net.parameters()).device.type == "cpu" for m in stack.members)
        assert stack.to("meta") is stack
    configs, seed = members("naf", "Bimodal", {}, [])[0]
    with GroupRun([(configs, seed)]) as group:
        rows, cols = group.stack.to("meta").below_diagonal   # a tuple of index tensors
        assert rows.device.type == cols.device.type == "meta"


def test_devices_are_checked_and_named():
    assert resolve_device("cpu") == torch.device("cpu")
    assert describe_device("cpu") == "cpu"
    for name in ("gpu", "cuda:", "cuda:-1", "CPU", ""):
        with pytest.raises(ValueError, match="cpu, cuda or cuda:N"):
            resolve_device(name)
    if not CUDA:
        with pytest.raises(ValueError, match="no CUDA device"):
            resolve_device("cuda")


# -- on a GPU ------------------------------------------------------------------------------------
cuda = pytest.mark.skipif(not CUDA, reason="no CUDA device on this machine")


@cuda
def test_on_a_gpu_a_runs_numbers_do_not_depend_on_its_group():
    """The engine's invariant on a GPU: one run at two positions of two different groups gives
    the same numbers, and they are finite."""
    configs, _ = members("ae", "Bimodal", {}, [])[0]
    others = [(configs, seed) for seed in (7, 8, 9)]
    first = run_group([(configs, 0), *others[:1]], device="cuda")[0]
    second = run_group([*others, (configs, 0)], device="cuda")[3]
    assert comparable([first]) == comparable([second])
    assert all(torch.isfinite(torch.tensor(r.eval_means)).all() for r in first)


@cuda
@pytest.mark.parametrize("case", CASES, ids=case_id)
def test_on_a_gpu_every_agent_trains_a_group(case):
    """Every case trains and evaluates as a group on the GPU, and gives the same numbers twice."""
    once = comparable(run_group(members(*case), GROUP_WIDTH, device="cuda"))
    assert once == comparable(run_group(members(*case), GROUP_WIDTH, device="cuda"))
