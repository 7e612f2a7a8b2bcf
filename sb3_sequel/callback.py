"""PreferenceCallback: the SB3 side of the feedback loop (hooks, replay relabelling, logging, run files).

The sessions themselves are :class:`~sb3_sequel.learner.PreferenceLearner`'s; the settings are
:class:`~sb3_sequel.config.PreferenceConfig`'s. The constructor keeps every setting as an explicit keyword argument
(about a sixth of this module) rather than ``**settings``: type checkers and editors then know each one, and
``tests/test_config.py`` checks that its defaults are the config's.
"""

from __future__ import annotations

import os
import sys
import time
from typing import Any

import numpy as np
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm
from stable_baselines3.common.vec_env import VecEnvWrapper, VecMonitor, unwrap_vec_wrapper
from stable_baselines3.her.her_replay_buffer import HerReplayBuffer

from sb3_sequel import rundir, runlock
from sb3_sequel.checkpoint import check_resumable, resume_arguments, write_checkpoint
from sb3_sequel.config import (
    NOT_SETTINGS,
    PreferenceConfig,
    add_forwarded_attributes,
    add_setting_attributes,
    check_episode_limit,
)
from sb3_sequel.exploration import StateEntropyReward, end_pretraining
from sb3_sequel.learner import PreferenceLearner
from sb3_sequel.relabel import relabel_replay_buffer
from sb3_sequel.rollout_reward import RolloutReward
from sb3_sequel.schedule import BackgroundTraining, Schedule, Stage, resolve_worker
from sb3_sequel.segments import SegmentRecorder, Segments
from sb3_sequel.session import Session
from sb3_sequel.teachers import Teacher
from sb3_sequel.utils import named_settings
from sb3_sequel.wrapper import PreferenceRewardWrapper

#: the learner's attributes that are the callback's too (``callback.dataset`` is ``callback.learner.dataset``)
LEARNER_ATTRIBUTES = ("teacher", "oracle", "rng", "torch_generator", "reward_model", "buffer", "dataset", "holdout",
                      "vae", "synthesized", "labels_used", "n_sessions", "last_session_serial")  # fmt: skip


def _is_ars(model: Any) -> bool:
    try:
        from sb3_contrib import ARS
    except ImportError:  # sb3-contrib is optional
        return False
    return isinstance(model, ARS)


def check_algorithm(model: Any, training_env: Any) -> None:
    """Refuse the agents that would learn from the env's own reward beside the learned one, naming why and what to do.

    - ``HerReplayBuffer``: its relabelled transitions (``n_sampled_goal`` of every ``n_sampled_goal + 1`` sampled)
      get their reward from ``env.compute_reward``, the env's reward, not r̂.
    - sb3-contrib ``ARS`` ranks its candidate policies by the episode returns of ``evaluate_policy``, which reads the
      Monitor below the :class:`PreferenceRewardWrapper` (the true return) unless a ``VecMonitor`` above the wrapper
      records the returns of the reward paid.
    """
    if isinstance(getattr(model, "replay_buffer", None), HerReplayBuffer):
        raise ValueError(
            "PreferenceCallback cannot train an agent with HerReplayBuffer: its relabelled goals are paid by "
            "env.compute_reward (the env's reward), not the learned one; use the default replay buffer "
            "(replay_buffer_class=None)"
        )
    if _is_ars(model):
        venv = training_env
        while isinstance(venv, VecEnvWrapper) and not isinstance(venv, PreferenceRewardWrapper):
            if isinstance(venv, VecMonitor):
                return
            venv = venv.venv
        raise ValueError(
            "ARS ranks its candidates by the episode returns its Monitor records, and the Monitor below the "
            "PreferenceRewardWrapper records the env's reward: put a VecMonitor over the wrapper, "
            "VecMonitor(PreferenceRewardWrapper(env)), so that ARS ranks them by the learned reward"
        )


class PreferenceCallback(BaseCallback):
    """Runs preference-based reward learning alongside any SB3 algorithm.

    Schedule (:class:`~sb3_sequel.schedule.Schedule`): a first session as soon as ``min_segments`` segments exist,
    then one every ``feedback_freq`` timesteps, each asking ``queries_per_session`` queries, until ``max_feedback``
    (skipped queries count: they cost the teacher's time too). On-policy algorithms run sessions at rollout end;
    off-policy ones end a "rollout" every ``train_freq`` steps, so the same hook serves both.

    A session is the learner's (:class:`~sb3_sequel.learner.PreferenceLearner`: evaluate on fresh oracle-judged
    pairs, query, augment, train Eq. 4, from the second session on in the background); this adapter publishes the
    new reward to the wrapper, relabels an off-policy replay buffer (:mod:`sb3_sequel.relabel`), logs, and writes
    the run directory and a checkpoint (:mod:`sb3_sequel.rundir`, :mod:`sb3_sequel.checkpoint`).

    The keyword arguments are the settings of :class:`~sb3_sequel.config.PreferenceConfig`, documented there by group
    (each is an attribute of the callback too; assigning one replaces the config with a checked copy), plus:

    :param teacher: a :class:`Teacher`, the name of a ScriptedTeacher preset (``"oracle"``, ``"mistake"``, ...) or a
        dict of ScriptedTeacher arguments (seeded with ``seed`` unless it sets one); default: the noiseless oracle
    :param resume_from: a run directory whose checkpoint this callback continues (see :meth:`load`)
    """

    @named_settings
    def __init__(
        self,
        teacher: Teacher | str | dict[str, Any] | None = None,
        max_feedback: int = 1000,
        queries_per_session: int = 50,
        feedback_freq: int = 20_000,
        segment_length: int = 50,
        selection: str = "disagreement",
        uniform_fraction: float = 0.0,
        oversample: int = 10,
        query_pool_size: int = 2000,
        buffer_capacity: int = 10_000,
        min_segments: int = 20,
        augmentation: str = "none",
        pseudo_labels: bool | None = None,
        temporal_crop: bool | None = None,
        latent_interpolation: bool | None = None,
        tau: float | None = None,
        mu: int = 4,
        lambda_u: float = 1.0,
        delta: float = 0.025,
        crop_window: int = 5,
        unlabeled_ratio: int = 10,
        synthesized_capacity: int = 20_000,
        n_members: int = 3,
        reward_profile: str = "auto",
        hidden_sizes: tuple[int, ...] | list[int] | None = None,
        reward_lr: float = 3e-4,
        reward_batch_size: int | None = None,
        reward_epochs: float = 50.0,
        max_reward_steps: int | None = None,
        reward_input_scaling: bool = False,
        reward_target_accuracy: float = 0.97,
        reward_normalization: bool = False,
        vae_latent_dim: int = 32,
        vae_beta: float = 0.1,
        vae_epochs: int = 50,
        vae_max_steps: int = 300,
        vae_stop_error: float | None = None,
        vae_max_error: float = 0.5,
        eval_queries: int = 1000,
        holdout_fraction: float = 0.0,
        relabel_buffer: bool = True,
        reward_per_rollout: bool = True,
        background_training: bool = True,
        background_lag: int | None = None,
        background_worker: str = "auto",
        pretrain_steps: int = 0,
        pretrain_k: int = 5,
        checkpoint_freq: int | None = None,
        save_path: str | os.PathLike | None = "auto",
        resume_from: str | os.PathLike | None = None,
        seed: int = 0,
        device: str = "cpu",
        true_reward: str | None = None,
        synthesis_judge: str = "trained",
        verbose: int = 1,
    ) -> None:
        settings = {k: v for k, v in locals().items() if k not in ("self", "__class__", *NOT_SETTINGS)}
        super().__init__(verbose)
        self.learner = PreferenceLearner(PreferenceConfig.from_flat(**settings), teacher)
        self.save_path_arg = self.config.run.save_path  # RL Zoo's hooks point "auto" at the run directory
        self.resume_from = check_resumable(resume_from)
        self.wrapper: PreferenceRewardWrapper | None = None
        self.save_path: str | None = None
        self.schedule = Schedule()
        self.background = BackgroundTraining()
        self.history: list[dict[str, float]] = []
        #: trainings of a resume on the answers of sessions the checkpoint had not seen (see _train_on_recovered_answers)
        self.recoveries: list[dict[str, float]] = []
        #: what the unsupervised pre-training did (``pretrain_steps``), once it ended
        self.pretraining: dict[str, float] | None = None
        self._training_ended = False
        #: the run directory's lock while training (:mod:`sb3_sequel.runlock`): one process per run directory
        self._run_lock: str | None = None
        #: the timestep of the last checkpoint (checkpoint_freq counts from it)
        self._checkpointed_at = 0
        #: a checkpoint waits for the next rollout start (or the training's end): see _on_rollout_start
        self._checkpoint_due = False
        self._resumed = False
        #: True until the run of resume_from is restored: nothing may be written over it before (see save())
        self._restore_pending = resume_from is not None
        #: an on-policy rollout's rewards computed at its end (:mod:`sb3_sequel.rollout_reward`)
        self.rollout_reward = RolloutReward()

    @property
    def config(self) -> PreferenceConfig:
        """Every setting, checked (:mod:`sb3_sequel.config`)."""
        return self.learner.config

    @config.setter
    def config(self, config: PreferenceConfig) -> None:
        if not isinstance(config, PreferenceConfig):
            raise ValueError(f"config must be a PreferenceConfig, got {type(config).__name__}")
        self.learner.config = config

    @property
    def next_session_at(self) -> int:
        return self.schedule.next_session_at

    # ------------------------------------------------------------------------------------------------ SB3 hooks
    def _init_callback(self) -> None:
        wrapper = unwrap_vec_wrapper(self.training_env, PreferenceRewardWrapper)
        if not isinstance(wrapper, PreferenceRewardWrapper):
            raise ValueError(
                "PreferenceCallback needs the training env to contain a PreferenceRewardWrapper (below VecNormalize), "
                f"got {type(self.training_env).__name__}; wrap it with sb3_sequel.PreferenceRewardWrapper(env)"
            )
        if wrapper.pay != "learned":
            raise ValueError(
                f"the PreferenceRewardWrapper pays pay={wrapper.pay!r} (the env's own reward, for replays); a "
                "PreferenceCallback trains with the learned reward: build the wrapper with pay='learned'"
            )
        self.wrapper = wrapper
        check_algorithm(self.model, self.training_env)
        try:
            spec = wrapper.venv.get_attr("spec", [0])[0]
        except Exception:  # some VecEnvs cannot answer; then there is nothing to check
            spec = None
        fl, learner = wrapper.flattener, self.learner
        env_id = getattr(spec, "id", None)
        check_episode_limit(learner.stored_length, learner.margin, getattr(spec, "max_episode_steps", None), env_id)
        learner.use_true_reward(env_id, fl.obs_dim)
        learner.build(fl.obs_dim, fl.act_dim, fl.describe(), reward_model=wrapper.reward_model)
        assert learner.buffer is not None and learner.dataset is not None
        if wrapper.reward_model is not None and wrapper.reward_model is not learner.reward_model:
            wrapper.set_reward_model(learner.reward_model)  # the same weights, moved to the run's device
        wrapper.recorder = SegmentRecorder(wrapper.num_envs, learner.buffer)
        self.save_path = rundir.resolve_save_path(
            self.save_path_arg,
            self.resume_from,
            wrapper.venv,
            lambda: self.logger.get_dir() if self.logger is not None else None,
            f"{type(self.model).__name__.lower()}-{env_id or 'env'}".replace(os.sep, "_"),
        )
        if self.save_path is not None and self.verbose and self.save_path_arg == "auto" and self.resume_from is None:
            print(f"[sb3-sequel] run files (reward model, answers, checkpoint): {os.path.abspath(self.save_path)}")
        if self.save_path is not None and self._run_lock is None:  # before anything is read, written or asked
            self._run_lock = runlock.acquire(self.save_path, "this run")
        if self.resume_from is None and self.save_path is not None and not self._resumed:
            rundir.take_over_answer_files(self.save_path, learner.dataset, learner.holdout)  # a learn() again: its own
        if self.resume_from is not None and not self._resumed:
            self._restore(self.resume_from)
        pretrain = self.config.schedule.pretrain_steps
        # the agent's clock: the callback's own is set at the first step (a resumed run's is past the pre-training)
        if self.model.num_timesteps < pretrain and learner.labels_used == 0:  # PEBBLE's unsupervised phase first
            wrapper.exploration = StateEntropyReward(fl.obs_dim, self.config.schedule.pretrain_k)
            self.schedule.next_session_at = max(self.schedule.next_session_at, pretrain)
        self._training_ended = False

    def _on_step(self) -> bool:
        if self.rollout_reward.active:  # the rollout's loop goes on (rollout_reward.py)
            self.wrapper.acknowledge_step()  # type: ignore[union-attr]
        return True

    def _on_rollout_start(self) -> None:
        # A session ends (and a checkpoint falls due) at a rollout end, before the algorithm trains on that rollout;
        # written now, the checkpoint's agent has trained on every step it counts, so a resumed run loses no update.
        # Nothing else changes in between: the answers and the learner's state are what the session left.
        if self._checkpoint_due and self.background.pending is None:
            self.checkpoint()
        if self.wrapper is not None:
            self.rollout_reward.enabled = self.config.run.reward_per_rollout
            self.rollout_reward.start(self.model, self.wrapper)

    def _on_rollout_end(self) -> None:
        assert self.wrapper is not None and self.learner.buffer is not None
        # first: the algorithm has not read the rollout's rewards yet, and a session below may publish a new reward
        if self.rollout_reward.finish(self.model, self.wrapper):
            self.logger.record("preference/rollout_reward_rollouts", self.rollout_reward.rollouts)
        if self.wrapper.true_episode_returns:
            self.logger.record("preference/true_return", float(np.mean(self.wrapper.true_episode_returns)))
        if self.wrapper.exploration is not None and self.num_timesteps >= self.config.schedule.pretrain_steps:
            self.pretraining = end_pretraining(self.wrapper, self.model)  # PEBBLE: then the first session runs
            for key, value in self.pretraining.items():
                self.logger.record(f"preference/{key}", value)
        if self.background.due(self.num_timesteps):
            self._take_over_reward()
        if self.background.finished():  # its later work is done too: log it and write the checkpoint
            self._join_background()
        n_segments, labels_left = len(self.learner.buffer), self.learner.labels_left
        if self.schedule.due(self.config.schedule, self.num_timesteps, n_segments, labels_left):
            if self.background.pending is not None:
                self._join_background()
            if self._checkpoint_due:  # the joined session's, before the new one changes the learner
                self.checkpoint()
            self.run_session()
        every = self.config.schedule.checkpoint_every
        if every and self.background.pending is None and self.num_timesteps - self._checkpointed_at >= every:
            self._checkpoint_due = True  # between sessions, e.g. once the budget is spent (a session has its own)

    def _on_training_end(self) -> None:
        # RL Zoo calls this a second time from a `finally`: the second call must do nothing.
        if self._training_ended:
            return
        self._training_ended = True
        if self.wrapper is not None:  # stopped mid-rollout: VecNormalize's statistics as if the steps were paid
            self.rollout_reward.abandon(self.wrapper)
        if self.background.pending is not None:
            self._join_background()
            if self.logger is not None:  # the algorithm dumps no more: the last session's keys reach the other outputs
                self.logger.dump(self.num_timesteps)
        self.save()
        if self._checkpoint_due:  # the agent has trained on its last rollout
            self.checkpoint()
        self.learner.teacher.close()
        if self.save_path is not None and self.verbose:
            print(f"[sb3-sequel] run saved in {os.path.abspath(self.save_path)}")
        if self._run_lock is not None:
            runlock.release(self._run_lock)
            self._run_lock = None

    # -------------------------------------------------------------------------------------------------- session
    def run_session(self) -> dict[str, float]:
        """One feedback session (see the class docstring); returns the numbers it logged (so far, when its reward
        training runs in the background)."""
        learner = self.learner
        if self.save_path is not None and not os.path.exists(os.path.join(self.save_path, "checkpoint", "manifest.json")):
            # the first question is asked only once a resume has a checkpoint to start from: answers given before a
            # kill, a worker's death or a full disk are then never stranded (the resume counts and trains on them)
            self.checkpoint()
        session = learner.open_session(self.num_timesteps)
        learner.query(session)
        self.schedule.advance(self.config.schedule, self.num_timesteps)
        # the answers are on disk before anything else runs: the augmentation (SEQUEL's synthesis with the paper's
        # judge) and the training can take long, and a kill there must not lose what the teacher said
        self._save_dataset()
        learner.augment(session)
        model = learner.reward_model
        assert model is not None
        # The first session trains here (no reward exists yet); only the work deferred until after its training
        # (SEQUEL's first VAE fit) may go to the thread, and not when a replay buffer waits to be relabelled.
        first = model.n_updates == 0
        relabels = isinstance(self.model, OffPolicyAlgorithm) and self.config.run.relabel_buffer
        if not self.config.schedule.background_training or (first and (relabels or not session.deferred)):
            return self._finish_session(session, learner.train_session(session))
        trained = learner.train_session(session, deferred=False) if first else None
        if trained is not None:
            session.stats["prepare_seconds"] += trained["train_seconds"]  # the agent waited for it
            learner.publish()  # and the env pays it from now on
            session.stats["published_at"] = float(self.num_timesteps)
        agent_pid, synthesized_before = os.getpid(), learner.synthesized.total_added

        def reward() -> dict[str, float]:
            return learner.train_session(session, deferred=False) if trained is None else dict(trained)

        def deferred() -> dict[str, float]:
            out = learner.run_deferred(session)
            out["background_process"] = float(os.getpid() != agent_pid)  # where it ran, as logged
            return out

        stages = [
            Stage(reward, learner.reward_result, learner.apply_reward_result, name="the reward training"),
            Stage(
                deferred,
                lambda out: learner.deferred_result(session, out, synthesized_before),
                lambda result: learner.apply_deferred_result(session, result),
                name="the work deferred after it (SEQUEL's VAE fit and synthesis)",
            ),
        ]
        if self.wrapper is not None:  # the env pays this snapshot while the background works
            self.wrapper.publish(model)
        self.background.worker = resolve_worker(self.config.schedule.background_worker, self.config.run.device)
        self.background.start(session, stages, self.num_timesteps + self.config.schedule.lag)
        return session.stats

    def _take_over_reward(self) -> None:
        """The pending session's reward takes over: join its training (waiting if it is not done), publish it, and
        relabel the replay buffer with it; its later work (SEQUEL's VAE fit and synthesis) may go on."""
        session, _, wait = self.background.join_reward()
        session.stats["background_wait_seconds"] = wait
        self._reward_takes_over(session.stats)

    def _reward_takes_over(self, stats: dict[str, float], published: bool = False) -> None:
        """The env pays the learned reward from now on, and an off-policy replay buffer is relabelled with it;
        ``stats`` records when (a first session trained in the foreground was published at once) and how many.
        ``published``: the model's snapshot is already of the session's weights (the foreground end just took it)."""
        model = self.learner.reward_model
        if self.wrapper is not None and model is not None:
            # a snapshot of the weights the session trained: the model's last one is older when its training ran in
            # the background (the worker's weights are assigned in place, a thread trains them in place)
            if not published:
                self.learner.publish()
            self.wrapper.publish(model)
        if model is not None:  # what the paid reward is measured from (reward_model.py): its mean over the members
            stats["reward_offset"] = float(model.snapshot.offset.mean())
            stats["reward_offset_absorbing"] = float(bool(model.ensemble.terminations_seen))
        stats.setdefault("published_at", float(self.num_timesteps))
        if isinstance(self.model, OffPolicyAlgorithm) and self.config.run.relabel_buffer:
            stats["relabelled_transitions"] = float(self.relabel_replay_buffer())

    def _join_background(self) -> None:
        """Finish the pending session: its reward first (if it has not taken over yet), then the rest of its work."""
        if not self.background.reward_taken_over():
            self._take_over_reward()
        session, trained, wait = self.background.join()
        trained["background_wait_seconds"] = session.stats.pop("background_wait_seconds") + wait
        self._finish_session(session, trained, background=True)

    def _finish_session(self, session: Session, trained: dict[str, float], background: bool = False) -> dict[str, float]:
        stats = self.learner.close_session(session, trained)  # publishes the session's weights
        if not background:  # a background session's reward took over at its switch (_take_over_reward)
            self._reward_takes_over(stats, published=True)
        # in the background the session's cost to the agent is the time spent outside the worker
        prepare = stats.pop("prepare_seconds")
        stats["session_seconds"] = (
            prepare + stats["background_wait_seconds"] if background else time.perf_counter() - session.started
        )
        self._log_session(stats)
        self.history.append(dict(stats))
        self.save()
        self._checkpoint_due = True  # written at the next rollout start (_on_rollout_start)
        if self.verbose:
            print(f"[sb3-sequel] {self.learner.summary(stats)}")
        return stats

    def _log_session(self, stats: dict[str, float]) -> None:
        """Log a session's statistics: to TensorBoard at once, at the session's own timestep (a background session
        ends rollouts after it began, the last one at the training's end, after the algorithm's last dump), and to
        the other outputs (stdout, csv, json) at the algorithm's next dump, as every other key."""
        from stable_baselines3.common.logger import TensorBoardOutputFormat

        keys = {f"preference/{key}": value for key, value in stats.items()}
        boards = [f for f in getattr(self.logger, "output_formats", ()) if isinstance(f, TensorBoardOutputFormat)]
        for board in boards:
            board.write(keys, {key: () for key in keys}, int(stats.get("timesteps", self.num_timesteps)))
            board.writer.flush()
        for key, value in keys.items():
            self.logger.record(key, value, exclude="tensorboard" if boards else None)

    def evaluate(self, segments: Segments, n_queries: int | None = None) -> float:
        """Accuracy of the current reward model on uniformly drawn pairs of ``segments`` judged by the oracle."""
        return self.learner.evaluate(segments, n_queries)

    def relabel_replay_buffer(self) -> int:
        """Recompute every stored reward of the off-policy replay buffer with the current reward model."""
        assert self.wrapper is not None and self.learner.reward_model is not None
        return relabel_replay_buffer(self.model, self.wrapper, self.learner.reward_model)

    # ------------------------------------------------------------------------------------------- run directory
    def _progress(self) -> dict[str, Any]:
        return {**self.learner.progress(), "next_session_at": self.next_session_at, "num_timesteps": self.num_timesteps,
                "history": self.history, "recoveries": self.recoveries}  # fmt: skip

    def _save_dataset(self, empty_holdout: bool = False) -> None:
        learner = self.learner
        if self.save_path is not None and learner.dataset is not None and not self._restore_pending:
            rundir.write_answers(self.save_path, learner.dataset, learner.holdout, self._progress(), empty_holdout)

    def save(self, path: str | os.PathLike | None = None) -> str | None:
        """Write reward model, VAE, preference data and progress into the run directory (:mod:`sb3_sequel.rundir`).

        Writes nothing while a ``resume_from`` run is not restored (a failed resume leaves the run as it was), and
        never replaces the answers or the progress with fewer (another process's, say): those files are kept and
        named in a warning. The reward model and VAE are this run's (they can be refitted from the answers).
        """
        folder = os.fspath(path) if path is not None else self.save_path
        if folder is None or not self.learner.built:
            return None
        if self._restore_pending:
            print(f"sb3-sequel: {self.resume_from} was not restored: nothing of it was written over", file=sys.stderr)
            return None
        learner = self.learner
        assert learner.dataset is not None
        rundir.write_run(folder, learner.reward_model, learner.dataset, learner.holdout, learner.vae, self._progress())
        return folder

    def checkpoint(self) -> int | None:
        """Write a crash-safe checkpoint of the whole run into ``save_path/checkpoint`` (see :mod:`sb3_sequel.checkpoint`)."""
        if self.save_path is None or not self.learner.built or self._restore_pending:
            return None
        self._checkpointed_at, self._checkpoint_due = self.num_timesteps, False
        if not os.path.exists(os.path.join(self.save_path, "preferences.json")):
            # before the first session: the empty D_l a resume reads, naming the teacher already, so that a kill
            # between the first session's .npz and .json leaves a newer .npz the .json vouches for (loaded, not refused)
            for data in (self.learner.dataset, self.learner.holdout):
                if data is not None and not len(data) and not data.teachers:
                    data.teachers.append(self.learner.teacher.name)
            self._save_dataset(empty_holdout=True)
        progress = self._progress()
        state = {"config": self.config.to_dict(), "progress": progress, **self.learner.state()}
        extra = {key: progress[key] for key in ("labels_used", "num_timesteps", "sessions")}
        return write_checkpoint(os.path.join(self.save_path, "checkpoint"), state, self.model, self.learner.vae, extra)

    def _restore(self, run_dir: str) -> None:
        assert self.wrapper is not None
        progress, position = rundir.restore(self.learner, run_dir)
        learner = self.learner
        self.schedule.next_session_at = position["next_session_at"]
        self.history = list(progress["history"])
        self.recoveries = list(progress.get("recoveries", []))
        assert learner.reward_model is not None
        if learner.reward_model.n_updates > 0:
            self.wrapper.publish(learner.reward_model)
        if self.model.num_timesteps < progress["num_timesteps"]:
            # RL Zoo restarts the step counter when it continues an agent; the run's clock must not restart
            self.model.num_timesteps = int(progress["num_timesteps"])
        self._checkpointed_at = int(progress["num_timesteps"])
        self._resumed, self._restore_pending = True, False
        self._train_on_recovered_answers(position["sessions"] - int(progress["sessions"]))

    def _train_on_recovered_answers(self, recovered: int) -> None:
        """Sessions whose answers reached the disk after the checkpoint (the run was killed between a session's answers
        and its checkpoint) count as asked (:func:`~sb3_sequel.rundir.resumed_position`), and their answers are trained
        on here, before the agent's first step: D_l alone, one session's training budget (their synthesized pairs
        or pseudo-labels are not made again). Otherwise the agent would be paid a reward that has not seen them
        until the next session. ``recoveries`` (saved with the progress, beside the sessions' ``history``) records it."""
        learner = self.learner
        if recovered <= 0 or learner.dataset is None or not len(learner.dataset):
            return
        start = time.perf_counter()
        trained = learner.train()
        now = float(self.model.num_timesteps)  # the callback's own counter is set at the agent's first step
        stats: dict[str, float] = {
            "timesteps": now,
            "published_at": now,
            "recovered_sessions": float(recovered),
            "labels_used": float(learner.labels_used),
            "labels_left": float(learner.labels_left),
            **trained,
            "train_seconds": time.perf_counter() - start,
            "sessions": float(learner.n_sessions),
        }
        self._reward_takes_over(stats)
        self.recoveries.append(stats)
        if self.verbose:
            accuracy = stats.get("train_accuracy", float("nan"))
            print(f"[sb3-sequel] resumed: the answers of {recovered} session(s) saved after the checkpoint trained on "
                  f"({int(learner.labels_used)} labels), train acc {accuracy:.3f}")  # fmt: skip

    @classmethod
    def load(
        cls, run_dir: str | os.PathLike, teacher: Teacher | str | dict | None = None, **overrides: Any
    ) -> PreferenceCallback:
        """A callback that continues the run saved in ``run_dir`` (its settings, schedule, data and models).

        The teacher is rebuilt from the checkpoint's :meth:`~sb3_sequel.teachers.Teacher.config` (scripted, recorded
        and human teachers have one); a teacher without one (a custom class) must be given again. Combine with
        :func:`sb3_sequel.checkpoint.load_agent` and ``learn(..., reset_num_timesteps=False)``.
        """
        return cls(**resume_arguments(run_dir, teacher, **overrides))


add_setting_attributes(PreferenceCallback, skip=("verbose", "save_path"))  # BaseCallback's; the resolved folder
add_forwarded_attributes(PreferenceCallback, [f"learner.{name}" for name in LEARNER_ATTRIBUTES])
add_forwarded_attributes(PreferenceCallback, ["learner.labels_left", "learner.stored_length", "learner.parts",
    "config.augmentation.use_pseudo_labels", "config.augmentation.use_temporal_crop",
    "config.augmentation.use_latent_interpolation"], settable=False)  # fmt: skip
