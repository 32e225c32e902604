"""Experience replay with storage allocated once, sampled with the run's own generator."""

from __future__ import annotations

from typing import NamedTuple, Sequence

import numpy as np
import torch


class Batch(NamedTuple):
    obs: torch.Tensor        # [B, obs_dim]
    actions: torch.Tensor    # [B, action_dim]
    rewards: torch.Tensor    # [B]
    next_obs: torch.Tensor   # [B, obs_dim]
    not_done: torch.Tensor   # [B]: 0 where the episode terminated (no bootstrap), else 1


class ReplayBuffer:
    """A ring buffer of transitions. Truncated episodes still bootstrap: only ``terminated`` stops it.

    The storage is numpy arrays with torch views of the same memory (``obs``, ``actions``, ...):
    one transition is written and one batch gathered by numpy indexing, which costs a few
    microseconds where a torch indexing call per field cost several times that. Writing a value
    casts it to float32 exactly as torch.as_tensor did (round to nearest).
    """

    FIELDS = ("obs", "actions", "rewards", "next_obs", "not_done")

    def __init__(self, capacity: int, obs_dim: int, action_dim: int, rng: np.random.Generator):
        self.capacity = capacity
        self.rng = rng
        self.arrays = {"obs": np.zeros((capacity, obs_dim), np.float32),
                       "actions": np.zeros((capacity, action_dim), np.float32),
                       "rewards": np.zeros(capacity, np.float32),
                       "next_obs": np.zeros((capacity, obs_dim), np.float32),
                       "not_done": np.zeros(capacity, np.float32)}
        self.obs, self.actions, self.rewards, self.next_obs, self.not_done = (
            torch.from_numpy(self.arrays[name]) for name in self.FIELDS)
        self.size = 0
        self.cursor = 0

    def __len__(self) -> int:
        return self.size

    def add(self, obs, action, reward: float, next_obs, terminated: bool) -> None:
        i, arrays = self.cursor, self.arrays
        arrays["obs"][i] = obs
        arrays["actions"][i] = action
        arrays["rewards"][i] = float(reward)
        arrays["next_obs"][i] = next_obs
        arrays["not_done"][i] = 0.0 if terminated else 1.0
        self.cursor = (i + 1) % self.capacity
        self.size = min(self.size + 1, self.capacity)

    def indices(self, batch_size: int) -> np.ndarray:
        """The positions of the next batch, drawn from the buffer's generator."""
        return self.rng.integers(0, self.size, size=batch_size)

    def sample(self, batch_size: int) -> Batch:
        idx = self.indices(batch_size)
        arrays = self.arrays
        return Batch(*(torch.from_numpy(arrays[name][idx]) for name in self.FIELDS))

    def store_in(self, arrays: dict[str, np.ndarray]) -> None:
        """Keep the transitions in ``arrays`` (one per field, of this buffer's shapes) from now on,
        with what the buffer holds copied there."""
        for name in self.FIELDS:
            arrays[name][:self.size] = self.arrays[name][:self.size]   # the rest was never written
        self.arrays = arrays
        self.obs, self.actions, self.rewards, self.next_obs, self.not_done = (
            torch.from_numpy(arrays[name]) for name in self.FIELDS)

    def state_dict(self) -> dict:
        n = self.size
        return {"obs": self.obs[:n].clone(), "actions": self.actions[:n].clone(),
                "rewards": self.rewards[:n].clone(), "next_obs": self.next_obs[:n].clone(),
                "not_done": self.not_done[:n].clone(), "size": n, "cursor": self.cursor,
                "rng": self.rng.bit_generator.state}

    def load_state_dict(self, state: dict) -> None:
        n = state["size"]
        for name in ("obs", "actions", "rewards", "next_obs", "not_done"):
            getattr(self, name)[:n] = state[name]
        self.size, self.cursor = n, state["cursor"]
        if "rng" in state:
            self.rng.bit_generator.state = state["rng"]


class StackedReplay:
    """The replay buffers of a group's runs in one storage per field, [runs, capacity, ...].

    Each buffer keeps its own generator, size and cursor and writes into its own slice, so it
    draws and holds what it would alone (and checkpoints as it would); a batch for every member
    of the group is then one gather per field instead of one per field and member, and comes out
    stacked.
    """

    def __init__(self, buffers: Sequence[ReplayBuffer]):
        self.buffers = list(buffers)
        # Zeros, as a buffer's own storage starts: memory is taken as transitions arrive.
        self.arrays = {name: np.zeros((len(self.buffers), *self.buffers[0].arrays[name].shape), np.float32)
                       for name in ReplayBuffer.FIELDS}
        for k, buffer in enumerate(self.buffers):
            buffer.store_in({name: stacked[k] for name, stacked in self.arrays.items()})

    def sample(self, members: Sequence[int], width: int, batch_size: int) -> Batch:
        """A batch of each of ``members`` (indices into the buffers) at its own slot of ``width``,
        fields [width, batch_size, ...], drawn as each buffer's ``sample`` draws; every other
        slot holds the first member's batch (its computation is discarded)."""
        rows = np.full(width, members[0])
        rows[list(members)] = members
        drawn = {i: self.buffers[i].indices(batch_size) for i in members}
        positions = np.stack([drawn[i] for i in rows])
        return Batch(*(torch.from_numpy(self.arrays[name][rows[:, None], positions])
                       for name in ReplayBuffer.FIELDS))
