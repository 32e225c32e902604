"""How fast does each agent learn, per update and per run, beside Stable-Baselines3?

    python benchmarks/agents.py                    # every agent x Bimodal, Pendulum, HalfCheetah
    python benchmarks/agents.py --quick            # ae, ae_plus, ddpg, sac; fewer repeats
    python benchmarks/agents.py --agents ddpg sac --envs Pendulum --repeats 5
    python benchmarks/agents.py --quick --tree before=/path/to/older/checkout

For every (agent, environment) it measures, one torch thread per process:

- **run-steps/s**: environment steps per second of wall time of a whole ``aectl.runner.run`` on a
  short protocol (construction, training, updates and the protocol's evaluations included):
  Bimodal its full protocol (750 steps, 151 evaluations of 10 episodes); Pendulum 1,000 steps with
  an evaluation of 10 episodes every 100 steps, as in the full protocol; HalfCheetah 1,000 steps
  with one 1,000-step evaluation episode at steps 0 and 1,000, which keeps the full protocol's two
  evaluation steps per training step.
- **update ms**: the median, over ``--repeats`` blocks, of the mean time of one ``agent.update``
  on a replay buffer filled with random-action transitions (batches drawn beforehand), after 300
  warm-up updates (or 3 s): some costs, such as subnormal numbers in Adam's moments, appear only
  a few hundred updates into a run.
- **FLOPs per update**: the matrix products (mm, addmm, bmm, ...) of one update, forward and
  backward, counted with the formulas of ``torch.utils.flop_counter`` by a dispatch mode that
  sees every operation (FlopCounterMode itself cannot follow ``torch.autograd.grad``, which
  Actor-Expert+ uses); element-wise operations are left out.
- Updates run as the runner runs them, inside ``aectl.runner.flushing_denormals`` where the
  measured checkout has it.

For DDPG and SAC on Pendulum the peer is Stable-Baselines3 with matched settings
(benchmarks/sb3_peer.py: 200-200 networks, batch 32, one gradient step per environment step from
the step aectl's first update comes, the two learning rates, OU noise for DDPG in action units,
and for SAC one critic (``n_critics=1``) and a fixed entropy coefficient). Two comparisons, each
with the same work on both sides:

- **run-steps/s**: with the protocol's evaluations. The peer's ``model.learn`` runs with an
  ``EvalCallback`` evaluating 10 deterministic episodes every 100 steps, plus one evaluation
  before training (``evaluate_policy``), as an aectl run evaluates at step 0 and every 100 steps.
- **training only**: no evaluation on either side (aectl's run evaluates at step 0 only, 1 of
  the 11 evaluations; the peer's ``learn`` runs without a callback).

The peer's update is one call of ``model.train(gradient_steps=1)``.

Every measurement runs in a fresh subprocess, and the repeats of all implementations are
interleaved (aectl, peer, aectl, peer, ...), so that a busy machine slows them alike; ratios of one
invocation are what to compare. One-time costs of a fresh process (the first optimiser imports
torch._dynamo, about a second) are paid before the clock starts, for aectl and the peer alike: a
worker pays them once for all its runs. ``--tree NAME=PATH`` also measures another checkout of the project
(for example an older one) in the same invocation and prints a before/after table.
Stable-Baselines3 is the ``bench`` extra of pyproject.toml, not a dependency; without it the peer
columns stay empty.
"""

from __future__ import annotations

from _standalone import REPO, sibling  # first: takes this folder off sys.path (see benchmarks/_standalone.py)

import argparse
import contextlib
import json
import math
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

ENVS = ("Bimodal", "Pendulum", "HalfCheetah")
QUICK_AGENTS = ("ae", "ae_plus", "ddpg", "sac")
# The short protocol of each environment (see the module docstring).
SHORT_PROTOCOLS = {
    "Bimodal": {"train_steps": 750, "eval_every": 5, "eval_episodes": 10},
    "Pendulum": {"train_steps": 1000, "eval_every": 100, "eval_episodes": 10},
    "HalfCheetah": {"train_steps": 1000, "eval_every": 1000, "eval_episodes": 1},
}
# Agents whose runs take minutes at the short protocol run fewer training steps (the evaluation
# interval stays, so evaluation takes a larger share); the table says how many steps ran.
SLOW = {("optimal_q", "Pendulum"): 0.2, ("picnn", "HalfCheetah"): 0.1, ("picnn", "Pendulum"): 0.5,
        ("wire_fitting", "HalfCheetah"): 0.5}
PEERS = {("ddpg", "Pendulum"): "DDPG", ("sac", "Pendulum"): "SAC"}
BATCH = 32
FILL = 1000          # transitions in the buffer an update is timed on
UPDATES_PER_BLOCK = 20
WARMUP_UPDATES, WARMUP_S = 300, 3.0   # Adam's state takes a few hundred updates to settle


# -- measurements, each in its own process -------------------------------------------------------
def _one_thread():
    """One torch thread, and the one-time imports a worker pays once, not per run, done."""
    import gymnasium as gym
    import torch
    torch.set_num_threads(1)
    torch.optim.Adam([torch.zeros(1, requires_grad=True)])  # the first optimiser imports torch._dynamo (~1 s)
    gym.make("Pendulum-v1").close()
    return torch


class OperationCounter:
    """Counts the FLOPs of matrix products, forward and backward, and every tensor operation
    dispatched (views included), while active (a context)."""

    def __init__(self):
        from torch.utils._python_dispatch import TorchDispatchMode
        from torch.utils.flop_counter import flop_registry

        counter = self

        class Mode(TorchDispatchMode):
            def __torch_dispatch__(self, func, types, args=(), kwargs=None):
                kwargs = kwargs or {}
                out = func(*args, **kwargs)
                counter.ops += 1
                formula = flop_registry.get(func._overloadpacket)
                if formula is not None:
                    counter.flops += formula(*args, **kwargs, out_val=out)
                return out

        self.flops, self.ops, self.mode = 0, 0, Mode()

    def __enter__(self):
        self.mode.__enter__()
        return self

    def __exit__(self, *exc):
        return self.mode.__exit__(*exc)


def measure_aectl(agent: str, env: str, steps_scale: float, repeats: int,
                  training_only: bool = False) -> dict:
    """Run-steps/s of one short run (and, with ``training_only``, of one that evaluates only at
    step 0), then update time and FLOPs on a filled buffer."""
    torch = _one_thread()
    import numpy as np

    import aectl.runner
    from aectl.config import RunConfig
    from aectl.runner import run
    from agents.registry import get_agent
    from agents.replay import ReplayBuffer
    from envs.factory import make_env

    protocol = scaled_protocol(agent, env, steps_scale)
    config = RunConfig.build(agent, env, protocol=protocol)
    started = time.perf_counter()
    result = run(config, seed=0)
    wall = time.perf_counter() - started
    train_only = {}
    if training_only:
        quiet = RunConfig.build(agent, env, protocol={**protocol, "eval_every": protocol["train_steps"] + 1})
        started = time.perf_counter()
        steps = run(quiet, seed=0).steps
        train_only = {"train_steps_per_s": steps / (time.perf_counter() - started)}

    torch.manual_seed(0)
    environment = make_env(env, seed=0)
    agent_obj = get_agent(agent)(environment.observation_space, environment.action_space,
                                 config.agent_params(), np.random.default_rng(0))
    buffer = ReplayBuffer(FILL, agent_obj.obs_dim, agent_obj.action_dim, np.random.default_rng(1))
    obs, _ = environment.reset()
    for _ in range(FILL):
        action = environment.action_space.sample()
        next_obs, reward, terminated, truncated, _ = environment.step(action)
        buffer.add(obs, action, reward, next_obs, terminated)
        obs = environment.reset()[0] if terminated or truncated else next_obs
    per_block = max(2, UPDATES_PER_BLOCK if not slow(agent, env) else UPDATES_PER_BLOCK // 4)
    as_in_runs = getattr(aectl.runner, "flushing_denormals", contextlib.nullcontext)
    with as_in_runs():  # warm up as a run would be a few hundred steps in (at most a few seconds)
        warm_until = time.perf_counter() + WARMUP_S
        for _ in range(WARMUP_UPDATES):
            agent_obj.update(buffer.sample(BATCH))
            if time.perf_counter() > warm_until:
                break
    blocks = []
    for _ in range(repeats):
        batches = [buffer.sample(BATCH) for _ in range(per_block)]
        with as_in_runs():
            t0 = time.perf_counter()
            for batch in batches:
                agent_obj.update(batch)
            blocks.append((time.perf_counter() - t0) / per_block)
    with as_in_runs(), OperationCounter() as counter:
        agent_obj.update(buffer.sample(BATCH))
    environment.close()
    return {"steps": result.steps, "wall_s": wall, "run_steps_per_s": result.steps / wall,
            "diverged": result.diverged, "update_ms": 1e3 * statistics.median(blocks),
            "flops": counter.flops, "ops": counter.ops, **train_only}


def measure_peer(algorithm: str, steps: int, repeats: int, eval_every: int, eval_episodes: int) -> dict:
    """Stable-Baselines3's DDPG or SAC on Pendulum with the settings matched to aectl's: learning
    alone, and learning with the study's evaluations (before training and every ``eval_every``
    steps, ``eval_episodes`` deterministic episodes, as aectl's runs evaluate)."""
    _one_thread()
    import gymnasium as gym
    from stable_baselines3.common.callbacks import EvalCallback
    from stable_baselines3.common.evaluation import evaluate_policy

    def build():
        return sibling("sb3_peer").sb3_model(algorithm.lower(), seed=0)

    started = time.perf_counter()
    model = build()
    model.learn(total_timesteps=steps)
    train_wall = time.perf_counter() - started

    started = time.perf_counter()
    evaluated = build()
    eval_env = gym.make("Pendulum-v1")
    evaluate_policy(evaluated, eval_env, n_eval_episodes=eval_episodes, deterministic=True)   # step 0
    evaluated.learn(total_timesteps=steps, callback=EvalCallback(
        eval_env, n_eval_episodes=eval_episodes, eval_freq=eval_every, deterministic=True, verbose=0))
    wall = time.perf_counter() - started
    for _ in range(5):
        model.train(gradient_steps=1, batch_size=BATCH)
    blocks = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(UPDATES_PER_BLOCK):
            model.train(gradient_steps=1, batch_size=BATCH)
        blocks.append((time.perf_counter() - t0) / UPDATES_PER_BLOCK)
    with OperationCounter() as counter:
        model.train(gradient_steps=1, batch_size=BATCH)
    return {"steps": steps, "wall_s": wall, "run_steps_per_s": steps / wall,
            "train_steps_per_s": steps / train_wall,
            "update_ms": 1e3 * statistics.median(blocks), "flops": counter.flops}


def slow(agent: str, env: str) -> bool:
    return (agent, env) in SLOW


def scaled_protocol(agent: str, env: str, steps_scale: float) -> dict:
    protocol = dict(SHORT_PROTOCOLS[env])
    scale = steps_scale * SLOW.get((agent, env), 1.0)
    if scale != 1.0:
        protocol["train_steps"] = max(BATCH + 2, round(protocol["train_steps"] * scale))
        protocol["eval_every"] = min(protocol["eval_every"], protocol["train_steps"])
    return protocol


# -- orchestration ---------------------------------------------------------------------------------
def in_subprocess(task: dict, tree: Path) -> dict:
    """Run one measurement in a fresh interpreter that imports the project from ``tree``."""
    env = {**os.environ, "PYTHONPATH": str(tree), "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    completed = subprocess.run([sys.executable, str(Path(__file__).resolve()), "--measure", json.dumps(task)],
                               env=env, cwd=tree, capture_output=True, text=True)
    if completed.returncode != 0:
        tail = completed.stderr.strip().splitlines()[-1:] or ["(no output)"]
        return {"error": tail[0]}
    return json.loads(completed.stdout.strip().splitlines()[-1])


def compatible(agent: str, env: str) -> bool:
    from aectl.config import USER_ERRORS, RunConfig
    try:
        RunConfig.build(agent, env)
        return True
    except USER_ERRORS:
        return False


def median_of(samples: list[dict], key: str) -> float:
    values = [s[key] for s in samples if key in s]
    return statistics.median(values) if values else math.nan


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--agents", nargs="+", help="agent keys (default: every registered agent)")
    parser.add_argument("--envs", nargs="+", default=list(ENVS), choices=ENVS)
    parser.add_argument("--quick", action="store_true",
                        help="ae, ae_plus, ddpg and sac only, runs a fifth as long, 1 round, 3 update blocks")
    parser.add_argument("--rounds", type=int,
                        help="whole runs per measurement, interleaved (default 2; quick 1)")
    parser.add_argument("--repeats", type=int, help="update-timing blocks of 20 updates (default 7; quick 3)")
    parser.add_argument("--steps-scale", type=float, help="shorten the short runs by this factor (quick 0.2)")
    parser.add_argument("--no-peer", action="store_true", help="skip Stable-Baselines3")
    parser.add_argument("--tree", action="append", default=[], metavar="NAME=PATH",
                        help="also measure the checkout at PATH under NAME, in the same invocation")
    parser.add_argument("--json", type=Path, help="also write every measurement to this file")
    parser.add_argument("--measure", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)

    if args.measure:
        task = json.loads(args.measure)
        if task["kind"] == "peer":
            out = measure_peer(task["algorithm"], task["steps"], task["repeats"], task["eval_every"],
                               task["eval_episodes"])
        else:
            out = measure_aectl(task["agent"], task["env"], task["steps_scale"], task["repeats"],
                                task.get("training_only", False))
        print(json.dumps(out))
        return

    sys.path.insert(0, str(REPO))
    from agents.registry import agent_keys

    agents = args.agents or (list(QUICK_AGENTS) if args.quick else agent_keys())
    rounds = args.rounds or (1 if args.quick else 2)
    repeats = args.repeats or (3 if args.quick else 7)
    steps_scale = args.steps_scale or (0.2 if args.quick else 1.0)
    trees = {}
    for spec in args.tree:
        name, _, path = spec.partition("=")
        trees[name] = Path(path).resolve()
    trees["aectl"] = REPO  # the current checkout, measured last in every round
    try:
        import stable_baselines3  # noqa: F401
        have_peer = not args.no_peer
    except ImportError:
        have_peer = False
        print("Stable-Baselines3 is not installed (pip install -e '.[bench]'): no peer columns.")

    cases = [(a, e) for e in args.envs for a in agents if compatible(a, e)]
    samples: dict[tuple, list[dict]] = {}
    for agent, env in cases:
        with_peer = have_peer and (agent, env) in PEERS
        jobs = [((name, agent, env), {"kind": "aectl", "agent": agent, "env": env, "steps_scale": steps_scale,
                                       "repeats": repeats, "training_only": with_peer}, tree)
                for name, tree in trees.items()]
        if with_peer:
            protocol = scaled_protocol(agent, env, steps_scale)
            jobs.append((("sb3", agent, env), {"kind": "peer", "algorithm": PEERS[agent, env],
                                                "steps": protocol["train_steps"], "repeats": repeats,
                                                "eval_every": protocol["eval_every"],
                                                "eval_episodes": protocol["eval_episodes"]}, REPO))
        for _ in range(rounds):
            for key, task, tree in jobs:
                samples.setdefault(key, []).append(in_subprocess(task, tree))
        print_progress(agent, env, samples, trees)

    print()
    print(main_table(cases, samples))
    ratios = update_ratios(cases, samples)
    if ratios:
        print(f"\nActor-Expert's update against DDPG's (target: at most 1.5x): {ratios}")
    if len(trees) > 1:
        print()
        print(comparison_table(cases, samples, list(trees)))
    if args.json:
        args.json.write_text(json.dumps({" ".join(k): v for k, v in samples.items()}, indent=1))


def print_progress(agent, env, samples, trees):
    parts = []
    for name in [*trees, "sb3"]:
        got = samples.get((name, agent, env))
        if got:
            error = next((s["error"] for s in got if "error" in s), None)
            parts.append(f"{name} " + (f"ERROR {error}" if error else
                                       f"{median_of(got, 'run_steps_per_s'):.0f} steps/s, "
                                       f"{median_of(got, 'update_ms'):.2f} ms/update"))
    print(f"{agent:>12} {env:<11} " + " | ".join(parts), flush=True)


def main_table(cases, samples) -> str:
    rows = ["| agent | environment | steps run | aectl run-steps/s | peer run-steps/s | ratio | "
            "update ms | peer update ms | MFLOP per update | peer MFLOP | aectl training only | "
            "peer training only | ratio |",
            "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for agent, env in cases:
        ours, peer = samples.get(("aectl", agent, env), []), samples.get(("sb3", agent, env), [])
        if any("error" in s for s in ours):
            rows.append(f"| {agent} | {env} | error: {ours[0].get('error', '')} ||||||||||")
            continue
        ours_rate, peer_rate = median_of(ours, "run_steps_per_s"), median_of(peer, "run_steps_per_s")
        rows.append("| " + " | ".join([
            agent, env, f"{int(median_of(ours, 'steps'))}", fmt(ours_rate, ".0f"), fmt(peer_rate, ".0f"),
            fmt(ours_rate / peer_rate, ".2f") + ("x" if peer else ""), f"{median_of(ours, 'update_ms'):.2f}",
            fmt(median_of(peer, "update_ms"), ".2f"), f"{median_of(ours, 'flops') / 1e6:.1f}",
            fmt(median_of(peer, "flops") / 1e6, ".1f"), fmt(median_of(ours, "train_steps_per_s"), ".0f"),
            fmt(median_of(peer, "train_steps_per_s"), ".0f"),
            fmt(median_of(ours, "train_steps_per_s") / median_of(peer, "train_steps_per_s"), ".2f")
            + ("x" if peer else "")]) + " |")
    return "\n".join(rows)


def update_ratios(cases, samples) -> str:
    """Actor-Expert's median update time over DDPG's, per environment where both ran."""
    parts = []
    for env in dict.fromkeys(e for _, e in cases):
        ae, ddpg = (median_of(samples.get(("aectl", a, env), []), "update_ms") for a in ("ae", "ddpg"))
        if math.isfinite(ae / ddpg):
            parts.append(f"{ae / ddpg:.2f}x {env}")
    return ", ".join(parts)


def comparison_table(cases, samples, names) -> str:
    """Run-steps/s and update ms of every measured tree, in the order given, the current one last."""
    order = [n for n in names if n != "aectl"] + ["aectl"]
    first = order[0]
    head = " | ".join(f"{n}" for n in order)
    rows = [f"| agent | environment | metric | {head} | current vs {first} |",
            "|---|---|---|" + "---:|" * (len(order) + 1)]
    for agent, env in cases:
        for metric, label, better_high in (("run_steps_per_s", "run-steps/s", True),
                                           ("update_ms", "update ms", False),
                                           ("ops", "tensor ops per update", False)):
            values = [median_of(samples.get((n, agent, env), []), metric) for n in order]
            if metric == "ops" and any(math.isnan(v) for v in values):
                continue  # trees measured before the count existed
            gain = values[-1] / values[0] if better_high else values[0] / values[-1]
            cells = [fmt(v, ".0f" if metric != "update_ms" else ".2f") for v in values]
            rows.append(f"| {agent} | {env} | {label} | " + " | ".join(cells) + f" | {fmt(gain, '.2f')}x |")
    return "\n".join(rows)


def fmt(value: float, spec: str) -> str:
    if value is None or not math.isfinite(value):
        return ""
    if spec == ".0f" and abs(value) < 10:
        spec = ".1f"
    return format(value, spec)


if __name__ == "__main__":
    main()
