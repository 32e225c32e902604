"""Sweep files: expansion, identity, idempotent creation, extension, and clean errors that write nothing."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from types import SimpleNamespace

import pytest
from sqlalchemy import select

from aectl import queue, sweeps
from aectl.db import Config, Evaluation, Job, Result, Sweep, SweepMember, make_engine
from aectl.sweeps import SweepError

SMALL = """
name = "small"
runs = 2

[[experiments]]
agent = "ae"
env = "Bimodal"

[experiments.params]
actor_lr = {actor_lr}
expert_lr = 1e-2

[experiments.protocol]
train_steps = 60
eval_every = 20
"""


def write(tmp_path, text: str, name: str = "sweep.toml"):
    path = tmp_path / name
    path.write_text(textwrap.dedent(text))
    return path


def small(tmp_path, actor_lr="[1e-3, 1e-2]", runs: int = 2, name: str = "sweep.toml"):
    return write(tmp_path, SMALL.format(actor_lr=actor_lr).replace("runs = 2", f"runs = {runs}"), name)


def dump(engine) -> dict:
    """Every row of every table, to show that something wrote nothing."""
    tables = {}
    with engine.connect() as conn:
        for model in (Sweep, Config, SweepMember, Job, Result, Evaluation):
            tables[model.__tablename__] = sorted(map(tuple, conn.execute(select(model.__table__))), key=repr)
    return tables


def finish_one(engine, diverged: bool = False) -> queue.ClaimedJob:
    job = queue.claim(engine, "test", 60)
    result = SimpleNamespace(score=1.0, last_half=1.0, final=1.0, diverged=diverged, eval_steps=[0],
                             eval_means=[1.0], eval_stds=[0.0], episode_returns=[], episode_lengths=[],
                             steps=1, wall_time=1.0, steps_per_s=1.0)
    assert queue.finish(engine, job, result, {})
    return job


# -- expansion -----------------------------------------------------------------------------------
def test_presets_expand_to_the_study_grid():
    ae = sweeps.plan_sweep(sweeps.load_sweep("bimodal-ae"))
    plus = sweeps.plan_sweep(sweeps.load_sweep("bimodal-ae-plus"))
    study = sweeps.plan_sweep(sweeps.load_sweep("bimodal-ae-study"))
    assert (len(ae.configs), len(ae.job_keys())) == (49, 49 * 30)
    assert (len(plus.configs), len(plus.job_keys())) == (49, 49 * 30)
    assert set(study.configs) == set(ae.configs) | set(plus.configs)   # the study shares every config
    assert len(study.job_keys()) == 2 * 49 * 30
    lrs = {(c.params["actor_lr"], c.params["expert_lr"]) for c in ae.configs.values()}
    assert len(lrs) == 49 and (5e-3, 5e-2) in lrs                     # Table A.1's best is in the grid
    assert {c.params["num_samples"] for c in plus.configs.values()} == {10}
    assert {m.label for m in study.members} == {"Actor-Expert", "Actor-Expert+"}
    assert set(sweeps.preset_names()) >= {"bimodal-ae", "bimodal-ae-plus", "bimodal-ae-study"}


def test_every_list_is_swept_as_a_cartesian_product(tmp_path):
    path = write(tmp_path, """
        runs = 3
        [[experiments]]
        agent = "ae"
        env = "Pendulum"
        [experiments.params]
        actor_lr = [1e-4, 1e-3, 1e-2]
        num_components = [1, 2]
        [experiments.env_kwargs]
        g = [9.8, 10.0]
        [[experiments]]
        agent = "ae_plus"
        env = "Bimodal"
        runs = 1
    """)
    plan = sweeps.plan_sweep(sweeps.load_sweep(path))
    assert [(g["agent"], g["configs"], g["runs"], g["jobs"]) for g in plan.groups()] == [
        ("ae", 12, 3, 36), ("ae_plus", 1, 1, 1)]
    grid = {(c.params["actor_lr"], c.params["num_components"], c.env_kwargs["g"])
            for c in plan.configs.values() if c.agent == "ae"}
    assert len(grid) == 12
    assert sweeps.expand_grid({"a": [1, 2], "b": "x", "c": [3, 4]}) == [
        {"a": 1, "b": "x", "c": 3}, {"a": 1, "b": "x", "c": 4},
        {"a": 2, "b": "x", "c": 3}, {"a": 2, "b": "x", "c": 4}]
    assert plan.name == "sweep"                                       # the file's stem by default


def test_scale_overrides_make_new_configs(tmp_path):
    spec = sweeps.load_sweep(small(tmp_path))
    full = sweeps.plan_sweep(spec)
    scaled = sweeps.plan_sweep(spec, runs=3, train_steps=40, name="quick")
    assert {c.protocol["train_steps"] for c in scaled.configs.values()} == {40}
    assert {m.runs for m in scaled.members} == {3} and len(scaled.job_keys()) == 6
    assert not set(scaled.configs) & set(full.configs)
    assert (scaled.name, scaled.scale) == ("quick", {"runs": 3, "train_steps": 40, "group_width": 8})


def test_grid_stride_keeps_every_kth_value_of_each_swept_list():
    full = sweeps.plan_sweep(sweeps.load_sweep("bimodal-ae"))
    coarse = sweeps.plan_sweep(sweeps.load_sweep("bimodal-ae"), grid_stride=2, runs=2)
    lrs = {(c.params["actor_lr"], c.params["expert_lr"]) for c in coarse.configs.values()}
    assert lrs == {(a, e) for a in (1e-5, 1e-4, 1e-3, 1e-2) for e in (1e-3, 1e-2, 1e-1, 1.0)}
    assert set(coarse.configs) < set(full.configs)                   # the same configs, fewer of them
    assert {c.params["num_samples"] for c in coarse.configs.values()} == {30}   # scalars untouched
    assert coarse.scale == {"grid_stride": 2, "runs": 2, "group_width": 8}
    assert len(coarse.job_keys()) == 16 * 2
    assert sweeps.coarsen({"a": [1, 2, 3, 4, 5], "b": 7, "c": [1]}, 3) == {"a": [1, 4], "b": 7, "c": [1]}
    # A stride of 1 is the grid as defined: same configs, and not a different scale.
    same = sweeps.plan_sweep(sweeps.load_sweep("bimodal-ae"), grid_stride=1)
    assert set(same.configs) == set(full.configs) and same.scale == {"group_width": 8}
    with pytest.raises(SweepError, match="--grid-stride: must be a positive integer"):
        sweeps.plan_sweep(sweeps.load_sweep("bimodal-ae"), grid_stride=0)


def test_a_chapter_preset_includes_its_chapters_presets():
    chapter = sweeps.plan_sweep(sweeps.load_sweep("bimodal-chapter"))
    parts = [sweeps.plan_sweep(sweeps.load_sweep(name)) for name in chapter.spec.document["include"]]
    assert set(chapter.configs) == set().union(*(part.configs for part in parts))
    assert {c.env for c in chapter.configs.values()} == {"Bimodal"}
    assert len(chapter.job_keys()) == 35_700


# -- identity ------------------------------------------------------------------------------------
def test_config_ids_are_stable_across_processes_and_spellings(tmp_path):
    path = small(tmp_path)
    here = sorted(sweeps.plan_sweep(sweeps.load_sweep(path)).configs)
    code = ("import json, sys; from aectl import sweeps; "
            "print(json.dumps(sorted(sweeps.plan_sweep(sweeps.load_sweep(sys.argv[1])).configs)))")
    env = {**os.environ, "PYTHONHASHSEED": "12345"}
    there = json.loads(subprocess.run([sys.executable, "-c", code, str(path)], env=env, check=True,
                                      capture_output=True, text=True).stdout)
    assert there == here and len(here) == 2
    # Another spelling of the same experiments: explicit defaults, ints for floats, keys reordered.
    respelled = write(tmp_path, """
        name = "other"
        runs = 2
        [[experiments]]
        env = "Bimodal"
        agent = "ae"
        [experiments.protocol]
        eval_every = 20
        train_steps = 60
        eval_episodes = 10
        [experiments.params]
        expert_lr = 0.01
        actor_lr = [0.01, 0.001]
        num_samples = 30
        gamma = 0.99
    """, "respelled.toml")
    assert sorted(sweeps.plan_sweep(sweeps.load_sweep(respelled)).configs) == here


# -- creating ------------------------------------------------------------------------------------
def test_creating_twice_adds_nothing(tmp_path, sqlite_url):
    engine = make_engine(sqlite_url)
    first = sweeps.create_sweep(engine, sweeps.load_sweep(small(tmp_path)))
    assert (first.created, first.configs, first.new_configs, first.jobs, first.new_jobs) == (True, 2, 2, 4, 4)
    before = dump(engine)
    again = sweeps.create_sweep(engine, sweeps.load_sweep(small(tmp_path)))
    assert (again.created, again.new_configs, again.new_jobs, again.new_members) == (False, 0, 0, 0)
    assert dump(engine) == before
    assert len(before["jobs"]) == 4 and len(before["sweep_members"]) == 2


def test_extending_grid_or_runs_adds_only_the_new_jobs(tmp_path, sqlite_url):
    engine = make_engine(sqlite_url)
    sweeps.create_sweep(engine, sweeps.load_sweep(small(tmp_path)))
    done = finish_one(engine)
    with engine.connect() as conn:
        old_jobs = {(r.config_id, r.seed): r.id
                    for r in conn.execute(select(Job.id, Job.config_id, Job.seed))}

    bigger = small(tmp_path, actor_lr="[1e-3, 1e-2, 1e-1]", runs=3)
    preview = sweeps.preview_sweep(engine, sweeps.plan_sweep(sweeps.load_sweep(bigger)))
    summary = sweeps.create_sweep(engine, sweeps.load_sweep(bigger))
    assert (summary.jobs, summary.new_jobs, summary.new_configs, summary.new_members) == (9, 5, 1, 1)
    assert (preview.jobs, preview.new_jobs, preview.new_configs) == (9, 5, 1)
    with engine.connect() as conn:
        jobs = {(r.config_id, r.seed): (r.id, r.state) for r in
                conn.execute(select(Job.id, Job.config_id, Job.seed, Job.state))}
        runs = set(conn.execute(select(SweepMember.runs)).scalars())
    assert len(jobs) == 9 and runs == {3}
    assert all(jobs[key][0] == job_id for key, job_id in old_jobs.items())   # old jobs untouched
    assert jobs[(done.config_id, done.seed)][1] == "done"
    # Fewer runs later never removes jobs.
    sweeps.create_sweep(engine, sweeps.load_sweep(small(tmp_path)))
    assert sum(g["jobs"] for g in queue.group_counts(engine, "small")) == 9


def test_a_config_in_two_sweeps_shares_its_jobs(tmp_path, sqlite_url):
    engine = make_engine(sqlite_url)
    sweeps.create_sweep(engine, sweeps.load_sweep(small(tmp_path)))
    finish_one(engine, diverged=True)
    other = sweeps.create_sweep(engine, sweeps.load_sweep(small(tmp_path, actor_lr="1e-3")), name="subset")
    assert (other.jobs, other.new_jobs, other.new_configs) == (2, 0, 0)
    listed = {s["name"]: s for s in sweeps.list_sweeps(engine)}
    assert (listed["small"]["jobs"], listed["subset"]["jobs"]) == (4, 2)
    assert listed["small"]["done"] == 1 and listed["small"]["diverged"] == 1
    shown = sweeps.show_sweep(engine, "small")
    counts = ("configs", "jobs", "pending", "done", "diverged")
    assert tuple(shown[k] for k in counts) == (2, 4, 3, 1, 1)
    assert shown["agents"] == ["ae"] and shown["envs"] == ["Bimodal"] and shown["labels"] == ["Actor-Expert"]
    assert shown["groups"][0]["swept"] == {"actor_lr": 2}


def test_a_coarse_sweep_records_its_scale_and_shares_the_full_grids_jobs(sqlite_url):
    engine = make_engine(sqlite_url)
    coarse = sweeps.create_sweep(engine, sweeps.load_sweep("bimodal-ae"), runs=1, grid_stride=2,
                                 name="ae-coarse")
    full = sweeps.create_sweep(engine, sweeps.load_sweep("bimodal-ae"), runs=1, name="ae-full")
    assert (coarse.jobs, full.jobs, full.new_jobs) == (16, 49, 33)   # the 16 coarse jobs are the full grid's
    assert sweeps.show_sweep(engine, "ae-coarse")["scale"] == {"grid_stride": 2, "runs": 1, "group_width": 8}
    with pytest.raises(SweepError, match="exists with scale grid_stride=2, group_width=8, runs=1, not"):
        sweeps.create_sweep(engine, sweeps.load_sweep("bimodal-ae"), runs=1, name="ae-coarse")


def test_existing_sweep_with_another_scale_is_refused(tmp_path, sqlite_url):
    engine = make_engine(sqlite_url)
    sweeps.create_sweep(engine, sweeps.load_sweep(small(tmp_path)))
    before = dump(engine)
    with pytest.raises(SweepError, match="already exists with scale.*--name"):
        sweeps.create_sweep(engine, sweeps.load_sweep(small(tmp_path)), train_steps=40)
    assert dump(engine) == before
    assert sweeps.create_sweep(engine, sweeps.load_sweep(small(tmp_path)), train_steps=40,
                               name="small-quick").new_jobs == 4


# -- bad input -----------------------------------------------------------------------------------
BASE = '[[experiments]]\nagent = "ae"\nenv = "Bimodal"\n'

BAD_INPUTS = [
    ("name = [", "sweep.toml: not valid TOML"),
    ("experimints = 1\n" + BASE, "sweep.toml: unknown key 'experimints' (did you mean 'experiments'?)"),
    ("runs = 0\n" + BASE, "sweep.toml: runs: must be a positive integer"),
    ('name = "has space"\n' + BASE, "sweep.toml: name: "),
    ('description = "x"', "sweep.toml: experiments: at least one"),
    ('[[experiments]]\nenv = "Bimodal"', "sweep.toml: experiments[0]: missing 'agent'"),
    (BASE + BASE.replace('"ae"', '"nope"'), "sweep.toml: experiments[1].agent: unknown agent 'nope'"),
    (BASE.replace("Bimodal", "Bimodl"), "sweep.toml: experiments[0].env: unknown environment 'Bimodl'"),
    (BASE + "colour = 1", "sweep.toml: experiments[0]: unknown key 'colour'"),
    (BASE + "[experiments.params]\nactr_lr = 1e-3",
     "sweep.toml: experiments[0].params.actr_lr: unknown hyperparameter 'actr_lr' for ae (did you mean "
     "'actor_lr'?)"),
    (BASE + BASE + BASE + "[experiments.params]\nactor_lr = [1e-3, -1.0]",
     "sweep.toml: experiments[2].params.actor_lr[1]: ae.actor_lr must be > 0"),
    (BASE + "[experiments.params]\nactor_lr = []",
     "sweep.toml: experiments[0].params.actor_lr: an empty list"),
    (BASE + "[experiments.params]\nactor_lr = [1e-3, 1e-3]",
     "experiments[0].params.actor_lr[1]: 0.001 appears twice"),
    (BASE + "[experiments.params]\nactor_lr = [[1e-3]]", "experiments[0].params.actor_lr[0]: a swept value"),
    (BASE + '[experiments.params]\narchitecture = "both"',
     "experiments[0].params.architecture: ae.architecture must be one of"),
    (BASE + "[experiments.protocol]\ntrain_step = 5",
     "experiments[0].protocol.train_step: unknown protocol setting"),
    (BASE + "[experiments.protocol]\ntrain_steps = 0.5",
     "experiments[0].protocol.train_steps: protocol setting train_steps must be"),
    (BASE + "[experiments.env_kwargs]\nfoo = [1, 2]",
     "experiments[0].env_kwargs: environment 'Bimodal' rejected"),
    (BASE + BASE.replace('"ae"', '"ae_plus"\nlabel = "Actor-Expert"'),
     "experiments[1].label: 'Actor-Expert' already names agent ae on Bimodal in experiments[0]"),
]


@pytest.mark.parametrize("text, message", BAD_INPUTS, ids=[m.split(": ", 1)[-1][:40] for _, m in BAD_INPUTS])
def test_bad_input_is_one_clean_error_and_writes_nothing(tmp_path, sqlite_url, text, message):
    engine = make_engine(sqlite_url)
    sweeps.create_sweep(engine, sweeps.load_sweep(small(tmp_path, name="good.toml")))
    before = dump(engine)
    path = write(tmp_path, text)
    with pytest.raises(SweepError) as raised:
        sweeps.create_sweep(engine, sweeps.load_sweep(path))
    error = str(raised.value)
    assert error.startswith(f"{path.parent}/")        # names the file as the user gave it
    assert message in error and "\n" not in error
    assert dump(engine) == before


def test_unknown_source_and_bad_scale_are_clean_errors(tmp_path):
    with pytest.raises(SweepError, match="neither a sweep file nor a preset.*bimodal-ae"):
        sweeps.load_sweep("no-such-preset")
    with pytest.raises(SweepError, match="missing.toml: no such file"):
        sweeps.load_sweep(str(tmp_path / "missing.toml"))
    spec = sweeps.load_sweep(small(tmp_path))
    with pytest.raises(SweepError, match="--runs: must be a positive integer"):
        sweeps.plan_sweep(spec, runs=0)
    with pytest.raises(SweepError, match="--name"):
        sweeps.plan_sweep(spec, name="a b")


def test_a_bad_file_never_opens_the_database(tmp_path):
    url = f"sqlite:///{tmp_path / 'never.db'}"
    path = write(tmp_path, BASE + "[experiments.params]\nactor_lr = -1")
    with pytest.raises(SweepError):
        sweeps.create_sweep(make_engine(url), sweeps.load_sweep(path))
    assert not (tmp_path / "never.db").exists()
