"""Cost estimates: which configurations share a measurement, the arithmetic of a sweep's cost, the
cache of measurements, and what `aectl sweep list --presets` and `--dry-run` print from them."""

from __future__ import annotations

import json
import math
import os
import shutil
import subprocess
import sys
from pathlib import Path

from aectl import costs, sweeps
from aectl.config import RunConfig
from aectl.costs import CostCache, RunCost

AECTL = shutil.which("aectl") or str(Path(sys.executable).with_name("aectl"))


def test_configs_that_differ_only_in_learning_rates_are_one_kind_of_run():
    base = RunConfig.build("ae", "Bimodal", {"actor_lr": 1e-3, "expert_lr": 1e-2})
    other_lr = RunConfig.build("ae", "Bimodal", {"actor_lr": 1e-4, "expert_lr": 1.0, "gamma": 0.5})
    more_samples = RunConfig.build("ae", "Bimodal", {"actor_lr": 1e-3, "expert_lr": 1e-2, "num_samples": 60})
    longer = RunConfig.build("ae", "Bimodal", {"actor_lr": 1e-3}, protocol={"train_steps": 100})
    assert costs.cost_kind(base) == costs.cost_kind(other_lr) == costs.cost_kind(longer)
    assert costs.cost_kind(base) != costs.cost_kind(more_samples)
    assert costs.cost_kind(base) != costs.cost_kind(RunConfig.build("ddpg", "Bimodal"))


def test_a_grouped_configuration_is_its_own_kind_and_is_timed_in_a_full_group():
    alone = RunConfig.build("ddpg", "Bimodal", protocol={"train_steps": 100})
    grouped = RunConfig.build("ddpg", "Bimodal", protocol={"train_steps": 100, "group_width": 4})
    assert costs.cost_kind(alone) != costs.cost_kind(grouped)
    assert costs.cost_kind(grouped) == costs.cost_kind(
        RunConfig.build("ddpg", "Bimodal", {"actor_lr": 1e-2}, protocol={"group_width": 4}))
    cost = costs.measure(grouped)   # one member's share: sane numbers, never a timing assertion
    assert 0 < cost.step_s < 10 and 0 < cost.evaluation_s < 10


def test_a_run_costs_its_steps_and_its_evaluations():
    cost = RunCost(step_s=2e-3, evaluation_s=1e-2)
    # 750 steps, an evaluation every 5 and one at step 0: 151 evaluations.
    assert math.isclose(cost.run_seconds({"train_steps": 750, "eval_every": 5}), 750 * 2e-3 + 151 * 1e-2)


def test_measuring_times_a_short_probe_and_leaves_the_config_alone():
    # Times themselves are never asserted (the machine is shared); only that they are sane numbers.
    config = RunConfig.build("ae", "Bimodal", {"num_samples": 10})
    before = config.canonical_json()
    for cost in (costs.measure(config), costs.measure(RunConfig.build("ddpg", "Pendulum"))):
        assert 0 < cost.step_s < 10 and 0 < cost.evaluation_s < 10 and math.isfinite(cost.step_s)
    assert config.canonical_json() == before


def fill(cache: CostCache, plans, cost: RunCost) -> None:
    for plan in plans:
        for config in plan.configs.values():
            cache.costs[costs.cost_kind(config)] = cost
    cache.changed = True


def test_a_sweep_estimate_is_the_sum_of_its_runs(tmp_path):
    plan = sweeps.plan_sweep(sweeps.load_sweep("bimodal-ae-study"), runs=3, grid_stride=2)
    cache = CostCache(tmp_path / "costs.json")
    fill(cache, [plan], RunCost(1e-3, 1e-2))
    estimate = costs.estimate(plan, cache)
    per_run = 750 * 1e-3 + 151 * 1e-2
    assert math.isclose(estimate.core_seconds, 2 * 16 * 3 * per_run)
    assert set(estimate.by_group) == {("Actor-Expert", "ae", "Bimodal"),
                                      ("Actor-Expert+", "ae_plus", "Bimodal")}
    assert math.isclose(estimate.by_group[("Actor-Expert", "ae", "Bimodal")], 16 * 3 * per_run)
    assert math.isclose(estimate.wall_seconds(2), estimate.core_seconds / 2)


def test_a_configuration_two_labels_share_is_counted_once(tmp_path):
    path = tmp_path / "shared.toml"
    path.write_text("""
[[experiments]]
label = "A"
agent = "ddpg"
env = "Bimodal"
runs = 2
params = { actor_lr = [1e-3, 1e-2] }

[[experiments]]
label = "B"
agent = "ddpg"
env = "Bimodal"
runs = 3
params = { actor_lr = 1e-2 }
""")
    plan = sweeps.plan_sweep(sweeps.load_sweep(str(path)))
    assert len(plan.job_keys()) == 2 + 3                 # 1e-3 twice; 1e-2 shared, three runs
    cache = CostCache(tmp_path / "costs.json")
    fill(cache, [plan], RunCost(1e-3, 1e-2))
    estimate = costs.estimate(plan, cache)
    per_run = 750 * 1e-3 + 151 * 1e-2
    assert math.isclose(estimate.core_seconds, 5 * per_run)
    assert math.isclose(estimate.by_group[("A", "ddpg", "Bimodal")], 4 * per_run)
    assert math.isclose(estimate.by_group[("B", "ddpg", "Bimodal")], 3 * per_run)


def test_runs_that_differ_only_in_how_they_evaluate_train_once(tmp_path):
    # bimodal-eval-action at stride 2: 16 Actor-Critic settings and 32 Soft Actor-Critic ones
    # (4 x 4 learning rates, 2 reward scales), each evaluated by sample and by mean, two runs
    # each; the worker trains each pair once.
    plan = sweeps.plan_sweep(sweeps.load_sweep("bimodal-eval-action"), runs=2, grid_stride=2)
    cache = CostCache(tmp_path / "costs.json")
    fill(cache, [plan], RunCost(1e-3, 1e-2))
    estimate = costs.estimate(plan, cache)
    training, evaluations = 750 * 1e-3, 151 * 1e-2
    pairs = (16 + 32) * 2
    assert len(plan.job_keys()) == 2 * pairs
    assert math.isclose(estimate.core_seconds, pairs * training + 2 * pairs * evaluations)
    assert math.isclose(sum(estimate.by_group.values()), 2 * pairs * (training + evaluations))


def test_the_cache_keeps_measurements_per_machine_and_survives_a_bad_file(tmp_path):
    path = tmp_path / "costs.json"
    config = RunConfig.build("ddpg", "Bimodal")
    cache = CostCache(path)
    measured = cache.get(config)                      # measured once ...
    cache.save()
    again = CostCache(path)
    assert again.get(config) == measured and not again.changed     # ... then read back, not re-measured
    stored = json.loads(path.read_text())
    stored = {"another host|x86_64": next(iter(stored.values()))}
    path.write_text(json.dumps(stored))
    assert CostCache(path).missing([config]) == 1    # another machine's numbers are not ours
    path.write_text("{not json")
    assert CostCache(path).costs == {}
    assert costs.hours_text(40) == "40 s" and costs.hours_text(720) == "12 min"
    assert costs.hours_text(3.4 * 3600) == "3.4 h" and costs.hours_text(3 * 86400) == "3.0 days"


def test_measurements_of_other_code_on_this_host_are_measured_again_and_dropped(tmp_path, monkeypatch):
    path = tmp_path / "costs.json"
    config = RunConfig.build("ddpg", "Bimodal")
    elsewhere = {"another host|x86_64|x|2|aectl 0 abc|torch 2": {"k": {}}}
    path.write_text(json.dumps(elsewhere))
    cache = CostCache(path)
    cache.get(config)
    cache.save()
    monkeypatch.setattr(costs, "code_fingerprint", lambda: "edited-code")   # the source changed
    edited = CostCache(path)
    assert edited.missing([config]) == 1
    edited.get(config)
    edited.save()
    stored = json.loads(path.read_text())
    assert set(stored) == {*elsewhere, edited.machine} and "edited-code" in edited.machine


def test_the_code_fingerprint_follows_the_source(tmp_path, monkeypatch):
    import agents

    first = costs.code_fingerprint()
    assert first == costs.code_fingerprint() and len(first) == 12
    copy = tmp_path / "agents"
    shutil.copytree(Path(agents.__file__).parent, copy)
    monkeypatch.setattr(agents, "__file__", str(copy / "__init__.py"))
    assert costs.code_fingerprint() == first          # the same source elsewhere: the same code
    (copy / "ddpg.py").write_text((copy / "ddpg.py").read_text() + "\n# edited\n")
    assert costs.code_fingerprint() != first


def run_cli(*args, cache_dir: Path) -> subprocess.CompletedProcess:
    env = {**os.environ, "AECTL_CACHE_DIR": str(cache_dir)}
    env.pop("AECTL_DB", None)
    return subprocess.run([AECTL, *args], capture_output=True, text=True, timeout=300, env=env)


def test_preset_list_and_dry_run_print_the_estimates(tmp_path):
    cache_dir = tmp_path / "cache"
    cache = CostCache(cache_dir / "run-costs.json")
    fill(cache, [sweeps.plan_sweep(sweeps.load_sweep(name)) for name in sweeps.preset_names()],
         RunCost(1e-3, 1e-2))
    cache.save()
    listed = run_cli("sweep", "list", "--presets", "--procs", "4", cache_dir=cache_dir)
    assert listed.returncode == 0, listed.stderr
    assert "timing short runs" not in listed.stderr                # everything was cached
    header, *rows = listed.stdout.splitlines()
    assert "core time" in header and "wall time (4 procs)" in header
    row = next(r for r in rows if r.startswith("bimodal-ae "))
    # 1,470 runs of 750 steps and 151 evaluations: 3,322 s of one core, 830 s on four.
    assert "1470" in row and "55 min" in row and "14 min" in row
    dry = run_cli("sweep", "create", "bimodal-ae", "--runs", "2", "--grid-stride", "2", "--dry-run",
                  "--db", f"sqlite:///{tmp_path / 'none.db'}", cache_dir=cache_dir)
    assert dry.returncode == 0, dry.stderr
    # 16 settings x 2 runs x 2.26 s = 72 s of one core, 36 s with the default two processes.
    assert "estimated on this machine: 72 s of one core, 36 s with --procs 2" in dry.stdout
    assert not (tmp_path / "none.db").exists()
    plain = run_cli("sweep", "list", "--presets", "--no-estimate", cache_dir=tmp_path / "unused")
    assert plain.returncode == 0 and "core time" not in plain.stdout and not (tmp_path / "unused").exists()


def test_a_timing_made_on_a_busy_machine_is_redone_when_it_is_quiet_and_warned_of_until_then(
        tmp_path, monkeypatch):
    path = tmp_path / "costs.json"
    config = RunConfig.build("ddpg", "Bimodal")
    monkeypatch.setattr(costs, "load_per_core", lambda: 3.0)       # six processes per core
    cache = CostCache(path)
    busy = cache.get(config)                                        # the real probe, load recorded
    assert busy.load == 3.0 and busy.timed_busy and cache.busy == 1
    cache.save()
    timed = []
    monkeypatch.setattr(costs, "measure", lambda c: timed.append(c) or RunCost(1e-3, 1e-2, 0.1))
    still_busy = CostCache(path)
    assert still_busy.get(config) == busy and timed == []           # busy still: timing again won't help
    assert still_busy.untimed([config]) == [] and still_busy.busy == 1
    monkeypatch.setattr(costs, "load_per_core", lambda: 0.1)       # the machine is quiet now
    quiet = CostCache(path)
    assert quiet.untimed([config]) == [config]
    assert quiet.get(config) == RunCost(1e-3, 1e-2, 0.1) and timed == [config]
    assert quiet.busy == 0
    quiet.save()
    assert CostCache(path).get(config).load == 0.1 and len(timed) == 1


def test_estimates_warn_of_timings_made_on_a_busy_machine(tmp_path, monkeypatch, capsys):
    from aectl.commands.sweep import _estimates

    monkeypatch.setenv("AECTL_CACHE_DIR", str(tmp_path / "cache"))
    monkeypatch.setattr(costs, "load_per_core", lambda: 2.0)       # busy now, as when it was timed
    cache = CostCache()
    plan = sweeps.plan_sweep(sweeps.load_sweep("bimodal-ae"), runs=1, grid_stride=4)
    fill(cache, [plan], RunCost(1e-3, 1e-2, load=2.5))
    cache.save()
    (estimate,) = _estimates([plan])
    assert estimate.core_seconds > 0
    err = capsys.readouterr().err
    assert "timing short runs" not in err                          # nothing re-timed while busy
    assert f"warning: {len({costs.cost_kind(c) for c in plan.configs.values()})} of this machine's cached " \
           "timings were made while it was busy (load average above 0.5 per core)" in err
