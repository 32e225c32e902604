"""Actor-Expert learns the Bimodal bandit's global peak at the thesis' best setting (Table A.1)."""

import math

import pytest

from aectl.config import RunConfig
from aectl.runner import run

SEEDS = range(5)


@pytest.mark.slow
def test_actor_expert_reaches_the_global_peak_in_most_seeds():
    config = RunConfig.build("ae", "Bimodal", {"actor_lr": 5e-3, "expert_lr": 5e-2})
    finals = [run(config, seed).final for seed in SEEDS]
    # The global peak is 1.5 and the local one 1.0: >= 1.4 means the greedy action is within ~0.1
    # of a = +1. Measured over 30 seeds this setting gets there in most runs (see docs/agents.md).
    assert sum(f >= 1.4 for f in finals) >= 3, finals
    # And never ends away from both peaks: within one bump width (0.2) of a peak, where the reward
    # is at least exp(-1/2) of the peak's. (Seeds 0-9 with the original's mean-head initialiser:
    # 8 at the global peak, the lowest final 0.996; 30 runs with the code before it: 26 at the
    # global peak, the lowest 1.00; docs/results/bimodal-table-a1.)
    assert all(f >= math.exp(-0.5) for f in finals), finals


@pytest.mark.slow
def test_actor_expert_plus_reaches_the_global_peak_in_most_seeds():
    config = RunConfig.build("ae_plus", "Bimodal", {"actor_lr": 5e-3, "expert_lr": 1e-1})
    finals = [run(config, seed).final for seed in range(3)]
    assert sum(f >= 1.4 for f in finals) >= 2, finals
