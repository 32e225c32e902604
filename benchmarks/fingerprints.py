"""Bit-for-bit fingerprints of short runs of every agent, to prove a refactoring changed no number.

    python benchmarks/fingerprints.py --write before.json      # on the old checkout
    python benchmarks/fingerprints.py --compare before.json    # on the new one; exit 1 on a change
    python benchmarks/fingerprints.py --only ae --compare before.json
    python benchmarks/fingerprints.py --group --write before.json   # the group engine's numbers

Each case is one short run through ``aectl.runner.run_together`` (the worker's own entry point)
with training diagnostics recorded at every update, so a case's fingerprint covers every
evaluation, every episode return and length, whether it diverged, and every loss and value the
agent reports while it learns: a change of any weight shows up in the next update's numbers.
The cases cover every agent on Bimodal (the full 750 steps) and Pendulum (the batched evaluators
of both), the variants that take other code paths (separate networks, a PICNN Expert, ascent,
evaluation by the mean action, evaluation variants trained once), and three agents on the two
MuJoCo robots (one of them with terminating episodes). Fingerprints are of this machine and
this torch build: compare two checkouts on the same machine, not against a stored file from
another.

With ``--group`` each case trains as a group of three members instead (``aectl.group_runner``,
seeds 3, 4 and 5, the second at twice the first's learning rates, at the engine's width) and
fingerprints every member's results: the proof for a change to the group engine. MuJoCo cases
are left out there (a group evaluates them run by run, as a single run does).
"""

from __future__ import annotations

import _standalone  # noqa: F401  (imports the project's packages, not this folder's files)

import argparse
import hashlib
import json
import sys
import time

import numpy as np

from aectl.config import GROUP_WIDTH, RunConfig
from aectl.group_runner import run_group
from aectl.runner import run_together
from agents.stacked.registry import per_member_params

QUICK_PENDULUM = {"train_steps": 600, "eval_every": 100, "eval_episodes": 3}
QUICK_MUJOCO = {"train_steps": 120, "eval_every": 60, "eval_episodes": 1}

# (name, agent, env, params, protocol, evaluation variants' params)
CASES: list[tuple[str, str, str, dict, dict, list[dict]]] = [
    ("ae-bimodal", "ae", "Bimodal", {}, {}, []),
    ("ae-separate-bimodal", "ae", "Bimodal", {"architecture": "separate"}, {}, []),
    ("ae-picnn-bimodal", "ae", "Bimodal", {"expert": "picnn", "architecture": "separate"}, {}, []),
    ("ae_plus-bimodal", "ae_plus", "Bimodal", {}, {}, []),
    ("qt_opt-bimodal", "qt_opt", "Bimodal", {}, {}, []),
    ("picnn-bimodal", "picnn", "Bimodal", {}, {}, []),
    ("naf-bimodal", "naf", "Bimodal", {}, {}, []),
    ("wire_fitting-bimodal", "wire_fitting", "Bimodal", {}, {}, []),
    ("optimal_q-bimodal", "optimal_q", "Bimodal", {}, {}, []),
    ("sql-bimodal", "sql", "Bimodal", {}, {}, []),
    ("ac-bimodal+mean", "ac", "Bimodal", {"eval_action": "sample"}, {}, [{"eval_action": "mean"}]),
    ("ddpg-bimodal", "ddpg", "Bimodal", {}, {}, []),
    ("sac-bimodal+mean", "sac", "Bimodal", {"eval_action": "sample"}, {}, [{"eval_action": "mean"}]),
    ("greedy_ac-bimodal", "greedy_ac", "Bimodal", {}, {}, []),
    ("ae-pendulum", "ae", "Pendulum", {}, QUICK_PENDULUM, []),
    ("ae-separate-pendulum", "ae", "Pendulum", {"architecture": "separate"}, QUICK_PENDULUM, []),
    ("ae_plus-separate-pendulum", "ae_plus", "Pendulum",
     {"architecture": "separate", "num_samples": 1, "rho": 1.0}, QUICK_PENDULUM, []),
    ("qt_opt-pendulum", "qt_opt", "Pendulum", {}, QUICK_PENDULUM, []),
    ("picnn-pendulum", "picnn", "Pendulum", {}, {**QUICK_PENDULUM, "train_steps": 150, "eval_every": 75}, []),
    ("naf-pendulum", "naf", "Pendulum", {}, QUICK_PENDULUM, []),
    ("wire_fitting-pendulum", "wire_fitting", "Pendulum", {}, QUICK_PENDULUM, []),
    ("optimal_q-pendulum", "optimal_q", "Pendulum", {}, {**QUICK_PENDULUM, "train_steps": 100,
                                                          "eval_every": 50, "eval_episodes": 1}, []),
    ("sql-pendulum", "sql", "Pendulum", {}, QUICK_PENDULUM, []),
    ("ac-pendulum+mean", "ac", "Pendulum", {"eval_action": "sample"}, QUICK_PENDULUM,
     [{"eval_action": "mean"}]),
    ("ddpg-pendulum", "ddpg", "Pendulum", {}, QUICK_PENDULUM, []),
    ("sac-pendulum+mean", "sac", "Pendulum", {"eval_action": "sample"}, QUICK_PENDULUM,
     [{"eval_action": "mean"}]),
    ("greedy_ac-pendulum", "greedy_ac", "Pendulum", {}, QUICK_PENDULUM, []),
    ("ae-separate-halfcheetah", "ae", "HalfCheetah", {"architecture": "separate"}, QUICK_MUJOCO, []),
    ("ddpg-halfcheetah", "ddpg", "HalfCheetah", {}, QUICK_MUJOCO, []),
    ("sac-hopper", "sac", "Hopper", {}, QUICK_MUJOCO, []),
    ("ae-hopper", "ae", "Hopper", {}, QUICK_MUJOCO, []),
]


def fingerprint(name: str, agent: str, env: str, params: dict, protocol: dict,
                variants: list[dict]) -> dict[str, str]:
    """The SHA-256 of each configuration's result (the first is the trained one), keyed by name."""
    protocol = {**protocol, "diagnostics_every": 1}
    configs = [RunConfig.build(agent, env, {**params, **extra}, protocol=protocol)
               for extra in [{}, *variants]]
    return result_prints(name, run_together(configs, seed=3))


def group_fingerprint(name: str, agent: str, env: str, params: dict, protocol: dict,
                      variants: list[dict]) -> dict[str, str]:
    """The fingerprints of a group of three members (``--group``), keyed by name and member."""
    protocol = {**protocol, "diagnostics_every": 1, "group_width": GROUP_WIDTH}
    members = []
    for member, seed in enumerate((3, 4, 5)):
        faster = {}
        if member == 1:  # a neighbour at other learning rates, as a sweep's group has
            defaults = RunConfig.build(agent, env, params).agent_params()
            faster = {key: 2 * getattr(defaults, key) for key in per_member_params(agent)}
        configs = [RunConfig.build(agent, env, {**params, **faster, **extra}, protocol=protocol)
                   for extra in [{}, *variants]]
        members.append((configs, seed))
    prints = {}
    for member, results in enumerate(run_group(members)):
        prints.update(result_prints(f"{name}@{member}", results))
    return prints


def result_prints(name: str, results) -> dict[str, str]:
    prints = {}
    for index, result in enumerate(results):
        digest = hashlib.sha256()
        for values in (result.eval_steps, result.eval_means, result.eval_stds, result.episode_returns,
                       result.episode_lengths):
            digest.update(np.asarray(values, dtype=np.float64).tobytes())
        digest.update(repr((result.diverged, result.steps)).encode())
        digest.update(json.dumps(result.diagnostics).encode())
        prints[name if index == 0 else f"{name}#variant{index}"] = digest.hexdigest()
    return prints


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    action = parser.add_mutually_exclusive_group(required=True)
    action.add_argument("--write", metavar="FILE", help="write the fingerprints as JSON")
    action.add_argument("--compare", metavar="FILE", help="compare with fingerprints written earlier")
    parser.add_argument("--only", nargs="+", metavar="PREFIX", help="only the cases whose name starts so")
    parser.add_argument("--group", action="store_true",
                        help="train each case as a group of three members (the group engine)")
    args = parser.parse_args(argv)
    cases = [c for c in CASES if not args.only or any(c[0].startswith(p) for p in args.only)]
    if args.group:
        cases = [c for c in cases if c[2] in ("Bimodal", "Pendulum")]
    found: dict[str, str] = {}
    for case in cases:
        start = time.perf_counter()
        prints = (group_fingerprint if args.group else fingerprint)(*case)
        found.update(prints)
        print(f"{case[0]:<28} {time.perf_counter() - start:6.1f} s  {next(iter(prints.values()))[:16]}",
              flush=True)
    if args.write:
        with open(args.write, "w") as handle:
            json.dump(found, handle, indent=1, sort_keys=True)
        print(f"{len(found)} fingerprints written to {args.write}")
        return 0
    with open(args.compare) as handle:
        expected = json.load(handle)
    changed = sorted(name for name in found if expected.get(name) != found[name])
    for name in changed:
        print(f"CHANGED: {name}" if name in expected else f"NEW (not in {args.compare}): {name}")
    print(f"{len(found) - len(changed)} of {len(found)} fingerprints equal")
    return 1 if changed else 0


if __name__ == "__main__":
    sys.exit(main())
