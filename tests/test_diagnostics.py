"""Training diagnostics: recorded only when asked, never moving training, stored whole with the result.

The claims under test: a run that records diagnostics trains and evaluates bit for bit as one that
does not, for every agent; each agent reports exactly the names it declares, with values that
mean what their names say; a configuration without diagnostics keeps its id; the worker writes
them in the transaction that finishes the job (for every job of a shared training), a resumed
run keeps those recorded before its checkpoint, and a retry of a diverged run removes them.
"""

from __future__ import annotations

import copy
import dataclasses
import json
import math

import numpy as np
import pytest
import torch
from sqlalchemy import create_engine, select
from sqlalchemy.exc import IntegrityError

from aectl import queue, sweeps
from aectl.checkpoint import CheckpointStore
from aectl.config import PROTOCOL_DEFAULTS, ConfigError, RunConfig
from aectl.db import Diagnostic, Evaluation, Job, Result, make_engine
from aectl.runner import Run, run, run_together
from agents.diagnostics import DESCRIPTIONS
from agents.registry import agent_keys, get_agent
from agents.replay import ReplayBuffer
from test_checkpoint import assert_same_state, resumed, uninterrupted

BIMODAL = {"train_steps": 50, "eval_every": 25, "eval_episodes": 2}
EVERY = 4


def with_diagnostics(config: RunConfig, every: int = EVERY) -> RunConfig:
    return RunConfig.build(config.agent, config.env, config.params, config.env_kwargs,
                           {**config.protocol, "diagnostics_every": every}, config.env_id)


def trained(config: RunConfig, seed: int):
    with Run(config, seed) as one:
        result = one.train()
        return result, one.agent.state_dict()


RUNS = [(key, "Bimodal", {}, BIMODAL) for key in agent_keys()] + [
    ("ae", "Bimodal", {"architecture": "separate", "expert": "picnn", "uniform_fraction": 0.2,
                       "ascent_for_target": True}, BIMODAL),
    ("ae", "Pendulum", {}, {"train_steps": 120, "eval_every": 60, "eval_episodes": 1}),
    ("sac", "Pendulum", {}, {"train_steps": 120, "eval_every": 60, "eval_episodes": 1}),
    ("ddpg", "Pendulum", {}, {"train_steps": 120, "eval_every": 60, "eval_episodes": 1}),
]


@pytest.mark.parametrize("agent, env, params, protocol", RUNS)
def test_recording_diagnostics_changes_no_training_number(agent, env, params, protocol):
    plain = RunConfig.build(agent, env, params, protocol=protocol)
    (result, state), (diagnosed, diagnosed_state) = trained(plain, 3), trained(with_diagnostics(plain), 3)
    assert diagnosed.eval_steps == result.eval_steps
    assert diagnosed.eval_means == result.eval_means            # exact equality, bit for bit
    assert diagnosed.eval_stds == result.eval_stds
    assert diagnosed.episode_returns == result.episode_returns
    assert diagnosed.diverged == result.diverged
    assert_same_state(state, diagnosed_state, "agent")           # weights, optimisers, generators
    assert result.diagnostics == []
    # Every EVERY-th step once updates begin (the buffer holds more than one batch), every name the
    # agent declares once at each of those steps, and nothing else.
    first_update = plain.protocol["batch_size"] + 1
    steps = [t for t in range(first_update, plain.protocol["train_steps"] + 1) if t % EVERY == 0]
    by_step: dict[int, list[str]] = {}
    for step, name, value in diagnosed.diagnostics:
        by_step.setdefault(step, []).append(name)
        assert isinstance(value, float) and math.isfinite(value), (step, name, value)
    assert list(by_step) == steps
    names = get_agent(agent).diagnostic_names
    assert all(sorted(recorded) == sorted(names) for recorded in by_step.values()), by_step


def test_every_agent_declares_known_diagnostics_with_a_loss_among_them():
    for key in agent_keys():
        names = get_agent(key).diagnostic_names
        assert names and set(names) <= set(DESCRIPTIONS), key
        assert "q_loss" in names and "q_mean" in names, key
    ccem = {key for key in agent_keys() if "elite_q" in get_agent(key).diagnostic_names}
    assert {"ae", "ae_plus", "greedy_ac"} <= ccem


def agent_with_batch(key: str, seed: int = 0, steps: int = 64):
    """An agent of ``key`` on Bimodal and a replay batch of random transitions."""
    config = RunConfig.build(key, "Bimodal")
    torch.manual_seed(seed)
    with Run(config, seed) as one:
        agent, env = one.agent, one.env
        buffer = ReplayBuffer(steps, agent.obs_dim, agent.action_dim, np.random.default_rng(seed))
        obs, _ = env.reset(seed=seed)
        for _ in range(steps):
            action = env.action_space.sample()
            next_obs, reward, terminated, truncated, _ = env.step(action)
            buffer.add(obs, action, reward, next_obs, terminated)
            obs = env.reset()[0] if terminated or truncated else next_obs
        return agent, buffer.sample(32)


def test_the_values_are_what_their_names_say():
    # NAF has one loss: the update returns it, and q_mean is the mean of Q(s, a) before the step.
    agent, batch = agent_with_batch("naf")
    before = copy.deepcopy(agent.net)
    with torch.no_grad():
        expected_q = before.q(batch.obs, batch.actions).double().mean().item()
    with agent.recording_diagnostics() as noted:
        loss = agent.update(batch)
    assert noted["q_loss"] == pytest.approx(loss, rel=1e-6)
    assert noted["q_mean"] == pytest.approx(expected_q, rel=1e-6)
    # CCEM keeps the top quantile of its samples by Q: the elites' mean value is at least the samples'.
    for key in ("ae", "greedy_ac"):
        agent, batch = agent_with_batch(key, seed=1)
        with agent.recording_diagnostics() as noted:
            agent.update(batch)
        assert noted["elite_q"] > noted["sample_q"], key
        assert noted["actor_std"] > 0
    # SAC's entropy estimate is minus the mean log-density of the actions its update samples first.
    agent, batch = agent_with_batch("sac", seed=2)
    generator = torch.get_rng_state()
    with torch.no_grad():
        _, log_prob = copy.deepcopy(agent.policy).rsample(batch.obs)
    torch.set_rng_state(generator)
    with agent.recording_diagnostics() as noted:
        agent.update(batch)
    assert noted["entropy"] == pytest.approx(-log_prob.double().mean().item(), rel=1e-6)


def test_noting_outside_a_recorded_update_does_nothing_and_unknown_names_are_refused():
    agent, batch = agent_with_batch("ddpg")
    agent.note(q_loss=float("nan"), not_a_diagnostic=1.0)       # not recording: ignored, even a bad name
    assert not agent.recording
    with agent.recording_diagnostics() as noted:
        assert agent.recording
        with pytest.raises(ValueError, match="'entropy' is not among its diagnostic_names"):
            agent.note(entropy=1.0)
    assert noted == {} and not agent.recording


# -- where the switch lives: the protocol, out of the identity when off ----------------------------
def test_a_config_without_diagnostics_keeps_its_id():
    plain = RunConfig.build("ae", "Bimodal", {"actor_lr": 1e-3})
    off = RunConfig.build("ae", "Bimodal", {"actor_lr": 1e-3}, protocol={"diagnostics_every": 0})
    on = RunConfig.build("ae", "Bimodal", {"actor_lr": 1e-3}, protocol={"diagnostics_every": 10})
    assert "diagnostics_every" not in plain.canonical_json()
    assert off == plain and off.config_id == plain.config_id
    assert on.config_id != plain.config_id and on.protocol["diagnostics_every"] == 10
    # The protocol holds what it held before diagnostics existed, so the canonical JSON, and the id, too.
    assert set(plain.protocol) == set(PROTOCOL_DEFAULTS)


@pytest.mark.parametrize("value", [-1, 2.5, True, "10"])
def test_a_bad_diagnostics_interval_is_one_clear_error(value):
    with pytest.raises(ConfigError, match="diagnostics_every must be a non-negative integer"):
        RunConfig.build("ae", "Bimodal", protocol={"diagnostics_every": value})


def test_sweep_create_option_makes_configs_that_record_and_says_so_in_the_scale(tmp_path):
    plan = sweeps.plan_sweep(sweeps.load_sweep("bimodal-ae"), runs=1, grid_stride=3, diagnostics_every=25)
    plain = sweeps.plan_sweep(sweeps.load_sweep("bimodal-ae"), runs=1, grid_stride=3)
    assert plan.scale == {"runs": 1, "grid_stride": 3, "diagnostics_every": 25, "group_width": 8}
    assert all(member.config.protocol["diagnostics_every"] == 25 for member in plan.members)
    assert {m.config_id for m in plan.members}.isdisjoint({m.config_id for m in plain.members})
    with pytest.raises(sweeps.SweepError, match="--diagnostics-every: must be a positive integer"):
        sweeps.plan_sweep(sweeps.load_sweep("bimodal-ae"), diagnostics_every=0)


# -- storage ---------------------------------------------------------------------------------------
SWEEP = """
name = "diag"
runs = 2

[[experiments]]
label = "SAC"
agent = "sac"
env = "Bimodal"

[experiments.params]
eval_action = ["sample", "mean"]

[experiments.protocol]
train_steps = 60
eval_every = 20
diagnostics_every = 10
"""


def stored_diagnostics(url: str) -> dict:
    engine = create_engine(url)
    with engine.connect() as conn:
        rows = conn.execute(select(Job.config_id, Job.seed, Diagnostic.step, Diagnostic.name,
                                   Diagnostic.value)
                            .join(Diagnostic, Diagnostic.job_id == Job.id)
                            .order_by(Job.config_id, Job.seed, Diagnostic.step, Diagnostic.name)).all()
    engine.dispose()
    found: dict = {}
    for config_id, seed, step, name, value in rows:
        found.setdefault((config_id, seed), []).append((step, name, value))
    return found


def test_the_worker_stores_what_the_run_recorded_for_each_job_of_a_shared_training(url, tmp_path):
    from aectl import worker

    path = tmp_path / "diag.toml"
    path.write_text(SWEEP)
    plan = sweeps.plan_sweep(sweeps.load_sweep(str(path)))
    sweeps.create_sweep(make_engine(url), plan)
    lines: list[str] = []
    worker.work_loop(worker.WorkerOptions(url=url, lease_s=60.0), worker.StopRequest(), worker.JobSlots(None),
                     worker.Tally(), lines.append)
    assert sum("trained with job" in line for line in lines) == 4          # two pairs, both halves
    stored = stored_diagnostics(url)
    assert len(stored) == 4
    for member in plan.members:
        for seed in range(2):
            alone = run(member.config, seed)         # a run of its own records the same values
            assert stored[(member.config_id, seed)] == sorted((step, name, value)
                                                              for step, name, value in alone.diagnostics)


def claimed_job(url: str, tmp_path) -> tuple:
    path = tmp_path / "diag.toml"
    path.write_text(SWEEP.replace("runs = 2", "runs = 1").replace('["sample", "mean"]', '"mean"'))
    engine = make_engine(url)
    sweeps.create_sweep(engine, sweeps.plan_sweep(sweeps.load_sweep(str(path))))
    job = queue.claim(engine, "tester", 60.0)
    return engine, job, run(RunConfig(**json.loads(job.spec)), job.seed)


def test_a_result_and_its_diagnostics_are_written_whole_or_not_at_all(url, tmp_path):
    engine, job, result = claimed_job(url, tmp_path)
    broken = dataclasses.replace(result,
                                 diagnostics=result.diagnostics + result.diagnostics[:1])  # a duplicate key
    with pytest.raises(IntegrityError):
        queue.finish(engine, job, broken)
    with engine.connect() as conn:
        assert conn.execute(select(Job.state).where(Job.id == job.id)).scalar_one() == "running"
        for model in (Result, Evaluation, Diagnostic):
            assert conn.execute(select(model.job_id)).first() is None, model.__tablename__
    assert queue.finish(engine, job, result)
    assert len(stored_diagnostics(url)[(job.config_id, job.seed)]) == len(result.diagnostics) > 0
    engine.dispose()


def test_a_retried_diverged_run_loses_its_diagnostics_and_can_record_them_again(url, tmp_path):
    engine, job, result = claimed_job(url, tmp_path)
    assert queue.finish(engine, job, dataclasses.replace(result, diverged=True))
    assert queue.requeue(engine, failed=False, diverged=True).diverged == 1
    assert stored_diagnostics(url) == {}
    again = queue.claim(engine, "tester", 60.0)
    assert queue.finish(engine, again, result)                     # no leftover row blocks it
    assert len(stored_diagnostics(url)[(job.config_id, job.seed)]) == len(result.diagnostics)
    engine.dispose()


def test_deleting_a_job_deletes_its_diagnostics(tmp_path):
    url = f"sqlite:///{tmp_path / 'cascade.db'}"
    engine, job, result = claimed_job(url, tmp_path)
    assert queue.finish(engine, job, result)
    with engine.begin() as conn:
        conn.execute(Result.__table__.delete())
        conn.execute(Evaluation.__table__.delete())
        conn.execute(Job.__table__.delete())
    assert stored_diagnostics(url) == {}
    engine.dispose()


# -- shared training and checkpoints ---------------------------------------------------------------
def test_each_variant_of_a_shared_training_gets_the_runs_diagnostics():
    config = with_diagnostics(RunConfig.build("ac", "Bimodal", {"eval_action": "sample"}, protocol=BIMODAL))
    (variant,) = config.evaluation_variants()
    together = run_together([config, variant], 5)
    alone = [run(config, 5), run(variant, 5)]
    assert together[0].diagnostics == together[1].diagnostics == alone[0].diagnostics == alone[1].diagnostics
    assert together[0].diagnostics


def test_a_resumed_run_keeps_the_diagnostics_recorded_before_its_checkpoint(tmp_path):
    config = with_diagnostics(RunConfig.build("ae", "Bimodal", protocol={**BIMODAL, "train_steps": 90}),
                              every=5)
    reference = uninterrupted(config, 2)
    again = resumed(config, 2, CheckpointStore(tmp_path).job(1, every_s=None), [41, 67])
    assert again[0].resumed_at == [41, 67]
    assert again[0].diagnostics == reference[0].diagnostics
    assert {step for step, _, _ in reference[0].diagnostics} == set(range(35, 91, 5))
