"""A group's evaluation through the stack against member by member, side by side: the
evaluations the stack took over last (a sampled action, a search from random starts, gradient
ascent after the greedy action).

    python benchmarks/sampled_evaluation.py              # SAC and AC on Pendulum, SAC on Bimodal
    python benchmarks/sampled_evaluation.py --runs sql:Bimodal:750 --rounds 5
    python benchmarks/sampled_evaluation.py --runs qt_opt:Pendulum:1000 picnn:Pendulum:300
    python benchmarks/sampled_evaluation.py --runs ae:Pendulum:500 --params ascent_for_eval=true

Each ``agent:env:steps`` trains one group of 8 runs (learning rates 1e-4 to 5e-3, seeds 0-7) with
the protocol's evaluations (Pendulum every 100 steps, Bimodal every 5), twice per round: once
evaluating member by member, through each run's own agent (the path before the stacked one,
restored by handing the group engine no configuration to evaluate together), and once through
the stack. ``--params`` are given to every run. The
rounds are interleaved in this process on one torch thread, so that a busy machine slows both
alike, after one short untimed group each way. Printed: the median time of each, the median of
the rounds' ratios, the largest difference between the two ways' evaluation means (the batched
products' rounding, amplified by Pendulum's dynamics) and the load average.
"""

from __future__ import annotations

from _standalone import sibling  # noqa: F401  first: imports the project's packages, not this folder's files

import argparse
import contextlib
import json
import os
import statistics
import time

import torch

from aectl import group_runner
from aectl.config import RunConfig
from aectl.group_runner import run_group
from agents.stacked.registry import per_member_params

LEARNING_RATES = (1e-3, 5e-4, 1e-4, 5e-3, 1e-3, 5e-4, 1e-4, 5e-3)


@contextlib.contextmanager
def member_by_member():
    """The group engine leaves every evaluation to its members' runs."""
    together = group_runner.evaluated_together
    group_runner.evaluated_together = lambda runs: []
    try:
        yield
    finally:
        group_runner.evaluated_together = together


def timed_group(agent: str, env: str, steps: int, params: dict) -> tuple[float, list]:
    rate = per_member_params(agent)[0]   # the actor's, or the action-value's for Q-learning agents
    configs = [RunConfig.build(agent, env, params={**params, rate: lr}, protocol={"train_steps": steps})
               for lr in LEARNING_RATES]
    started = time.perf_counter()
    results = run_group([([config], seed) for seed, config in enumerate(configs)])
    return time.perf_counter() - started, results


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", nargs="+", help="agent:env:steps, each a group of 8",
                        default=["sac:Pendulum:1000", "ac:Pendulum:1000", "sac:Bimodal:750"])
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--params", nargs="+", default=[], metavar="NAME=VALUE",
                        help="parameters of every run (JSON values)")
    args = parser.parse_args()
    params = {name: json.loads(value) for name, _, value in (item.partition("=") for item in args.params)}
    torch.set_num_threads(1)
    for spec in args.runs:
        agent, env, steps = spec.split(":")
        before, after, ratios, difference = [], [], [], 0.0
        with member_by_member():   # warm-up: a process's first group pays one-time costs
            timed_group(agent, env, 40, params)
        timed_group(agent, env, 40, params)
        for _ in range(args.rounds):
            with member_by_member():
                old, old_results = timed_group(agent, env, int(steps), params)
            new, new_results = timed_group(agent, env, int(steps), params)
            before.append(old)
            after.append(new)
            ratios.append(old / new)
            difference = max(difference, *(abs(a - b) for o, n in zip(old_results, new_results)
                                           for a, b in zip(o[0].eval_means, n[0].eval_means)))
        print(f"{agent} on {env}, {steps} steps, group of 8: "
              f"member by member {statistics.median(before):.1f} s, "
              f"stacked {statistics.median(after):.1f} s, "
              f"ratio {statistics.median(ratios):.2f} "
              f"({', '.join(f'{r:.2f}' for r in ratios)}); largest evaluation difference {difference:.2g}; "
              f"load average {os.getloadavg()[0]:.1f}", flush=True)


if __name__ == "__main__":
    main()
