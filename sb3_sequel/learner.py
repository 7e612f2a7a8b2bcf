"""PreferenceLearner: preference-based reward learning on segments, without any RL library.

The learner owns what a preference run learns from and with: D_σ (the recent segments, a
:class:`~sb3_sequel.segments.SegmentBuffer`), D_l and the held-out answers
(:class:`~sb3_sequel.dataset.PreferenceDataset`), the reward ensemble, SEQUEL's VAE and D_u, the teacher, the oracle
that measures accuracy, and the random generators. A feedback session is a few small steps, each usable on its own::

    learner = PreferenceLearner.from_flat(obs_dim=3, act_dim=1, segment_length=20, augmentation="surf")
    learner.add_segments(segments)              # Segments of numpy arrays (stored length: l + 2w with SURF's crop)
    session = learner.open_session()            # fresh pairs to judge the model on, the parts' before-query steps
    learner.query(session)                      # select, ask the teacher, hold out a share, grow D_l
    learner.augment(session)                    # unlabeled sources of the augmentation parts
    stats = learner.close_session(session, learner.train_session(session))  # Eq. 4, then publish the reward
    learner.reward_model.predict_reward(obs, actions)

or ``learner.run_session()`` for all of it. :class:`~sb3_sequel.PreferenceCallback` drives the same steps from SB3's
hooks (and may run :meth:`train_session` on a background thread); :func:`sb3_sequel.offline.fit_reward_model` fits a
saved dataset with :meth:`train`, :meth:`fit_vae`, :meth:`synthesize` and :meth:`augment`. :meth:`state` and
:meth:`load_state` hold everything a checkpoint needs of it, assembled from each component's own state.
"""

from __future__ import annotations

import math
import time
import warnings
from collections.abc import Sequence
from typing import Any, cast

import numpy as np
import torch

from sb3_sequel.augment.latent_interpolation import SynthesizedPool, synthesize
from sb3_sequel.augment.registry import AugmentationPart
from sb3_sequel.config import PreferenceConfig
from sb3_sequel.dataset import PreferenceDataset
from sb3_sequel.reward_model import RewardModel, RewardSnapshot
from sb3_sequel.segments import SegmentBuffer, Segments
from sb3_sequel.selection import random_pairs, select_queries
from sb3_sequel.session import Answers, Session
from sb3_sequel.teachers import Teacher, make_teacher
from sb3_sequel.teachers.scripted import ScriptedTeacher
from sb3_sequel.trainer import Crop, PairTensors, RewardTrainer, UnlabeledSource
from sb3_sequel.true_reward import TRUE_REWARDS, FeatureReward, label_agreement, segment_returns
from sb3_sequel.true_reward import for_env as true_reward_for
from sb3_sequel.utils import resolve_device

#: added to the run's seed for the scripted teacher's noise (a teacher passed as an object keeps its own seed)
TEACHER_SEED_OFFSET = 104_729

#: One segment in this many (by serial) is never trained on by the VAE: its error there is logged as
#: ``preference/vae_heldout_error`` (the error on D_σ's trained part is ``vae_reconstruction_error``).
VAE_HELDOUT = 20


def check_labels(answer: Any, n_queries: int, teacher: str) -> np.ndarray:
    """A teacher's answer as float labels in {0, 0.5, 1, NaN}; a ValueError naming ``teacher`` otherwise."""
    try:
        labels = np.asarray(answer, dtype=np.float64)
    except (TypeError, ValueError):
        labels = None
    if labels is None or np.asarray(answer).dtype.kind not in "biuf" or labels.shape != (n_queries,):
        raise ValueError(
            f"the teacher {teacher} must return {n_queries} labels as numbers in {{0, 0.5, 1, NaN}}, "
            f"got {np.asarray(answer, dtype=object).shape} values of type {np.asarray(answer).dtype}"
        )
    if not np.all(np.isnan(labels) | np.isin(labels, (0.0, 0.5, 1.0))):
        raise ValueError(
            f"the teacher {teacher} returned labels {np.unique(labels[~np.isnan(labels)])[:5]}; "
            "allowed are 0 (left preferred), 1 (right), 0.5 (equal) and NaN (skipped)"
        )
    return labels


class PreferenceLearner:
    """Preference-based reward learning: segments in, a reward model out (see the module docstring).

    The models are made by :meth:`build` once the spaces are known: right away when ``obs_dim``/``act_dim`` or a
    ``dataset`` are given, else by the caller (the callback, when training starts).

    :param config: the settings (default: all defaults); :attr:`config` may be replaced later by a checked copy
    :param teacher: who answers queries: a :class:`~sb3_sequel.teachers.Teacher`, a ScriptedTeacher preset name, a
        dict of ScriptedTeacher arguments or a teacher config (:meth:`Teacher.config`); None: the noiseless oracle
    :param obs_dim: flattened observation size
    :param act_dim: flattened action size
    :param space_description: the env's spaces (:meth:`sb3_sequel.spaces.SpaceFlattener.describe`), kept with the
        reward model and D_l
    :param dataset: D_l to continue (its segments' length and margin then set the learner's)
    :param reward_model: the reward model to train (None: a new one from the config)
    :param margin: the steps stored on each side of the judged ones in ``dataset``'s segments (None: its
        ``crop_window``)
    """

    def __init__(
        self,
        config: PreferenceConfig | None = None,
        teacher: Teacher | str | dict[str, Any] | None = None,
        *,
        obs_dim: int | None = None,
        act_dim: int | None = None,
        space_description: dict[str, Any] | None = None,
        dataset: PreferenceDataset | None = None,
        reward_model: RewardModel | None = None,
        margin: int | None = None,
    ) -> None:
        config = PreferenceConfig() if config is None else config
        if not isinstance(config, PreferenceConfig):
            raise ValueError(f"config must be a PreferenceConfig, got {type(config).__name__}")
        self.config = config
        seed = config.run.seed
        # a scripted teacher gets a stream of its own: seeded with the run's seed, its noise draws were the very
        # numbers that picked the queries (in a first, uniform session the mistake of query m was decided by which
        # segment query 2m + 1 got)
        self.teacher = make_teacher(teacher, seed=TEACHER_SEED_OFFSET + seed)
        #: the noiseless teacher that judges the accuracy of the reward model on fresh pairs
        self.oracle = ScriptedTeacher.oracle(seed=seed)
        self.rng = np.random.default_rng(seed)
        self.torch_generator = torch.Generator().manual_seed(seed + 7)
        self.synthesized = SynthesizedPool(config.augmentation.synthesized_capacity)
        #: the env's true reward of a feature row, for the label-agreement diagnostic only (None: off)
        self.true_reward: FeatureReward | None = None
        self.reward_model: RewardModel | None = None
        self.buffer: SegmentBuffer | None = None
        self.dataset: PreferenceDataset | None = None
        self.holdout: PreferenceDataset | None = None  # answered queries kept out of training (holdout_fraction)
        self.vae: Any = None
        self.labels_used = 0
        self.n_sessions = 0
        self.last_session_serial = -1
        self.obs_dim: int | None = None
        self.act_dim: int | None = None
        self.space_description = space_description
        #: (l, w) of the stored segments, fixed by :meth:`build` (before it: the config's)
        self._geometry: tuple[int, int] | None = None
        if dataset is not None:
            self.build(dataset.obs_dim, dataset.act_dim, dataset.spaces, reward_model, dataset, margin)
        elif obs_dim is not None and act_dim is not None:
            self.build(obs_dim, act_dim, space_description, reward_model=reward_model)

    @classmethod
    def from_flat(
        cls,
        teacher: Teacher | str | dict[str, Any] | None = None,
        *,
        obs_dim: int | None = None,
        act_dim: int | None = None,
        **settings: Any,
    ) -> PreferenceLearner:
        """A learner of flat settings (the callback's keyword arguments, see :mod:`sb3_sequel.config`)."""
        return cls(PreferenceConfig.from_flat(**settings), teacher, obs_dim=obs_dim, act_dim=act_dim)

    # ------------------------------------------------------------------------------------------------ structure
    @property
    def built(self) -> bool:
        return self.buffer is not None and self.reward_model is not None

    @property
    def segment_length(self) -> int:
        """l, the steps the teacher judges."""
        return self.config.queries.segment_length if self._geometry is None else self._geometry[0]

    @property
    def margin(self) -> int:
        """w, the steps stored on each side of the judged ones (the crop margin while a part needs one; a given
        dataset's own)."""
        return self.config.stored_margin if self._geometry is None else self._geometry[1]

    @property
    def stored_length(self) -> int:
        return self.segment_length + 2 * self.margin

    @property
    def labels_left(self) -> int:
        return self.config.schedule.max_feedback - self.labels_used

    @property
    def parts(self) -> tuple[AugmentationPart, ...]:
        """The active augmentation parts (:mod:`sb3_sequel.augment.registry`), in the order their hooks run."""
        return self.config.augmentation.parts

    def build(
        self,
        obs_dim: int,
        act_dim: int,
        space_description: dict[str, Any] | None = None,
        reward_model: RewardModel | None = None,
        dataset: PreferenceDataset | None = None,
        margin: int | None = None,
    ) -> None:
        """Make what is missing of the reward model, D_σ, D_l, the held-out set and the parts' models (SEQUEL's VAE).

        :param dataset: D_l to continue, whose segments then set the stored length
        :param margin: the margin of ``dataset``'s segments (None: its ``crop_window``)
        """
        config = self.config
        if self.buffer is None:
            if dataset is not None:
                w = dataset.crop_window if margin is None else int(margin)
                self._geometry = (dataset.length - 2 * w, w)
            else:
                self._geometry = (self.segment_length, self.margin)
            self.obs_dim, self.act_dim = int(obs_dim), int(act_dim)
            self.space_description = space_description
            self.buffer = SegmentBuffer(config.queries.buffer_capacity, self.stored_length, self.obs_dim, self.act_dim)
            if dataset is None:
                dataset = PreferenceDataset(
                    self.stored_length, self.obs_dim, self.act_dim, space_description, crop_window=self.margin
                )
            self.dataset = dataset
            self.holdout = dataset._like()
        if self.reward_model is None:
            if reward_model is not None and reward_model.device != resolve_device(config.run.device):
                # a model given with the env (a saved one loads on the CPU) is trained where the run's models live
                reward_model = RewardModel.from_state(reward_model.state(), device=config.run.device)
            if reward_model is None:
                reward, sizes = config.reward, config.reward_sizes
                reward_model = RewardModel(
                    self.obs_dim,  # type: ignore[arg-type]
                    self.act_dim,  # type: ignore[arg-type]
                    reward.n_members,
                    sizes.hidden_sizes,
                    reward.reward_lr,
                    sizes.reward_batch_size,
                    seed=config.run.seed,
                    device=config.run.device,
                    space_description=space_description,
                )
            self.reward_model = reward_model
        for part in self.parts:
            part.setup(self)

    def build_vae(self) -> Any:
        """A new segment VAE for the stored segments (SEQUEL's, see :class:`~sb3_sequel.vae.SegmentVAE`)."""
        from sb3_sequel.vae import SegmentVAE

        assert self.obs_dim is not None and self.act_dim is not None
        vae = self.config.vae
        return SegmentVAE(
            self.obs_dim + self.act_dim,
            self.stored_length,
            latent_dim=vae.vae_latent_dim,
            beta=vae.vae_beta,
            device=self.config.run.device,
            seed=self.config.run.seed,
        )

    def _models(self) -> tuple[RewardModel, SegmentBuffer, PreferenceDataset]:
        if self.reward_model is None or self.buffer is None or self.dataset is None:
            raise RuntimeError("the learner has no models yet: call build(obs_dim, act_dim) first")
        return self.reward_model, self.buffer, self.dataset

    # ---------------------------------------------------------------------------------------------------- data
    def add_segments(self, segments: Segments) -> None:
        """Add segments of the stored length to D_σ (the callback's recorder does this for every env step)."""
        self._models()[1].add(segments)

    def recent_segments(self) -> Segments:
        """The ``query_pool_size`` most recent segments: the pool queries are drawn from."""
        buffer = self._models()[1]
        return buffer.get(buffer.indices(most_recent=self.config.queries.query_pool_size))

    def fresh_segments(self) -> Segments:
        """The segments collected since the last session (the most recent pool when fewer than two are new)."""
        buffer = self._models()[1]
        fresh = buffer.indices(newer_than=self.last_session_serial)
        if len(fresh) < 2:
            fresh = buffer.indices(most_recent=self.config.queries.query_pool_size)
        return buffer.get(fresh)

    def labeled_pairs(self) -> PairTensors:
        """D_l as tensors for the reward training."""
        dataset = self._models()[2]
        d0, d1 = dataset.segments(0), dataset.segments(1)
        return PairTensors.from_numpy(d0.features(), d0.mask, d1.features(), d1.mask, dataset.labels)

    def vae_segments(self) -> tuple[Segments, Segments | None]:
        """D_σ for the VAE: the segments it trains on, and every VAE_HELDOUT-th one (by serial), never trained on."""
        buffer = self._models()[1]
        slots = buffer.indices()
        held = buffer.serial[slots] % VAE_HELDOUT == 0
        if (~held).sum() < 2 or held.sum() < 2:
            return buffer.get(slots[~held] if (~held).sum() >= 2 else slots), None
        return buffer.get(slots[~held]), buffer.get(slots[held])

    # --------------------------------------------------------------------------------------------------- steps
    def evaluate(self, segments: Segments | None = None, n_queries: int | None = None) -> float:
        """Accuracy of the reward model on uniformly drawn pairs of ``segments`` (default: the fresh ones) judged by
        the oracle, over the judged steps (ties left out)."""
        return self._models()[0].accuracy(*self.eval_queries(segments, n_queries))

    def eval_queries(
        self, segments: Segments | None = None, n_queries: int | None = None
    ) -> tuple[Segments, Segments, np.ndarray]:
        """The pairs :meth:`evaluate` judges: uniformly drawn pairs of ``segments`` (default: the fresh ones), over the
        judged steps, and the oracle's labels of them."""
        segments = self.fresh_segments() if segments is None else segments
        judged = segments.window(self.margin, self.segment_length)
        n = self.config.queries.eval_queries if n_queries is None else n_queries
        i, j = random_pairs(len(judged), n, self.rng)
        return judged[i], judged[j], self.oracle.label(judged[i], judged[j])

    def fit_vae(
        self,
        trained: Segments | None = None,
        unseen: Segments | None = None,
        *,
        epochs: int | None = None,
        max_steps: int | None = None,
    ) -> dict[str, float]:
        """Fine-tune the VAE (Algorithm 1, line 8); returns what to log (``vae_reconstruction_error`` on ``trained``,
        ``vae_heldout_error`` on ``unseen``).

        :param trained: the segments to fit (default with ``unseen``: :meth:`vae_segments`)
        :param unseen: segments to measure only
        :param epochs: passes over ``trained``, up to ``max_steps`` gradient steps (None: a session's budget,
            ``vae_epochs`` and ``vae_max_steps``, three times both for the first fit, which starts from scratch, and
            stopped early once the error on ``unseen`` is at most ``vae_stop_error``)
        """
        if self.vae is None:
            self.vae = self.build_vae()
        if trained is None:
            trained, unseen = self.vae_segments()
        stop_error = None
        if epochs is None:
            first = int(self.vae.n_updates) == 0
            epochs = self.config.vae.vae_epochs * (3 if first else 1)
            max_steps = self.config.vae.vae_max_steps * (3 if first else 1)
            stop_error = self.config.vae.vae_stop_error if unseen is not None else None
        check = None if unseen is None else (unseen.features(), unseen.mask)
        start = time.perf_counter()
        fit = self.vae.fit(trained.features(), trained.mask, epochs=epochs, max_steps=max_steps,
                           stop_error=stop_error, check=check)  # fmt: skip
        heldout = fit.pop("check_error", None)
        out = {"vae_seconds": time.perf_counter() - start, **{f"vae_{k}": float(v) for k, v in fit.items()}}
        out["vae_reconstruction_error"] = self.vae.reconstruction_error(trained.features(), trained.mask)
        if heldout is not None:
            out["vae_heldout_error"] = float(heldout)
        return out

    def open_session(self, timestep: int = 0) -> Session:
        """Start a session: measure the reward model on fresh pairs (once it has been trained), tell the teacher the
        typical return and the budget, and run the parts' before-query steps.

        :param timestep: the env step of the session (recorded with its answers)
        """
        model, _, _ = self._models()
        config = self.config
        pool = self.recent_segments()
        n_queries = min(config.schedule.queries_per_session, self.labels_left)
        session = Session(self.n_sessions, int(timestep), time.perf_counter(), pool, n_queries)
        session.stats["timesteps"] = float(timestep)
        if config.queries.eval_queries and model.n_updates > 0:  # judged where the training runs, before it
            session.eval_queries = self.eval_queries(self.fresh_segments())
        judged = pool.window(self.margin, self.segment_length)
        self.teacher.set_margin(float(np.mean(judged.returns())))
        self.teacher.set_progress(self.labels_used, config.schedule.max_feedback)
        for part in self.parts:
            part.before_queries(self, session)
        return session

    def query(self, session: Session) -> Answers:
        """Select the session's queries from its pool, ask the teacher, count them against the budget, hold out a
        share of the answers and add the rest to D_l; returns what entered D_l."""
        model, buffer, dataset = self._models()
        q, l, w = self.config.queries, self.segment_length, self.margin
        pool, n_queries, stats = session.pool, session.n_queries, session.stats
        judged = pool.window(w, l)
        i0, i1 = select_queries(judged, n_queries, q.selection, model, self.rng, q.oversample, q.uniform_fraction)
        seg0, seg1 = pool[i0], pool[i1]
        labels = check_labels(self.teacher.label(seg0.window(w, l), seg1.window(w, l)), n_queries, self.teacher.name)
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
        answered = self._hold_out(seg0, seg1, labels, answered, session)
        answers = Answers(seg0[answered], seg1[answered], labels[answered].astype(np.float32))
        dataset.add(
            answers.seg0,
            answers.seg1,
            answers.labels,
            teacher=self.teacher.name,
            timestep=session.timestep,
            session=session.index,
        )
        stats["labels_used"] = float(self.labels_used)
        stats["labels_left"] = float(self.labels_left)
        stats["D_l_size"] = float(len(dataset))
        if q.holdout_fraction > 0:
            stats["holdout_size"] = float(len(self.holdout))  # type: ignore[arg-type]
        session.answers = answers
        self.n_sessions += 1
        self.last_session_serial = buffer.total_added - 1
        return answers

    def _hold_out(
        self, seg0: Segments, seg1: Segments, labels: np.ndarray, answered: np.ndarray, session: Session
    ) -> np.ndarray:
        """Move a random ``holdout_fraction`` of the answered queries into the held-out set; returns the rest.

        The count keeps the held-out share of all answers so far at the fraction (rounded), so small sessions
        still hold out their part.
        """
        fraction = self.config.queries.holdout_fraction
        if fraction == 0 or len(answered) == 0:
            return answered
        assert self.holdout is not None and self.dataset is not None
        total = len(self.dataset) + len(self.holdout) + len(answered)
        k = int(np.clip(round(fraction * total) - len(self.holdout), 0, len(answered)))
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
            timestep=session.timestep,
            session=session.index,
        )
        return answered[~pick]

    def augment(self, session: Session) -> list[UnlabeledSource]:
        """Run the parts' after-answer steps (unlabeled sources, work deferred until after the training) and gather
        the session's training data; returns its unlabeled sources."""
        for part in self.parts:
            part.after_answers(self, session)
        session.labeled = self.labeled_pairs()
        session.stats["prepare_seconds"] = time.perf_counter() - session.started
        return session.sources

    def crop(self) -> Crop | None:
        """The transformation of every training batch: the first active part's (SURF's temporal crop), or None."""
        return next((c for c in (part.crop(self) for part in self.parts) if c is not None), None)

    def train(
        self,
        sources: Sequence[UnlabeledSource] = (),
        *,
        epochs: float | None = None,
        labeled: PairTensors | None = None,
    ) -> dict[str, float]:
        """Gradient steps on Eq. 4: D_l and the unlabeled ``sources``; returns the mean losses of the last steps.

        :param epochs: passes over D_l, exactly ``ceil(epochs × |D_l| / batch)`` steps (None: a session's budget,
            ``reward_epochs`` up to ``max_reward_steps``, stopped early at 97% training accuracy)
        :param labeled: D_l as tensors (default: :meth:`labeled_pairs`)
        """
        model = self._models()[0]
        labeled = self.labeled_pairs() if labeled is None else labeled
        config = self.config
        if config.reward.reward_input_scaling and len(labeled):
            model.scale_inputs(torch.cat([labeled.f0, labeled.f1]), torch.cat([labeled.m0, labeled.m1]))
        mu, lambda_u = config.augmentation.mu, config.augmentation.lambda_u
        l, w = self.segment_length, self.margin
        if epochs is None:
            epochs_cap = (config.reward.reward_epochs, config.reward_sizes.max_reward_steps)
            target = config.reward.reward_target_accuracy
            trainer = RewardTrainer(model, l, w, *epochs_cap, mu=mu, lambda_u=lambda_u, target_accuracy=target)
        else:
            batch = model.batch_size if sources else min(model.batch_size, len(labeled))
            steps = max(1, math.ceil(epochs * len(labeled) / batch))
            trainer = RewardTrainer(
                model, l, w, epochs, max_steps=steps, min_steps=steps, target_accuracy=1.0, mu=mu, lambda_u=lambda_u
            )
        return trainer.train(labeled, list(sources), self.crop())

    def normalize_reward(self, session: Session) -> dict[str, float]:
        """Scale the paid reward to a standard deviation of 1 over the real steps of the session's pool, D_σ's most
        recent segments as the session opened (``reward_normalization``; the pool is the session's own copy, so a
        worker thread and a worker process see the same rows); returns ``reward_std_unscaled`` and ``reward_scale``."""
        model = self._models()[0]
        real = session.pool.mask.astype(bool)
        std, scale = model.normalize_scale(session.pool.obs[real], session.pool.actions[real])
        return {"reward_std_unscaled": std, "reward_scale": scale}

    def train_session(self, session: Session, deferred: bool = True) -> dict[str, float]:
        """The accuracy of the reward model before the session on its fresh pairs (``eval_accuracy``, drawn by
        :meth:`open_session`), the session's reward training, then (unless ``deferred=False``) the work the parts
        deferred until after it (:meth:`run_deferred`). It touches only the learner's models: the callback runs it in
        the background while the env pays the last published reward."""
        out: dict[str, float] = {}
        if session.eval_queries is not None:
            start = time.perf_counter()
            out["eval_accuracy"] = self._models()[0].accuracy(*session.eval_queries)
            out["eval_seconds"] = time.perf_counter() - start
            session.eval_queries = None
        start = time.perf_counter()
        out.update(self.train(session.sources, labeled=session.labeled))
        if self.config.reward.reward_normalization:
            out.update(self.normalize_reward(session))
        out["train_seconds"] = time.perf_counter() - start
        if deferred:
            out.update(self.run_deferred(session))
        return out

    def run_deferred(self, session: Session) -> dict[str, float]:
        """The work the parts deferred until after the session's reward training (SEQUEL's VAE fit and synthesis),
        with its time as ``deferred_seconds``. Like :meth:`train_session` it touches only the learner's models."""
        start = time.perf_counter()
        out: dict[str, float] = {}
        for work in session.deferred:
            out.update(work())
        out["deferred_seconds"] = time.perf_counter() - start
        return out

    # The reward training and the deferred work may run in a worker process (a fork of the agent's): what each
    # changed is sent back (``*_result``, in the worker) and taken over in the agent's process (``apply_*``).
    def reward_result(self, trained: dict[str, float]) -> dict[str, Any]:
        """What :meth:`train` changed, once it ran in a worker process: the reward model, and what it returned."""
        return {"trained": trained, "reward_model": self._models()[0].state()}

    def apply_reward_result(self, result: dict[str, Any]) -> dict[str, float]:
        """Take over :meth:`reward_result`'s reward model (in place: whoever holds it keeps it, and the snapshot an env
        pays is left as it was); returns what the training returned."""
        self._models()[0].assign(result["reward_model"])
        return result["trained"]

    def deferred_result(self, session: Session, done: dict[str, float], synthesized_before: int) -> dict[str, Any]:
        """What :meth:`run_deferred` changed, once it ran in a worker process after the session's training: the VAE,
        the pairs added to D_u, the torch generator (the training's crops, the synthesis), what each unlabeled source
        logs, and what it returned.

        :param synthesized_before: D_u's ``total_added`` when the worker was forked
        """
        return {
            "done": done,
            "vae": None if self.vae is None else self.vae.state(),
            "synthesized": self.synthesized.added_since(synthesized_before),
            "synthesized_total": self.synthesized.total_added,
            "synthesized_stats": self.synthesized.last_stats,
            "torch_generator": self.torch_generator.get_state(),
            "source_stats": [source.stats() for source in session.sources],
        }

    def apply_deferred_result(self, session: Session, result: dict[str, Any]) -> dict[str, float]:
        """Take over what :meth:`deferred_result` sent (in place); returns what the deferred work returned."""
        if result["vae"] is not None:
            if self.vae is None:
                self.vae = self.build_vae()
            self.vae.assign(result["vae"], source="the worker's VAE")
        self.synthesized.add(result["synthesized"])  # the pool as the worker left it (the oldest dropped the same)
        self.synthesized.total_added = int(result["synthesized_total"])  # with those the worker added and dropped
        self.synthesized.last_stats = result["synthesized_stats"]
        self.torch_generator.set_state(result["torch_generator"])
        session.source_stats = result["source_stats"]
        return result["done"]

    def synthesize(self, seg0: Segments, seg1: Segments, labels: np.ndarray) -> dict[str, float]:
        """Algorithm 1, lines 13-23, for labeled queries: the pairs go into D_u; returns what to log."""
        model = self._models()[0]
        assert self.vae is not None
        tau = self.config.augmentation.effective_tau
        pairs, syn, confidence = cast(tuple[PairTensors, dict[str, float], np.ndarray], synthesize(
            self.vae, model, seg0.features(), seg0.mask, seg1.features(), seg1.mask, labels, tau,
            self.config.augmentation.delta, generator=self.torch_generator, return_confidence=True,
            judged=(self.margin, self.segment_length) if self.margin else None,
        ))  # fmt: skip
        self.synthesized.add(pairs)
        self.synthesized.last_stats = syn
        out: dict[str, float] = {}
        if self.true_reward is not None and len(pairs):
            r0, r1 = (self.window_returns(f, m) for f, m in ((pairs.f0, pairs.m0), (pairs.f1, pairs.m1)))
            labels_np = pairs.labels.numpy()
            out["synthesized_label_agreement"] = label_agreement(labels_np, r0, r1)[0]
            # the same, split at τ: the pairs the judge was confident about, and the stopping pair below it
            for key, part in (("confident", confidence >= tau), ("below_tau", confidence < tau)):
                if part.any():
                    out[f"synthesized_label_agreement_{key}"] = label_agreement(labels_np[part], r0[part], r1[part])[0]
        return out

    def publish(self) -> RewardSnapshot:
        """Publish the reward model's current weights (what an env pays from now on); returns the snapshot."""
        return self._models()[0].publish()

    def close_session(self, session: Session, trained: dict[str, float]) -> dict[str, float]:
        """End a session once its training is done: publish the reward, add what the sources and the held-out answers
        say; returns the session's statistics."""
        stats = session.stats
        stats.update(trained)
        model = self._models()[0]
        self.publish()
        source_stats = session.source_stats
        for part in source_stats if source_stats is not None else (source.stats() for source in session.sources):
            stats.update(part)
        if self.holdout is not None and len(self.holdout):
            h0, h1 = self.holdout.segments(0), self.holdout.segments(1)
            w, l = self.margin, self.segment_length
            stats["holdout_accuracy"] = model.accuracy(h0.window(w, l), h1.window(w, l), self.holdout.labels)
        stats["sessions"] = float(self.n_sessions)
        return stats

    def summary(self, stats: dict[str, float]) -> str:
        """One line about a closed session (its statistics), for the console."""

        def number(key: str) -> str:  # n/a where it is not defined (no held-out pairs yet, nothing trained)
            value = stats.get(key, float("nan"))
            return "n/a" if value != value else f"{value:.3f}"

        return (
            f"session {self.n_sessions} at {int(stats['timesteps'])} steps: "
            f"{self.labels_used}/{self.config.schedule.max_feedback} labels, loss {number('loss')}, "
            f"train acc {number('train_accuracy')}, eval acc {number('eval_accuracy')}, "
            f"{stats.get('session_seconds', 0.0):.1f}s"
        )

    def run_session(self, timestep: int = 0) -> dict[str, float]:
        """A whole session in the foreground: :meth:`open_session`, :meth:`query`, :meth:`augment`,
        :meth:`train_session`, :meth:`close_session`."""
        session = self.open_session(timestep)
        self.query(session)
        self.augment(session)
        return self.close_session(session, self.train_session(session))

    # ------------------------------------------------------------------------------------------------ diagnostic
    def use_true_reward(self, env_id: str | None, obs_dim: int) -> None:
        """Turn the label-agreement diagnostic on as ``true_reward`` says: ``"auto"`` with the true reward of
        ``env_id`` where :mod:`sb3_sequel.true_reward` knows it, an env id of it with that one's (refused for an
        observation size it does not fit)."""
        wanted = self.config.run.true_reward
        if wanted is None:
            return
        self.true_reward = true_reward_for(env_id if wanted == "auto" else wanted, obs_dim)
        if self.true_reward is None and wanted != "auto":
            raise ValueError(
                f"true_reward {wanted!r} expects {TRUE_REWARDS[wanted][1]}-dim observations, this env has {obs_dim}"
            )

    def window_returns(self, features: torch.Tensor, mask: torch.Tensor) -> np.ndarray:
        """True returns (diagnostic) over the central ``segment_length`` steps that the teacher judges."""
        assert self.true_reward is not None and self.obs_dim is not None
        w, l = self.margin, self.segment_length
        f, m = features[:, w : w + l].cpu().numpy(), mask[:, w : w + l].cpu().numpy()
        return segment_returns(self.true_reward, f, m, self.obs_dim)

    def true_labels(self, f0: Any, m0: Any, f1: Any, m1: Any) -> np.ndarray | None:
        """The labels the true reward gives pairs of stored segments (1, 0, NaN for ties), for the diagnostic only;
        None when it is off."""
        if self.true_reward is None:
            return None
        r0, r1 = self.window_returns(f0, m0), self.window_returns(f1, m1)
        return np.where(r1 > r0, 1.0, np.where(r0 > r1, 0.0, np.nan))

    # ------------------------------------------------------------------------------------------------- state
    def progress(self) -> dict[str, Any]:
        """The budget and session counters (part of ``progress.json``)."""
        return {
            "labels_used": self.labels_used,
            "max_feedback": self.config.schedule.max_feedback,
            "sessions": self.n_sessions,
            "last_session_serial": self.last_session_serial,
            "augmentation": self.config.augmentation.augmentation,
        }

    def _rng_states(self) -> dict[str, Any]:
        states: dict[str, Any] = {
            "callback": self.rng.bit_generator.state,
            "oracle": self.oracle.rng.bit_generator.state,
            "torch": self.torch_generator.get_state(),
        }
        teacher_rng = getattr(self.teacher, "rng", None)
        if isinstance(teacher_rng, np.random.Generator):
            states["teacher"] = teacher_rng.bit_generator.state
        return states

    def state(self) -> dict[str, Any]:
        """Everything of the learner a checkpoint holds but D_l and the VAE (saved as files of their own): each
        component's state, the random generators and the teacher's config (None when it cannot be rebuilt)."""
        model, buffer, dataset = self._models()
        return {
            "teacher": self.teacher.config(),
            "rng": self._rng_states(),
            "reward_model": model.state(),
            "buffer": buffer.state(),
            "synthesized": self.synthesized.state(),
            "n_labeled": len(dataset),
        }

    def load_state(
        self,
        state: dict[str, Any],
        *,
        dataset: PreferenceDataset,
        holdout: PreferenceDataset | None = None,
        reward_model: RewardModel | None = None,
        vae: Any = None,
        progress: dict[str, Any] | None = None,
        source: str = "the checkpoint",
    ) -> None:
        """Continue from :meth:`state` (and the files saved beside it); everything is checked before anything changes.

        :param dataset: D_l (it may hold answers newer than the state: they are kept)
        :param holdout: the held-out answers (None: none)
        :param reward_model: the reward model of ``state``, already rebuilt (None: rebuilt here)
        :param vae: the VAE saved with the state (None: keep the learner's)
        :param progress: the budget and session counters to continue from (:meth:`progress`; None: keep the learner's)
        :param source: what ``state`` is, for error messages
        """
        _, buffer, _ = self._models()
        if reward_model is None:
            reward_model = RewardModel.from_state(state["reward_model"], device=self.config.run.device)
        if self.space_description is not None:
            reward_model.check_compatible(self.space_description)
        stored = tuple(state["buffer"]["obs"].shape[1:])
        if stored != buffer.obs.shape[1:]:
            raise ValueError(
                f"{source} stores segments of shape {stored}, this run needs {buffer.obs.shape[1:]} "
                "(segment_length/crop_window or the env changed)"
            )
        self.synthesized.load_state(state["synthesized"])
        self.reward_model = reward_model
        buffer.load_state(state["buffer"])
        if vae is not None:
            self.vae = vae
        rngs = state["rng"]
        self.rng.bit_generator.state = rngs["callback"]
        self.oracle.rng.bit_generator.state = rngs["oracle"]
        self.torch_generator.set_state(rngs["torch"])
        teacher_rng = getattr(self.teacher, "rng", None)
        if "teacher" in rngs and isinstance(teacher_rng, np.random.Generator):
            teacher_rng.bit_generator.state = rngs["teacher"]
        self.dataset = dataset
        self.holdout = holdout if holdout is not None else dataset._like()
        if progress is not None:
            self.labels_used, self.n_sessions = int(progress["labels_used"]), int(progress["sessions"])
            self.last_session_serial = int(progress.get("last_session_serial", -1))
