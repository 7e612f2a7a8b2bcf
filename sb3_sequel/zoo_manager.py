"""``sb3-sequel train``'s RL Zoo experiment: an :class:`~rl_zoo3.exp_manager.ExperimentManager` subclass.

:class:`SequelExperimentManager` is RL Zoo's ExperimentManager with what ``sb3-sequel train`` adds, each in the
method RL Zoo calls for that step:

- ``_preprocess_hyperparams``: the sb3-sequel entries of the YAML are checked first
  (:func:`sb3_sequel.entries.resolve_hyperparams`), a wrong key or value stops the run with one line naming it;
- ``_save_config``: callbacks with ``save_path="auto"`` write into ``<run directory>/preference``, the saved
  ``config.yml`` points the wrapper at the callback's reward model (for ``rl_zoo3.enjoy``), and ``run_info.json``
  records env, algorithm, seed and method (:func:`sb3_sequel.zoo.save_run_files`);
- ``--resume`` (``resume=`` a :class:`~sb3_sequel.zoo.ResumePlan`): ``setup_experiment`` keeps the killed run's
  folder, ``read_hyperparameters`` its ``config.yml``, ``_load_pretrained_agent`` adds the checkpoint's replay
  buffer, ``_maybe_normalize`` loads its VecNormalize statistics, ``create_envs`` appends to its Monitor files and
  ``create_callbacks`` gives the EvalCallback the evaluations up to the checkpoint (``evaluations.npz`` goes on
  from them, and a new ``best_model.zip`` must beat the best of them);
- ``-optimize``: ``objective`` gives every trial its own draw of the preference settings
  (:func:`sb3_sequel.zoo.suggest_preference_params`) and ``load_trial`` routes them back to the callback. The
  algorithm keeps its YAML settings unless ``SB3_SEQUEL_TUNE_ALGO=1``: RL Zoo looks its sampler up in
  ``rl_zoo3.exp_manager.HYPERPARAMS_SAMPLER`` and offers no other hook, so ``hyperparameters_optimization``
  replaces this algorithm's entry for the duration of the search and puts it back after.

This module changes nothing in RL Zoo (importing :mod:`sb3_sequel` inside an RL Zoo process adds the two hooks of
:func:`sb3_sequel.zoo.install` for plain ``rl_zoo3.train`` runs; instances of this class pass through them).
:func:`train` runs RL Zoo's own ``rl_zoo3.train`` (its argument parser included) with this class;
:func:`run_experiment` runs an experiment from a complete set of ``rl_zoo3.train`` arguments (a run's ``args.yml``,
as ``--resume`` does).
"""

from __future__ import annotations

import argparse
import contextlib
import copy
import importlib
import inspect
import io
import os
import sys
import threading
import warnings
from collections import OrderedDict
from collections.abc import Iterator
from typing import Any

from rl_zoo3 import exp_manager as rl_zoo_exp_manager
from rl_zoo3 import hyperparams_opt
from rl_zoo3.exp_manager import ExperimentManager
from stable_baselines3.common.callbacks import EvalCallback

from sb3_sequel import zoo
from sb3_sequel.entries import PREFERENCE_KEY, preference_settings
from sb3_sequel.runinfo import continue_monitor_files

#: ``ExperimentManager`` parameters whose ``rl_zoo3.train`` argument has another name
_ARGUMENT_OF_PARAMETER = {
    "env_id": "env",
    "n_eval_episodes": "eval_episodes",
    "vec_env_type": "vec_env",
    "config": "conf_file",
    "show_progress": "progress",
}


class SequelExperimentManager(ExperimentManager):
    """RL Zoo's ExperimentManager for ``sb3-sequel train`` (see the module docstring).

    :param resume: continue this killed run in its own directory instead of starting a new one
    Every other argument is ExperimentManager's.
    """

    #: marks the instances that :func:`sb3_sequel.zoo.install`'s hooks pass through
    sb3_sequel_manager = True
    #: the run directories of the experiments a :meth:`bound` class set up, oldest first (the base class keeps none)
    run_dirs: tuple[str, ...] | list[str] = ()
    #: the run a :meth:`bound` class continues
    resume_plan: zoo.ResumePlan | None = None

    def __init__(self, *args: Any, resume: zoo.ResumePlan | None = None, **kwargs: Any) -> None:
        self._trial = threading.local()  # the optuna trial this thread's objective evaluates
        self._callbacks_spec: list[Any] = []
        self.resume = resume if resume is not None else type(self).resume_plan
        self._monitors_continued = False
        super().__init__(*args, **kwargs)

    @classmethod
    def bound(cls, resume: zoo.ResumePlan | None = None) -> type[SequelExperimentManager]:
        """A subclass whose instances continue ``resume`` and record their run directories in its own ``run_dirs``
        (for callers such as ``rl_zoo3.train.train`` that build the manager themselves)."""
        return type(cls.__name__, (cls,), {"resume_plan": resume, "run_dirs": []})

    # ----------------------------------------------------------------------------------------- YAML and files
    def _preprocess_hyperparams(self, hyperparams: dict[str, Any]) -> Any:
        return super()._preprocess_hyperparams(zoo.checked_hyperparams(self, hyperparams))

    def _save_config(self, saved_hyperparams: dict[str, Any]) -> None:
        run_dirs = type(self).run_dirs
        if isinstance(run_dirs, list):
            run_dirs.append(self.save_path)
        if self.resume is None:
            zoo.save_run_files(self, saved_hyperparams, super()._save_config)
        else:  # a resumed run keeps the files it was started with
            zoo.point_callbacks_at_run_dir(self)

    # ------------------------------------------------------------------------------------------------ resume
    def setup_experiment(self) -> Any:
        if self.resume is not None:
            self.save_path = self.resume.run_dir
            self.params_path = f"{self.save_path}/{self.env_name}"
        return super().setup_experiment()

    def read_hyperparameters(self) -> tuple[dict[str, Any], dict[str, Any]]:
        if self.resume is None:
            if self.verbose > 0:
                return super().read_hyperparameters()
            with contextlib.redirect_stdout(io.StringIO()):  # RL Zoo's 40-line dump of every hyperparameter
                hyperparams, saved = super().read_hyperparameters()
            print(hyperparameter_line(saved, f"{self.params_path}/config.yml"))
            return hyperparams, saved
        print(f"Loading hyperparameters from: {self.resume.config_file}")
        hyperparams = copy.deepcopy(self.resume.hyperparams)
        if "env_kwargs" in hyperparams and self.env_kwargs and self._eval_env_kwargs_args is None:
            self.eval_env_kwargs = hyperparams["env_kwargs"]  # as RL Zoo's read_hyperparameters
        return hyperparams, OrderedDict(sorted(hyperparams.items()))

    def _load_pretrained_agent(self, hyperparams: dict[str, Any], env: Any) -> Any:
        model = super()._load_pretrained_agent(hyperparams, env)
        if self.resume is not None and self.resume.replay_buffer is not None and hasattr(model, "load_replay_buffer"):
            print("Loading the checkpoint's replay buffer")
            model.load_replay_buffer(self.resume.replay_buffer, truncate_last_traj=self.truncate_last_trajectory)
        return model

    def _maybe_normalize(self, env: Any, eval_env: bool) -> Any:
        if self.resume is None or self.resume.vecnormalize is None:
            return super()._maybe_normalize(env, eval_env)
        from stable_baselines3.common.vec_env import VecNormalize

        print("Loading the checkpoint's VecNormalize stats")
        env = VecNormalize.load(self.resume.vecnormalize, env)
        if eval_env:
            env.training = False
            env.norm_reward = False
        return env

    def create_envs(self, n_envs: int, eval_env: bool = False, no_log: bool = False) -> Any:
        if self.resume is not None and not (eval_env or no_log) and self._has_monitor_files(self.resume.run_dir, n_envs):
            if not self._monitors_continued:
                continue_monitor_files(self.resume.run_dir, self.resume.checkpoint_time)
                self._monitors_continued = True
            self.monitor_kwargs = {**self.monitor_kwargs, "override_existing": False}
        return super().create_envs(n_envs, eval_env=eval_env, no_log=no_log)

    def create_callbacks(self) -> None:
        super().create_callbacks()
        if self.resume is not None:
            for callback in self.callbacks:
                if isinstance(callback, EvalCallback):
                    continue_evaluations(callback, os.path.join(self.resume.run_dir, "evaluations.npz"), self.resume.done)

    def _has_monitor_files(self, run_dir: str, n_envs: int) -> bool:
        """Whether the training envs log into ``run_dir``, which holds a Monitor file for each of them."""
        files = [os.path.join(run_dir, f"{rank}.monitor.csv") for rank in range(n_envs)]
        return os.path.normpath(self.save_path) == run_dir and all(os.path.isfile(f) for f in files)

    # ------------------------------------------------------------------------------------------------ optuna
    @property  # type: ignore[override]
    def specified_callbacks(self) -> list[Any]:
        """The YAML's callbacks; inside a trial's objective, with that trial's preference settings."""
        trial = getattr(self._trial, "value", None)
        if trial is None or not self._callbacks_spec:
            return self._callbacks_spec
        save_path = (
            os.path.join(self.optimization_log_path, f"trial_{trial.number}", "preference")
            if self.optimization_log_path
            else None
        )

        def drawn(settings: dict[str, Any]) -> dict[str, Any]:
            settings = {**settings, **zoo.suggest_preference_params(trial, settings)}
            if settings.get("save_path", "auto") == "auto":
                settings["save_path"] = save_path
            return settings

        return zoo.with_preference_settings({"callback": self._callbacks_spec}, drawn)["callback"]

    @specified_callbacks.setter
    def specified_callbacks(self, value: list[Any]) -> None:
        self._callbacks_spec = value

    def objective(self, trial: Any) -> float:
        self._trial.value = trial
        try:
            return super().objective(trial)
        finally:
            self._trial.value = None

    def _tunes_preference_only(self) -> bool:
        return not zoo.tune_algo() and preference_settings({"callback": self._callbacks_spec}) is not None

    def hyperparameters_optimization(self) -> None:
        if not self._tunes_preference_only():
            return super().hyperparameters_optimization()
        samplers = rl_zoo_exp_manager.HYPERPARAMS_SAMPLER
        original = samplers[self.algo]
        samplers[self.algo] = _keep_the_algorithm_settings
        try:
            return super().hyperparameters_optimization()
        finally:
            samplers[self.algo] = original

    def load_trial(self, storage: str, study_name: str, trial_id: int | None = None, convert: bool = True) -> dict:
        params = super().load_trial(storage, study_name, trial_id, convert=False)
        preference = {k: v for k, v in params.items() if k in zoo.SEARCH_SPACE}
        algo_params = {k: v for k, v in params.items() if k not in zoo.SEARCH_SPACE}
        if convert and algo_params:
            algo_params = hyperparams_opt.HYPERPARAMS_CONVERTER[self.algo](algo_params)
        return {**algo_params, PREFERENCE_KEY: preference} if preference else algo_params


#: the hyperparameters the one-line summary names (the rest are in the run's config.yml)
SUMMARY_KEYS = ("n_timesteps", "policy", "n_envs", "n_steps", "batch_size", "learning_rate", "gamma", "normalize")


def hyperparameter_line(saved: dict[str, Any], where: str) -> str:
    """One line for the hyperparameters of a run at verbosity 0 (RL Zoo prints all of them at any verbosity)."""
    shown = ", ".join(f"{key}={saved[key]}" for key in SUMMARY_KEYS if key in saved)
    return f"sb3-sequel: hyperparameters: {shown}; all {len(saved)} in {where} (--verbose 1 prints them)"


def continue_evaluations(callback: EvalCallback, path: str, done: int) -> int:
    """Give a resumed run's EvalCallback the evaluations in ``path`` made up to the checkpoint (``done`` timesteps;
    those after it belong to the part of the run that is done again): it writes them back with its own, and its
    best mean reward is their best, so ``best_model.zip`` is replaced only by a better one. Returns how many."""
    import numpy as np

    if not os.path.isfile(path):
        return 0
    with np.load(path, allow_pickle=False) as data:
        keep = np.asarray(data["timesteps"]) <= done
        callback.evaluations_timesteps = [int(t) for t in np.asarray(data["timesteps"])[keep]]
        callback.evaluations_results = [list(map(float, r)) for r in np.asarray(data["results"])[keep]]
        callback.evaluations_length = [list(map(int, r)) for r in np.asarray(data["ep_lengths"])[keep]]
        if "successes" in data.files:
            callback.evaluations_successes = [list(map(bool, r)) for r in np.asarray(data["successes"])[keep]]
    if callback.evaluations_results:
        means = [float(np.mean(r)) for r in callback.evaluations_results]
        callback.best_mean_reward, callback.last_mean_reward = max(means), means[-1]
    return len(callback.evaluations_timesteps)


def _keep_the_algorithm_settings(trial: Any, n_actions: int, n_envs: int, additional_args: dict) -> dict[str, Any]:
    """The algorithm sampler of a preference-only search: the algorithm keeps its YAML settings."""
    return {}


@contextlib.contextmanager
def _rl_zoo_train_with(manager_class: type[ExperimentManager], argv: list[str]) -> Iterator[Any]:
    """``rl_zoo3.train`` with ``argv`` and ``manager_class`` for this call: ``train()`` builds its manager from
    the module's name ``ExperimentManager`` and takes no parameter for it; the name is restored afterwards."""
    from rl_zoo3 import train as rl_zoo_train

    saved_argv, saved_class = sys.argv, rl_zoo_train.ExperimentManager
    sys.argv = ["rl_zoo3.train", *argv]
    rl_zoo_train.ExperimentManager = manager_class  # type: ignore[misc]
    try:
        yield rl_zoo_train
    finally:
        sys.argv = saved_argv
        rl_zoo_train.ExperimentManager = saved_class  # type: ignore[misc]


def train(argv: list[str]) -> str | None:
    """``python -m rl_zoo3.train *argv`` in this process, with :class:`SequelExperimentManager`; returns the run
    directory (None for a hyperparameter search)."""
    manager_class = SequelExperimentManager.bound()
    with _rl_zoo_train_with(manager_class, argv) as rl_zoo_train:
        rl_zoo_train.train()
    return manager_class.run_dirs[-1] if manager_class.run_dirs else None


def run_experiment(arguments: dict[str, Any], resume: zoo.ResumePlan | None = None) -> str:
    """Run one experiment from ``rl_zoo3.train``'s parsed arguments (e.g. a run's ``args.yml``); returns the run
    directory. What ``rl_zoo3.train`` does around its manager is done here too: the ``gym_packages`` are imported,
    the seed is set for every library, torch gets ``num_threads`` threads. W&B tracking is not continued."""
    import torch as th
    from stable_baselines3.common.utils import set_random_seed

    args = argparse.Namespace(**arguments)
    for module in getattr(args, "gym_packages", None) or ():
        importlib.import_module(module)
    if getattr(args, "track", False):
        warnings.warn("this run was tracked with Weights & Biases; the continued part is not tracked", stacklevel=2)
    set_random_seed(int(args.seed))
    if int(getattr(args, "num_threads", -1) or -1) > 0:
        th.set_num_threads(int(args.num_threads))
    kwargs = {}
    for name in list(inspect.signature(ExperimentManager.__init__).parameters)[2:]:
        argument = _ARGUMENT_OF_PARAMETER.get(name, name)
        if hasattr(args, argument):
            kwargs[name] = getattr(args, argument)
    kwargs["uuid_str"] = ""
    manager = SequelExperimentManager.bound(resume)(args, **kwargs)
    results = manager.setup_experiment()
    if results is None:
        raise ValueError("run_experiment runs one experiment; a hyperparameter search (-optimize) is not resumed")
    model, _ = results
    if model is not None:
        manager.learn(model)
        manager.save_trained_model(model)
    return manager.save_path
