"""The files of a preference run directory, besides its checkpoint (:mod:`sb3_sequel.checkpoint`).

``RUN/preferences.npz/json`` is D_l, ``RUN/holdout.npz/json`` the held-out answers, ``RUN/progress.json`` the budget,
the schedule and every session's statistics, ``RUN/reward_model.pt`` and ``RUN/vae.pt`` the models. The answers
are written as soon as they arrive (before the training), and no file is ever replaced by one holding less: a file
with more answers or a later progress than this process holds is another process's, or a run this one failed to
restore, and is the only copy of its labels.

Where a run writes (``save_path="auto"``) is found here too: next to the Monitor files of the training env (RL Zoo's
run directory), else in the logger's folder when one was chosen (``tensorboard_log``, ``SB3_LOGDIR``), else in
``./runs/<algo>-<env>-<time>/`` (SB3's own temporary logger folder is nowhere a user looks).
"""

from __future__ import annotations

import json
import os
import tempfile
import time
import warnings
from collections.abc import Callable
from typing import Any

import numpy as np

from sb3_sequel.config import ScheduleConfig
from sb3_sequel.dataset import PreferenceDataset
from sb3_sequel.utils import atomic_write_json

#: the progress keys a newer ``progress.json`` (answers saved after the last checkpoint) sets on resume
POSITION_KEYS = ("labels_used", "sessions", "next_session_at", "last_session_serial")


def stored_count(path: str, key: str) -> int:
    """The integer ``key`` of the JSON file at ``path`` (0 when there is none or it cannot be read)."""
    try:
        with open(path) as f:
            return int(json.load(f).get(key, 0))
    except (OSError, ValueError, TypeError, AttributeError):
        return 0


def stored_queries(base: str) -> int:
    """Queries of the dataset at ``base`` as its JSON half says."""
    return stored_count(base + ".json", "n_queries")


def write_progress(folder: str, progress: dict[str, Any]) -> None:
    atomic_write_json(os.path.join(folder, "progress.json"), progress)


def write_answers(
    folder: str,
    dataset: PreferenceDataset,
    holdout: PreferenceDataset | None,
    progress: dict[str, Any],
    empty_holdout: bool = False,
) -> list[str]:
    """Write D_l, the held-out answers and progress into ``folder``, never over a fuller version of one of them;
    returns the names of the files kept. An empty held-out set is written only with ``empty_holdout`` (the files
    written before a run's first question)."""
    kept = []
    for name, data in (("preferences", dataset), ("holdout", holdout)):
        if data is None or (name == "holdout" and not len(data) and not empty_holdout):
            continue
        base = os.path.join(folder, name)
        if stored_queries(base) > len(data):
            kept.append(f"{name}.npz/json")
            continue
        data.save(base)
    if stored_count(os.path.join(folder, "progress.json"), "labels_used") > progress["labels_used"]:
        kept.append("progress.json")
    else:
        write_progress(folder, progress)
    return kept


def write_run(
    folder: str,
    reward_model: Any,
    dataset: PreferenceDataset,
    holdout: PreferenceDataset | None,
    vae: Any,
    progress: dict[str, Any],
) -> None:
    """Write the reward model, the answers, progress and the VAE into ``folder``; files holding more answers than
    this run are kept and named in a warning."""
    os.makedirs(folder, exist_ok=True)
    reward_model.save(os.path.join(folder, "reward_model.pt"))
    kept = write_answers(folder, dataset, holdout, progress)
    if vae is not None:
        vae.save(os.path.join(folder, "vae.pt"))
    if kept:
        warnings.warn(
            f"kept {', '.join(kept)} in {folder}: the files there hold more than this run (not replaced)", stacklevel=3
        )


def take_over_answer_files(folder: str, dataset: PreferenceDataset, holdout: PreferenceDataset | None) -> None:
    """Before a fresh run asks anything: its D_l and held-out answers can be saved in ``folder`` (see
    :meth:`PreferenceDataset.take_over`). Another run's answers there, or files that are not a readable dataset, are
    refused now, not at the first save, after the teacher has answered."""
    for name, data in (("preferences", dataset), ("holdout", holdout)):
        if data is None:
            continue
        try:
            data.take_over(os.path.join(folder, name))
        except ValueError as exc:
            raise ValueError(
                f"save_path {folder!r} already holds {name} of a preference run that this one cannot continue "
                f"({exc}): continue that run with PreferenceCallback.load(save_path) (or resume_from=save_path), "
                "or choose another save_path"
            ) from None


def check_answer_sessions(answers: list[PreferenceDataset | None], max_feedback: int) -> None:
    """Refuse stored answers whose session index no run with a budget of ``max_feedback`` labels can have written:
    every session asks at least one query (a flipped bit in the file would otherwise make a resume count to 2^40).

    :raises ValueError: naming the file (``preferences`` or ``holdout``) and the index
    """
    for name, data in zip(("preferences", "holdout"), answers):
        if data is None or not len(data):
            continue
        sessions = data.arrays()["sessions"]
        low, high = int(sessions.min()), int(sessions.max())
        if low < 0 or high >= max_feedback:
            raise ValueError(
                f"{name}.npz names session {low if low < 0 else high}, outside 0..{max_feedback - 1} (a budget of "
                f"{max_feedback} labels): the file is damaged"
            )


def resumed_position(
    progress: dict[str, Any],
    on_disk: dict[str, Any] | None,
    answers: list[PreferenceDataset | None],
    schedule: ScheduleConfig,
) -> dict[str, int]:
    """Where a resumed run stands: ``labels_used``, ``sessions``, ``next_session_at`` and ``last_session_serial``.

    The checkpoint's ``progress`` gives them, unless ``progress.json`` (``on_disk``) holds more labels: the answers
    are saved before the training, so they can be newer than the checkpoint, and they stay counted. Sessions whose
    answers reached the disk but whose progress did not (a kill between the two writes) are counted from the
    answers: each stored answer carries its 0-based session and the timestep it was asked at, and a session asks
    ``min(queries_per_session, labels left)`` queries (its skipped ones are not stored, but were asked).

    :param progress: the checkpoint's progress
    :param on_disk: ``progress.json`` (None when missing)
    :param answers: D_l and the held-out answers on disk
    """
    latest = dict(progress)
    if on_disk is not None and on_disk.get("labels_used", 0) > progress["labels_used"]:
        latest.update({k: on_disk[k] for k in POSITION_KEYS if k in on_disk})
    position = {
        "labels_used": int(latest["labels_used"]),
        "sessions": int(latest["sessions"]),
        "next_session_at": int(latest["next_session_at"]),
        "last_session_serial": int(latest.get("last_session_serial", -1)),
    }
    parts = [d.arrays() for d in answers if d is not None and len(d)]
    if not parts:
        return position
    sessions = np.concatenate([a["sessions"] for a in parts])
    timesteps = np.concatenate([a["timesteps"] for a in parts])
    check_answer_sessions(answers, schedule.max_feedback)
    for session in range(position["sessions"], int(sessions.max()) + 1):
        position["labels_used"] += min(schedule.queries_per_session, schedule.max_feedback - position["labels_used"])
        position["sessions"] = session + 1
        asked_at = timesteps[sessions == session]
        if len(asked_at):
            position["next_session_at"] = max(position["next_session_at"], int(asked_at.max()) + schedule.feedback_freq)
    return position


def resumed_history(progress: dict[str, Any], on_disk: dict[str, Any] | None) -> list[dict[str, Any]]:
    """The sessions' statistics a resumed run continues: the checkpoint's, or ``progress.json``'s (``on_disk``) when
    that holds the same sessions and more. A session's statistics are saved when it ends, its checkpoint only at the
    next rollout start: a run killed in between keeps them (its answers are trained on again at the resume)."""
    history = list(progress.get("history", []))
    later = list((on_disk or {}).get("history", []))
    same = [h.get("timesteps") for h in later[: len(history)]] == [h.get("timesteps") for h in history]
    return later if len(later) > len(history) and same else history


def restore(learner: Any, run_dir: str) -> tuple[dict[str, Any], dict[str, int]]:
    """Load the run saved in ``run_dir`` into a built :class:`~sb3_sequel.learner.PreferenceLearner`; returns the
    checkpoint's progress (its history: :func:`resumed_history`) and the position the run continues from
    (:func:`resumed_position`).

    Every file is read and checked first (:func:`~sb3_sequel.checkpoint.read_run`): the learner changes only once
    all of them are fine. A fallback to the checkpoint's previous generation is said on stderr.
    """
    import sys

    from sb3_sequel.checkpoint import read_run

    data = read_run(run_dir, device=learner.config.run.device)
    _set_aside_lone_holdout(run_dir, data.holdout)
    if data.manifest.get("fallback"):
        print(f"sb3-sequel: {data.manifest['fallback']}", file=sys.stderr)
    progress = data.state["progress"]
    position = resumed_position(progress, data.progress, [data.dataset, data.holdout], learner.config.schedule)
    progress = {**progress, "history": resumed_history(progress, data.progress)}
    learner.load_state(data.state, dataset=data.dataset, holdout=data.holdout, reward_model=data.reward_model,
                       vae=data.vae, progress=position, source=f"the checkpoint in {run_dir}")  # fmt: skip
    return progress, position


def _set_aside_lone_holdout(run_dir: str, holdout: PreferenceDataset | None) -> None:
    """A ``holdout.npz`` without its ``.json`` (a kill during the first save of held-out answers, the ``.npz`` is
    written first) is moved aside, never deleted: the resumed run saves its held-out answers anew."""
    lone = os.path.join(run_dir, "holdout.npz")
    if holdout is not None or not os.path.exists(lone):
        return
    aside = os.path.join(run_dir, time.strftime("holdout.interrupted-%Y%m%d-%H%M%S.npz"))
    os.replace(lone, aside)
    warnings.warn(
        f"{lone} had no holdout.json (a save interrupted before its second file): moved to {aside}, where its "
        "answers are kept; the resumed run goes on without them",
        stacklevel=3,
    )


# ------------------------------------------------------------------------------------------------ save_path="auto"
def monitor_dir(venv: Any) -> str | None:
    """Folder of the first training env's Monitor file: RL Zoo's run directory (only for envs in this process)."""
    import gymnasium as gym
    from stable_baselines3.common.monitor import Monitor
    from stable_baselines3.common.vec_env import DummyVecEnv

    if not isinstance(venv, DummyVecEnv):
        return None  # the Monitor of a SubprocVecEnv lives in another process
    env = venv.envs[0]
    while isinstance(env, gym.Wrapper):
        writer = getattr(env, "results_writer", None) if isinstance(env, Monitor) else None
        if writer is not None:
            return os.path.dirname(writer.file_handler.name) or "."
        env = env.env
    return None


def sb3_temporary_dir(folder: str | None) -> bool:
    """Whether ``folder`` is the logger folder SB3 makes up when nobody chose one (``SB3-<time>`` in the system's
    temporary folder: no ``tensorboard_log``, no ``SB3_LOGDIR``), where nobody would look for a run's files."""
    if not folder or os.environ.get("SB3_LOGDIR"):
        return False
    parent, name = os.path.split(os.path.normpath(folder))
    return name.startswith("SB3-") and os.path.realpath(parent) == os.path.realpath(tempfile.gettempdir())


def resolve_save_path(
    setting: str | None, resume_from: str | None, venv: Any, logger_dir: Callable[[], str | None], name: str = "preference"
) -> str | None:
    """The run directory a ``save_path`` setting names (``"auto"``: see the module docstring; None: none).

    :param resume_from: the run a callback continues (``"auto"`` is that run's directory)
    :param venv: the VecEnv below the PreferenceRewardWrapper, whose Monitor files may name the run directory
    :param logger_dir: gives the SB3 logger's folder (None: no logger), asked only when the Monitor files name none;
        SB3's own temporary folder does not count (:func:`sb3_temporary_dir`)
    :param name: the run's name in ``./runs/<name>-<time>`` (e.g. ``ppo-Pendulum-v1``), where nothing else names a
        folder
    """
    if setting is None:
        return None
    if setting != "auto":
        return os.fspath(setting)
    if resume_from is not None:
        return resume_from
    folder = monitor_dir(venv)
    if not folder:
        folder = logger_dir()
        folder = None if sb3_temporary_dir(folder) else folder
    if folder:
        return os.path.join(folder, "preference")
    return os.path.join("runs", f"{name}-{time.strftime('%Y%m%d-%H%M%S')}")
