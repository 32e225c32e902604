"""Run-steps per core of aectl's DDPG and SAC against Stable-Baselines3's on Pendulum, training only.

    pip install stable-baselines3==2.9.2      # this benchmark's alone; not a dependency of aectl
    python benchmarks/sb3_comparison.py                     # DDPG and SAC, 2,000 steps, 3 rounds
    python benchmarks/sb3_comparison.py --agents sac --steps 1000 --repeats 5 --runs 2

For each agent, ``--repeats`` rounds, each timing, one after the other in this process with one
torch thread (interleaved, so a busy machine slows all three alike): ``--runs`` Stable-Baselines3
runs (seeds 0 .. runs - 1), the same number of aectl single runs (``aectl.runner.run``), and
``--members`` aectl runs as one group (``aectl.group_runner.run_group``, width GROUP_WIDTH). Every
run is gymnasium's Pendulum-v1 for ``--steps`` training steps. Printed: each engine's median
run-steps per second (one thread: per core), the ratios group / SB3 and single / SB3 (the median
of the rounds' ratios, and their range), and the load average, which says how busy the machine was
(on a shared machine only the ratios mean anything). Before the rounds each engine trains once,
untimed, for a few steps (imports and first calls).

What is timed. aectl: the whole of ``run`` / ``run_group``, which includes building the run
(environment, networks, replay buffer) and, to keep it mostly training, the protocol
{"train_steps": N, "eval_every": N, "eval_episodes": 1}: one greedy evaluation episode (200
steps, no updates) at step 0 and one at step N, which count against aectl. SB3: building the
environment and the model, then ``model.learn(total_timesteps=N)``, without callbacks or
evaluation, progress bar off, verbose 0, ``device="cpu"``; the construction's share of SB3's time
is printed below the table.

The settings, matched to aectl's, and what still differs: benchmarks/sb3_peer.py.
"""

from __future__ import annotations

from _standalone import sibling  # first: imports the project's packages, not this folder's files

import argparse
import os
import statistics
import time

import torch

from aectl.config import GROUP_WIDTH, RunConfig
from aectl.group_runner import run_group
from aectl.runner import run

ENV = "Pendulum"
WARMUP_STEPS = 64
peer = sibling("sb3_peer")
timed = sibling("group_engine").timed


def aectl_config(agent: str, steps: int) -> RunConfig:
    """aectl's defaults, evaluating (one episode) only at step 0 and at the end."""
    return RunConfig.build(agent, ENV, protocol={"train_steps": steps, "eval_every": steps,
                                                 "eval_episodes": 1})


def sb3_run(agent: str, steps: int, seed: int) -> float:
    """One SB3 run, built and trained; returns the seconds its construction took."""
    started = time.perf_counter()
    model = peer.sb3_model(agent, seed)
    built = time.perf_counter() - started
    model.learn(total_timesteps=steps, progress_bar=False)
    return built


def measure(agent: str, steps: int, runs: int, members: int, repeats: int) -> dict:
    config = aectl_config(agent, steps)
    # Untimed: imports and first calls of each engine.
    sb3_run(agent, WARMUP_STEPS, 0)
    warmup = aectl_config(agent, WARMUP_STEPS)
    run(warmup, 0)
    run_group([([warmup], seed) for seed in range(members)])
    seeds = range(runs)
    sb3, single, group, over_sb3, single_over_sb3, built = [], [], [], [], [], []
    for _ in range(repeats):
        construction: list[float] = []
        sb3_s = timed(lambda: construction.extend(sb3_run(agent, steps, seed) for seed in seeds))
        single_s = timed(lambda: [run(config, seed) for seed in seeds])
        group_s = timed(lambda: run_group([([config], seed) for seed in range(members)]))
        sb3.append(runs * steps / sb3_s)
        single.append(runs * steps / single_s)
        group.append(members * steps / group_s)
        over_sb3.append(group[-1] / sb3[-1])
        single_over_sb3.append(single[-1] / sb3[-1])
        built.append(sum(construction) / sb3_s)
    return {"sb3": statistics.median(sb3), "single": statistics.median(single),
            "group": statistics.median(group),
            "group_ratio": statistics.median(over_sb3), "group_spread": (min(over_sb3), max(over_sb3)),
            "single_ratio": statistics.median(single_over_sb3),
            "single_spread": (min(single_over_sb3), max(single_over_sb3)),
            "built": statistics.median(built)}


def load_average() -> str:
    return " ".join(f"{x:.1f}" for x in os.getloadavg())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--agents", nargs="+", default=["ddpg", "sac"], choices=["ddpg", "sac"])
    parser.add_argument("--steps", type=int, default=2000, help="training steps per run")
    parser.add_argument("--repeats", type=int, default=3, help="interleaved rounds")
    parser.add_argument("--members", type=int, default=GROUP_WIDTH, help="runs in the aectl group")
    parser.add_argument("--runs", type=int, default=1,
                        help="SB3 runs and aectl single runs per round (seeds 0 .. runs - 1)")
    args = parser.parse_args()
    if not peer.available():
        raise SystemExit("this benchmark needs Stable-Baselines3: pip install stable-baselines3==2.9.2")
    torch.set_num_threads(1)
    print(f"{peer.GYM_ID}, {args.steps} training steps per run, {args.repeats} rounds, per round "
          f"{args.runs} SB3 run(s), {args.runs} aectl single run(s), a group of {args.members} "
          f"(width {GROUP_WIDTH}); one torch thread (run-steps/s are per core); "
          f"stable-baselines3 {peer.version()}, torch {torch.__version__}")
    print(f"aectl timed whole (building the run included), evaluating one episode at step 0 and at step "
          f"{args.steps} only; SB3 timed from building the environment and model through learn(), "
          f"no evaluation")
    print(f"load average before: {load_average()}")
    print(f"{'agent':6} {'SB3 run-steps/s':>16} {'single run-steps/s':>19} {'group run-steps/s':>18} "
          f"{'group/SB3':>10}  range      {'single/SB3':>10}  range")
    built = {}
    for agent in args.agents:
        m = measure(agent, args.steps, args.runs, args.members, args.repeats)
        built[agent] = m["built"]
        print(f"{agent:6} {m['sb3']:16.0f} {m['single']:19.0f} {m['group']:18.0f} "
              f"{m['group_ratio']:10.2f}  {m['group_spread'][0]:.2f}-{m['group_spread'][1]:.2f}  "
              f"{m['single_ratio']:10.2f}  {m['single_spread'][0]:.2f}-{m['single_spread'][1]:.2f}")
    print("SB3 construction's share of its timed seconds (median): "
          + ", ".join(f"{agent} {share:.1%}" for agent, share in built.items()))
    print(f"load average after: {load_average()}")


if __name__ == "__main__":
    main()
