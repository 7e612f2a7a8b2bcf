"""Transitions → fixed-length trajectory segments, and the bounded pool of recent segments D_σ.

Policy for episodes that end early (documented once, here):

- A segment never mixes two episodes. Each episode is cut into consecutive, non-overlapping windows of
  ``stored_length`` steps starting at the episode's first step.
- When an episode *terminates* (the robot fell, the task ended) inside a window, the window is kept and padded
  with **absorbing steps**: their ``mask`` is False, their observations/actions are zero and their true reward is 0
  (the environment pays nothing after termination). The reward model gives every absorbing step a *learned*
  reward (see :mod:`sb3_sequel.reward_model`), so "falling early" is something the teacher's labels can punish.
  Short episodes therefore never starve the loop: every terminated episode yields at least one segment.
- When an episode is *truncated* (time limit) inside a window, the partial window is dropped: the episode did not
  end, so padding it as absorbing would misstate what happened.
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from typing import Any

import numpy as np


@dataclass
class Segments:
    """A batch of N segments of length L.

    :param obs: (N, L, obs_dim) float32 flattened observations s_t
    :param actions: (N, L, act_dim) float32 flattened actions a_t
    :param rewards: (N, L) float32 true environment rewards (0 on absorbing steps)
    :param mask: (N, L) bool, True on real steps, False on absorbing padding
    :param states: (N, L, state_dim) float64 render states (physics state per step) or None when not recorded
    """

    obs: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    mask: np.ndarray
    states: np.ndarray | None = None

    def __len__(self) -> int:
        return int(self.obs.shape[0])

    @property
    def length(self) -> int:
        return int(self.obs.shape[1])

    def __getitem__(self, idx: np.ndarray | slice | int) -> Segments:
        if isinstance(idx, (int, np.integer)):
            idx = np.array([idx])
        return Segments(
            self.obs[idx],
            self.actions[idx],
            self.rewards[idx],
            self.mask[idx],
            None if self.states is None else self.states[idx],
        )

    def window(self, start: int, length: int) -> Segments:
        """The same segments restricted to steps ``start … start + length - 1``."""
        sl = slice(start, start + length)
        return Segments(
            self.obs[:, sl],
            self.actions[:, sl],
            self.rewards[:, sl],
            self.mask[:, sl],
            None if self.states is None else self.states[:, sl],
        )

    def features(self) -> np.ndarray:
        """(N, L, obs_dim + act_dim) concatenation of observations and actions."""
        return np.concatenate([self.obs, self.actions], axis=-1)

    def returns(self) -> np.ndarray:
        """(N,) undiscounted true return of each segment."""
        return self.rewards.sum(axis=1)

    @staticmethod
    def concatenate(parts: list[Segments]) -> Segments:
        has_states = all(p.states is not None for p in parts)
        return Segments(
            np.concatenate([p.obs for p in parts]),
            np.concatenate([p.actions for p in parts]),
            np.concatenate([p.rewards for p in parts]),
            np.concatenate([p.mask for p in parts]),
            np.concatenate([p.states for p in parts]) if has_states else None,  # type: ignore[misc]
        )

    def as_dict(self, prefix: str = "") -> dict[str, np.ndarray]:
        out = {}
        for f in fields(self):
            value = getattr(self, f.name)
            if value is not None:
                out[prefix + f.name] = value
        return out


class SegmentBuffer:
    """A FIFO pool of the most recent segments (the paper's D_σ), with a fixed capacity.

    :param capacity: the most segments kept; the oldest are overwritten first
    :param length: the stored length of every segment (``segment_length + 2 * crop_window``)
    :param obs_dim: flattened observation size
    :param act_dim: flattened action size
    """

    def __init__(self, capacity: int, length: int, obs_dim: int, act_dim: int) -> None:
        if capacity < 2:
            raise ValueError(f"capacity must be at least 2 segments, got {capacity}")
        if length < 1:
            raise ValueError(f"length must be a positive number of steps, got {length}")
        self.capacity = capacity
        self.length = length
        self.obs_dim = obs_dim
        self.act_dim = act_dim
        self.obs = np.zeros((capacity, length, obs_dim), dtype=np.float32)
        self.actions = np.zeros((capacity, length, act_dim), dtype=np.float32)
        self.rewards = np.zeros((capacity, length), dtype=np.float32)
        self.mask = np.zeros((capacity, length), dtype=bool)
        self.states: np.ndarray | None = None
        # Global index of each stored segment, to tell "collected since the last session" from older ones.
        self.serial = np.full(capacity, -1, dtype=np.int64)
        self.total_added = 0

    def __len__(self) -> int:
        return min(self.total_added, self.capacity)

    def add(self, segments: Segments) -> None:
        n = len(segments)
        if n == 0:
            return
        if segments.length != self.length:
            raise ValueError(f"segments have length {segments.length}, the buffer stores length {self.length}")
        sizes = (segments.obs.shape[1:], segments.actions.shape[1:])
        if sizes != ((self.length, self.obs_dim), (self.length, self.act_dim)):  # numpy would broadcast some
            raise ValueError(
                f"segments have obs of shape {sizes[0]} and actions of shape {sizes[1]} per segment, the buffer "
                f"stores {(self.length, self.obs_dim)} and {(self.length, self.act_dim)}"
            )
        if n > self.capacity:
            segments = segments[np.arange(n - self.capacity, n)]
            self.total_added += n - self.capacity
            n = self.capacity
        slots = (self.total_added + np.arange(n)) % self.capacity
        self.obs[slots] = segments.obs
        self.actions[slots] = segments.actions
        self.rewards[slots] = segments.rewards
        self.mask[slots] = segments.mask
        if segments.states is not None:
            states = segments.states
            if self.states is None:
                self.states = np.zeros((self.capacity, self.length, states.shape[-1]), dtype=np.float64)
            elif states.shape[-1] != self.states.shape[-1]:
                # render states of another size (a run resumed from a checkpoint recorded before the render state
                # carried the episode's layout): the narrower ones are padded with NaN, which the renderer reads
                # as "not recorded" (sb3_sequel.render.EpisodeLayout)
                width = max(states.shape[-1], self.states.shape[-1])
                self.states, states = pad_last_axis(self.states, width), pad_last_axis(states, width)
            self.states[slots] = states
        elif self.states is not None:  # no render states: zeros (as before the first), never a former segment's
            self.states[slots] = 0.0
        self.serial[slots] = self.total_added + np.arange(n)
        self.total_added += n

    def indices(self, newer_than: int = -1, most_recent: int | None = None) -> np.ndarray:
        """Slots of stored segments with serial > ``newer_than``, optionally only the ``most_recent`` ones."""
        valid = np.flatnonzero(self.serial > newer_than)
        if most_recent is not None and len(valid) > most_recent:
            order = np.argsort(self.serial[valid])
            valid = valid[order[len(order) - max(most_recent, 0) :]]
        return valid

    def get(self, slots: np.ndarray) -> Segments:
        return Segments(
            self.obs[slots],
            self.actions[slots],
            self.rewards[slots],
            self.mask[slots],
            None if self.states is None else self.states[slots],
        )

    def all(self) -> Segments:
        return self.get(self.indices())

    #: the arrays of :meth:`state`, one row per slot
    STATE_ARRAYS = ("obs", "actions", "rewards", "mask", "states", "serial")

    def state(self) -> dict[str, Any]:
        """Every slot and counter, for a checkpoint (:meth:`load_state` restores it)."""
        return {**{key: getattr(self, key) for key in self.STATE_ARRAYS}, "total_added": self.total_added}

    def load_state(self, state: dict[str, Any]) -> None:
        """Take the slots and counters of :meth:`state`, whose segments must have this buffer's length and sizes (its
        capacity becomes the state's)."""
        obs, actions = np.asarray(state["obs"]), np.asarray(state["actions"])
        shapes = (obs.shape[1:], actions.shape[1:])
        if obs.ndim != 3 or shapes != ((self.length, self.obs_dim), (self.length, self.act_dim)):
            raise ValueError(
                f"the state holds segments of shape {shapes[0]} with {shapes[1]} actions, this buffer stores "
                f"{(self.length, self.obs_dim)} with {(self.length, self.act_dim)}"
            )
        capacity = obs.shape[0]
        expected = {"rewards": (capacity, self.length), "mask": (capacity, self.length), "serial": (capacity,)}
        for key in self.STATE_ARRAYS:
            value = state[key]
            if value is not None and len(value) != capacity:
                raise ValueError(f"the state's {key} has {len(value)} rows, its obs {capacity}")
            if key in expected and np.shape(value) != expected[key]:
                raise ValueError(f"the state's {key} has shape {np.shape(value)}, expected {expected[key]}")
        if capacity < 2:
            raise ValueError(f"capacity must be at least 2 segments, got {capacity}")
        self.capacity = capacity
        self.obs, self.actions = obs, actions
        self.rewards, self.mask = np.asarray(state["rewards"]), np.asarray(state["mask"])
        self.states = None if state["states"] is None else np.asarray(state["states"])
        self.serial = np.asarray(state["serial"])
        self.total_added = int(state["total_added"])


def pad_last_axis(values: np.ndarray, width: int) -> np.ndarray:
    """``values`` (float64) widened along the last axis to ``width`` with NaN."""
    values = np.asarray(values, dtype=np.float64)
    return np.pad(values, [(0, 0)] * (values.ndim - 1) + [(0, width - values.shape[-1])], constant_values=np.nan)


class SegmentRecorder:
    """Cuts the stream of vectorized transitions into segments, with no Python loop over envs on ordinary steps.

    Each env writes into its own window of ``length`` steps; a window is emitted to the :class:`SegmentBuffer`
    when it is full or when its episode terminates (absorbing padding), and dropped when its episode is truncated.

    :param n_envs: number of parallel environments
    :param buffer: the pool that receives finished segments
    """

    def __init__(self, n_envs: int, buffer: SegmentBuffer) -> None:
        self.n_envs = n_envs
        self.buffer = buffer
        length = buffer.length
        self._obs = np.zeros((n_envs, length, buffer.obs_dim), dtype=np.float32)
        self._actions = np.zeros((n_envs, length, buffer.act_dim), dtype=np.float32)
        self._rewards = np.zeros((n_envs, length), dtype=np.float32)
        self._states: np.ndarray | None = None
        self._pos = np.zeros(n_envs, dtype=np.int64)
        self._arange = np.arange(n_envs)

    def reset(self) -> None:
        """Forget partial windows (after the envs were reset from outside)."""
        self._pos[:] = 0

    def add(
        self,
        obs: np.ndarray,
        actions: np.ndarray,
        rewards: np.ndarray,
        terminated: np.ndarray,
        truncated: np.ndarray,
        states: np.ndarray | None = None,
    ) -> None:
        """Record one vectorized step: (s_t, a_t, r_t) per env and how the step ended."""
        length = self.buffer.length
        pos = self._pos
        self._obs[self._arange, pos] = obs
        self._actions[self._arange, pos] = actions
        self._rewards[self._arange, pos] = rewards
        if states is not None:
            if self._states is None:
                self._states = np.zeros((self.n_envs, length, states.shape[-1]), dtype=np.float64)
            self._states[self._arange, pos] = states
        pos += 1
        full = pos >= length
        ended = full | terminated | truncated
        if not ended.any():
            return
        emit = np.flatnonzero(full | (terminated & ~full))
        if len(emit):
            mask = np.arange(length)[None, :] < pos[emit, None]
            self.buffer.add(
                Segments(
                    np.where(mask[..., None], self._obs[emit], 0.0).astype(np.float32),
                    np.where(mask[..., None], self._actions[emit], 0.0).astype(np.float32),
                    np.where(mask, self._rewards[emit], 0.0).astype(np.float32),
                    mask,
                    None if self._states is None else np.where(mask[..., None], self._states[emit], 0.0),
                )
            )
        pos[ended] = 0
