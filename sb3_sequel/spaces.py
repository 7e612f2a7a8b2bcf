"""The one place that turns observations and actions into flat float32 vectors for the reward model and the VAE."""

from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium import spaces


def _check_supported(space: spaces.Space, what: str) -> None:
    if isinstance(space, spaces.Box):
        if len(space.shape) == 3 and space.dtype == np.uint8:
            raise ValueError(
                f"{what} space {space} looks like an image: image inputs need a CNN encoder, which sb3-sequel does not "
                "provide; use a state-based observation or flatten the image yourself with a gymnasium wrapper"
            )
        if int(np.prod(space.shape)) == 0:
            raise ValueError(f"{what} space {space} has no dimensions (shape {space.shape}): there is nothing to learn from")
        return
    if isinstance(space, (spaces.Discrete, spaces.MultiDiscrete, spaces.MultiBinary)):
        return
    if isinstance(space, spaces.Dict):
        for sub in space.spaces.values():
            _check_supported(sub, what)
        return
    if isinstance(space, spaces.Tuple):
        for sub in space.spaces:
            _check_supported(sub, what)
        return
    raise ValueError(
        f"{what} space {space} ({type(space).__name__}) is not supported; supported spaces are Box, Discrete, MultiDiscrete, "
        "MultiBinary and Dict/Tuple of those"
    )


def _flat_dim(space: spaces.Space) -> int:
    if isinstance(space, spaces.Box):
        return int(np.prod(space.shape))
    if isinstance(space, spaces.Discrete):
        return int(space.n)
    if isinstance(space, spaces.MultiDiscrete):
        return int(np.sum(space.nvec))
    if isinstance(space, spaces.MultiBinary):
        return int(np.prod(space.shape))
    if isinstance(space, spaces.Dict):
        return sum(_flat_dim(s) for s in space.spaces.values())
    if isinstance(space, spaces.Tuple):
        return sum(_flat_dim(s) for s in space.spaces)
    raise AssertionError(space)


def _flatten_batch(space: spaces.Space, x: Any, n: int) -> list[np.ndarray]:
    """Flatten a batch of ``n`` elements of ``space`` into a list of (n, k) float32 blocks."""
    if isinstance(space, spaces.Box):
        return [np.asarray(x, dtype=np.float32).reshape(n, -1)]
    if isinstance(space, spaces.Discrete):
        raw = np.asarray(x)
        if raw.dtype.kind == "f" and n and not (raw == np.round(raw)).all():  # 1.9 would be read as class 1
            bad = raw.reshape(-1)[raw.reshape(-1) != np.round(raw.reshape(-1))][0]
            raise ValueError(f"value {bad} is not an element of {space} (integers only)")
        idx = raw.astype(np.int64).reshape(n) - int(space.start)
        if n and (idx.min() < 0 or idx.max() >= space.n):
            bad = int(idx[(idx < 0) | (idx >= space.n)][0] + space.start)
            raise ValueError(
                f"value {bad} is outside {space} (allowed: {int(space.start)} to {int(space.start + space.n - 1)})"
            )
        out = np.zeros((n, int(space.n)), dtype=np.float32)
        out[np.arange(n), idx] = 1.0
        return [out]
    if isinstance(space, spaces.MultiDiscrete):
        idx = np.asarray(x, dtype=np.int64).reshape(n, -1) - np.asarray(space.start, dtype=np.int64).reshape(-1)
        if n and (idx.min() < 0 or (idx >= space.nvec.reshape(1, -1)).any()):
            raise ValueError(f"a value outside {space} was given: {np.asarray(x).reshape(n, -1)[0].tolist()} ...")
        offsets = np.concatenate([[0], np.cumsum(space.nvec.reshape(-1))[:-1]])
        out = np.zeros((n, int(np.sum(space.nvec))), dtype=np.float32)
        out[np.arange(n)[:, None], idx + offsets] = 1.0
        return [out]
    if isinstance(space, spaces.MultiBinary):
        bits = np.asarray(x).reshape(n, -1)
        if n and not np.isin(bits, (0, 1)).all():
            raise ValueError(f"a value outside {space} was given (0 and 1 only): {bits[0].tolist()} ...")
        return [bits.astype(np.float32)]
    if isinstance(space, spaces.Dict):
        blocks: list[np.ndarray] = []
        for key, sub in space.spaces.items():
            blocks.extend(_flatten_batch(sub, x[key], n))
        return blocks
    if isinstance(space, spaces.Tuple):
        blocks = []
        for i, sub in enumerate(space.spaces):
            blocks.extend(_flatten_batch(sub, x[i], n))
        return blocks
    raise AssertionError(space)


class SpaceFlattener:
    """Flattens batches of observations and actions into float32 matrices.

    Box spaces are reshaped to vectors, Discrete and MultiDiscrete values are one-hot encoded, MultiBinary bits kept
    as 0/1 floats, Dict and Tuple spaces are concatenated in their key / index order (gymnasium keeps Dict keys
    sorted).

    :param observation_space: the environment's observation space
    :param action_space: the environment's action space
    """

    def __init__(self, observation_space: spaces.Space, action_space: spaces.Space) -> None:
        _check_supported(observation_space, "observation")
        _check_supported(action_space, "action")
        if isinstance(observation_space, (spaces.Dict, spaces.Tuple)) and _flat_dim(observation_space) == 0:
            raise ValueError(f"observation space {observation_space} holds no space: there is nothing to learn from")
        self.observation_space = observation_space
        self.action_space = action_space
        self.obs_dim = _flat_dim(observation_space)
        self.act_dim = _flat_dim(action_space)

    @property
    def input_dim(self) -> int:
        return self.obs_dim + self.act_dim

    def _flatten(self, space: spaces.Space, x: Any, n: int) -> np.ndarray:
        blocks = _flatten_batch(space, x, n)
        return blocks[0] if len(blocks) == 1 else np.concatenate(blocks, axis=1)

    def flatten_obs(self, obs: Any, n: int) -> np.ndarray:
        """Flatten a batch of ``n`` observations into an (n, obs_dim) float32 array."""
        return self._flatten(self.observation_space, obs, n)

    def flatten_actions(self, actions: Any, n: int) -> np.ndarray:
        """Flatten a batch of ``n`` actions into an (n, act_dim) float32 array."""
        return self._flatten(self.action_space, actions, n)

    def describe(self) -> dict[str, Any]:
        """A JSON-able description used to refuse loading a reward model for an env with other spaces."""
        return {
            "observation_space": repr(self.observation_space),
            "action_space": repr(self.action_space),
            "obs_dim": self.obs_dim,
            "act_dim": self.act_dim,
        }
