"""The group engine (aectl/group_runner.py, agents/stacked/): runs of one kind trained as one
stacked model give each run numbers of its own, whoever its neighbours are."""

import math
import re

import numpy as np
import pytest
import torch

from aectl.config import RunConfig
from aectl.group_runner import GroupRun, group_kind, run_group
from aectl.runner import Run, RunInterrupted
from agents.naf import advantage
from agents.stacked.adam import StackedAdam
from agents.stacked.parameters import StackedParameters, linear
from agents.wire_fitting import interpolate

SHORT = {"train_steps": 60, "eval_every": 10}


def ddpg(actor_lr=1e-4, steps=SHORT, **params):
    return RunConfig.build("ddpg", "Bimodal", params={"actor_lr": actor_lr, **params}, protocol=steps)


def curves(results):
    """Each member's first result as comparable data: evaluations, episodes, divergence."""
    return [(r[0].eval_steps, r[0].eval_means, r[0].episode_returns, r[0].diverged) for r in results]


class MemoryCheckpoint:
    """A checkpoint kept in memory, never due on its own."""

    def __init__(self):
        self.state = None

    def load(self):
        return self.state

    def save(self, state):
        self.state = state

    def due(self):
        return False


def sac(actor_lr=1e-3, **params):
    return RunConfig.build("sac", "Bimodal", params={"actor_lr": actor_lr, **params}, protocol=SHORT)


def ae(actor_lr=1e-3, **params):
    return RunConfig.build("ae", "Bimodal", params={"actor_lr": actor_lr, **params}, protocol=SHORT)


def ae_separate_ou(actor_lr=1e-3):
    """Actor-Expert's other network and exploration, with a uniform share of CCEM's samples and
    gradient ascent in the target: every branch of the stacked agent but Actor-Expert+'s."""
    return ae(actor_lr, architecture="separate", exploration="ou", uniform_fraction=0.2,
              ascent_for_target=True)


def ae_picnn(actor_lr=1e-3):
    """Actor-Expert with the input-concave Expert, whose Wz the stack keeps non-negative."""
    return ae(actor_lr, expert="picnn", architecture="separate")


def ae_plus_picnn_pendulum(actor_lr=1e-3):
    """Actor-Expert+ with the PICNN Expert, shared layer, where transitions bootstrap."""
    return RunConfig.build("ae_plus", "Pendulum", params={"actor_lr": actor_lr, "expert": "picnn"},
                           protocol={"train_steps": 60, "eval_every": 30})


def ae_plus(actor_lr=1e-3, **params):
    return RunConfig.build("ae_plus", "Bimodal", params={"actor_lr": actor_lr, **params}, protocol=SHORT)


def ac(actor_lr=1e-3, **params):
    return RunConfig.build("ac", "Bimodal", params={"actor_lr": actor_lr, **params}, protocol=SHORT)


def ac_mean(actor_lr=1e-3):
    return ac(actor_lr, eval_action="mean")


def sql(actor_lr=1e-3, **params):
    return RunConfig.build("sql", "Bimodal", params={"actor_lr": actor_lr, **params}, protocol=SHORT)


def sql_pendulum(actor_lr=1e-3):
    """Soft Q-learning where transitions bootstrap: the soft value of the next state is computed."""
    return RunConfig.build("sql", "Pendulum", params={"actor_lr": actor_lr},
                           protocol={"train_steps": 60, "eval_every": 30})


def qt_opt(expert_lr=1e-2, **params):
    return RunConfig.build("qt_opt", "Bimodal", params={"expert_lr": expert_lr, **params}, protocol=SHORT)


def qt_opt_unimodal_ou(expert_lr=1e-2):
    return qt_opt(expert_lr, num_components=1, exploration="ou")


def qt_opt_pendulum(expert_lr=1e-2):
    """QT-Opt where transitions bootstrap: the target's search runs."""
    return RunConfig.build("qt_opt", "Pendulum", params={"expert_lr": expert_lr},
                           protocol={"train_steps": 60, "eval_every": 30})


def picnn(expert_lr=1e-2, **params):
    return RunConfig.build("picnn", "Bimodal", params={"expert_lr": expert_lr, **params}, protocol=SHORT)


def picnn_pendulum(expert_lr=1e-2):
    """PICNN where transitions bootstrap: bundle entropy on the target network runs."""
    return RunConfig.build("picnn", "Pendulum", params={"expert_lr": expert_lr},
                           protocol={"train_steps": 60, "eval_every": 30})


def greedy_ac(actor_lr=1e-3, **params):
    return RunConfig.build("greedy_ac", "Bimodal", params={"actor_lr": actor_lr, **params}, protocol=SHORT)


def greedy_ac_pendulum(actor_lr=1e-3):
    return RunConfig.build("greedy_ac", "Pendulum", params={"actor_lr": actor_lr},
                           protocol={"train_steps": 60, "eval_every": 30})


def optimal_q(expert_lr=1e-2):
    return RunConfig.build("optimal_q", "Bimodal", params={"expert_lr": expert_lr}, protocol=SHORT)


def optimal_q_pendulum(expert_lr=1e-2):
    """Optimal Q where transitions bootstrap: 32 distinct next states, scored one at a time (one
    evaluation episode: each of its 200 steps scores the grid)."""
    return RunConfig.build("optimal_q", "Pendulum", params={"expert_lr": expert_lr},
                           protocol={"train_steps": 36, "eval_every": 36, "eval_episodes": 1})


def naf(expert_lr=1e-2, **params):
    return RunConfig.build("naf", "Bimodal", params={"expert_lr": expert_lr, **params}, protocol=SHORT)


def naf_pendulum(expert_lr=1e-2):
    return RunConfig.build("naf", "Pendulum", params={"expert_lr": expert_lr},
                           protocol={"train_steps": 60, "eval_every": 30})


def wire_fitting(expert_lr=1e-2, **params):
    return RunConfig.build("wire_fitting", "Bimodal", params={"expert_lr": expert_lr, **params},
                           protocol=SHORT)


def wire_fitting_pendulum(expert_lr=1e-2):
    """Wire-fitting with 1,000 control points where transitions bootstrap."""
    return RunConfig.build("wire_fitting", "Pendulum", params={"expert_lr": expert_lr},
                           protocol={"train_steps": 60, "eval_every": 30})


STACKED = [ddpg, sac, ae, ae_separate_ou, ae_picnn, ae_plus_picnn_pendulum, ae_plus, ac_mean, sql,
           sql_pendulum, qt_opt, qt_opt_unimodal_ou, qt_opt_pendulum, picnn, picnn_pendulum, naf,
           naf_pendulum, wire_fitting, wire_fitting_pendulum, greedy_ac, greedy_ac_pendulum,
           optimal_q, optimal_q_pendulum]


@pytest.mark.parametrize("build", STACKED, ids=lambda build: build.__name__)
def test_a_run_gives_the_same_numbers_at_any_position_and_beside_any_runs(build):
    a, b, c = build(1e-3), build(1e-2), build(1e-4)
    first = run_group([([a], 0), ([b], 1), ([c], 2)])
    second = run_group([([c], 5), ([a], 0)])
    alone = run_group([([a], 0)])
    assert curves(first)[0] == curves(second)[1] == curves(alone)[0]
    assert curves(first)[0] != curves(first)[2]   # and the members are different runs


def test_members_differ_by_seed_and_learning_rate_only_where_given():
    same_seed = run_group([([ddpg(1e-3)], 4), ([ddpg(1e-3)], 4)])
    assert curves(same_seed)[0] == curves(same_seed)[1]
    other_seed = run_group([([ddpg(1e-3)], 4), ([ddpg(1e-3)], 5)])
    assert curves(other_seed)[0] != curves(other_seed)[1]


def test_a_diverging_member_ends_as_diverged_and_changes_nothing_for_the_others():
    members = [([ddpg(1e-3)], 0), ([ddpg(1e-3)], 1), ([ddpg(1e-4)], 2)]
    with GroupRun(members) as group:
        with torch.no_grad():
            group.stack.net["actor_out.bias"][1] = math.nan   # member 1's policy outputs NaN
        results = group.train()
    assert results[1][0].diverged and results[1][0].eval_steps == [0]
    undisturbed = run_group([members[0], members[2]])
    assert curves(results)[0] == curves(undisturbed)[0]
    assert curves(results)[2] == curves(undisturbed)[1]
    assert not results[0][0].diverged and results[0][0].eval_steps[-1] == 60


ONE_OF_EACH_AGENT = [ddpg, sac, ae, ae_plus, ac, ac_mean, sql, qt_opt, picnn, naf, wire_fitting,
                     greedy_ac, optimal_q]


@pytest.mark.parametrize("build", ONE_OF_EACH_AGENT, ids=lambda build: build.__name__)
def test_a_member_that_diverges_mid_run_ends_there_and_its_group_goes_on(build):
    """Every network of member 1 turns NaN at step 25 (as a run that diverges): it ends as
    diverged, its slot goes on being computed (a mixture policy's NaN weights must not stop the
    group's sampling), and the others' numbers are those of a group without it."""
    members = [([build(1e-3)], 0), ([build(1e-3)], 1), ([build(1e-4)], 2)]
    with GroupRun(members) as group:
        for run in group.runs:
            run.begin()
        for _ in range(25):
            group.step()
        with torch.no_grad():
            for name in group.stack.trained_stacks:
                stack = getattr(group.stack, name)
                if isinstance(stack, StackedParameters):
                    for tensor in stack.all():
                        tensor[1] = math.nan
        results = group.train()
    assert results[1][0].diverged and results[1][0].eval_steps[-1] <= 30
    assert not results[0][0].diverged and results[0][0].eval_steps[-1] == 60
    undisturbed = run_group([members[0], members[2]])
    assert curves(results)[0] == curves(undisturbed)[0]
    assert curves(results)[2] == curves(undisturbed)[1]


def sample_and_mean(agent):
    def both(lr):
        return [RunConfig.build(agent, "Bimodal", params={"actor_lr": lr, "eval_action": way},
                                protocol=SHORT) for way in ("sample", "mean")]
    return both


def greedy_and_ascent(lr):
    return [ae(lr), ae(lr, ascent_for_eval=True)]


@pytest.mark.parametrize("both", [sample_and_mean("sac"), sample_and_mean("ac"), greedy_and_ascent],
                         ids=["sac sample and mean", "ac sample and mean", "ae greedy and ascent"])
def test_a_runs_two_evaluations_in_one_group_are_each_those_it_gives_alone(both):
    """Runs evaluated two ways (one training, two configurations: a sampled action and the mean;
    the greedy action and gradient ascent after it) beside a run evaluated one way: the stack
    evaluates each way in passes of its own, and every configuration records what it records
    trained alone."""
    members = [(both(1e-3), 0), (both(1e-2)[:1], 1), (both(1e-4), 2)]
    group = run_group(members)
    for (configs, seed), results in zip(members, group):
        for config, result in zip(configs, results):
            assert curves([[result]]) == curves(run_group([([config], seed)]))
    assert group[0][0].eval_means != group[0][1].eval_means   # two ways, two curves


def ae_ascent_for_eval(actor_lr=1e-3):
    """Actor-Expert evaluated by its greedy action improved by gradient ascent on its Q."""
    return ae(actor_lr, ascent_for_eval=True)


def ae_plus_ascent_for_eval_pendulum(actor_lr=1e-3):
    return RunConfig.build("ae_plus", "Pendulum", params={"actor_lr": actor_lr, "ascent_for_eval": True},
                           protocol={"train_steps": 60, "eval_every": 30})


EVALUATED_WITH_DRAWS = [sac, ac, sql, sql_pendulum, qt_opt, qt_opt_pendulum, picnn, picnn_pendulum]
EVALUATED_DETERMINISTICALLY = [ae_ascent_for_eval, ae_plus_ascent_for_eval_pendulum, ac_mean, ddpg]


@pytest.mark.parametrize("build", EVALUATED_WITH_DRAWS + EVALUATED_DETERMINISTICALLY,
                         ids=lambda build: build.__name__)
def test_an_evaluation_in_the_stack_gives_each_members_own_actions_and_draws(build):
    """Each member's evaluation actions through the stack are those its own agent gives (up to
    the batched products' rounding), deterministic ones (gradient ascent after the greedy action
    included) and those with random draws (a sampled action, a search from random starts); with
    draws, the member's evaluation generator moves exactly as its own evaluator's would: the
    draws are the member's own."""
    members = [([build(1e-3)], 0), ([build(1e-2)], 1)]
    with GroupRun(members) as group:
        for run in group.runs:
            run.begin()
        for _ in range(40):   # trained a little, so that the two policies differ
            group.step()
        stack, params = group.stack, [run.evaluations.members[0].params for run in group.runs]
        draws = build in EVALUATED_WITH_DRAWS
        assert all(stack.evaluation_draws(p) == draws for p in params)
        torch.manual_seed(3)
        obs = torch.randn(group.width, 10, group.runs[0].agent.obs_dim)
        generators = [torch.Generator().manual_seed(100 + slot) for slot in range(group.width)]
        with stack.evaluating_with(stack.evaluation_params(params[0])):
            stacked = (stack.sampled_evaluation_actions(obs, generators) if draws
                       else stack.evaluation_actions(obs))
        for i, run in enumerate(group.runs):
            stack.write_policy(i)
            torch.manual_seed(100 + i)
            with run.agent.evaluating_as(params[i]):
                alone = run.agent.evaluation_action(obs[i])
            if draws:
                assert torch.equal(generators[i].get_state(), torch.get_rng_state())
            assert torch.allclose(stacked[i], alone, atol=1e-5)
        assert not torch.allclose(stacked[0], stacked[1], atol=1e-3)


@pytest.mark.parametrize("build", [ddpg, sac, ae_plus, ae_picnn, ac, sql, qt_opt, picnn, naf,
                                   wire_fitting, greedy_ac],
                         ids=lambda build: build.__name__)
def test_a_member_stopped_in_one_group_resumes_bitwise_in_another(build):
    x, y, z = ([build(1e-3)], 0), ([build(1e-2)], 1), ([build(1e-4)], 2)
    uninterrupted = run_group([x, y])
    z_alone = run_group([z])
    saved = [MemoryCheckpoint(), MemoryCheckpoint()]
    calls = iter(range(10_000))
    with GroupRun([y, x]) as first:
        with pytest.raises(RunInterrupted, match="stopped at step 12"):
            first.train(should_stop=lambda: next(calls) >= 12, checkpoints=saved)
    assert saved[1].state["t"] == 12
    # x and y resume, at other positions, beside z starting from step 0: z sits out the updates
    # of steps 33-44 (its buffer holds no batch yet), then all three learn at different Adam
    # steps. Each gives the numbers it gives in any other group.
    with GroupRun([z, x, y], states=[None, saved[1].state, saved[0].state]) as later:
        assert later.steps == "steps 0, 12, 12"
        resumed = later.train()
    assert curves(resumed[1:]) == curves(uninterrupted)
    assert curves(resumed[:1]) == curves(z_alone)
    assert resumed[1][0].resumed_at == [12] and resumed[0][0].resumed_at == []


def test_a_checkpoint_that_cannot_be_restored_starts_its_member_from_step_0():
    x, y = ([ddpg(1e-3)], 0), ([ddpg(1e-2)], 1)
    fresh = run_group([x, y])
    saved = [MemoryCheckpoint(), MemoryCheckpoint()]
    calls = iter(range(10_000))
    with GroupRun([x, y]) as first:
        with pytest.raises(RunInterrupted):
            first.train(should_stop=lambda: next(calls) >= 20, checkpoints=saved)
    # x is handed y's checkpoint: another run's, refused; x starts over, y resumes.
    with GroupRun([x, y], states=[saved[1].state, saved[1].state]) as later:
        assert later.steps == "steps 0, 20"
        assert curves(later.train()) == curves(fresh)


def test_a_members_checkpoint_is_a_single_runs_and_round_trips_exactly():
    members = [([ddpg(1e-3)], 0), ([ddpg(1e-4)], 3)]
    with GroupRun(members) as group:
        stop = iter(range(10_000))
        saved = [MemoryCheckpoint(), MemoryCheckpoint()]
        with pytest.raises(RunInterrupted):
            group.train(should_stop=lambda: next(stop) >= 40, checkpoints=saved)
        stack = group.stack
        # The state loads into a single run of the member's configuration ...
        with Run(members[1][0][0], 3) as single:
            single.load_state_dict(saved[1].state)
            assert single.t == 40
            optimizer_state = single.agent.critic_optimizer.state_dict()["state"]
            assert float(optimizer_state[0]["step"]) == 40 - 32   # one Adam step per update
        # ... and stacking the written-back agents again gives the stack's tensors bit for bit.
        again = StackedParameters([run.agent.net for run in group.runs])
        for name in again.names:
            assert torch.equal(again[name], stack.net[name][:2])


def test_stacked_adam_takes_each_members_own_adam_step():
    torch.manual_seed(0)
    singles = [torch.nn.Linear(5, 3) for _ in range(3)]
    lrs = [1e-3, 1e-2, 3e-4]
    optimizers = [torch.optim.Adam(m.parameters(), lr=lr) for m, lr in zip(singles, lrs)]
    x = torch.randn(3, 7, 5)
    for _ in range(3):   # the last member is 3 Adam steps ahead of the others (a resumed run)
        optimizers[2].zero_grad()
        (singles[2](x[2]) ** 2).mean().backward()
        optimizers[2].step()
    stack = StackedParameters(singles)
    stacked_adam = StackedAdam(stack.all(), optimizers)
    assert stacked_adam.steps.tolist() == [0, 0, 3]
    for _ in range(5):
        losses = [(m(x[i]) ** 2).mean() for i, m in enumerate(singles)]
        for optimizer, loss in zip(optimizers, losses):
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
        stacked_adam.zero_grad()
        out = torch.baddbmm(stack["bias"], x, stack["weight"])
        (out ** 2).mean(dim=(1, 2)).sum().backward()
        stacked_adam.step()
    for i, module in enumerate(singles):
        assert torch.allclose(stack["weight"][i].t(), module.weight, rtol=0, atol=1e-6)
        assert torch.allclose(stack["bias"][i, 0], module.bias, rtol=0, atol=1e-6)
    assert not torch.allclose(stack["weight"][0], stack["weight"][1])
    stacked_adam.write_member(2, optimizers[2])
    assert float(optimizers[2].state[singles[2].weight]["step"]) == 8


def test_only_runs_of_one_kind_share_a_group():
    assert group_kind(ddpg(1e-3)) == group_kind(ddpg(1e-2))         # learning rates are per member
    assert group_kind(ddpg(1e-3)) != group_kind(ddpg(1e-3, tau=0.1))
    with pytest.raises(ValueError, match="one kind"):
        GroupRun([([ddpg()], 0), ([ddpg(steps={"train_steps": 80})], 1)])


def test_a_group_of_ddpg_runs_learns_the_bimodal_bandit():
    """Table A.1's DDPG setting (actor 5e-3, critic 1e-1), 8 seeds, 300 steps: a run that learns
    ends at one of the two peaks (evaluation >= 0.9); single runs of 300 steps do in 6-8 of 8."""
    config = ddpg(5e-3, critic_lr=1e-1, steps={"train_steps": 300})
    results = run_group([([config], seed) for seed in range(8)])
    finals = np.array([r[0].final for r in results])
    assert (finals >= 0.9).sum() >= 6, finals


def test_a_protocols_group_width_runs_a_single_job_as_a_group_of_that_width():
    from aectl.runner import run
    grouped = ddpg(1e-3, steps={**SHORT, "group_width": 8})
    assert grouped.config_id != ddpg(1e-3).config_id          # the engine is part of the config
    assert ddpg(1e-3, steps={**SHORT, "group_width": 0}).config_id == ddpg(1e-3).config_id
    alone = run(grouped, 0)
    inside = run_group([([grouped], 0), ([ddpg(1e-2, steps={**SHORT, "group_width": 8})], 1)])[0][0]
    assert (alone.eval_means, alone.episode_returns) == (inside.eval_means, inside.episode_returns)
    assert (alone.eval_means, alone.episode_returns) != (run(ddpg(1e-3), 0).eval_means,
                                                         run(ddpg(1e-3), 0).episode_returns)


def test_every_agent_of_the_study_has_a_stacked_form():
    from agents.registry import agent_keys
    from agents.stacked import unstackable
    assert len(agent_keys()) == 12 and all(unstackable(key) is None for key in agent_keys())
    assert "does not train 'no_such_agent' yet" in unstackable("no_such_agent")


@pytest.mark.parametrize("outputs", [1, 2, 3, 4, 5, 6, 7, 9, 13, 26, 33, 200])
@pytest.mark.parametrize("rows", [1, 2, 10])
def test_a_stacked_layer_computes_a_members_outputs_alike_at_every_position(outputs, rows):
    """The batched product rounds one member's slice differently by position for some output
    widths at small batches (5 to 7 outputs of one row: a mixture head acting); stacked layers
    are padded to widths where it does not."""
    torch.manual_seed(outputs)
    mine, x = torch.nn.Sequential(torch.nn.Linear(200, outputs)), torch.randn(rows, 200)
    seen = []
    for position in range(8):
        others = [torch.nn.Sequential(torch.nn.Linear(200, outputs)) for _ in range(7)]
        inputs = torch.randn(8, rows, 200)
        inputs[position] = x
        stack = StackedParameters([*others[:position], mine, *others[position:]])
        seen.append(linear(inputs, stack, "0")[position])
    assert seen[0].shape == (rows, outputs)
    assert all(torch.equal(seen[0], y) for y in seen[1:])


def test_a_sweep_trains_in_groups_by_default_and_alone_at_group_width_0():
    from aectl import sweeps
    from aectl.config import RunConfig

    spec = sweeps.load_sweep("bimodal-chapter")
    plan = sweeps.plan_sweep(spec, runs=1, grid_stride=3)
    assert {m.config.protocol.get("group_width") for m in plan.members} == {8}
    assert {m.config.agent for m in plan.members} >= {"ae", "ae_plus", "ddpg", "sac", "picnn", "optimal_q",
                                                      "sql", "qt_opt", "naf", "wire_fitting", "ac"}
    assert plan.scale["group_width"] == 8
    assert sweeps.plan_sweep(spec, runs=1, grid_stride=3, group_width=8).configs.keys() == plan.configs.keys()
    # Width 0: every run alone, with the ids a configuration built without a width has, and no
    # width in the sweep's scale, as every sweep made before groups were the default.
    alone = sweeps.plan_sweep(spec, runs=1, grid_stride=3, group_width=0)
    assert all("group_width" not in m.config.protocol for m in alone.members)
    assert "group_width" not in alone.scale
    member = alone.members[0]
    assert member.config_id == RunConfig.build(member.config.agent, member.config.env, member.config.params,
                                               member.config.env_kwargs, member.config.protocol).config_id
    assert not set(alone.configs) & set(plan.configs)
    wider = sweeps.plan_sweep(spec, runs=1, grid_stride=3, group_width=16)
    assert {m.config.protocol["group_width"] for m in wider.members} == {16}
    for bad in (-1, True, 2.5):
        with pytest.raises(sweeps.SweepError, match="--group-width: must be 0 .every run alone. or a"):
            sweeps.plan_sweep(spec, group_width=bad)


def test_an_experiments_own_group_width_stands_unless_the_sweep_is_given_one(tmp_path):
    from aectl import sweeps

    path = tmp_path / "own.toml"
    path.write_text(GROUPED_SWEEP.replace("group_width = 8", "group_width = 0", 1))
    spec = sweeps.load_sweep(str(path))
    widths = {m.config.agent: m.config.protocol.get("group_width") for m in sweeps.plan_sweep(spec).members}
    assert widths == {"ddpg": None, "sac": 8}
    widths = {m.config.agent: m.config.protocol.get("group_width")
              for m in sweeps.plan_sweep(spec, group_width=4).members}
    assert widths == {"ddpg": 4, "sac": 4}


GROUPED_SWEEP = """
name = "grouped"
runs = 3
[[experiments]]
agent = "ddpg"
env = "Bimodal"
[experiments.params]
actor_lr = [1e-3, 1e-2]
[experiments.protocol]
train_steps = 60
eval_every = 10
group_width = 8

[[experiments]]
agent = "sac"
env = "Bimodal"
runs = 2
[experiments.params]
eval_action = ["sample", "mean"]
[experiments.protocol]
train_steps = 60
eval_every = 10
group_width = 8
"""


def grouped_sweep(tmp_path, url):
    from aectl import sweeps
    from aectl.db import make_engine

    path = tmp_path / "grouped.toml"
    path.write_text(GROUPED_SWEEP)
    sweeps.create_sweep(make_engine(url), sweeps.plan_sweep(sweeps.load_sweep(str(path))))


def work(url, stop=None):
    from aectl import worker

    tally, lines = worker.Tally(), []
    worker.work_loop(worker.WorkerOptions(url=url, lease_s=60.0), stop or worker.StopRequest(),
                     worker.JobSlots(None), tally, lines.append)
    return tally.as_dict(), lines


def recorded_runs(url):
    """(config, seed) -> the recorded curve and episode returns of every finished job."""
    import json

    from sqlalchemy import create_engine, select

    from aectl.db import Config, Evaluation, Job, Result, unpack

    engine = create_engine(url)
    with engine.connect() as conn:
        specs = dict(conn.execute(select(Config.id, Config.spec)).all())
        returns = {(c, s): unpack(r, "f8").tolist() for c, s, r in conn.execute(
            select(Job.config_id, Job.seed, Result.episode_returns).join(Result, Result.job_id == Job.id))}
        curves: dict = {}
        for c, s, mean in conn.execute(select(Job.config_id, Job.seed, Evaluation.mean)
                                       .join(Evaluation, Evaluation.job_id == Job.id)
                                       .order_by(Job.config_id, Job.seed, Evaluation.idx)):
            curves.setdefault((c, s), []).append(mean)
    engine.dispose()
    return {key: (RunConfig(**json.loads(specs[key[0]])), curves[key], returns[key]) for key in returns}


def stop_after(polls):
    """A worker's stop request that asks it to stop after ``polls`` polls (or on a signal)."""
    from aectl import worker

    class StopAfter(worker.StopRequest):
        def __call__(self):
            nonlocal polls
            polls -= 1
            return polls < 0 or super().__call__()

    return StopAfter()


def assert_each_run_gives_its_numbers_alone(url):
    """Every finished job's recorded curve and episode returns are its run's alone (a group of one,
    idle members beside it), whichever group trained it."""
    from aectl.runner import run

    for (_, seed), (config, curve, returns) in recorded_runs(url).items():
        alone = run(config, seed)
        assert (curve, returns) == (alone.eval_means, alone.episode_returns), (config.agent, seed)


def test_the_worker_trains_runs_of_one_kind_in_groups_with_the_numbers_of_each_run_alone(tmp_path, url):
    grouped_sweep(tmp_path, url)
    outcomes, lines = work(url)
    assert outcomes["done"] == 10
    groups = [line for line in lines if "in a group" in line]
    assert groups, lines                            # DDPG's six runs and SAC's two pairs, in groups
    assert len(recorded_runs(url)) == 10
    assert_each_run_gives_its_numbers_alone(url)


def test_a_group_stopped_by_a_signal_is_released_whole_and_each_run_resumes_bitwise(tmp_path):
    from aectl.checkpoint import CheckpointStore

    url = f"sqlite:///{tmp_path / 'stopped.db'}"
    grouped_sweep(tmp_path, url)

    outcomes, lines = work(url, stop_after(40))
    assert outcomes["released"] >= 2 and outcomes["done"] == 0, lines
    store = CheckpointStore.for_database(url)
    assert any(store.path(job_id).exists() for job_id in range(1, 11))
    outcomes, lines = work(url)
    assert outcomes["done"] == 10
    assert any("resumed from step" in line for line in lines), lines
    assert_each_run_gives_its_numbers_alone(url)


def test_runs_resumed_by_the_worker_share_a_group_with_runs_that_start_and_keep_their_numbers(tmp_path):
    from aectl import sweeps
    from aectl.db import make_engine

    url = f"sqlite:///{tmp_path / 'mixed.db'}"
    grouped_sweep(tmp_path, url)

    stopped, _ = work(url, stop_after(40))            # the first group stops near step 40
    assert stopped["released"] >= 2 and stopped["done"] == 0
    # One more seed of every setting (another sweep): new runs of each kind, to start beside the
    # resumed ones.
    more = tmp_path / "more.toml"
    more.write_text(GROUPED_SWEEP.replace('name = "grouped"\nruns = 3', 'name = "more"\nruns = 4')
                    .replace("runs = 2", "runs = 3"))
    sweeps.create_sweep(make_engine(url), sweeps.plan_sweep(sweeps.load_sweep(str(more))))
    outcomes, lines = work(url)
    assert outcomes["done"] == 14

    def group_of(line):
        return {int(job) for job in re.findall(r"\d+", line.partition("in a group with job ")[2])}

    mixed = [line for line in lines if "resumed from step" in line and group_of(line) & {11, 12, 13, 14}]
    assert len(mixed) == stopped["released"], lines   # every resumed job, beside a new run
    assert_each_run_gives_its_numbers_alone(url)


def _pendulum(agent, **params):
    return RunConfig.build(agent, "Pendulum", params=params, protocol={"train_steps": 60, "eval_every": 30})


def _naf_q(stack, obs, actions):
    mu, v, lower = stack.forward(stack.net, obs)
    return v + advantage(actions, mu, lower)


def _wire_fitting_q(stack, obs, actions):
    return interpolate(*stack.wires(stack.net, obs), torch.sigmoid(stack.net["smoothing_logits"]), actions)


# For each agent, Q at states [S, B, obs] and actions [S, B, D] from the stack, and from a member's
# own network at its slice.
STACKED_AND_SINGLE_Q = {
    "qt_opt": (lambda stack, obs, a: stack.q_of_actions(stack.q, obs)(a),
               lambda agent, obs, a: agent.q(obs, a)),
    "naf": (_naf_q, lambda agent, obs, a: agent.net.q(obs, a)),
    "wire_fitting": (_wire_fitting_q, lambda agent, obs, a: agent.net(obs, a)),
    "picnn": (lambda stack, obs, a: stack.q_value(stack.q, obs, a), lambda agent, obs, a: agent.q(obs, a)),
    "optimal_q": (lambda stack, obs, a: stack.q_of_actions(stack.q, obs)(a),
                  lambda agent, obs, a: agent.q(obs, a)),
    "ae": (lambda stack, obs, a: stack.q_of_actions(stack.net, obs, stack.expert_features(stack.net, obs))(a),
           lambda agent, obs, a: agent.net.q(obs, a)),
}


@pytest.mark.parametrize("agent, params", [("qt_opt", {}), ("naf", {}), ("wire_fitting", {}), ("picnn", {}),
                                           ("optimal_q", {}),
                                           ("ae", {"expert": "picnn"}),
                                           ("ae", {"expert": "picnn", "architecture": "separate"})])
def test_the_stacked_network_computes_each_members_own_q(agent, params):
    members = [([_pendulum(agent, expert_lr=lr, **params)], seed)
               for seed, lr in enumerate((1e-2, 1e-3, 1e-4))]
    torch.manual_seed(1)
    obs, actions = torch.randn(8, 5, 3), torch.rand(8, 5, 1) * 4 - 2
    stacked_q, single_q = STACKED_AND_SINGLE_Q[agent]
    with GroupRun(members) as group:
        with torch.no_grad():
            together = stacked_q(group.stack, obs, actions)
            alone = [single_q(run.agent, obs[i], actions[i]) for i, run in enumerate(group.runs)]
    assert together.shape == (8, 5)
    for i, q in enumerate(alone):
        assert torch.allclose(together[i], q, rtol=1e-5, atol=1e-6), (i, together[i], q)
    assert not torch.allclose(alone[0], alone[1])   # members are different networks


def test_a_stacked_picnn_expert_stays_concave_in_the_action():
    """After training, every member's non-negative PICNN weights are >= 0, as its single run keeps them."""
    members = [([_pendulum("ae", expert="picnn", expert_lr=0.05)], seed) for seed in range(2)]
    with GroupRun(members) as group:
        group.train()
        for i, run in enumerate(group.runs):
            group.stack.write_back(i)
            expert = run.agent.net.expert
            assert (expert.z1.weight >= 0).all() and (expert.z2.weight >= 0).all()
            assert (expert.z1.weight == 0).any()   # the clipping acted: the step alone made some negative


def test_the_stacked_bundle_search_finds_each_members_own_maximiser():
    """From the same starts, up to the rounding of the bundle steps (about 6e-6 here)."""
    members = [([_pendulum("picnn", expert_lr=lr)], seed) for seed, lr in enumerate((1e-2, 1e-3))]
    torch.manual_seed(3)
    obs = torch.randn(8, 5, 3)
    with GroupRun(members) as group:
        starts = [torch.Generator().manual_seed(7) for _ in range(8)]
        together = group.stack.argmax(group.stack.q, obs, starts)
        for i, run in enumerate(group.runs):
            torch.manual_seed(7)   # the single run starts from torch's generator
            alone = run.agent.q.argmax(obs[i], run.agent.params.bundle_iters)
            assert torch.allclose(together[i], alone, rtol=0, atol=1e-4), (together[i], alone)


def test_the_heartbeat_records_each_group_members_own_step():
    from types import SimpleNamespace

    from aectl.worker import Heartbeat

    jobs = [SimpleNamespace(id=job_id) for job_id in (4, 5, 9)]
    heartbeat = Heartbeat(None, jobs, 60.0, None)
    heartbeat.reporter(jobs[:2])(35, 60)    # a run resumed at step 35 and its evaluation variant
    heartbeat.reporter(jobs[2:])(1, 60)     # a run that started beside it
    assert heartbeat.steps == {4: 35, 5: 35, 9: 1}
    heartbeat.report(40, 60)                # a run that serves every job
    assert heartbeat.steps == {4: 40, 5: 40, 9: 40}
