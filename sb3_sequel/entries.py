"""The sb3-sequel part of an RL Zoo hyperparameter entry: read, checked and completed.

An entry names :class:`~sb3_sequel.PreferenceRewardWrapper` under ``vec_env_wrapper`` and
:class:`~sb3_sequel.PreferenceCallback` under ``callback``; a top-level ``preference`` dict overrides the callback's
settings. Nothing here imports RL Zoo: the CLI, :mod:`sb3_sequel.zoo` and :mod:`sb3_sequel.runinfo` use it alike.
"""

from __future__ import annotations

import copy
import difflib
import importlib
import inspect
import os
from collections import OrderedDict
from typing import Any

import gymnasium as gym

from sb3_sequel.augment import registry
from sb3_sequel.callback import PreferenceCallback
from sb3_sequel.config import check_settings
from sb3_sequel.run_checkpoint import RunCheckpoint
from sb3_sequel.wrapper import PreferenceRewardWrapper

#: Top-level hyperparameter whose dict overrides the PreferenceCallback's settings.
PREFERENCE_KEY = "preference"


class PreferenceConfigError(ValueError):
    """A wrong sb3-sequel setting in an RL Zoo hyperparameter entry."""


def _resolve_class(name: Any) -> type | None:
    """The class a wrapper/callback spec names, if it is one of ours (other names are left to RL Zoo)."""
    if isinstance(name, type):
        return name
    if not isinstance(name, str) or not name.startswith("sb3_sequel."):
        return None
    module, _, attr = name.rpartition(".")
    try:
        return getattr(importlib.import_module(module), attr)
    except (ImportError, AttributeError) as exc:
        raise PreferenceConfigError(f"cannot import {name!r}: {exc}") from None


def _items(spec: Any, key: str, where: str) -> list[tuple[Any, dict[str, Any] | None]]:
    """RL Zoo's wrapper/callback spec (a name, ``{name: kwargs}`` or a list of those) as (name, kwargs) pairs."""
    if spec is None:
        return []
    items = []
    for item in spec if isinstance(spec, list) else [spec]:
        if isinstance(item, dict):
            if len(item) != 1:
                raise PreferenceConfigError(f"{where}{key}: each item must be one class name with its settings, got {item}")
            name, kwargs = next(iter(item.items()))
            if kwargs is not None and not isinstance(kwargs, dict):
                raise PreferenceConfigError(f"{where}{key}: the settings of {name} must be a mapping, got {kwargs!r}")
            items.append((name, kwargs))
        else:
            items.append((item, None))
    return items


def _spec(items: list[tuple[Any, dict[str, Any] | None]]) -> list[Any]:
    return [name if kwargs is None else {name: kwargs} for name, kwargs in items]


def _check_keys(cls: type, kwargs: dict[str, Any], label: str, skip: tuple[str, ...]) -> None:
    allowed = [p for p in inspect.signature(cls).parameters if p not in skip]
    for key in kwargs:
        if key not in allowed:
            close = difflib.get_close_matches(str(key), allowed, n=1)
            hint = f" (did you mean {close[0]!r}?)" if close else ""
            raise PreferenceConfigError(f"{label} has no setting {key!r}{hint}; its settings are: {', '.join(allowed)}")


def resolve_hyperparams(
    hyperparams: dict[str, Any],
    seed: int | None = None,
    run_dir: str | None = None,
    where: str = "",
    check_pairing: bool = True,
    env_id: str | None = None,
) -> dict[str, Any]:
    """Check and complete the sb3-sequel part of one RL Zoo hyperparameter entry; returns a new entry.

    The ``preference`` overrides are merged into the PreferenceCallback's settings (and removed), its ``seed``
    defaults to ``seed``, every setting is checked (:func:`sb3_sequel.config.check_settings`), and with ``run_dir`` the
    wrapper is pointed at the reward model the callback will save there (what ``rl_zoo3.enjoy`` needs).
    ``vec_env_wrapper``/``callback`` keys set to None are dropped (``enjoy`` expects them absent).

    :param hyperparams: the entry, as RL Zoo read it from the YAML file
    :param seed: the run's seed
    :param run_dir: RL Zoo's run directory, when the entry is saved into it
    :param where: prefix of error messages (file and entry)
    :param check_pairing: require a PreferenceRewardWrapper wherever a PreferenceCallback is
    :param env_id: the env, to check that a stored segment fits in its episode limit
    :raises PreferenceConfigError: naming the wrong key or value
    """
    out = OrderedDict(hyperparams) if isinstance(hyperparams, OrderedDict) else dict(hyperparams)
    overrides = out.pop(PREFERENCE_KEY, None)
    if overrides is not None and not isinstance(overrides, dict):
        raise PreferenceConfigError(
            f"{where}{PREFERENCE_KEY} must be a dict of PreferenceCallback settings, got {overrides!r}"
        )
    for key in ("env_wrapper", "vec_env_wrapper", "callback"):
        if key in out and out[key] is None:
            del out[key]

    callbacks = _items(out.get("callback"), "callback", where)
    save_paths = []  # one per PreferenceCallback
    run_checkpoints = 0
    for i, (name, kwargs) in enumerate(callbacks):
        cls = _resolve_class(name)
        if cls is not None and issubclass(cls, RunCheckpoint):
            _check_keys(cls, kwargs or {}, f"{where}callback {name}", skip=())
            run_checkpoints += 1
        if cls is None or not issubclass(cls, PreferenceCallback):
            continue
        kwargs = copy.deepcopy(kwargs or {})
        kwargs.update(copy.deepcopy(overrides or {}))
        overrides = None
        if seed is not None:
            kwargs.setdefault("seed", int(seed))
        label = f"{where}callback {name}"
        _check_keys(cls, kwargs, label, skip=())
        limit = gym.spec(env_id).max_episode_steps if env_id is not None and env_id in gym.registry else None
        try:
            check_settings(kwargs).check_episode_limit(limit, env_id)
        except (ValueError, TypeError) as exc:
            raise PreferenceConfigError(f"{label}: {exc}") from None
        save_paths.append(kwargs.get("save_path", "auto"))
        callbacks[i] = (name, kwargs)
    if overrides:
        raise PreferenceConfigError(
            f"{where}{PREFERENCE_KEY} overrides {sorted(overrides)} but the entry has no PreferenceCallback"
        )
    if run_checkpoints and save_paths:
        raise PreferenceConfigError(
            f"{where}callback lists sb3_sequel.RunCheckpoint beside a PreferenceCallback, which checkpoints its run "
            "itself (its checkpoint_freq): drop RunCheckpoint"
        )
    if run_checkpoints > 1:
        raise PreferenceConfigError(f"{where}callback lists sb3_sequel.RunCheckpoint {run_checkpoints} times")
    if len(save_paths) > 1:  # one wrapper pays one reward model: a second callback would train another, unpaid
        raise PreferenceConfigError(f"{where}callback lists a PreferenceCallback {len(save_paths)} times")
    if callbacks:
        out["callback"] = _spec(callbacks)

    wrappers = _items(out.get("vec_env_wrapper"), "vec_env_wrapper", where)
    n_wrappers = 0
    for i, (name, kwargs) in enumerate(wrappers):
        cls = _resolve_class(name)
        if cls is None or not issubclass(cls, PreferenceRewardWrapper):
            continue
        n_wrappers += 1
        kwargs = copy.deepcopy(kwargs or {})
        _check_keys(cls, kwargs, f"{where}vec_env_wrapper {name}", skip=("venv",))
        if run_dir is not None and kwargs.get("reward_model") is None and save_paths and save_paths[0] is not None:
            folder = os.path.join(run_dir, "preference") if save_paths[0] == "auto" else os.fspath(save_paths[0])
            kwargs["reward_model"] = os.path.join(folder, "reward_model.pt")
        elif run_dir is None and isinstance(kwargs.get("reward_model"), str) and not os.path.isfile(kwargs["reward_model"]):
            raise PreferenceConfigError(
                f"{where}vec_env_wrapper {name}: reward_model file {kwargs['reward_model']!r} not found"
            )
        wrappers[i] = (name, kwargs or None)
    if wrappers:
        out["vec_env_wrapper"] = _spec(wrappers)

    if check_pairing and save_paths and n_wrappers == 0:
        raise PreferenceConfigError(
            f"{where}callback PreferenceCallback needs vec_env_wrapper: sb3_sequel.PreferenceRewardWrapper in the same entry"
        )
    if n_wrappers > 1:
        raise PreferenceConfigError(f"{where}vec_env_wrapper lists PreferenceRewardWrapper {n_wrappers} times")
    return out


def method_of(hyperparams: dict[str, Any]) -> str:
    """``sequel``, ``surf``, ``pref`` (the method name of a registered augmentation,
    :mod:`sb3_sequel.augment.registry`), ``reuse`` (a fixed saved reward model) or ``true`` for a resolved entry.

    Switches set against the ``augmentation`` (e.g. temporal cropping on for SEQUEL) are appended: ``sequel+crop``.
    """
    for name, kwargs in _items(hyperparams.get("callback"), "callback", ""):
        cls = _resolve_class(name)
        if cls is not None and issubclass(cls, PreferenceCallback):
            return registry.method_of(kwargs or {})
    for name, _ in _items(hyperparams.get("vec_env_wrapper"), "vec_env_wrapper", ""):
        cls = _resolve_class(name)
        if cls is not None and issubclass(cls, PreferenceRewardWrapper):
            return "reuse"
    return "true"


def strip_preference(hyperparams: dict[str, Any]) -> dict[str, Any]:
    """The entry without sb3-sequel's wrapper and callback (the true-reward reference run); emptied keys are None."""
    out = dict(hyperparams)
    for key, base in (("vec_env_wrapper", PreferenceRewardWrapper), ("callback", PreferenceCallback)):
        if key in out:
            kept = []
            for name, kwargs in _items(out[key], key, ""):
                cls = _resolve_class(name)
                if cls is None or not issubclass(cls, base):
                    kept.append((name, kwargs))
            out[key] = _spec(kept) or None
    return out


def callback_settings(hyperparams: dict[str, Any], base: type) -> dict[str, Any] | None:
    """The settings of an entry's (first) callback of class ``base`` (None when it has none)."""
    for name, kwargs in _items(hyperparams.get("callback"), "callback", ""):
        cls = _resolve_class(name)
        if cls is not None and issubclass(cls, base):
            return dict(kwargs or {})
    return None


def with_callback_settings(hyperparams: dict[str, Any], base: type, change: Any) -> dict[str, Any]:
    """A copy of the entry whose (first) callback of class ``base`` has the settings ``change(settings)``."""
    out = dict(hyperparams)
    items = _items(out.get("callback"), "callback", "")
    for i, (name, kwargs) in enumerate(items):
        cls = _resolve_class(name)
        if cls is not None and issubclass(cls, base):
            items[i] = (name, change(dict(kwargs or {})))
            out["callback"] = _spec(items)
            break
    return out


def preference_settings(hyperparams: dict[str, Any]) -> dict[str, Any] | None:
    """The PreferenceCallback settings of an entry (None when it has none)."""
    return callback_settings(hyperparams, PreferenceCallback)


def with_preference_settings(hyperparams: dict[str, Any], change: Any) -> dict[str, Any]:
    """A copy of the entry whose (first) PreferenceCallback's settings are ``change(settings)``."""
    return with_callback_settings(hyperparams, PreferenceCallback, change)
