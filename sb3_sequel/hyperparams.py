"""Where a run's hyperparameters come from, for any registered env id.

``sb3-sequel train --env ENV`` looks in three places, in order, and says which one it used:

1. sb3-sequel's own ``hyperparams/<algo>.yml`` (the paper's envs, every number sourced in the file);
2. RL Zoo's tuned hyperparameters, which ``rl_zoo3`` ships inside its package (``rl_zoo3/hyperparams/<algo>.yml``):
   the entry of the same id, else the entry of the same task under another version (``InvertedDoublePendulum-v5``
   takes RL Zoo's ``InvertedDoublePendulum-v2``: gymnasium keeps dynamics and observations across these versions,
   as our own YAML does for the MuJoCo v5 tasks);
3. SB3's defaults for the algorithm (RL Zoo's ``default`` entry: the policy and 1e6 timesteps, nothing else).

In cases 2 and 3 the preference part is added: :class:`~sb3_sequel.PreferenceRewardWrapper` first under
``vec_env_wrapper`` (so that it sees the raw observations: RL Zoo stacks gym.make, Monitor, ``env_wrapper``, the
VecEnv, ``vec_env_wrapper``, VecNormalize) and :class:`~sb3_sequel.PreferenceCallback` last under ``callback``,
with the shared ``x-preference`` block of our YAML. Segments are shortened to half an episode where an episode is
shorter than two segments.
"""

from __future__ import annotations

import copy
import os
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml

#: The shared preference settings block of sb3-sequel's YAML files.
PREFERENCE_BLOCK = "x-preference"
WRAPPER = "sb3_sequel.PreferenceRewardWrapper"
VEC_MONITOR = "stable_baselines3.common.vec_env.VecMonitor"
CALLBACK = "sb3_sequel.PreferenceCallback"
#: Segment length of the preference block (SURF/B-Pref); shorter episodes get half an episode.
SEGMENT_LENGTH = 50

_VERSION = re.compile(r"^(?P<name>.+)-v(?P<version>\d+)$")


@dataclass(frozen=True)
class Source:
    """One env's hyperparameter entry and where it was found.

    :param entry: the RL Zoo entry (a new dict, the caller may change it)
    :param kind: ``"sb3-sequel"``, ``"rl-zoo"`` or ``"sb3-defaults"``
    :param file: the YAML file the entry was read from
    :param key: the entry's key in that file (another version's id, or ``default``)
    """

    entry: dict[str, Any]
    kind: str
    file: str
    key: str

    def describe(self, env_id: str) -> str:
        """One line for the user: which file and entry the run's hyperparameters come from."""
        if self.kind == "sb3-sequel":
            return f"hyperparameters: sb3-sequel's {self.file} [{self.key}]"
        if self.kind == "rl-zoo":
            other = "" if self.key == env_id else f" (the same task, another version than {env_id})"
            return f"hyperparameters: RL Zoo's tuned {self.file} [{self.key}]{other}, with sb3-sequel's preference settings"
        return (
            f"hyperparameters: SB3's defaults ({self.file} [default]: no tuned entry for {env_id}), "
            "with sb3-sequel's preference settings"
        )


def read_yaml(path: str | os.PathLike) -> dict[str, Any]:
    """A hyperparameter file as a dict of entries (safe loading: data only)."""
    with open(path) as f:
        entries = yaml.safe_load(f)
    if not isinstance(entries, dict):
        raise ValueError(f"{path} must map env ids to settings")
    return entries


def rl_zoo_file(algo: str) -> str | None:
    """RL Zoo's packaged ``hyperparams/<algo>.yml`` (None without rl_zoo3 or for an algorithm it does not tune)."""
    import importlib.util

    spec = importlib.util.find_spec("rl_zoo3")
    if spec is None or spec.origin is None:
        return None
    path = Path(spec.origin).parent / "hyperparams" / f"{algo}.yml"
    return str(path) if path.is_file() else None


def same_task_key(env_id: str, keys: list[str]) -> str | None:
    """The key among ``keys`` naming ``env_id``'s task under the newest other version (None when there is none)."""
    match = _VERSION.match(env_id)
    if match is None:
        return None
    versions = []
    for key in keys:
        other = _VERSION.match(str(key))
        if other is not None and other["name"] == match["name"]:
            versions.append((int(other["version"]), str(key)))
    return max(versions)[1] if versions else None


def find(env_id: str, algo: str, ours: str | None) -> Source | None:
    """The entry for ``env_id`` from our file ``ours``, else RL Zoo's tuned file, else SB3's defaults.

    None when neither our file nor RL Zoo has anything for ``algo`` (not even a ``default`` entry).
    """
    if ours is not None:
        entries = read_yaml(ours)
        if env_id in entries:
            if not isinstance(entries[env_id], dict):
                raise ValueError(
                    f"{ours}: the entry {env_id!r} must be a mapping of hyperparameters (policy, n_timesteps, ...), "
                    f"got {entries[env_id]!r}"
                )
            return Source(dict(entries[env_id]), "sb3-sequel", ours, env_id)
    zoo = rl_zoo_file(algo)
    if zoo is None:
        return None
    entries = read_yaml(zoo)
    key = env_id if env_id in entries else same_task_key(env_id, [k for k in entries if k not in ("default", "atari")])
    if key is not None:
        return Source(copy.deepcopy(dict(entries[key])), "rl-zoo", zoo, key)
    return Source(copy.deepcopy(dict(entries.get("default") or {"n_timesteps": 1e6, "policy": "MlpPolicy"})),
                  "sb3-defaults", zoo, "default")  # fmt: skip


def _as_list(spec: Any) -> list[Any]:
    return [] if spec is None else list(spec) if isinstance(spec, list) else [spec]


def add_preference(entry: dict[str, Any], preference: dict[str, Any], env_id: str, algo: str | None = None) -> dict[str, Any]:
    """``entry`` with our wrapper (first) and callback (last), the callback set to ``preference``; a new dict.

    The policy becomes ``MultiInputPolicy`` for Dict observations (RL Zoo's default entry says ``MlpPolicy``) and the
    segment length half an episode where ``env_id``'s episodes are shorter than two segments. For ``algo="ars"`` a
    ``VecMonitor`` follows the wrapper: ARS ranks its candidates by the returns a Monitor records, which must be the
    learned reward's (:func:`sb3_sequel.callback.check_algorithm`).
    """
    import gymnasium as gym

    out = copy.deepcopy(entry)
    settings = copy.deepcopy(preference)
    spec = gym.spec(env_id)
    limit = spec.max_episode_steps
    length = int(settings.get("segment_length", SEGMENT_LENGTH))
    if limit is not None and 2 * length > limit:
        settings["segment_length"] = max(1, limit // 2)
    if out.get("policy", "MlpPolicy") == "MlpPolicy":
        env = gym.make(env_id)
        try:
            if isinstance(env.observation_space, gym.spaces.Dict):
                out["policy"] = "MultiInputPolicy"
        finally:
            env.close()
    monitor = [VEC_MONITOR] if algo == "ars" else []
    out["vec_env_wrapper"] = [WRAPPER, *monitor, *_as_list(out.get("vec_env_wrapper"))]
    out["callback"] = [*_as_list(out.get("callback")), {CALLBACK: settings}]
    return out


def write_entry(path: str | os.PathLike, env_id: str, entry: dict[str, Any], source: Source) -> str:
    """Write a one-entry hyperparameter file for ``rl_zoo3.train --conf-file`` (atomically); returns its path."""
    from sb3_sequel.utils import atomic_write_bytes

    header = f"# {source.describe(env_id)}\n# written by sb3-sequel train; the run's config.yml keeps what it used\n"
    text = header + yaml.safe_dump({env_id: entry}, sort_keys=False, default_flow_style=False)
    atomic_write_bytes(path, text.encode())
    return os.fspath(path)
