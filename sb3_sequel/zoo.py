"""RL Zoo integration: env aliases, checks of the YAML settings, run directories and the optuna search space.

RL Zoo (``rl_zoo3``) runs sb3-sequel unchanged: the YAML puts :class:`~sb3_sequel.PreferenceRewardWrapper` under
``vec_env_wrapper`` and :class:`~sb3_sequel.PreferenceCallback` under ``callback``. What RL Zoo cannot know is
plugged in by :func:`install`, which runs when this module is imported inside an RL Zoo process (pass
``--gym-packages sb3_sequel.zoo``):

- the sb3-sequel entries of a YAML entry are checked before anything is built: a wrong key or value stops the run
  with one line naming it, instead of a traceback from deep inside;
- a top-level ``preference`` hyperparameter (a dict) overrides the callback's settings, so that
  ``--hyperparams preference:"dict(augmentation='surf')"`` changes one setting without rewriting the ``callback``
  list; the callback's ``seed`` defaults to the run's ``--seed``;
- the callback writes reward model, VAE and preference data to ``<run directory>/preference/`` (RL Zoo saves only
  the agent, VecNormalize and the replay buffer), and the saved ``config.yml`` points the wrapper at that reward
  model, so ``python -m rl_zoo3.enjoy`` rebuilds the wrapper with it; ``run_info.json`` records env, algorithm,
  seed and method for :mod:`sb3_sequel.plotting`;
- ``sb3-sequel train --resume RUN_DIR`` continues a killed run in its own directory (:func:`plan_resume`,
  :func:`resuming`): RL Zoo loads agent, replay buffer and VecNormalize from the callback's last checkpoint, the
  callback continues from it, and the Monitor files are appended to (:func:`continue_monitor_files`);
- ``-optimize`` tunes the preference settings (:data:`SEARCH_SPACE`: τ, δ, λ, queries per session) through
  optuna; the algorithm keeps its YAML settings unless ``SB3_SEQUEL_TUNE_ALGO=1`` adds RL Zoo's own sampler.
"""

from __future__ import annotations

import contextlib
import copy
import csv
import difflib
import glob
import importlib
import inspect
import io
import json
import os
import sys
import threading
import time
import zipfile
from collections import OrderedDict
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import yaml

from sb3_sequel.augment import registry
from sb3_sequel.callback import PreferenceCallback
from sb3_sequel.checkpoint import checkpoint_file, read_manifest, read_run
from sb3_sequel.config import check_settings
from sb3_sequel.utils import atomic_write_bytes, atomic_write_json
from sb3_sequel.version import __version__
from sb3_sequel.wrapper import PreferenceRewardWrapper

#: Top-level hyperparameter whose dict overrides the PreferenceCallback's settings.
PREFERENCE_KEY = "preference"
#: The Meta-World tasks of the paper, registered as ``MetaWorld-<task>`` (see :func:`register_envs`).
METAWORLD_TASKS = ("door-close-v3", "drawer-close-v3", "window-close-v3", "reach-v3")
#: Method names used by the CLI, ``run_info.json`` and the plots, by the callback's ``augmentation`` (derived from the
#: augmentation registry).
METHOD_OF_AUGMENTATION = registry.METHOD_OF_AUGMENTATION
#: What optuna may change, by PreferenceCallback setting: ("float", low, high), ("log", low, high) or
#: ("categorical", choices). τ and λ are drawn only when pseudo-labels or interpolation are on, δ only for SEQUEL.
SEARCH_SPACE: dict[str, tuple[Any, ...]] = {
    "queries_per_session": ("categorical", (10, 25, 50, 100)),
    "tau": ("float", 0.7, 0.995),  # SEQUEL 0.9 and SURF 0.99 (paper) lie inside
    "lambda_u": ("log", 0.1, 10.0),  # paper: 1
    "delta": ("log", 0.005, 0.1),  # paper: 0.025
}
RUN_INFO_FILE = "run_info.json"

_last_run_dir: str | None = None
_trial_context = threading.local()  # the optuna trial that the current thread's RL Zoo objective evaluates
_resume: ResumePlan | None = None  # the run that the hooks continue instead of starting a new one (see resuming())


class PreferenceConfigError(ValueError):
    """A wrong sb3-sequel setting in an RL Zoo hyperparameter entry."""


class ResumeError(ValueError):
    """A run directory that cannot be continued (no checkpoint, not an RL Zoo run, already finished, ...)."""


# ------------------------------------------------------------------------------------------------ environments
def metaworld_id(task: str) -> str:
    """The gymnasium id under which a Meta-World task is registered, e.g. ``MetaWorld-door-close-v3``."""
    return f"MetaWorld-{task}"


def make_metaworld(env_name: str, **kwargs: Any) -> gym.Env:
    """One Meta-World MT1 task, through gymnasium's ``Meta-World/MT1`` (500 steps per episode)."""
    import metaworld  # noqa: F401  (registers Meta-World/MT1)

    return gym.make("Meta-World/MT1", env_name=env_name, **kwargs)


def register_envs() -> None:
    """Register the Meta-World aliases; RL Zoo names runs and YAML entries by env id, and ``Meta-World/MT1`` with
    ``env_kwargs`` would give all four tasks the same name. Calling it again does nothing."""
    for task in METAWORLD_TASKS:
        env_id = metaworld_id(task)
        if env_id not in gym.registry:
            gym.register(
                id=env_id,
                entry_point="sb3_sequel.zoo:make_metaworld",
                kwargs={"env_name": task},
                max_episode_steps=500,
                disable_env_checker=True,  # the inner gym.make already checks
            )


# ------------------------------------------------------------------------------------------- YAML entries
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
    for i, (name, kwargs) in enumerate(callbacks):
        cls = _resolve_class(name)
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


def preference_settings(hyperparams: dict[str, Any]) -> dict[str, Any] | None:
    """The PreferenceCallback settings of an entry (None when it has none)."""
    for name, kwargs in _items(hyperparams.get("callback"), "callback", ""):
        cls = _resolve_class(name)
        if cls is not None and issubclass(cls, PreferenceCallback):
            return dict(kwargs or {})
    return None


# --------------------------------------------------------------------------------------------- run directories
class _RunFileLoader(yaml.SafeLoader):
    """Reads RL Zoo's ``config.yml``/``args.yml`` (dumped OrderedDicts and tuples) without running arbitrary tags."""


def _construct_ordered_dict(loader: yaml.SafeLoader, node: yaml.Node) -> OrderedDict:
    args = loader.construct_sequence(node, deep=True)  # type: ignore[arg-type]
    return OrderedDict(args[0] if args else [])


_RunFileLoader.add_constructor("tag:yaml.org,2002:python/object/apply:collections.OrderedDict", _construct_ordered_dict)
_RunFileLoader.add_constructor(
    "tag:yaml.org,2002:python/tuple",
    lambda loader, node: tuple(loader.construct_sequence(node, deep=True)),  # type: ignore[arg-type]
)


def load_run_file(path: str | os.PathLike) -> Any:
    """Load an RL Zoo ``config.yml`` or ``args.yml``."""
    with open(path) as f:
        return yaml.load(f, Loader=_RunFileLoader)  # noqa: S506 - a SafeLoader with two data-only constructors


def params_dir(run_dir: str | os.PathLike) -> str | None:
    """The folder of a run directory holding RL Zoo's ``args.yml`` and ``config.yml`` (``<run>/<env>``), or None."""
    run_dir = os.fspath(run_dir)
    for sub in sorted(os.listdir(run_dir)) if os.path.isdir(run_dir) else []:
        folder = os.path.join(run_dir, sub)
        if os.path.isfile(os.path.join(folder, "config.yml")) and os.path.isfile(os.path.join(folder, "args.yml")):
            return folder
    return None


def run_info(run_dir: str | os.PathLike) -> dict[str, Any] | None:
    """What a run was: env, algo, seed, method, ... from ``run_info.json``, else from RL Zoo's saved files."""
    run_dir = os.fspath(run_dir)
    path = os.path.join(run_dir, RUN_INFO_FILE)
    if os.path.isfile(path):
        with open(path) as f:
            return json.load(f)
    folder = params_dir(run_dir)
    if folder is None:
        return None
    loaded_args = load_run_file(os.path.join(folder, "args.yml"))
    return _describe(load_run_file(os.path.join(folder, "config.yml")), loaded_args["env"], loaded_args["algo"],
                     loaded_args["seed"])  # fmt: skip


def _describe(hyperparams: dict[str, Any], env: str, algo: str, seed: int | None) -> dict[str, Any]:
    settings = preference_settings(hyperparams) or {}
    teacher = settings.get("teacher", "oracle" if settings else None)
    return {
        "env": env,
        "algo": algo,
        "seed": seed,
        "method": method_of(hyperparams),
        "teacher": teacher if isinstance(teacher, (str, dict)) or teacher is None else type(teacher).__name__,
        "max_feedback": settings.get("max_feedback") if settings else None,
        "sb3_sequel": __version__,
    }


def last_run_dir() -> str | None:
    """RL Zoo's run directory of the last run started in this process (None before any)."""
    return _last_run_dir


# ---------------------------------------------------------------------------------------------------- resume
@dataclass
class ResumePlan:
    """Everything :func:`install`'s hooks need to continue a killed run in its own directory (see :func:`plan_resume`).

    :param run_dir: RL Zoo's run directory (``<log>/<algo>/<env>_<n>``)
    :param env: the env id
    :param algo: the RL Zoo algorithm
    :param args: ``rl_zoo3.train``'s arguments of the run, as saved in ``<env>/args.yml``
    :param config_file: ``<env>/config.yml``, the run's hyperparameters as RL Zoo saved them
    :param hyperparams: those hyperparameters, with the PreferenceCallback told to ``resume_from`` its checkpoint
    :param n_timesteps: the timesteps the run was started for
    :param preference_dir: the callback's ``save_path`` (``<run>/preference``)
    :param agent: the checkpoint's agent, given to RL Zoo as ``--trained-agent``
    :param replay_buffer: the checkpoint's replay buffer (off-policy algorithms)
    :param vecnormalize: the checkpoint's VecNormalize statistics
    :param done: timesteps at the checkpoint
    :param checkpoint_time: wall time at which the checkpoint was written: later episodes are played again
    """

    run_dir: str
    env: str
    algo: str
    args: dict[str, Any]
    config_file: str
    hyperparams: dict[str, Any]
    n_timesteps: int
    preference_dir: str
    agent: str
    replay_buffer: str | None
    vecnormalize: str | None
    done: int
    checkpoint_time: float
    monitors_continued: bool = False


def _agent_timesteps(path: str) -> int | None:
    """``num_timesteps`` of an SB3 agent zip, without loading the agent."""
    try:
        with zipfile.ZipFile(path) as archive:
            return int(json.loads(archive.read("data"))["num_timesteps"])
    except (OSError, KeyError, ValueError, zipfile.BadZipFile):
        return None


def _is_callback_reward_model(path: Any, preference_dir: str) -> bool:
    """Whether a wrapper's ``reward_model`` is the one the callback saves (``<preference_dir>/reward_model.pt``), as
    the saved ``config.yml`` names it for ``rl_zoo3.enjoy`` (relative to the directory the run was started in)."""
    if not isinstance(path, str):
        return False
    path = os.path.normpath(path)
    return os.path.basename(path) == "reward_model.pt" and os.path.basename(os.path.dirname(path)) == os.path.basename(
        preference_dir
    )


def plan_resume(run_dir: str | os.PathLike) -> ResumePlan:
    """Read what a killed ``sb3-sequel train`` run was (``run_info.json``, ``<env>/args.yml``, ``<env>/config.yml``)
    and where its PreferenceCallback's last checkpoint is; raises :class:`ResumeError` with one sentence when the run
    cannot be continued."""
    run_dir = os.path.normpath(os.fspath(run_dir))
    if not os.path.isdir(run_dir):
        raise ResumeError(f"{run_dir} is not a folder")
    folder = params_dir(run_dir)
    if folder is None:
        raise ResumeError(f"{run_dir} is not an RL Zoo run directory (no <env>/args.yml and <env>/config.yml)")
    config_file = os.path.join(folder, "config.yml")
    try:
        args, hyperparams = load_run_file(os.path.join(folder, "args.yml")), load_run_file(config_file)
    except yaml.YAMLError as exc:
        raise ResumeError(f"cannot read the settings saved in {folder}: {' '.join(str(exc).split())}") from None
    if not isinstance(args, dict) or not isinstance(hyperparams, dict) or not {"env", "algo"} <= set(args):
        raise ResumeError(f"{folder}/args.yml and config.yml are not the files RL Zoo writes")
    args, hyperparams = dict(args), dict(hyperparams)
    if args.get("optimize_hyperparameters"):
        raise ResumeError(f"{run_dir} is a hyperparameter search (-optimize), which cannot be resumed")
    settings = preference_settings(hyperparams)
    if settings is None:
        raise ResumeError(f"{run_dir} holds no checkpoint: it was trained without a PreferenceCallback (--method true)")
    save_path = settings.get("save_path", "auto")
    if save_path is None:
        raise ResumeError(f"{run_dir} holds no checkpoint: its PreferenceCallback had save_path None")
    preference_dir = os.path.join(run_dir, "preference") if save_path == "auto" else os.fspath(save_path)
    checkpoint = os.path.join(preference_dir, "checkpoint")
    manifest = read_manifest(checkpoint, missing_ok=True, verify=False)  # a corrupted one raises ValueError
    if manifest is None:
        raise ResumeError(
            f"{run_dir} holds no checkpoint (no {os.path.join(checkpoint, 'manifest.json')}): the callback writes one "
            "after each feedback session"
        )
    try:  # every file the callback will restore, read and checked before RL Zoo writes anything
        data = read_run(preference_dir)
    except (OSError, ValueError) as exc:
        raise ResumeError(f"cannot resume {run_dir}: {exc}") from None
    manifest = data.manifest  # the callback says so when it falls back to the previous generation
    agent = checkpoint_file(checkpoint, "agent", manifest)
    if agent is None:
        raise ResumeError(f"the checkpoint in {checkpoint} holds no agent")
    n_timesteps = (run_info(run_dir) or {}).get("n_timesteps")  # what RL Zoo resolved: -n, else the YAML's
    if not n_timesteps:
        n_timesteps = args["n_timesteps"] if (args.get("n_timesteps") or -1) > 0 else hyperparams.get("n_timesteps")
    if not n_timesteps:
        raise ResumeError(f"{run_dir} does not say how many timesteps it was started for (run_info.json, args.yml)")
    n_timesteps = int(float(n_timesteps))
    final = _agent_timesteps(os.path.join(run_dir, os.path.basename(folder) + ".zip"))
    if final is not None and final >= n_timesteps:
        raise ResumeError(f"{run_dir} finished: its agent was saved after {final} of {n_timesteps} timesteps")

    hyperparams = copy.deepcopy(hyperparams)
    callbacks = _items(hyperparams.get("callback"), "callback", "")
    for i, (name, kwargs) in enumerate(callbacks):
        cls = _resolve_class(name)
        if cls is not None and issubclass(cls, PreferenceCallback):
            callbacks[i] = (name, {**(kwargs or {}), "resume_from": preference_dir})
            break
    hyperparams["callback"] = _spec(callbacks)
    # config.yml points the wrapper at the callback's reward model for rl_zoo3.enjoy; the run itself started without
    # one, and the callback restores the checkpoint's
    wrappers = _items(hyperparams.get("vec_env_wrapper"), "vec_env_wrapper", "")
    for i, (name, kwargs) in enumerate(wrappers):
        cls = _resolve_class(name)
        ours = _is_callback_reward_model((kwargs or {}).get("reward_model"), preference_dir)
        if cls is not None and issubclass(cls, PreferenceRewardWrapper) and ours:
            kwargs = {k: v for k, v in (kwargs or {}).items() if k != "reward_model"}
            wrappers[i] = (name, kwargs or None)
    if wrappers:
        hyperparams["vec_env_wrapper"] = _spec(wrappers)
    return ResumePlan(
        run_dir=run_dir,
        env=str(args["env"]),
        algo=str(args["algo"]),
        args=args,
        config_file=config_file,
        hyperparams=hyperparams,
        n_timesteps=n_timesteps,
        preference_dir=preference_dir,
        agent=agent,
        replay_buffer=checkpoint_file(checkpoint, "replay_buffer", manifest),
        vecnormalize=checkpoint_file(checkpoint, "vecnormalize", manifest),
        done=int(manifest.get("num_timesteps", 0)),
        # the manifest is written last, after every step up to the checkpoint and before any later one
        checkpoint_time=os.path.getmtime(os.path.join(checkpoint, "manifest.json")),
    )


@contextlib.contextmanager
def resuming(plan: ResumePlan) -> Iterator[ResumePlan]:
    """Within this block, the RL Zoo run started in this process continues ``plan``'s run (see :func:`install`)."""
    global _resume
    if _resume is not None:
        raise RuntimeError(f"already resuming {_resume.run_dir}")
    _resume = plan
    try:
        yield plan
    finally:
        _resume = None


def continue_monitor_files(run_dir: str | os.PathLike, until: float, now: float | None = None) -> int:
    """Make a run's Monitor CSVs ready for the resumed run's Monitors to append to; returns the episodes kept.

    Episodes that ended after ``until`` (the checkpoint's wall time) are dropped: the resumed run plays those
    timesteps again. The kept rows' times ``t`` are shifted to count from ``now``, the new ``t_start`` of the header,
    so that they are negative and the new Monitors' (counted from their own start, just after ``now``) follow them:
    the file stays one run in time order, with every episode's absolute time ``t_start + t`` unchanged. A row cut by
    the kill (the file does not end with a newline) is dropped.
    """
    now = time.time() if now is None else now
    kept = 0
    for path in sorted(glob.glob(os.path.join(os.fspath(run_dir), "*.monitor.csv"))):
        with open(path, newline="") as f:
            text = f.read()
        lines = text.splitlines(keepends=True)
        if lines and not lines[-1].endswith("\n"):
            lines.pop()
        header: dict[str, Any] = {}
        if lines and lines[0].startswith("#"):
            header = json.loads(lines.pop(0)[1:])
        t_start = float(header.get("t_start", now))
        reader = csv.DictReader(lines)
        fields = list(reader.fieldnames or ("r", "l", "t"))
        rows = []
        for row in reader:
            try:
                t = float(row["t"])
            except (KeyError, TypeError, ValueError):
                continue
            if t_start + t <= until:
                rows.append({**row, "t": round(t_start + t - now, 6)})
        out = io.StringIO(newline="")
        out.write(f"#{json.dumps({**header, 't_start': now})}\n")
        writer = csv.DictWriter(out, fieldnames=fields)
        writer.writeheader()
        writer.writerows(rows)
        atomic_write_bytes(path, out.getvalue().encode())
        kept += len(rows)
    return kept


# ------------------------------------------------------------------------------------------------- optuna
def suggest_preference_params(trial: Any, kwargs: dict[str, Any]) -> dict[str, Any]:
    """Draw the :data:`SEARCH_SPACE` settings that matter for this callback's method from an optuna trial."""
    config = check_settings(kwargs)
    parts = config.augmentation
    wanted = ["queries_per_session"]
    if parts.use_pseudo_labels or parts.use_latent_interpolation:
        wanted += ["tau", "lambda_u"]
    if parts.use_latent_interpolation:
        wanted.append("delta")
    params: dict[str, Any] = {}
    for name in wanted:
        kind, *bounds = SEARCH_SPACE[name]
        if kind == "categorical":
            choices = tuple(bounds[0])
            if name == "queries_per_session":
                budget = config.schedule.max_feedback
                choices = tuple(c for c in choices if c <= budget) or (budget,)
            params[name] = trial.suggest_categorical(name, choices)
        else:
            params[name] = trial.suggest_float(name, bounds[0], bounds[1], log=kind == "log")
    return params


def _tune_algo() -> bool:
    return os.environ.get("SB3_SEQUEL_TUNE_ALGO", "0").lower() not in ("", "0", "false", "no")


# --------------------------------------------------------------------------------------------------- hooks
def install() -> None:
    """Plug the sb3-sequel hooks into RL Zoo's ExperimentManager (see the module docstring); idempotent."""
    from rl_zoo3 import exp_manager, hyperparams_opt

    manager = exp_manager.ExperimentManager
    if getattr(manager, "_sb3_sequel_hooks", False):
        return
    manager._sb3_sequel_hooks = True  # type: ignore[attr-defined]
    register_envs()

    def where(self: Any) -> str:
        return f"{self.config} [{self.env_name.gym_id}]: "

    original_preprocess = manager._preprocess_hyperparams

    def _preprocess_hyperparams(self: Any, hyperparams: dict[str, Any]) -> Any:
        try:
            hyperparams = resolve_hyperparams(hyperparams, seed=self.seed, where=where(self), env_id=self.env_name.gym_id)
        except PreferenceConfigError as exc:
            raise SystemExit(f"sb3-sequel: error: {exc}") from None
        return original_preprocess(self, hyperparams)

    # --resume: the experiment's folder, settings, agent, replay buffer and VecNormalize are the killed run's
    original_setup_experiment = manager.setup_experiment

    def setup_experiment(self: Any) -> Any:
        if _resume is not None:
            self.save_path = _resume.run_dir
            self.params_path = f"{self.save_path}/{self.env_name}"
        return original_setup_experiment(self)

    original_read_hyperparameters = manager.read_hyperparameters

    def read_hyperparameters(self: Any) -> tuple[dict[str, Any], dict[str, Any]]:
        if _resume is None:
            return original_read_hyperparameters(self)
        print(f"Loading hyperparameters from: {_resume.config_file}")
        hyperparams = copy.deepcopy(_resume.hyperparams)
        if "env_kwargs" in hyperparams and self.env_kwargs and self._eval_env_kwargs_args is None:
            self.eval_env_kwargs = hyperparams["env_kwargs"]  # as RL Zoo's read_hyperparameters
        return hyperparams, OrderedDict(sorted(hyperparams.items()))

    original_load_pretrained_agent = manager._load_pretrained_agent

    def _load_pretrained_agent(self: Any, hyperparams: dict[str, Any], env: Any) -> Any:
        model = original_load_pretrained_agent(self, hyperparams, env)
        if _resume is not None and _resume.replay_buffer is not None and hasattr(model, "load_replay_buffer"):
            print("Loading the checkpoint's replay buffer")
            model.load_replay_buffer(_resume.replay_buffer, truncate_last_traj=self.truncate_last_trajectory)
        return model

    original_maybe_normalize = manager._maybe_normalize

    def _maybe_normalize(self: Any, env: Any, eval_env: bool) -> Any:
        if _resume is None or _resume.vecnormalize is None:
            return original_maybe_normalize(self, env, eval_env)
        from stable_baselines3.common.vec_env import VecNormalize

        print("Loading the checkpoint's VecNormalize stats")
        env = VecNormalize.load(_resume.vecnormalize, env)
        if eval_env:
            env.training = False
            env.norm_reward = False
        return env

    original_make_vec_env = exp_manager.make_vec_env

    def make_vec_env(*args: Any, **kwargs: Any) -> Any:
        resume, monitor_dir = _resume, kwargs.get("monitor_dir")  # setup_experiment made it the run's (eval env: None)
        if resume is not None and monitor_dir is not None and monitor_dir == resume.run_dir:
            n_envs = int(kwargs.get("n_envs", 1))
            if all(os.path.isfile(os.path.join(monitor_dir, f"{rank}.monitor.csv")) for rank in range(n_envs)):
                if not resume.monitors_continued:
                    continue_monitor_files(monitor_dir, resume.checkpoint_time)
                    resume.monitors_continued = True
                kwargs["monitor_kwargs"] = {**(kwargs.get("monitor_kwargs") or {}), "override_existing": False}
        return original_make_vec_env(*args, **kwargs)

    original_save_config = manager._save_config

    def _save_config(self: Any, saved_hyperparams: dict[str, Any]) -> None:
        global _last_run_dir
        if _resume is not None:  # the run keeps the files it was started with
            _last_run_dir = self.save_path
            return
        resolved = resolve_hyperparams(saved_hyperparams, seed=self.seed, run_dir=self.save_path, where=where(self))
        original_save_config(self, resolved)
        info = _describe(resolved, self.env_name.gym_id, self.algo, self.seed)
        info["n_timesteps"] = int(self.n_timesteps)
        atomic_write_json(os.path.join(self.save_path, RUN_INFO_FILE), info)
        _last_run_dir = self.save_path

    original_learn = manager.learn

    def learn(self: Any, model: Any) -> None:
        # The callback finds the run directory from the Monitor files only when the envs run in this process.
        for callback in self.callbacks:
            if isinstance(callback, PreferenceCallback) and callback.save_path_arg == "auto":
                callback.save_path_arg = os.path.join(self.save_path, "preference")
        return original_learn(self, model)

    original_objective = manager.objective

    def objective(self: Any, trial: Any) -> float:
        _trial_context.trial = trial
        _trial_context.save_path = (
            os.path.join(self.optimization_log_path, f"trial_{trial.number}", "preference")
            if self.optimization_log_path
            else None
        )
        _trial_context.preference_only = (
            not _tune_algo() and preference_settings({"callback": self.specified_callbacks}) is not None
        )
        try:
            return original_objective(self, trial)
        finally:
            _trial_context.trial = None

    original_get_callback_list = exp_manager.get_callback_list

    def get_callback_list(hyperparams: dict[str, Any]) -> list[Any]:
        trial = getattr(_trial_context, "trial", None)
        if trial is not None and hyperparams.get("callback") is not None:
            items = _items(hyperparams["callback"], "callback", "")
            for i, (name, kwargs) in enumerate(items):
                cls = _resolve_class(name)
                if cls is not None and issubclass(cls, PreferenceCallback):
                    kwargs = {**(kwargs or {}), **suggest_preference_params(trial, kwargs or {})}
                    if kwargs.get("save_path", "auto") == "auto":
                        kwargs["save_path"] = _trial_context.save_path
                    items[i] = (name, kwargs)
            hyperparams = {**hyperparams, "callback": _spec(items)}
        return original_get_callback_list(hyperparams)

    def wrap_sampler(sampler: Callable[..., dict[str, Any]]) -> Callable[..., dict[str, Any]]:
        def sample(trial: Any, n_actions: int, n_envs: int, additional_args: dict) -> dict[str, Any]:
            if getattr(_trial_context, "preference_only", False):
                return {}
            return sampler(trial, n_actions, n_envs, additional_args)

        return sample

    original_load_trial = manager.load_trial

    def load_trial(self: Any, storage: str, study_name: str, trial_id: int | None = None, convert: bool = True) -> dict:
        params = original_load_trial(self, storage, study_name, trial_id, convert=False)
        preference = {k: v for k, v in params.items() if k in SEARCH_SPACE}
        algo_params = {k: v for k, v in params.items() if k not in SEARCH_SPACE}
        if convert and algo_params:
            algo_params = hyperparams_opt.HYPERPARAMS_CONVERTER[self.algo](algo_params)
        return {**algo_params, PREFERENCE_KEY: preference} if preference else algo_params

    manager.setup_experiment = setup_experiment  # type: ignore[method-assign]
    manager.read_hyperparameters = read_hyperparameters  # type: ignore[method-assign]
    manager._load_pretrained_agent = _load_pretrained_agent  # type: ignore[method-assign]
    manager._maybe_normalize = _maybe_normalize  # type: ignore[method-assign]
    exp_manager.make_vec_env = make_vec_env  # type: ignore[assignment]
    manager._preprocess_hyperparams = _preprocess_hyperparams  # type: ignore[method-assign]
    manager._save_config = _save_config  # type: ignore[method-assign]
    manager.learn = learn  # type: ignore[method-assign]
    manager.objective = objective  # type: ignore[method-assign]
    manager.load_trial = load_trial  # type: ignore[method-assign]
    exp_manager.get_callback_list = get_callback_list  # type: ignore[assignment]
    for algo, sampler in list(hyperparams_opt.HYPERPARAMS_SAMPLER.items()):
        hyperparams_opt.HYPERPARAMS_SAMPLER[algo] = wrap_sampler(sampler)  # the dict exp_manager imported


def install_if_in_rl_zoo() -> None:
    """:func:`install` when RL Zoo's ExperimentManager is loaded (i.e. inside ``rl_zoo3.train``/``enjoy``)."""
    if "rl_zoo3.exp_manager" in sys.modules:
        install()


register_envs()
install_if_in_rl_zoo()
