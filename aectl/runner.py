"""One run of the study's protocol, from a config and a seed to a RunResult.

    evaluate the greedy policy at step 0
    for t = 1 .. train_steps:
        act, step the environment, store the transition
        one gradient update once the buffer holds more than one batch
        at episode end: record its return and length, reset
        every eval_every steps: evaluate the greedy policy (no exploration) in separate envs

With ``diagnostics_every`` N in the protocol, the update of every N-th step is recorded: what the
agent notes about it (losses, mean Q, ...: agents/diagnostics.py) goes into the result's
``diagnostics``. The agent computes those values only for the updates recorded and draws no random
number for them, so a run with diagnostics trains and evaluates bit for bit as one without.

The runner knows agents and environments but nothing of databases. Every random source derives
from the seed, so the same (config, seed) gives bitwise the same result on the same machine. A NaN
or infinity in a loss, an action or a return ends the run as *diverged*, keeping the evaluations
it reached; it is a result, not an error.

Evaluation draws its random numbers from streams of its own, so how a run evaluates never changes
how it trains; ``run_together`` uses that to train once for configurations that differ only in how
they evaluate (sample vs mean action), giving each the result of its own run.

A run is a ``Run`` object whose whole state can be captured (``state_dict``) and restored
(``load_state_dict``) between two steps; ``run(checkpoint=...)`` saves it every so often and when
asked to stop, and resumes from it, so an interrupted-and-resumed run gives bitwise the result of
an uninterrupted one (see aectl/checkpoint.py and docs/checkpoints.md).

This module is the protocol's loop. Its parts live beside it: the configurations a run evaluates
and their results (aectl/evaluations.py), one configuration's evaluation episodes
(aectl/evaluator.py, and envs/batched_episodes.py for the environments that batch them), the
checkpoint's content (aectl/run_state.py) and the wall time (aectl/stopwatch.py).
"""

from __future__ import annotations

import contextlib
import logging
import math
from typing import Callable, Protocol, Sequence, TypeVar

import numpy as np
import torch
from gymnasium.spaces import Box

from aectl import run_state
from aectl.checkpoint import CheckpointMismatch
from aectl.config import RunConfig
from aectl.evaluations import Evaluations, check_variants
from aectl.evaluator import EvaluationStopped, Evaluator
from aectl.memory import keep_freed_memory
from aectl.run_result import Diverged, RunResult, finite
from aectl.stopwatch import Stopwatch
from agents.base import Agent
from agents.registry import get_agent
from agents.replay import ReplayBuffer
from envs.factory import make_env

__all__ = ["Checkpoint", "Run", "RunInterrupted", "RunResult", "flushing_denormals", "run", "run_together"]

# Independent random streams derived from one run seed (the evaluator's: aectl/evaluator.py).
AGENT_STREAM, REPLAY_STREAM = 1, 2

log = logging.getLogger(__name__)


class RunInterrupted(Exception):
    """The caller asked the run to stop (a signal reached the worker) before it finished.

    ``saved``: whether the run's state was handed to its checkpoint as it stopped. A stop between two
    steps saves; a stop in the middle of an evaluation does not (the state there is half a step), and
    the job resumes from its last periodic checkpoint.
    """

    def __init__(self, message: str, saved: bool = True):
        super().__init__(message)
        self.saved = saved


@contextlib.contextmanager
def flushing_denormals():
    """Treat subnormal floats as zero while an agent updates (torch.set_flush_denormal).

    Adam's moment estimates of a weight whose gradient has become zero (a dead unit) decay
    geometrically through the subnormal range, where x86 arithmetic is tens of times slower: a
    3,000-step Actor-Expert run on Pendulum took 16% less time without them. Flushing them can
    change a number only where a value below 1.2e-38 would have mattered; in the runs
    docs/performance.md compares with and without it the results are bitwise the same, only Adam's
    tiniest moments differ. Scoped to the update, so that environments (MuJoCo, numpy) compute as
    they always do; the default, off, is restored after.
    """
    torch.set_flush_denormal(True)
    try:
        yield
    finally:
        torch.set_flush_denormal(False)


class Checkpoint(Protocol):
    """Where a run keeps its state (aectl.checkpoint.JobCheckpoint is one)."""

    def load(self) -> dict | None: ...
    def save(self, state: dict) -> None: ...
    def due(self) -> bool: ...  # the interval policy: is a periodic save due now?


class Run:
    """One run between two steps: environment, agent, replay buffer, evaluations and partial results.

    ``train`` drives it to the end; ``state_dict`` / ``load_state_dict`` capture and restore it
    whole (aectl/run_state.py), so that training can stop after any step and go on later, in
    another process.

    ``variants``: configurations that differ from ``config`` only in evaluation-only parameters
    (``config.evaluation_variants()``); the run trains once, as ``config`` does, and evaluates each
    its own way (aectl/evaluations.py).
    """

    def __init__(self, config: RunConfig, seed: int,
                 on_progress: Callable[[int, int], None] | None = None,
                 variants: Sequence[RunConfig] = ()):
        self.stopwatch = Stopwatch()
        keep_freed_memory()  # once per process: updates reuse their tensors' memory (aectl/memory.py)
        self.config, self.seed, self.on_progress = config, seed, on_progress
        self.protocol = proto = config.protocol
        check_variants(config, variants)
        # The order of construction fixes what the seeded torch generator produces: keep it.
        torch.manual_seed(seed)
        agent_cls = get_agent(config.agent)
        self.env = make_env(config.env, seed=seed, env_id=config.env_id, **config.env_kwargs)
        observation_space, action_space = self.env.observation_space, self.env.action_space
        if not isinstance(observation_space, Box) or not isinstance(action_space, Box):
            self.env.close()
            raise ValueError(f"environment {config.env_id}: the agents need continuous (Box) spaces")
        self.evaluations = Evaluations((config, *variants), seed)
        self.agent: Agent = agent_cls(observation_space, action_space, self.evaluations.members[0].params,
                                      np.random.default_rng([seed, AGENT_STREAM]))
        self.buffer = ReplayBuffer(min(proto["buffer_size"], proto["train_steps"]), self.agent.obs_dim,
                                   self.agent.action_dim, np.random.default_rng([seed, REPLAY_STREAM]))
        self.started = False           # the step-0 evaluation and first reset are done
        self.t = 0                     # training steps taken
        self.obs: np.ndarray | None = None
        self.episode_return, self.episode_length = 0.0, 0
        self.should_stop: Callable[[], bool] | None = None  # polled inside evaluations too (train)

    @property
    def result(self) -> RunResult:
        """The result of ``config`` (``results`` holds every variant's)."""
        return self.evaluations.members[0].result

    @property
    def results(self) -> list[RunResult]:
        return self.evaluations.results

    @property
    def evaluate(self) -> Evaluator:
        """The evaluator of ``config``."""
        return self.evaluations.members[0].evaluate

    @property
    def finished(self) -> bool:
        return not self.evaluations.live() or self.t >= self.protocol["train_steps"]

    def wall_time(self) -> float:
        return self.stopwatch.seconds()

    # -- the protocol ----------------------------------------------------------------------------
    def begin(self, evaluate: bool = True) -> None:
        """The step-0 evaluation and the first reset (``evaluate=False``: the reset only, for probes
        that time training steps and never report a result)."""
        if evaluate:
            self.evaluations.evaluate(self.agent, 0, self.should_stop)
        self.obs, _ = self.env.reset()
        self.agent.start_episode()
        self.started = True

    def step(self) -> None:
        """Training step t + 1: act, store, update, handle the episode's end, evaluate on schedule."""
        assert self.obs is not None, "a run steps after begin()"
        transition = self.take(self.agent.act(self.obs))
        if self.ready_to_learn():
            loss = self.update(self.buffer.sample(self.protocol["batch_size"]), self.t)
            if not math.isfinite(loss):
                raise Diverged("non-finite loss")
        self.end_step(*transition)

    # The phases of a step, which the group engine (aectl/group_runner.py) calls for each member
    # around one update of all members together.
    def take(self, action: np.ndarray) -> tuple[np.ndarray, bool, bool]:
        """Step the environment with ``action`` and store the transition; returns (next observation,
        terminated, truncated) for ``end_step``."""
        if not finite(action):
            raise Diverged("non-finite action")
        next_obs, step_reward, terminated, truncated, _ = self.env.step(action)
        reward = float(step_reward)
        self.buffer.add(self.obs, action, reward, next_obs, terminated)
        self.t += 1
        self.evaluations.took_step(self.t)
        self.episode_return += reward
        self.episode_length += 1
        return next_obs, bool(terminated), bool(truncated)

    def ready_to_learn(self) -> bool:
        """Whether this step updates: once the buffer holds more than one batch."""
        return len(self.buffer) > self.protocol["batch_size"]

    def end_step(self, next_obs: np.ndarray, terminated: bool, truncated: bool,
                 evaluate: bool = True) -> None:
        """After the update: end the episode if it ended, evaluate on schedule (unless the caller
        evaluates, ``evaluate=False``), report progress."""
        t, proto = self.t, self.protocol
        if terminated or truncated:
            if not math.isfinite(self.episode_return):
                raise Diverged("non-finite episode return")
            self.evaluations.ended_episode(self.episode_return, self.episode_length)
            self.episode_return, self.episode_length = 0.0, 0
            self.obs, _ = self.env.reset()
            self.agent.start_episode()
        else:
            self.obs = next_obs
        if evaluate and self.evaluation_due():
            self.evaluations.evaluate(self.agent, t, self.should_stop)
        if self.on_progress:  # reads nothing of the run's state, so results stay as they are
            self.on_progress(t, proto["train_steps"])

    def evaluation_due(self) -> bool:
        return self.t % self.protocol["eval_every"] == 0

    def diagnostics_due(self, t: int) -> bool:
        """Whether the update of step t is recorded (protocol ``diagnostics_every``)."""
        every = self.protocol.get("diagnostics_every", 0)
        return bool(every) and t % every == 0

    def update(self, batch, t: int) -> float:
        """The agent's update at step t; every diagnostics_every steps it also records what the
        agent notes about it, for every configuration still running (they share the training)."""
        if not self.diagnostics_due(t):
            with flushing_denormals():
                return self.agent.update(batch)
        with flushing_denormals(), self.agent.recording_diagnostics() as noted:
            loss = self.agent.update(batch)
        self.evaluations.noted(t, noted)
        return loss

    def train(self, should_stop: Callable[[], bool] | None = None,
              checkpoint: Checkpoint | None = None) -> RunResult:
        """Run to the end and return ``config``'s result (``results``: every variant's);
        ``should_stop`` is polled before every step (then the state is saved to ``checkpoint``, if
        given, and RunInterrupted raised), ``checkpoint.due()`` after every step, and inside an
        evaluation at every step of its episodes (then RunInterrupted is raised with nothing saved)."""
        self.should_stop = should_stop
        try:
            if not self.started:
                self.begin()
            while not self.finished:
                if should_stop and should_stop():
                    if checkpoint is not None:
                        checkpoint.save(self.state_dict())
                    raise RunInterrupted(f"stopped at step {self.t}")
                self.step()
                if checkpoint is not None and not self.finished and checkpoint.due():
                    checkpoint.save(self.state_dict())
        except EvaluationStopped:
            raise RunInterrupted(f"stopped during the evaluation at step {self.t}", saved=False) from None
        except Diverged:
            self.evaluations.diverge()
        except (RuntimeError, ValueError):
            # Non-finite weights can make an operation fail before any loss turns NaN (a mixture
            # whose weights are NaN cannot be sampled): that is divergence too, anything else is a bug.
            if self.agent.parameters_finite():
                raise
            self.evaluations.diverge()
        self.evaluations.charge(self.wall_time())
        return self.result

    # -- checkpoints -----------------------------------------------------------------------------
    def state_dict(self) -> dict:
        """Everything that decides the rest of the run, between two steps."""
        return run_state.capture(self)

    def load_state_dict(self, state: dict) -> None:
        """Continue from ``state``; raises CheckpointMismatch if it belongs to another run."""
        run_state.restore(self, state)

    def close(self) -> None:
        self.env.close()
        self.evaluations.close()

    def __enter__(self) -> "Run":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def run(config: RunConfig, seed: int, *, should_stop: Callable[[], bool] | None = None,
        on_progress: Callable[[int, int], None] | None = None,
        checkpoint: Checkpoint | None = None) -> RunResult:
    """Train and evaluate one agent; ``should_stop`` is polled before every step, ``on_progress(t, T)``
    called after every step (t of T training steps taken).

    With ``checkpoint`` the run resumes from ``checkpoint.load()`` when that holds a state of this
    (config, seed), saves whenever ``checkpoint.due()`` and when ``should_stop`` stops it. A
    checkpoint of another run, or one that cannot be restored, is ignored (logged) and the run
    starts from step 0: always correct, only slower.
    """
    return run_together([config], seed, should_stop=should_stop, on_progress=on_progress,
                        checkpoint=checkpoint)[0]


def run_together(configs: Sequence[RunConfig], seed: int, *,
                 should_stop: Callable[[], bool] | None = None,
                 on_progress: Callable[[int, int], None] | None = None,
                 checkpoint: Checkpoint | None = None, device: str = "cpu") -> list[RunResult]:
    """``run`` for configurations that differ only in how they evaluate: one training, each
    configuration's own result, in order (the same results as separate runs, see ``Run``).
    ``device``: where the group engine computes; a run outside it trains on the host."""
    state = checkpoint.load() if checkpoint is not None else None
    if configs[0].protocol.get("group_width"):  # the group engine, as a group of one
        from aectl.group_runner import run_one_in_group
        return run_one_in_group(configs, seed, should_stop=should_stop, on_progress=on_progress,
                                checkpoint=checkpoint, state=state, device=device)

    with restored_run(configs, seed, state, on_progress) as this_run:
        this_run.train(should_stop, checkpoint)
        return this_run.results


def restored_run(configs: Sequence[RunConfig], seed: int, state: dict | None,
                 on_progress: Callable[[int, int], None] | None = None) -> Run:
    """A Run of ``configs`` (the first trains, the others are its evaluation variants) restored
    from a checkpoint's ``state``, or a fresh one when there is none or it cannot be restored."""
    def restored(state: dict | None) -> Run:
        this_run = Run(configs[0], seed, on_progress, configs[1:])
        if state is not None:
            try:
                this_run.load_state_dict(state)
            except Exception:
                this_run.close()  # it may be half-restored
                raise
        return this_run

    return restored_or_fresh(restored, state)


R = TypeVar("R")


def restored_or_fresh(build: Callable[[dict | None], R], state: dict | None) -> R:
    """``build(state)``: a run restored from a checkpoint's state; when that fails (another run's
    checkpoint, or one that cannot be restored), logged and ``build(None)``, a fresh run.
    ``build`` closes what it built before it raises."""
    if state is None:
        return build(None)
    try:
        return build(state)
    except Exception as error:
        reason = error if isinstance(error, CheckpointMismatch) else f"{type(error).__name__}: {error}"
        log.warning("ignoring checkpoint: %s; starting from step 0", reason)
        return build(None)
