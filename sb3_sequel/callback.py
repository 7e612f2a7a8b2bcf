"""PreferenceCallback: the feedback loop (collect → select → ask → fit VAE → augment → train reward → relabel)."""

from __future__ import annotations

import json
import os
import sys
import threading
import time
import warnings
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from gymnasium import spaces
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm
from stable_baselines3.common.vec_env import DummyVecEnv, unwrap_vec_wrapper

from sb3_sequel.augment.latent_interpolation import SynthesizedPool, synthesize
from sb3_sequel.augment.registry import AugmentationPart
from sb3_sequel.checkpoint import check_resumable, read_run, read_state, write_checkpoint
from sb3_sequel.config import GROUP_OF, NOT_SETTINGS, PreferenceConfig
from sb3_sequel.dataset import PreferenceDataset
from sb3_sequel.reward_model import RewardModel
from sb3_sequel.segments import SegmentBuffer, SegmentRecorder, Segments
from sb3_sequel.selection import random_pairs, select_queries
from sb3_sequel.session import Answers, Session
from sb3_sequel.teachers import Teacher, make_teacher
from sb3_sequel.teachers.scripted import ScriptedTeacher
from sb3_sequel.trainer import PairTensors, RewardTrainer
from sb3_sequel.true_reward import TRUE_REWARDS, FeatureReward, label_agreement, segment_returns
from sb3_sequel.true_reward import for_env as true_reward_for
from sb3_sequel.utils import atomic_write_json
from sb3_sequel.wrapper import PreferenceRewardWrapper

#: One segment in this many (by serial) is never trained on by the VAE: its error there is logged as
#: ``preference/vae_heldout_error`` (the error on D_σ's trained part is ``vae_reconstruction_error``).
VAE_HELDOUT = 20


class PreferenceCallback(BaseCallback):
    """Runs preference-based reward learning alongside any SB3 algorithm.

    Schedule: a first feedback session as soon as ``min_segments`` segments exist (at the end of the first rollout),
    then one every ``feedback_freq`` timesteps, each asking ``queries_per_session`` queries, until ``max_feedback``
    queries have been asked (skipped queries count against the budget: they cost the teacher's time too).

    A session: (1) measure the current reward model's accuracy on ``eval_queries`` fresh pairs from the segments
    collected since the last session, judged by the noiseless oracle (the paper's Fig. 3); (2) fine-tune the segment
    VAE on all collected segments D_σ (SEQUEL); (3) select queries from the most recent segments and ask the
    teacher; (4) synthesize interpolated queries for the new labels (SEQUEL) and/or draw an unlabeled pool (SURF);
    (5) train the reward ensemble on Eq. 4; (6) relabel the replay buffer of off-policy algorithms; (7) write the
    reward model, VAE, preference data and progress to ``save_path``.

    With on-policy algorithms sessions run at rollout end; off-policy algorithms end a "rollout" every
    ``train_freq`` steps, so the same hook serves both.

    :param teacher: who answers the queries: a :class:`Teacher`, the name of a :class:`ScriptedTeacher` preset
        (``"oracle"``, ``"mistake"``, ...) or a dict of ScriptedTeacher arguments (both as written in an RL Zoo YAML
        file, seeded with ``seed`` unless the dict sets one); default: the noiseless oracle
    :param max_feedback: total queries to ask
    :param queries_per_session: queries per session (M in Algorithm 1)
    :param feedback_freq: timesteps between sessions (paper: 20,000)
    :param segment_length: l, steps per segment shown to the teacher (SURF/B-Pref: 50)
    :param selection: ``uniform``, ``disagreement`` (paper) or ``entropy``
    :param uniform_fraction: fraction of each session's queries drawn uniformly (paper's human study: 0.3)
    :param oversample: candidates drawn per kept query for active selection (SURF/B-Pref: 10)
    :param query_pool_size: queries are drawn from this many most recent segments
    :param buffer_capacity: the most segments kept in D_σ (FIFO)
    :param min_segments: the first session waits until this many segments exist
    :param augmentation: ``none`` (plain preference learning after Christiano et al.), ``surf`` (pseudo-labels +
        temporal cropping) or ``sequel`` (latent interpolation); the three switches below override it
    :param pseudo_labels: SURF pseudo-labels on/off (None: from ``augmentation``)
    :param temporal_crop: temporal cropping on/off (None: from ``augmentation``)
    :param latent_interpolation: SEQUEL query synthesis on/off (None: from ``augmentation``)
    :param tau: confidence threshold τ (None: 0.99 for SURF, 0.9 for SEQUEL, as the paper)
    :param mu: unlabeled batch ratio μ (paper: 4)
    :param lambda_u: unlabeled loss weight λ (paper: 1)
    :param delta: interpolation increment δ (paper: 0.025)
    :param crop_window: w, crop lengths are drawn from [l − w, l + w] (SURF: 5)
    :param unlabeled_ratio: SURF's unlabeled pool size per session, as a multiple of the session's queries
    :param synthesized_capacity: the most synthesized pairs kept in D_u
    :param n_members: reward ensemble size
    :param hidden_sizes: hidden widths of each reward network
    :param reward_lr: Adam learning rate of the reward model
    :param reward_batch_size: labeled pairs per reward gradient step
    :param reward_epochs: passes over D_l per session (SURF/PEBBLE: 50), stopped early once the training accuracy
        reaches 97%
    :param max_reward_steps: cap on reward gradient steps per session: it bounds the wall-clock cost of a session
        (one step of the default 3 × 3×256 ensemble on 128 pairs of 50 steps takes ~0.5 s on one CPU core, ~5× that
        with μ = 4 unlabeled pairs per labeled one)
    :param vae_latent_dim: latent channels per 4 steps of the segment VAE (:class:`~sb3_sequel.vae.SegmentVAE`, its
        time-local "conv" latent: 32 × ⌈L/4⌉ numbers per segment)
    :param vae_beta: β of the VAE loss (Eq. 5)
    :param vae_epochs: VAE fine-tuning epochs over D_σ per session
    :param vae_max_steps: cap on VAE gradient steps per session (3× epochs and steps for the first fit); with the
        defaults a session's fit takes ~5 s on one CPU core (HalfCheetah, 50-step segments) and the held-out error
        reaches ~0.2 within ~1,000 steps (``benchmarks/vae_quality.py``)
    :param vae_max_error: synthesize only while the VAE's reconstruction error on D_σ (MSE in normalized units,
        decoding the encoder mean; 1 is what predicting the mean segment gets) is at most this: a decoder that
        cannot reproduce segments yet would turn labeled queries into noise carrying confident labels
    :param eval_queries: fresh pairs judged by the oracle to measure accuracy each session (0: off)
    :param holdout_fraction: fraction of the answered queries kept out of training to measure accuracy against the
        teacher's own labels (the paper's human study: 0.2); they are saved in ``save_path/holdout`` like D_l and
        count against ``max_feedback``. Logged after every session as ``preference/holdout_accuracy``
    :param relabel_buffer: relabel an off-policy replay buffer with the new reward after each session
    :param background_training: after the first session, train the reward model in a background thread (on the
        machine's second core) while the agent keeps collecting with the last published reward; the new reward
        takes over at the first rollout end ``background_lag`` timesteps after the session (waiting there if
        training is not done), so runs stay deterministic. The first session always trains in the foreground.
    :param background_lag: timesteps between a session and the switch to its reward model (None: half of
        ``feedback_freq``; must be at most ``feedback_freq``)
    :param save_path: run directory for reward model, VAE and preference data; ``"auto"`` uses ``preference/`` in
        the folder of the training env's Monitor files (RL Zoo's run directory), else in the logger's folder (or
        ``./runs/preference-<time>``); None saves nothing
    :param seed: seed of the reward model, the VAE and the query draws
    :param device: torch device of the reward model and VAE
    :param true_reward: a diagnostic, never seen by the learner: ``"auto"`` (the env's, where
        :mod:`sb3_sequel.true_reward` knows it) or one of its env ids computes the true return of synthesized and
        pseudo-labeled pairs from their features, and each session logs how often their labels agree with it
        (``preference/synthesized_label_agreement``, ``preference/pseudo_label_agreement``); None: off
    :param synthesis_judge: which reward model's confidence stops SEQUEL's interpolation (Algorithm 1, line 22):
        ``"trained"`` (default) the model after this session's training, so that it has fitted the labels it judges;
        the pairs join D_u for the following sessions, and the VAE is fine-tuned after the reward training too, on
        the background thread from the second session on (off the agent's critical path). ``"paper"``: Algorithm 1's
        order, the model before it saw the new labels; the queries were picked where that model is least sure
        (disagreement), so its confidence in the label is below τ at the first ζ step and each query gives one pair
    :param verbose: 0 silent, 1 one line per session
    """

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
        hidden_sizes: tuple[int, ...] | list[int] = (256, 256, 256),
        reward_lr: float = 3e-4,
        reward_batch_size: int = 128,
        reward_epochs: float = 50.0,
        max_reward_steps: int = 100,
        vae_latent_dim: int = 32,
        vae_beta: float = 0.1,
        vae_epochs: int = 50,
        vae_max_steps: int = 300,
        vae_max_error: float = 0.5,
        eval_queries: int = 1000,
        holdout_fraction: float = 0.0,
        relabel_buffer: bool = True,
        background_training: bool = True,
        background_lag: int | None = None,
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
        #: every setting, checked (:mod:`sb3_sequel.config`); assigning one of the attributes named after a setting
        #: (``callback.max_feedback = 60``) replaces it with a checked copy
        self.config = PreferenceConfig.from_flat(**settings)
        seed = self.config.run.seed
        self.teacher = make_teacher(teacher, seed=seed)
        self.save_path_arg = self.config.run.save_path
        self.resume_from = check_resumable(resume_from)
        self._true_reward_fn: FeatureReward | None = None
        self.oracle = ScriptedTeacher.oracle(seed=seed)
        self.rng = np.random.default_rng(seed)
        self.torch_generator = torch.Generator().manual_seed(seed + 7)
        # state, created in _init_callback
        self.wrapper: PreferenceRewardWrapper | None = None
        self.reward_model: RewardModel | None = None
        self.buffer: SegmentBuffer | None = None
        self.dataset: PreferenceDataset | None = None
        self.holdout: PreferenceDataset | None = None  # answered queries kept out of training (holdout_fraction)
        self.vae: Any = None
        self.synthesized = SynthesizedPool(self.synthesized_capacity)
        self.labels_used = 0
        self.n_sessions = 0
        self.next_session_at = 0
        self.last_session_serial = -1
        self.save_path: str | None = None
        self.history: list[dict[str, float]] = []
        self._training_ended = False
        self._pending: tuple | None = None
        self._resumed = False
        #: True until the run of resume_from is restored: nothing may be written over it before (see save())
        self._restore_pending = resume_from is not None

    # ------------------------------------------------------------------------------------------------ settings
    def _configure(self, **changes: Any) -> None:
        self.config = self.config.replace(**changes)

    @property
    def tau(self) -> float:
        """τ as it is used: ``tau``, else the default of the active augmentation."""
        return self.config.augmentation.effective_tau

    @tau.setter
    def tau(self, value: float | None) -> None:
        self._configure(tau=value)

    @property
    def crop_window(self) -> int:
        """The margin stored on each side of the judged steps: ``crop_window`` while cropping is on, else 0."""
        return self.config.augmentation.effective_crop_window

    @crop_window.setter
    def crop_window(self, value: int) -> None:
        self._configure(crop_window=value)

    @property
    def use_pseudo_labels(self) -> bool:
        return self.config.augmentation.use_pseudo_labels

    @property
    def use_temporal_crop(self) -> bool:
        return self.config.augmentation.use_temporal_crop

    @property
    def use_latent_interpolation(self) -> bool:
        return self.config.augmentation.use_latent_interpolation

    @property
    def stored_length(self) -> int:
        return self.config.stored_length

    @property
    def labels_left(self) -> int:
        return self.max_feedback - self.labels_used

    # ------------------------------------------------------------------------------------------------ SB3 hooks
    def _init_callback(self) -> None:
        wrapper = unwrap_vec_wrapper(self.training_env, PreferenceRewardWrapper)
        if wrapper is None:
            raise ValueError(
                "PreferenceCallback needs the training env to contain a PreferenceRewardWrapper (below VecNormalize), "
                f"got {type(self.training_env).__name__}; wrap it with sb3_sequel.PreferenceRewardWrapper(env)"
            )
        self.wrapper = wrapper  # type: ignore[assignment]
        env_id = self._check_episode_limit()
        fl = wrapper.flattener  # type: ignore[attr-defined]
        if self.true_reward is not None:
            wanted = env_id if self.true_reward == "auto" else self.true_reward
            self._true_reward_fn = true_reward_for(wanted, fl.obs_dim)
            if self._true_reward_fn is None and self.true_reward != "auto":
                raise ValueError(
                    f"true_reward {self.true_reward!r} expects {TRUE_REWARDS[self.true_reward][1]}-dim observations, "
                    f"this env has {fl.obs_dim}"
                )
        if self.reward_model is None:
            if wrapper.reward_model is not None:  # type: ignore[attr-defined]
                self.reward_model = wrapper.reward_model  # type: ignore[attr-defined]
            else:
                self.reward_model = RewardModel(
                    fl.obs_dim,
                    fl.act_dim,
                    self.n_members,
                    self.hidden_sizes,
                    self.reward_lr,
                    self.reward_batch_size,
                    seed=self.seed,
                    device=self.device,
                    space_description=fl.describe(),
                )
        if self.buffer is None:
            self.buffer = SegmentBuffer(self.buffer_capacity, self.stored_length, fl.obs_dim, fl.act_dim)
            self.dataset = PreferenceDataset(
                self.stored_length, fl.obs_dim, fl.act_dim, fl.describe(), crop_window=self.crop_window
            )
            self.holdout = self.dataset._like()
        wrapper.recorder = SegmentRecorder(wrapper.num_envs, self.buffer)  # type: ignore[attr-defined]
        self.trainer = RewardTrainer(
            self.reward_model,
            self.segment_length,
            self.crop_window,
            self.reward_epochs,
            self.max_reward_steps,
            mu=self.mu,
            lambda_u=self.lambda_u,
        )
        for part in self.parts:
            part.setup(self)
        self.save_path = self._resolve_save_path()
        if self.resume_from is None and self.save_path is not None and not self._resumed:
            # answers on disk that this callback does not hold (a learn() called again holds its own)
            held = _stored_queries(os.path.join(self.save_path, "preferences"))
            if held > len(self.dataset):
                raise ValueError(
                    f"save_path {self.save_path!r} already holds a preference run with {held} answers: continue it "
                    "with PreferenceCallback.load(save_path) (or resume_from=save_path), or choose another save_path"
                )
        if self.resume_from is not None and not self._resumed:
            self._restore(self.resume_from)
        self._training_ended = False

    def _check_episode_limit(self) -> str | None:
        """Refuse segments longer than an episode; returns the env id (None when the VecEnv cannot say)."""
        assert self.wrapper is not None
        try:
            spec = self.wrapper.venv.get_attr("spec", [0])[0]
        except Exception:  # some VecEnvs cannot answer; then there is nothing to check
            spec = None
        limit = getattr(spec, "max_episode_steps", None)
        if limit is not None and self.stored_length > limit:
            raise ValueError(
                f"segment_length + 2 * crop_window = {self.stored_length} is longer than the environment's episode limit "
                f"({limit} steps for {spec.id}); choose segment_length <= {limit - 2 * self.crop_window}"
            )
        return getattr(spec, "id", None)

    def _resolve_save_path(self) -> str | None:
        if self.save_path_arg is None:
            return None
        if self.save_path_arg != "auto":
            return os.fspath(self.save_path_arg)
        if self.resume_from is not None:
            return self.resume_from
        folder = self._monitor_dir() or (self.logger.get_dir() if self.logger is not None else None)
        if folder:
            return os.path.join(folder, "preference")
        return os.path.join("runs", time.strftime("preference-%Y%m%d-%H%M%S"))

    def _monitor_dir(self) -> str | None:
        """Folder of the first training env's Monitor file: RL Zoo's run directory (only for envs in this process)."""
        assert self.wrapper is not None
        if not isinstance(self.wrapper.venv, DummyVecEnv):
            return None  # the Monitor of a SubprocVecEnv lives in another process
        env = self.wrapper.venv.envs[0]
        while isinstance(env, gym.Wrapper):
            writer = getattr(env, "results_writer", None) if isinstance(env, Monitor) else None
            if writer is not None:
                return os.path.dirname(writer.file_handler.name) or "."
            env = env.env
        return None

    def _on_step(self) -> bool:
        return True

    def _on_rollout_end(self) -> None:
        assert self.wrapper is not None and self.buffer is not None
        if self.wrapper.true_episode_returns:
            self.logger.record("preference/true_return", float(np.mean(self.wrapper.true_episode_returns)))
        if self._pending is not None and self.num_timesteps >= self._pending[-1]:
            self._join_background()
        if self.labels_left <= 0 or self.num_timesteps < self.next_session_at or len(self.buffer) < self.min_segments:
            return
        if self._pending is not None:
            self._join_background()
        self.run_session()

    def _on_training_end(self) -> None:
        # RL Zoo calls this a second time from a `finally`: the second call must do nothing.
        if self._training_ended:
            return
        self._training_ended = True
        if self._pending is not None:
            self._join_background()
        self.save()
        self.teacher.close()

    # -------------------------------------------------------------------------------------------------- session
    @property
    def parts(self) -> tuple[AugmentationPart, ...]:
        """The active augmentation parts (:mod:`sb3_sequel.augment.registry`), in the order their hooks run."""
        return self.config.augmentation.parts

    def run_session(self) -> dict[str, float]:
        """One feedback session (see the class docstring); returns the numbers it logged."""
        assert self.buffer is not None and self.reward_model is not None and self.dataset is not None
        l, w = self.segment_length, self.crop_window
        recent = self.buffer.indices(most_recent=self.query_pool_size)
        pool = self.buffer.get(recent)
        n_queries = min(self.queries_per_session, self.labels_left)
        session = Session(self.n_sessions, self.num_timesteps, time.perf_counter(), pool, n_queries)
        stats = session.stats
        stats["timesteps"] = float(self.num_timesteps)
        judged = pool.window(w, l)

        if self.eval_queries and self.reward_model.n_updates > 0:
            stats["eval_accuracy"] = self.evaluate(self.buffer.get(self._fresh_slots()))
        self.teacher.set_margin(float(np.mean(judged.returns())))
        self.teacher.set_progress(self.labels_used, self.max_feedback)
        for part in self.parts:
            part.before_queries(self, session)

        i0, i1 = select_queries(
            judged, n_queries, self.selection, self.reward_model, self.rng, self.oversample, self.uniform_fraction
        )
        seg0, seg1 = pool[i0], pool[i1]
        answer = self.teacher.label(seg0.window(w, l), seg1.window(w, l))
        try:
            labels = np.asarray(answer, dtype=np.float64)
        except (TypeError, ValueError):
            labels = None
        if labels is None or np.asarray(answer).dtype.kind not in "biuf" or labels.shape != (n_queries,):
            raise ValueError(
                f"the teacher {self.teacher.name} must return {n_queries} labels as numbers in {{0, 0.5, 1, NaN}}, "
                f"got {np.asarray(answer, dtype=object).shape} values of type {np.asarray(answer).dtype}"
            )
        if not np.all(np.isnan(labels) | np.isin(labels, (0.0, 0.5, 1.0))):
            raise ValueError(
                f"the teacher {self.teacher.name} returned labels {np.unique(labels[~np.isnan(labels)])[:5]}; "
                "allowed are 0 (left preferred), 1 (right), 0.5 (equal) and NaN (skipped)"
            )
        self.labels_used += n_queries
        answered = np.flatnonzero(~np.isnan(labels))
        stats["labels_answered"] = float(len(answered))
        if len(answered) == 0 and n_queries > 0:
            warnings.warn(
                f"the teacher {self.teacher.name} skipped all {n_queries} queries of session {self.n_sessions + 1} "
                "(they still count against max_feedback); a scripted skip teacher's threshold is eps_skip × the mean "
                "segment return",
                stacklevel=2,
            )
        answered = self._hold_out(seg0, seg1, labels, answered)
        session.answers = Answers(seg0[answered], seg1[answered], labels[answered].astype(np.float32))
        self.dataset.add(
            session.answers.seg0,
            session.answers.seg1,
            session.answers.labels,
            teacher=self.teacher.name,
            timestep=self.num_timesteps,
            session=self.n_sessions,
        )
        stats["labels_used"] = float(self.labels_used)
        stats["labels_left"] = float(self.labels_left)
        stats["D_l_size"] = float(len(self.dataset))
        if self.holdout_fraction > 0:
            stats["holdout_size"] = float(len(self.holdout))  # type: ignore[arg-type]

        for part in self.parts:
            part.after_answers(self, session)
        d0, d1 = self.dataset.segments(0), self.dataset.segments(1)
        session.labeled = PairTensors.from_numpy(d0.features(), d0.mask, d1.features(), d1.mask, self.dataset.labels)
        stats["prepare_seconds"] = time.perf_counter() - session.started
        self.n_sessions += 1
        self.next_session_at = self.num_timesteps + self.feedback_freq
        self.last_session_serial = self.buffer.total_added - 1
        self._save_dataset()  # the answers are on disk before any training starts
        if self.background_training and self.reward_model.n_updates > 0:
            self._start_background(session)
            return stats
        stats.update(self._train(session))
        return self._finish_session(session)

    def _train(self, session: Session) -> dict[str, float]:
        """Eq. 4 on D_l and the session's unlabeled sources, then the work the parts deferred until after it (SEQUEL's
        VAE fit and synthesis judged by the trained model). From the second session on all of it runs on the
        background thread, off the agent's critical path."""
        assert session.labeled is not None
        crop = next((c for c in (part.crop(self) for part in self.parts) if c is not None), None)
        out = self.trainer.train(session.labeled, session.sources, crop)
        for work in session.deferred:
            out.update(work())
        return out

    def build_vae(self) -> Any:
        """A new segment VAE for the stored segments (SEQUEL's, see :class:`~sb3_sequel.vae.SegmentVAE`)."""
        from sb3_sequel.vae import SegmentVAE

        assert self.wrapper is not None
        fl = self.wrapper.flattener
        return SegmentVAE(
            fl.obs_dim + fl.act_dim,
            self.stored_length,
            latent_dim=self.vae_latent_dim,
            beta=self.vae_beta,
            device=self.device,
            seed=self.seed,
        )

    def vae_segments(self) -> tuple[Segments, Segments | None]:
        """D_σ for the VAE: the segments it trains on, and every VAE_HELDOUT-th one (by serial), never trained on."""
        assert self.buffer is not None
        slots = self.buffer.indices()
        held = self.buffer.serial[slots] % VAE_HELDOUT == 0
        if (~held).sum() < 2 or held.sum() < 2:
            return self.buffer.get(slots[~held] if (~held).sum() >= 2 else slots), None
        return self.buffer.get(slots[~held]), self.buffer.get(slots[held])

    def fit_vae(self, trained: Segments, unseen: Segments | None = None) -> dict[str, float]:
        """Algorithm 1, line 8: fine-tune the VAE (the first fit starts from scratch and gets a larger budget)."""
        assert self.vae is not None
        first = int(self.vae.n_updates) == 0
        start = time.perf_counter()
        fit = self.vae.fit(
            trained.features(),
            trained.mask,
            epochs=self.vae_epochs * (3 if first else 1),
            max_steps=self.vae_max_steps * (3 if first else 1),
        )
        out = {"vae_seconds": time.perf_counter() - start, **{f"vae_{k}": float(v) for k, v in fit.items()}}
        out["vae_reconstruction_error"] = self.vae.reconstruction_error(trained.features(), trained.mask)
        if unseen is not None:
            out["vae_heldout_error"] = self.vae.reconstruction_error(unseen.features(), unseen.mask)
        return out

    def synthesize(self, seg0: Segments, seg1: Segments, labels: np.ndarray) -> dict[str, float]:
        """Algorithm 1, lines 13-23, for labeled queries: the pairs go into D_u; returns what to log."""
        assert self.vae is not None and self.reward_model is not None
        pairs, syn, confidence = synthesize(
            self.vae, self.reward_model, seg0.features(), seg0.mask, seg1.features(), seg1.mask, labels, self.tau,
            self.delta, generator=self.torch_generator, return_confidence=True,
        )  # fmt: skip
        self.synthesized.add(pairs)
        self.synthesized.last_stats = syn
        out: dict[str, float] = {}
        if self._true_reward_fn is not None and len(pairs):
            r0, r1 = (self._window_returns(f, m) for f, m in ((pairs.f0, pairs.m0), (pairs.f1, pairs.m1)))
            labels_np = pairs.labels.numpy()
            out["synthesized_label_agreement"] = label_agreement(labels_np, r0, r1)[0]
            # the same, split at τ: the pairs the judge was confident about, and the stopping pair below it
            for key, part in (("confident", confidence >= self.tau), ("below_tau", confidence < self.tau)):
                if part.any():
                    out[f"synthesized_label_agreement_{key}"] = label_agreement(labels_np[part], r0[part], r1[part])[0]
        return out

    def true_labels(self, f0: Any, m0: Any, f1: Any, m1: Any) -> np.ndarray | None:
        """The labels the true reward gives pairs of stored segments (1, 0, NaN for ties), for the diagnostic only;
        None when ``true_reward`` is off."""
        if self._true_reward_fn is None:
            return None
        r0, r1 = self._window_returns(f0, m0), self._window_returns(f1, m1)
        return np.where(r1 > r0, 1.0, np.where(r0 > r1, 0.0, np.nan))

    def _start_background(self, session: Session) -> None:
        """Train on the second core while the agent keeps collecting with the published reward."""
        assert self.reward_model is not None
        self.reward_model.auto_publish = False
        result: dict[str, Any] = {}

        def work() -> None:
            try:
                result["stats"] = self._train(session)
            except BaseException as exc:  # re-raised in the main thread at the join
                result["error"] = exc

        thread = threading.Thread(target=work, name="sb3-sequel-reward-training", daemon=True)
        thread.start()
        lag = self.feedback_freq // 2 if self.background_lag is None else self.background_lag
        self._pending = (thread, result, session, self.num_timesteps + lag)

    def _join_background(self) -> None:
        assert self._pending is not None and self.reward_model is not None
        thread, result, session, _ = self._pending
        wait = time.perf_counter()
        thread.join()
        self._pending = None
        self.reward_model.auto_publish = True
        if "error" in result:
            raise RuntimeError("reward training failed; the preference data on disk is complete") from result["error"]
        session.stats.update(result["stats"])
        session.stats["background_wait_seconds"] = time.perf_counter() - wait
        self._finish_session(session, background=True)

    def _finish_session(self, session: Session, background: bool = False) -> dict[str, float]:
        assert self.reward_model is not None
        stats = session.stats
        self.reward_model.publish()
        if self.wrapper is not None and self.wrapper.reward_model is not self.reward_model:
            self.wrapper.set_reward_model(self.reward_model)  # from now on the env pays the learned reward
        for source in session.sources:
            stats.update(source.stats())
        if isinstance(self.model, OffPolicyAlgorithm) and self.relabel_buffer:
            stats["relabelled_transitions"] = float(self.relabel_replay_buffer())
        if self.holdout is not None and len(self.holdout):
            h0, h1 = self.holdout.segments(0), self.holdout.segments(1)
            w, l = self.crop_window, self.segment_length
            stats["holdout_accuracy"] = self.reward_model.accuracy(h0.window(w, l), h1.window(w, l), self.holdout.labels)
        stats["sessions"] = float(self.n_sessions)
        stats["published_at"] = float(self.num_timesteps)
        # in the background the session's cost to the agent is the time spent outside the training thread
        stats["session_seconds"] = (
            (stats["prepare_seconds"] + stats["background_wait_seconds"])
            if background
            else time.perf_counter() - session.started
        )
        stats.pop("prepare_seconds", None)
        for key, value in stats.items():
            self.logger.record(f"preference/{key}", value)
        self.history.append(dict(stats))
        self.save()
        self.checkpoint()
        if self.verbose:
            acc = stats.get("eval_accuracy", float("nan"))
            print(
                f"[sb3-sequel] session {self.n_sessions} at {int(stats['timesteps'])} steps: "
                f"{self.labels_used}/{self.max_feedback} labels, loss {stats.get('loss', float('nan')):.3f}, "
                f"train acc {stats.get('train_accuracy', float('nan')):.3f}, eval acc {acc:.3f}, "
                f"{stats['session_seconds']:.1f}s"
            )
        return stats

    def _window_returns(self, features: torch.Tensor, mask: torch.Tensor) -> np.ndarray:
        """True returns (diagnostic) over the central ``segment_length`` steps that the teacher judges."""
        assert self._true_reward_fn is not None and self.wrapper is not None
        w, l = self.crop_window, self.segment_length
        f, m = features[:, w : w + l].numpy(), mask[:, w : w + l].numpy()
        return segment_returns(self._true_reward_fn, f, m, self.wrapper.flattener.obs_dim)

    def _hold_out(self, seg0: Segments, seg1: Segments, labels: np.ndarray, answered: np.ndarray) -> np.ndarray:
        """Move a random ``holdout_fraction`` of the answered queries into the held-out set; returns the rest.

        The count keeps the held-out share of all answers so far at the fraction (rounded), so small sessions
        still hold out their part.
        """
        if self.holdout_fraction == 0 or len(answered) == 0:
            return answered
        assert self.holdout is not None and self.dataset is not None
        total = len(self.dataset) + len(self.holdout) + len(answered)
        k = int(np.clip(round(self.holdout_fraction * total) - len(self.holdout), 0, len(answered)))
        if k == 0:
            return answered
        pick = np.zeros(len(answered), dtype=bool)
        pick[self.rng.choice(len(answered), size=k, replace=False)] = True
        held = answered[pick]
        self.holdout.add(
            seg0[held],
            seg1[held],
            labels[held].astype(np.float32),
            teacher=self.teacher.name,
            timestep=self.num_timesteps,
            session=self.n_sessions,
        )
        return answered[~pick]

    def _fresh_slots(self) -> np.ndarray:
        assert self.buffer is not None
        fresh = self.buffer.indices(newer_than=self.last_session_serial)
        return fresh if len(fresh) >= 2 else self.buffer.indices(most_recent=self.query_pool_size)

    def evaluate(self, segments: Segments, n_queries: int | None = None) -> float:
        """Accuracy of the current reward model on uniformly drawn pairs of ``segments`` judged by the oracle."""
        assert self.reward_model is not None
        judged = segments.window(self.crop_window, self.segment_length)
        n = self.eval_queries if n_queries is None else n_queries
        i, j = random_pairs(len(judged), n, self.rng)
        return self.reward_model.accuracy(judged[i], judged[j], self.oracle.label(judged[i], judged[j]))

    # ------------------------------------------------------------------------------------------------ relabel
    def relabel_replay_buffer(self) -> int:
        """Recompute every stored reward of the off-policy replay buffer with the current reward model."""
        assert self.wrapper is not None and self.reward_model is not None
        rb = getattr(self.model, "replay_buffer", None)
        if rb is None:
            return 0
        n = rb.buffer_size if rb.full else rb.pos
        if n == 0:
            return 0
        n_envs = rb.n_envs
        obs = rb.observations
        if isinstance(obs, dict):
            flat_obs = self.wrapper.flattener.flatten_obs(
                {k: v[:n].reshape(n * n_envs, *v.shape[2:]) for k, v in obs.items()}, n * n_envs
            )
        else:
            flat_obs = self.wrapper.flattener.flatten_obs(obs[:n].reshape(n * n_envs, *obs.shape[2:]), n * n_envs)
        actions = rb.actions[:n].reshape(n * n_envs, -1)
        action_space = self.wrapper.action_space
        if isinstance(action_space, spaces.Box):
            # SB3 stores off-policy actions scaled to [-1, 1]; the reward model saw the env's actions.
            actions = self.model.policy.unscale_action(actions)  # type: ignore[union-attr]
        flat_act = self.wrapper.flattener.flatten_actions(actions, n * n_envs)
        rb.rewards[:n] = self.reward_model.predict_reward_chunked(flat_obs, flat_act).reshape(n, n_envs)
        return n * n_envs

    # ------------------------------------------------------------------------------------------------ save
    def _save_dataset(self) -> None:
        if self.save_path is not None and self.dataset is not None and not self._restore_pending:
            self._write_data(self.save_path)

    def _write_data(self, folder: str) -> list[str]:
        """Write D_l, the held-out answers and progress into ``folder``, never over a fuller version of one of them.

        A file on disk with more answers (or a later progress) than this callback holds is the only copy of labels
        that this process does not have (another process's, or a run this one failed to restore): it is kept, and
        its name returned.
        """
        assert self.dataset is not None
        kept = []
        for name, data in (("preferences", self.dataset), ("holdout", self.holdout)):
            if data is None or (name == "holdout" and not len(data)):
                continue
            base = os.path.join(folder, name)
            if _stored_queries(base) > len(data):
                kept.append(f"{name}.npz/json")
                continue
            data.save(base)
        progress_path = os.path.join(folder, "progress.json")
        if _stored_count(progress_path, "labels_used") > self.labels_used:
            kept.append("progress.json")
        else:
            self._save_progress(folder)
        return kept

    def _progress(self) -> dict[str, Any]:
        return {
            "labels_used": self.labels_used,
            "max_feedback": self.max_feedback,
            "sessions": self.n_sessions,
            "next_session_at": self.next_session_at,
            "last_session_serial": self.last_session_serial,
            "num_timesteps": self.num_timesteps,
            "augmentation": self.augmentation,
            "history": self.history,
        }

    def _save_progress(self, folder: str) -> None:
        atomic_write_json(os.path.join(folder, "progress.json"), self._progress())

    def save(self, path: str | os.PathLike | None = None) -> str | None:
        """Write reward model, VAE, preference data and progress into the run directory.

        Writes nothing while a ``resume_from`` run is not restored (a failed resume leaves the run as it was), and
        never replaces the answers or the progress with fewer (another process's, say): those files are kept and
        named in a warning. The reward model and VAE are this run's (they can be refitted from the answers).
        """
        folder = os.fspath(path) if path is not None else self.save_path
        if folder is None or self.reward_model is None or self.dataset is None:
            return None
        if self._restore_pending:
            print(f"sb3-sequel: {self.resume_from} was not restored: nothing of it was written over", file=sys.stderr)
            return None
        os.makedirs(folder, exist_ok=True)
        self.reward_model.save(os.path.join(folder, "reward_model.pt"))
        kept = self._write_data(folder)
        if self.vae is not None:
            self.vae.save(os.path.join(folder, "vae.pt"))
        if kept:
            warnings.warn(
                f"kept {', '.join(kept)} in {folder}: the files there hold more than this run (not replaced)", stacklevel=2
            )
        return folder

    # ------------------------------------------------------------------------------------------- checkpoints
    def _teacher_description(self) -> dict[str, Any] | None:
        t = self.teacher
        if isinstance(t, ScriptedTeacher):
            return {
                "preset": t.preset,
                "beta": t.beta,
                "gamma": t.gamma,
                "eps_mistake": t.eps_mistake,
                "eps_skip": t.eps_skip,
                "eps_equal": t.eps_equal,
                "seed": t.seed,
            }
        return None

    def checkpoint(self) -> int | None:
        """Write a crash-safe checkpoint of the whole run into ``save_path/checkpoint`` (see :mod:`sb3_sequel.checkpoint`)."""
        if self.save_path is None or self.reward_model is None or self.buffer is None or self.dataset is None:
            return None
        if self._restore_pending:
            return None
        buf = self.buffer
        rngs: dict[str, Any] = {
            "callback": self.rng.bit_generator.state,
            "oracle": self.oracle.rng.bit_generator.state,
            "torch": self.torch_generator.get_state(),
        }
        teacher_rng = getattr(self.teacher, "rng", None)
        if isinstance(teacher_rng, np.random.Generator):
            rngs["teacher"] = teacher_rng.bit_generator.state
        state = {
            "config": self.config.to_dict(),
            "teacher": self._teacher_description(),
            "progress": self._progress(),
            "rng": rngs,
            "reward_model": self.reward_model.state(),
            "buffer": {
                "obs": buf.obs,
                "actions": buf.actions,
                "rewards": buf.rewards,
                "mask": buf.mask,
                "states": buf.states,
                "serial": buf.serial,
                "total_added": buf.total_added,
            },
            "synthesized": self.synthesized.state(),
            "n_labeled": len(self.dataset),
        }
        return write_checkpoint(
            os.path.join(self.save_path, "checkpoint"),
            state,
            model=self.model,
            vae=self.vae,
            extra={"labels_used": self.labels_used, "num_timesteps": self.num_timesteps, "sessions": self.n_sessions},
        )

    def _restore(self, run_dir: str) -> None:
        assert self.buffer is not None and self.wrapper is not None
        # every file is read and checked first (read_run); the callback changes only once all of them are fine
        data = read_run(run_dir, device=self.device)
        if data.manifest.get("fallback"):
            print(f"sb3-sequel: {data.manifest['fallback']}", file=sys.stderr)
        state = data.state
        progress = state["progress"]
        reward_model = data.reward_model
        reward_model.check_compatible(self.wrapper.flattener.describe())
        b = state["buffer"]
        if b["obs"].shape[1:] != self.buffer.obs.shape[1:]:
            raise ValueError(
                f"the checkpoint in {run_dir} stores segments of shape {b['obs'].shape[1:]}, this run needs "
                f"{self.buffer.obs.shape[1:]} (segment_length/crop_window or the env changed)"
            )
        buffer = SegmentBuffer(b["obs"].shape[0], b["obs"].shape[1], b["obs"].shape[2], b["actions"].shape[2])
        for key in ("obs", "actions", "rewards", "mask", "states", "serial"):
            setattr(buffer, key, b[key])
        buffer.total_added = int(b["total_added"])
        self.synthesized.load_state(state["synthesized"])
        self.reward_model = reward_model
        self.trainer.model = reward_model
        self.buffer = buffer
        self.wrapper.recorder = SegmentRecorder(self.wrapper.num_envs, self.buffer)
        if data.vae is not None:
            self.vae = data.vae
        self.rng.bit_generator.state = state["rng"]["callback"]
        self.oracle.rng.bit_generator.state = state["rng"]["oracle"]
        self.torch_generator.set_state(state["rng"]["torch"])
        if "teacher" in state["rng"] and isinstance(getattr(self.teacher, "rng", None), np.random.Generator):
            self.teacher.rng.bit_generator.state = state["rng"]["teacher"]  # type: ignore[attr-defined]
        # D_l on disk may be newer than the checkpoint (answers are saved before training): keep every answer
        self.dataset = data.dataset
        self.holdout = data.holdout if data.holdout is not None else data.dataset._like()
        latest = progress
        on_disk = data.progress
        if on_disk is not None and on_disk.get("labels_used", 0) > progress["labels_used"]:
            latest = {
                **progress,
                **{
                    k: on_disk[k]
                    for k in ("labels_used", "sessions", "next_session_at", "last_session_serial")
                    if k in on_disk
                },
            }
        self.labels_used = int(latest["labels_used"])
        self.n_sessions = int(latest["sessions"])
        self.next_session_at = int(latest["next_session_at"])
        self.last_session_serial = int(latest.get("last_session_serial", -1))
        self.history = list(progress["history"])
        self._count_unrecorded_sessions()
        if self.reward_model.n_updates > 0:
            self.wrapper.set_reward_model(self.reward_model)
        if self.model.num_timesteps < progress["num_timesteps"]:
            # RL Zoo restarts the step counter when it continues an agent; the run's clock must not restart
            self.model.num_timesteps = int(progress["num_timesteps"])
        self._resumed = True
        self._restore_pending = False

    def _count_unrecorded_sessions(self) -> None:
        """Count the sessions whose answers reached the disk but whose progress did not (a kill between the two
        writes): the budget and the schedule include them, so their queries are never asked again.

        Each stored answer carries its 0-based session and the timestep it was asked at; a session asks
        ``min(queries_per_session, labels left)`` queries (its skipped ones are not stored, but were asked).
        """
        parts = [d.arrays() for d in (self.dataset, self.holdout) if d is not None and len(d)]
        if not parts:
            return
        sessions = np.concatenate([a["sessions"] for a in parts])
        timesteps = np.concatenate([a["timesteps"] for a in parts])
        for session in range(self.n_sessions, int(sessions.max()) + 1):
            self.labels_used += min(self.queries_per_session, self.labels_left)
            self.n_sessions = session + 1
            asked_at = timesteps[sessions == session]
            if len(asked_at):
                self.next_session_at = max(self.next_session_at, int(asked_at.max()) + self.feedback_freq)

    @classmethod
    def load(
        cls, run_dir: str | os.PathLike, teacher: Teacher | str | dict | None = None, **overrides: Any
    ) -> PreferenceCallback:
        """A callback that continues the run saved in ``run_dir`` (its settings, schedule, data and models).

        A scripted teacher is rebuilt from the checkpoint; any other teacher (e.g. a :class:`HumanTeacher`) must be
        given again. Combine with :func:`sb3_sequel.checkpoint.load_agent` and ``learn(..., reset_num_timesteps=False)``.
        """
        run_dir = os.fspath(run_dir)
        state = read_state(os.path.join(run_dir, "checkpoint"))
        kwargs = dict(state["config"])
        if kwargs.get("save_path") == "auto" or kwargs.get("save_path") is None:
            kwargs["save_path"] = run_dir
        kwargs.update(overrides)
        if teacher is None:
            teacher = state["teacher"]
            if teacher is None:
                raise ValueError(f"the run in {run_dir} used a non-scripted teacher: pass teacher=... to load it")
        return cls(teacher=teacher, resume_from=run_dir, **kwargs)


# ------------------------------------------------------------------------------------------ what is on disk
def _stored_count(path: str, key: str) -> int:
    """The integer ``key`` of the JSON file at ``path`` (0 when there is none or it cannot be read)."""
    try:
        with open(path) as f:
            return int(json.load(f).get(key, 0))
    except (OSError, ValueError, TypeError, AttributeError):
        return 0


def _stored_queries(base: str) -> int:
    """Queries of the dataset at ``base`` as its JSON half says."""
    return _stored_count(base + ".json", "n_queries")


def _setting(name: str) -> property:
    """The callback's attribute for the setting ``name``: read from :attr:`PreferenceCallback.config`, and assigned
    by replacing the config with a checked copy."""

    def get(self: PreferenceCallback) -> Any:
        return self.config.get(name)

    def set(self: PreferenceCallback, value: Any) -> None:
        self._configure(**{name: value})

    return property(get, set, doc=f"The ``{name}`` setting (see :mod:`sb3_sequel.config`).")


for _name in GROUP_OF:  # verbose is BaseCallback's; save_path is the resolved folder (the setting is save_path_arg)
    if _name not in ("verbose", "save_path") and _name not in vars(PreferenceCallback):
        setattr(PreferenceCallback, _name, _setting(_name))
