"""Every member of a group evaluated in one batch of episodes, one stacked forward pass per step.

A single run's evaluator steps its ``eval_episodes`` episodes together (aectl/evaluator.py). Here
the episodes of all members due at a step are stepped together: one set of batched episodes
(envs/batched_episodes.py) as long as all of theirs, holding each member's own episode generators
and seeds in its slice, and acting through the stacked agent on [members, episodes, obs] at once.
An evaluation that draws random numbers (a sampled action: Actor-Critic, Soft Actor-Critic, Soft
Q-learning; a search from random starts: QT-Opt, PICNN) draws from each member's own evaluation
generator, in the shapes its own evaluator draws, and the generator goes back to that evaluator
after: each member's returns, generator states and recorded results are those its own evaluator
would give with the same actions; the actions are the stacked network's, which is how the group
trains too. Each way of evaluating (the configuration's evaluation-only parameters, such as
Actor-Expert's gradient ascent after its greedy action) takes passes of its own. Where this does
not apply (episodes that gymnasium steps), the caller evaluates the configuration with its run's
own agent and evaluator. Which way a configuration is evaluated depends on the
configuration alone, so its numbers do not depend on its group.
"""

from __future__ import annotations

from typing import Sequence, cast

import numpy as np
import torch

from aectl.evaluations import Evaluated
from aectl.runner import Run
from agents.params import evaluation_choices
from envs.batched_episodes import batched_episodes
from envs.episodes import SeededEpisodes


def evaluated_together(runs: Sequence[Run]) -> list[tuple[int, Evaluated]]:
    """The (run index, configuration) pairs whose evaluation the stack computes: every live
    configuration evaluated in batched episodes (the others step gymnasium's environments).
    Which way a configuration is evaluated depends on it alone, never on its group or its variants."""
    return [(k, member) for k, run in enumerate(runs) for member in run.evaluations.live()
            if isinstance(member.evaluate.episodes, SeededEpisodes)]


def evaluate_together(pairs: Sequence[tuple[int, Evaluated]], slots: Sequence[int], stack, width: int,
                      steps: Sequence[int]) -> None:
    """Evaluate each configuration of ``pairs`` (run index into ``slots``, the runs' places in the
    stack, and into ``steps``, the runs' steps, and the configuration), recording each one's result."""
    members = [member for _, member in pairs]
    places = [slots[k] for k, _ in pairs]
    episodes = [cast(SeededEpisodes, member.evaluate.episodes) for member in members]
    n = len(episodes[0].generators)
    config = members[0].config
    together = batched_episodes(config.env_id, config.env_kwargs, n * len(members))
    assert isinstance(together, SeededEpisodes), "batched episodes keep seeded generators"
    seeds: list[int | None] = []
    for k, member in enumerate(members):
        together.generators[k * n:(k + 1) * n] = episodes[k].generators
        seeds += member.evaluate.seeds
        member.evaluate.seeds = [None] * n
    # A sampling member's evaluation generator; the other slots of a pass draw from a throwaway one.
    action_generators = [member.evaluate.action_generator() if stack.evaluation_draws(member.params)
                         else None for member in members]
    throwaway = torch.Generator()
    # Each configuration's rows go to its run's slot: two configurations of one run take two
    # passes, one slot each, and each way of evaluating takes passes of its own. A pass is the
    # same at every step of the episodes: its rows, their slots, its parameters and its generators.
    passes = []
    for rows in _passes(places, [evaluation_way(member.params) for member in members]):
        taken = [places[k] for k in rows]
        generators: list[torch.Generator] | None = None
        if action_generators[rows[0]] is not None:
            generators = [throwaway] * width
            for k, slot in zip(rows, taken):
                generators[slot] = cast(torch.Generator, action_generators[k])
        passes.append((rows, taken, stack.evaluation_params(members[rows[0]].params), generators))
    non_finite = np.zeros(len(members), dtype=bool)
    whole = list(range(width))

    def act(obs: np.ndarray) -> np.ndarray:
        # One stacked forward per pass and batch of evaluation episodes.
        by_member = torch.from_numpy(obs).to(stack.device).reshape(len(members), n, -1)
        actions = np.zeros((len(members), n, stack.action_dim), dtype=np.float32)
        for rows, taken, params, generators in passes:
            full = rows == taken == whole   # a full group's one pass: every member at its own slot
            if full:
                padded = by_member
            else:
                padded = by_member.new_zeros((width, *by_member.shape[1:]))
                padded[taken] = by_member[rows]
            with stack.evaluating_with(params):
                computed = (stack.evaluation_actions(padded) if generators is None
                            else stack.sampled_evaluation_actions(padded, generators))
            actions[rows] = stack.on_host(computed if full else computed[taken])
        bad = ~np.isfinite(actions).reshape(len(members), -1).all(axis=1)
        non_finite[:] |= bad
        actions[bad] = 0.0   # a member whose policy diverged: its episodes go on, its result is void
        return actions.reshape(len(members) * n, -1)

    returns = together.run(act, seeds).reshape(len(members), n)
    for k, (run_index, member) in enumerate(pairs):
        episodes[k].generators[:] = together.generators[k * n:(k + 1) * n]
        action_generator = action_generators[k]
        if action_generator is not None:
            member.evaluate.action_rng = action_generator.get_state()
        if non_finite[k] or not np.isfinite(returns[k]).all():
            member.result.diverged = True
            continue
        member.result.eval_steps.append(steps[run_index])
        member.result.eval_means.append(float(returns[k].mean()))
        member.result.eval_stds.append(float(returns[k].std()))


def evaluation_way(params) -> tuple:
    """What a configuration's evaluation-only parameters say (the way it evaluates): the
    configurations of one pass share it."""
    return tuple(getattr(params, name) for name in evaluation_choices(type(params)))


def _passes(places: Sequence[int], ways: Sequence[tuple]) -> list[list[int]]:
    """Indices of ``places`` split into passes in which no slot appears twice and every
    configuration is evaluated the same way (``ways``)."""
    passes: list[list[int]] = []
    for k, place in enumerate(places):
        for rows in passes:
            if ways[rows[0]] == ways[k] and all(places[j] != place for j in rows):
                rows.append(k)
                break
        else:
            passes.append([k])
    return passes
