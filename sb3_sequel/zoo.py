"""RL Zoo integration: env aliases, resuming a killed run, the optuna search space, and the hooks for plain RL Zoo.

RL Zoo (``rl_zoo3``) runs sb3-sequel unchanged: the YAML puts :class:`~sb3_sequel.PreferenceRewardWrapper` under
``vec_env_wrapper`` and :class:`~sb3_sequel.PreferenceCallback` under ``callback``.

- ``sb3-sequel train`` runs RL Zoo with :class:`~sb3_sequel.zoo_manager.SequelExperimentManager`, an
  ExperimentManager subclass that checks the YAML, saves the run's files, resumes (``--resume``, planned here by
  :func:`plan_resume`) and tunes the preference settings (``-optimize``, :data:`SEARCH_SPACE`).
- ``python -m rl_zoo3.train ... --gym-packages sb3_sequel.zoo`` (and ``rl_zoo3.enjoy``) import this module, which
  then plugs only two steps into RL Zoo's own ExperimentManager (:func:`install`): the YAML check (a wrong key or
  value stops the run with one line naming it; a top-level ``preference`` dict overrides the callback's settings; the
  callback's ``seed`` defaults to ``--seed``) and the saving of the run's files (the callback writes into
  ``<run directory>/preference/``; the saved ``config.yml`` points the wrapper at its reward model, so that
  ``rl_zoo3.enjoy`` rebuilds the wrapper with it; ``run_info.json`` records env, algorithm, seed and method).
  Resuming and tuning the preference settings need ``sb3-sequel train``.

Reading entries lives in :mod:`sb3_sequel.entries`, reading run directories in :mod:`sb3_sequel.runinfo`; their
names are importable from here too.
"""

from __future__ import annotations

import copy
import os
import sys
from dataclasses import dataclass
from typing import Any

import yaml

from sb3_sequel import envs
from sb3_sequel.augment import registry
from sb3_sequel.callback import PreferenceCallback
from sb3_sequel.checkpoint import checkpoint_file, read_manifest, read_run
from sb3_sequel.config import ScheduleConfig, check_settings
from sb3_sequel.entries import (  # noqa: F401  (public names of this module before the split)
    PREFERENCE_KEY,
    PreferenceConfigError,
    _items,
    _resolve_class,
    _spec,
    callback_settings,
    method_of,
    preference_settings,
    resolve_hyperparams,
    strip_preference,
    with_callback_settings,
    with_preference_settings,
)
from sb3_sequel.envs import METAWORLD_TASKS, make_metaworld, metaworld_id  # noqa: F401  (public names of this module)
from sb3_sequel.run_checkpoint import RunCheckpoint
from sb3_sequel.rundir import check_answer_sessions
from sb3_sequel.runinfo import (  # noqa: F401  (public names of this module before the split)
    RUN_INFO_FILE,
    agent_timesteps,
    continue_monitor_files,
    describe,
    load_run_file,
    params_dir,
    run_info,
)
from sb3_sequel.utils import atomic_write_json
from sb3_sequel.wrapper import PreferenceRewardWrapper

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


class ResumeError(ValueError):
    """A run directory that ``sb3-sequel train --resume`` cannot continue."""


# ------------------------------------------------------------------------------------------------ environments
def register_envs() -> None:
    """Register the Meta-World aliases (and SocialNav-v0): :func:`sb3_sequel.envs.register_envs`."""
    envs.register_envs()


# ---------------------------------------------------------------------------------------------------- resume
@dataclass
class ResumePlan:
    """Everything :class:`~sb3_sequel.zoo_manager.SequelExperimentManager` needs to continue a killed run in its own
    directory (see :func:`plan_resume`).

    :param run_dir: RL Zoo's run directory (``<log>/<algo>/<env>_<n>``)
    :param env: the env id
    :param algo: the RL Zoo algorithm
    :param args: ``rl_zoo3.train``'s arguments of the run, as saved in ``<env>/args.yml``
    :param config_file: ``<env>/config.yml``, the run's hyperparameters as RL Zoo saved them
    :param hyperparams: those hyperparameters, with the PreferenceCallback (or RunCheckpoint) told to ``resume_from``
        its checkpoint
    :param n_timesteps: the timesteps the run was started for
    :param preference_dir: the PreferenceCallback's ``save_path`` (``<run>/preference``); None for a run checkpointed
        by a :class:`~sb3_sequel.RunCheckpoint` (``<run>/checkpoint``)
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
    preference_dir: str | None
    agent: str
    replay_buffer: str | None
    vecnormalize: str | None
    done: int
    checkpoint_time: float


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
    plain = callback_settings(hyperparams, RunCheckpoint) if settings is None else None
    if settings is None and plain is None:
        raise ResumeError(
            f"{run_dir} holds no checkpoint: it was trained without a PreferenceCallback or a RunCheckpoint (a "
            "true-reward run started before --method true added one)"
        )
    save_path = (settings if settings is not None else plain).get("save_path", "auto")
    if save_path is None:
        raise ResumeError(f"{run_dir} holds no checkpoint: its PreferenceCallback had save_path None")
    if settings is not None:
        preference_dir: str | None = os.path.join(run_dir, "preference") if save_path == "auto" else os.fspath(save_path)
        state_dir = preference_dir
    else:  # RunCheckpoint: save_path is the run directory
        preference_dir, state_dir = None, run_dir if save_path == "auto" else os.fspath(save_path)
    checkpoint = os.path.join(state_dir, "checkpoint")
    manifest = read_manifest(checkpoint, missing_ok=True, verify=False)  # a corrupted one raises ValueError
    if manifest is None:
        every = "feedback session" if settings is not None else f"{plain.get('checkpoint_freq', 'checkpoint_freq')} timesteps"
        raise ResumeError(
            f"{run_dir} holds no checkpoint (no {os.path.join(checkpoint, 'manifest.json')}): the callback writes one "
            f"after each {every}"
        )
    try:  # every file the callback will restore, read and checked before RL Zoo writes anything
        if settings is not None:
            data = read_run(state_dir)
            budget = settings.get("max_feedback", ScheduleConfig.max_feedback)
            check_answer_sessions([data.dataset, data.holdout], int(budget))
            manifest = data.manifest
        else:
            manifest = read_manifest(checkpoint)
    except (OSError, ValueError, TypeError) as exc:
        raise ResumeError(f"cannot resume {run_dir}: {exc}") from None
    assert manifest is not None  # the callback says so when it falls back to the previous generation
    agent = checkpoint_file(checkpoint, "agent", manifest)
    if agent is None:
        raise ResumeError(f"the checkpoint in {checkpoint} holds no agent")
    n_timesteps = (run_info(run_dir) or {}).get("n_timesteps")  # what RL Zoo resolved: -n, else the YAML's
    if not n_timesteps:
        n_timesteps = args["n_timesteps"] if (args.get("n_timesteps") or -1) > 0 else hyperparams.get("n_timesteps")
    if not n_timesteps:
        raise ResumeError(f"{run_dir} does not say how many timesteps it was started for (run_info.json, args.yml)")
    n_timesteps = int(float(n_timesteps))
    final = agent_timesteps(os.path.join(run_dir, os.path.basename(folder) + ".zip"))
    if final is not None and final >= n_timesteps:
        raise ResumeError(f"{run_dir} finished: its agent was saved after {final} of {n_timesteps} timesteps")

    hyperparams = with_callback_settings(
        copy.deepcopy(hyperparams),
        PreferenceCallback if settings is not None else RunCheckpoint,
        lambda kwargs: {**kwargs, "resume_from": state_dir},
    )
    # config.yml points the wrapper at the callback's reward model for rl_zoo3.enjoy; the run itself started without
    # one, and the callback restores the checkpoint's
    wrappers = _items(hyperparams.get("vec_env_wrapper"), "vec_env_wrapper", "")
    for i, (name, kwargs) in enumerate(wrappers):
        cls = _resolve_class(name)
        ours = preference_dir is not None and _is_callback_reward_model((kwargs or {}).get("reward_model"), preference_dir)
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


def tune_algo() -> bool:
    return os.environ.get("SB3_SEQUEL_TUNE_ALGO", "0").lower() not in ("", "0", "false", "no")


# --------------------------------------------------------------------------------------------------- hooks
def where(manager: Any) -> str:
    """The prefix of an ExperimentManager's error messages: conf file and env."""
    return f"{manager.config} [{manager.env_name.gym_id}]: "


def checked_hyperparams(manager: Any, hyperparams: dict[str, Any]) -> dict[str, Any]:
    """The entry an ExperimentManager read, checked and completed; a wrong setting exits with one line naming it."""
    try:
        return resolve_hyperparams(hyperparams, seed=manager.seed, where=where(manager), env_id=manager.env_name.gym_id)
    except PreferenceConfigError as exc:
        raise SystemExit(f"sb3-sequel: error: {exc}") from None


def point_callbacks_at_run_dir(manager: Any) -> None:
    """PreferenceCallbacks with ``save_path="auto"`` write into ``<run>/preference``, RunCheckpoints into
    ``<run>/checkpoint``: from the Monitor files they would find it only when the envs run in this process."""
    for callback in manager.callbacks:
        if isinstance(callback, PreferenceCallback) and callback.save_path_arg == "auto":
            callback.save_path_arg = os.path.join(manager.save_path, "preference")
        elif isinstance(callback, RunCheckpoint) and callback.save_path_arg == "auto":
            callback.save_path_arg = manager.save_path


def save_run_files(manager: Any, saved_hyperparams: dict[str, Any], save_config: Any) -> None:
    """What an ExperimentManager saves for sb3-sequel: callbacks write into ``<run>/preference``
    (:func:`point_callbacks_at_run_dir`), ``config.yml`` (through ``save_config``) points the wrapper at that reward
    model, ``run_info.json`` describes the run."""
    point_callbacks_at_run_dir(manager)
    resolved = resolve_hyperparams(saved_hyperparams, seed=manager.seed, run_dir=manager.save_path, where=where(manager))
    save_config(resolved)
    info = describe(resolved, manager.env_name.gym_id, manager.algo, manager.seed)
    info["n_timesteps"] = int(manager.n_timesteps)
    atomic_write_json(os.path.join(manager.save_path, RUN_INFO_FILE), info)


def install() -> None:
    """Plug the YAML check and the saving of the run's files into RL Zoo's ExperimentManager, for
    ``python -m rl_zoo3.train/enjoy --gym-packages sb3_sequel.zoo`` (see the module docstring); idempotent.
    ``sb3-sequel train`` does not need it: its :class:`~sb3_sequel.zoo_manager.SequelExperimentManager` does both."""
    from rl_zoo3 import exp_manager

    manager = exp_manager.ExperimentManager
    if getattr(manager, "_sb3_sequel_hooks", False):
        return
    manager._sb3_sequel_hooks = True  # type: ignore[attr-defined]
    original_preprocess, original_save_config = manager._preprocess_hyperparams, manager._save_config

    # SequelExperimentManager does both itself and passes through
    def _preprocess_hyperparams(self: Any, hyperparams: dict[str, Any]) -> Any:
        if not getattr(self, "sb3_sequel_manager", False):
            hyperparams = checked_hyperparams(self, hyperparams)
        return original_preprocess(self, hyperparams)

    def _save_config(self: Any, saved_hyperparams: dict[str, Any]) -> None:
        if getattr(self, "sb3_sequel_manager", False):
            return original_save_config(self, saved_hyperparams)
        save_run_files(self, saved_hyperparams, lambda resolved: original_save_config(self, resolved))

    manager._preprocess_hyperparams = _preprocess_hyperparams  # type: ignore[method-assign]
    manager._save_config = _save_config  # type: ignore[method-assign]


def install_if_in_rl_zoo() -> None:
    """:func:`install` when RL Zoo's ExperimentManager is loaded (i.e. inside ``rl_zoo3.train``/``enjoy``)."""
    if "rl_zoo3.exp_manager" in sys.modules:
        install()


#: set to ``learned`` to have ``rl_zoo3.enjoy`` report the learned reward instead of the env's true one
ENJOY_REWARD_VARIABLE = "SB3_SEQUEL_ENJOY_REWARD"


def in_rl_zoo_enjoy() -> bool:
    """Whether this process is RL Zoo's replay (``python -m rl_zoo3.enjoy`` or ``rl_zoo3 enjoy``)."""
    main = sys.modules.get("__main__")
    name = getattr(getattr(main, "__spec__", None), "name", "") or ""
    argv = sys.argv or [""]
    script = os.path.normpath(argv[0])
    return (
        name == "rl_zoo3.enjoy"
        or script.endswith(os.path.join("rl_zoo3", "enjoy.py"))
        or (os.path.basename(script) == "rl_zoo3" and len(argv) > 1 and argv[1] == "enjoy")
    )


def pay_true_reward_in_enjoy() -> None:
    """Inside ``rl_zoo3.enjoy``, make every PreferenceRewardWrapper the saved config rebuilds pay the env's true
    reward, so that its "Episode Reward" is the true return (``SB3_SEQUEL_ENJOY_REWARD=learned``: the learned one),
    and say so once."""
    if not in_rl_zoo_enjoy():
        return
    choice = os.environ.get(ENJOY_REWARD_VARIABLE, "true")
    if choice not in ("true", "learned"):
        raise ValueError(f"{ENJOY_REWARD_VARIABLE} must be 'true' or 'learned', got {choice!r}")
    PreferenceRewardWrapper.default_pay = choice
    which = "the environment's true reward" if choice == "true" else "the learned reward"
    other = "learned" if choice == "true" else "true"
    print(f"sb3-sequel: the episode rewards below are {which} ({ENJOY_REWARD_VARIABLE}={other} for the {other} one)",
          file=sys.stderr, flush=True)  # fmt: skip


register_envs()
install_if_in_rl_zoo()
pay_true_reward_in_enjoy()
