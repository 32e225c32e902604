"""Run-steps per core of the group engine against single runs, measured side by side.

    python benchmarks/group_engine.py                       # DDPG on Bimodal and Pendulum
    python benchmarks/group_engine.py --envs Pendulum --steps 2000 --repeats 5 --members 8
    python benchmarks/group_engine.py --agents ae --params expert=picnn     # Actor-Expert with PICNN
    python benchmarks/group_engine.py --device cuda --width 256 --members 256 --single-runs 8
    python benchmarks/group_engine.py --outcomes 30      # where 30 group-trained Bimodal runs end
    python benchmarks/group_engine.py --outcomes 30 --label "Soft Actor-Critic (mean action)"

For each environment, ``--repeats`` rounds, each timing ``--members`` single runs
(``aectl.runner.run``, seeds 0 .. members - 1, one after the other) and then the same runs as one
group (``aectl.group_runner.run_group``), one torch thread, in this process: interleaved, so a
busy machine slows both alike. Each run is a whole run of ``--steps`` training steps with the
protocol's evaluations (Bimodal every 5 steps, Pendulum every 100). Printed: the median run-steps
per second of each engine, their ratio (the median of the rounds' ratios), and the load average,
which says how busy the machine was (on a shared machine only the ratios mean anything).

``--device cuda`` trains the group's stacked model on the GPU (single runs stay on the host, as
aectl trains them), ``--width`` sets the group's width (the protocol's ``group_width``; hundreds
suit a GPU) and ``--single-runs`` how many of the members are also timed as single runs (a single
run's speed does not depend on how many others run after it, so a few give its rate).

``--outcomes N`` instead trains a variant at its Table A.1 setting on Bimodal (``--label``, as
docs/examples/table-a1-settings.toml names it; DDPG by default) for seeds 0 .. N-1 with the group
engine, full protocol, and prints where the runs end as
benchmarks/bimodal_outcomes.py counts it (global peak, local peak, elsewhere), the run-averaged
evaluation at steps 25, 50 and 100 and the selection score: the same row that script gives for
single runs from a database, to compare the engines in distribution.
"""

from __future__ import annotations

from _standalone import HERE, sibling  # first: imports the project's packages, not this folder's files

import argparse
import json
import os
import statistics
import time
import tomllib

import numpy as np
import torch

from aectl.config import RunConfig
from aectl.devices import describe_device, resolve_device
from aectl.group_runner import GROUP_WIDTH, run_group
from aectl.runner import run


def timed(work) -> float:
    started = time.perf_counter()
    work()
    return time.perf_counter() - started


def measure(agent: str, env: str, steps: int, members: int, repeats: int, params: dict,
            width: int = GROUP_WIDTH, single_runs: int | None = None, device: str = "cpu") -> dict:
    config = RunConfig.build(agent, env, params=params, protocol={"train_steps": steps})
    seeds = range(members)
    alone = range(min(single_runs or members, members))
    single, group, ratios = [], [], []
    for _ in range(repeats):
        single_s = timed(lambda: [run(config, seed) for seed in alone])   # no group width: alone
        group_s = timed(lambda: run_group([([config], seed) for seed in seeds], width, device=device))
        single.append(len(alone) * steps / single_s)
        group.append(members * steps / group_s)
        ratios.append(group[-1] / single[-1])
    return {"single": statistics.median(single), "group": statistics.median(group),
            "ratio": statistics.median(ratios), "spread": (min(ratios), max(ratios))}


def table_a1_setting(label: str) -> RunConfig:
    settings = tomllib.loads((HERE.parent / "docs" / "examples" / "table-a1-settings.toml").read_text())
    for experiment in settings["experiments"]:
        if experiment["label"] == label:
            return RunConfig.build(experiment["agent"], experiment["env"], params=experiment["params"])
    raise SystemExit(f"no variant {label!r} in docs/examples/table-a1-settings.toml")


def outcomes(runs: int, label: str) -> None:
    config = table_a1_setting(label)
    defined = sibling("bimodal_outcomes")
    results = []
    for start in range(0, runs, GROUP_WIDTH):
        seeds = range(start, min(start + GROUP_WIDTH, runs))
        results += [member[0] for member in run_group([([config], seed) for seed in seeds])]
    ends = [defined.outcome(r.final, r.diverged) for r in results]
    scores = np.array([r.score for r in results])
    curves = np.array([r.eval_means for r in results])
    at = {step: curves[:, results[0].eval_steps.index(step)].mean() for step in defined.STEPS}
    print(f"{label} on Bimodal, group engine (width {GROUP_WIDTH}), seeds 0-{runs - 1}: "
          + ", ".join(f"{where} {ends.count(where) / runs:.2f}" for where in ("global", "local", "elsewhere"))
          + ", " + ", ".join(f"eval @ {step} {value:.2f}" for step, value in at.items())
          + f", score {scores.mean():.4f} ± {scores.std(ddof=1) / np.sqrt(runs):.4f}")


def _parameter(item: str) -> tuple[str, object]:
    name, _, text = item.partition("=")
    try:
        return name, json.loads(text)
    except json.JSONDecodeError:
        return name, text


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--agents", nargs="+", default=["ddpg"])
    parser.add_argument("--envs", nargs="+", default=["Bimodal", "Pendulum"])
    parser.add_argument("--steps", type=int, default=None, help="training steps per run "
                        "(default: Bimodal's 750, Pendulum 1,000)")
    parser.add_argument("--members", type=int, default=None, help="runs in the group (default: its width)")
    parser.add_argument("--width", type=int, default=GROUP_WIDTH, help="the group's width")
    parser.add_argument("--single-runs", type=int, default=None,
                        help="how many members are also timed as single runs (default: all)")
    parser.add_argument("--device", default="cpu", help="where the group's model computes (cpu, cuda)")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--outcomes", type=int, metavar="N", help="train N Bimodal runs in groups "
                        "and print where they end, instead of timing")
    parser.add_argument("--label", default="DDPG", help="with --outcomes: the Table A.1 variant")
    parser.add_argument("--params", nargs="+", default=[], metavar="NAME=VALUE",
                        help="parameters of every agent timed (expert=picnn; a number is read as one)")
    args = parser.parse_args()
    params = dict(_parameter(item) for item in args.params)
    torch.set_num_threads(1)
    try:
        resolve_device(args.device)
    except ValueError as error:
        parser.error(str(error))
    members = args.members or args.width
    if args.outcomes:
        outcomes(args.outcomes, args.label)
        return
    print(f"group width {args.width}, {members} members on {describe_device(args.device)}, "
          f"parameters {params or 'the defaults'}, "
          f"load average before: "
          f"{' '.join(f'{x:.1f}' for x in os.getloadavg())}")
    print(f"{'agent':8} {'env':10} {'single run-steps/s':>19} {'group run-steps/s':>18} "
          f"{'ratio':>6}  ratio range")
    for agent in args.agents:
        for env in args.envs:
            steps = args.steps or {"Bimodal": 750}.get(env, 1000)
            m = measure(agent, env, steps, members, args.repeats, params, args.width, args.single_runs,
                        args.device)
            print(f"{agent:8} {env:10} {m['single']:19.0f} {m['group']:18.0f} {m['ratio']:6.2f}  "
                  f"{m['spread'][0]:.2f}-{m['spread'][1]:.2f}")
    print(f"load average after: {' '.join(f'{x:.1f}' for x in os.getloadavg())}")


if __name__ == "__main__":
    main()
