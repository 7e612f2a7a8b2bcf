"""The settings of a preference run, in groups: frozen dataclasses that check their values once, when built.

:class:`PreferenceConfig` holds one group of each kind (:class:`ScheduleConfig`, :class:`QueryConfig`,
:class:`AugmentationConfig`, :class:`RewardConfig`, :class:`VAEConfig`, :class:`RunConfig`). Each field keeps the
name and the default of the :class:`~sb3_sequel.PreferenceCallback` argument (and RL Zoo YAML key) it comes from, and
holds the value as given (numbers as ``int``/``float``, paths as ``str``); what a value resolves to (e.g. ``tau=None``:
the default of the active augmentation) is a property of its group. The flat form, one key per callback argument, is
what YAML files, ``--pref`` and checkpoints hold::

    config = PreferenceConfig.from_flat(augmentation="surf", max_feedback=500)
    config.augmentation.effective_tau      # 0.99
    PreferenceConfig.from_flat(**config.to_dict()) == config

:func:`check_settings` checks the keyword arguments of a callback as a YAML entry gives them (the teacher and
``resume_from`` included) without building anything: RL Zoo's entry checks and the CLI use it.
"""

from __future__ import annotations

import dataclasses
import functools
import operator
import os
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any, NamedTuple

from sb3_sequel.augment.registry import AUGMENTATIONS, SWITCHES, AugmentationPart, default_tau, resolve_parts
from sb3_sequel.selection import SELECTION_METHODS
from sb3_sequel.true_reward import TRUE_REWARDS
from sb3_sequel.utils import check_bool, check_choice, check_range, check_sizes, resolve_device

#: ``synthesis_judge`` values (see :class:`AugmentationConfig`).
SYNTHESIS_JUDGES = ("trained", "paper")
#: where a session's background training may run (``background_worker``; :func:`sb3_sequel.schedule.resolve_worker`)
BACKGROUND_WORKERS = ("auto", "process", "thread")
#: The arguments of :class:`~sb3_sequel.PreferenceCallback` that are not settings of a config: who answers, and the
#: run to continue.
NOT_SETTINGS = ("teacher", "resume_from")


def _set(obj: Any, name: str, value: Any) -> None:
    """Store a normalized value on a frozen dataclass while it checks itself."""
    object.__setattr__(obj, name, value)


@dataclass(frozen=True)
class ScheduleConfig:
    """When feedback sessions happen and how many queries they ask.

    :param max_feedback: total queries to ask (skipped ones count: they cost the teacher's time too)
    :param queries_per_session: queries per session (M in Algorithm 1)
    :param feedback_freq: timesteps between sessions (paper: 20,000)
    :param min_segments: the first session waits until this many segments exist
    :param background_training: after the first session, train the reward model in the background (on the
        machine's second core: ``background_worker``) while the agent keeps collecting with the last published
        reward; the new reward takes over at the first rollout end ``background_lag`` timesteps after the session
        (waiting there if training is not done), so runs stay deterministic. The work deferred until after the
        training (SEQUEL's VAE fit and synthesis, which only the next session uses) may go on after the switch; the
        session's statistics are written at the first rollout end after it is done (at the latest when the next
        session starts or training ends), its checkpoint at the rollout start after that. The first session trains
        in the foreground (no reward exists before it) and the env pays its reward at once; its deferred work
        (SEQUEL's first VAE fit, 3× a session's budget) goes to the background, except for an off-policy agent whose
        replay buffer is relabelled (``relabel_buffer``): its first session stays in the foreground.
    :param background_lag: timesteps between a session and the switch to its reward model (None: half of
        ``feedback_freq``; must be at most ``feedback_freq``)
    :param background_worker: where the background training runs: ``"process"``, a worker forked from the agent's
        process, which sends back what the training changed (its own interpreter lock: the agent does not wait for
        it; one torch thread); ``"thread"``, a thread of the agent's process (shares the interpreter lock: with small
        networks the agent and the training each wait for the other); ``"auto"``: the process on Linux with the
        models on the CPU, the thread elsewhere. Both give the same numbers
    :param pretrain_steps: PEBBLE's unsupervised pre-training: for the first ``pretrain_steps`` timesteps the env
        pays a k-nearest-neighbour state-entropy reward (:mod:`sb3_sequel.exploration`) and no session runs; then an
        off-policy agent's critic is re-initialized and the first session starts (0: off)
    :param pretrain_k: the neighbour of the state-entropy estimate (PEBBLE: 5)
    :param checkpoint_freq: a checkpoint (what ``train --resume`` continues from) is written at the first rollout start
        at least this many timesteps after the last one, besides the one every session writes: a run killed after
        its label budget is spent (in the full tier, 400k of 1M steps) loses at most this many steps, not all since
        its last session. None: ``feedback_freq`` (while sessions come, they alone write them); 0: at sessions only.
        An off-policy agent's checkpoint holds its replay buffer (hundreds of MB at 1M transitions): raise it there if
        the writes cost too much
    """

    max_feedback: int = 1000
    queries_per_session: int = 50
    feedback_freq: int = 20_000
    min_segments: int = 20
    background_training: bool = True
    background_lag: int | None = None
    background_worker: str = "auto"
    pretrain_steps: int = 0
    pretrain_k: int = 5
    checkpoint_freq: int | None = None

    def __post_init__(self) -> None:
        check_range("max_feedback", self.max_feedback, 1, None, integer=True)
        check_range("queries_per_session", self.queries_per_session, 1, None, integer=True)
        if self.max_feedback < self.queries_per_session:
            raise ValueError(
                f"max_feedback ({self.max_feedback}) must be at least queries_per_session "
                f"({self.queries_per_session}): the first session alone would exceed the budget"
            )
        check_range("feedback_freq", self.feedback_freq, 1, None, integer=True)
        check_range("min_segments", self.min_segments, 2, None, integer=True)
        check_bool("background_training", self.background_training)
        if self.background_lag is not None:
            check_range("background_lag", self.background_lag, 0, self.feedback_freq, integer=True)
            _set(self, "background_lag", int(self.background_lag))
        check_choice("background_worker", self.background_worker, BACKGROUND_WORKERS)
        check_range("pretrain_steps", self.pretrain_steps, 0, None, integer=True)
        # the k-th nearest of the last StateEntropyReward.CAPACITY states (10,000)
        check_range("pretrain_k", self.pretrain_k, 1, 9_999, integer=True)
        if self.checkpoint_freq is not None:
            check_range("checkpoint_freq", self.checkpoint_freq, 0, None, integer=True)
            _set(self, "checkpoint_freq", int(self.checkpoint_freq))
        for name in ("max_feedback", "queries_per_session", "feedback_freq", "min_segments", "pretrain_steps", "pretrain_k"):
            _set(self, name, int(getattr(self, name)))
        _set(self, "background_training", bool(self.background_training))

    @property
    def lag(self) -> int:
        """Timesteps between a background session and the switch to its reward model."""
        return self.feedback_freq // 2 if self.background_lag is None else self.background_lag

    @property
    def checkpoint_every(self) -> int:
        """Timesteps between checkpoints when no session writes one (0: none but the sessions')."""
        return self.feedback_freq if self.checkpoint_freq is None else self.checkpoint_freq


@dataclass(frozen=True)
class QueryConfig:
    """Which segments are kept, which pairs are asked and how the reward model is measured.

    :param segment_length: l, steps per segment shown to the teacher (SURF/B-Pref: 50)
    :param selection: ``uniform``, ``disagreement`` (paper) or ``entropy``
    :param uniform_fraction: fraction of each session's queries drawn uniformly (paper's human study: 0.3)
    :param oversample: candidates drawn per kept query for active selection (SURF/B-Pref: 10)
    :param query_pool_size: queries are drawn from this many most recent segments
    :param buffer_capacity: the most segments kept in D_σ (FIFO)
    :param eval_queries: fresh pairs judged by the oracle to measure accuracy each session (0: off)
    :param holdout_fraction: fraction of the answered queries kept out of training to measure accuracy against the
        teacher's own labels (the paper's human study: 0.2); they are saved in ``save_path/holdout`` like D_l and
        count against ``max_feedback``. Logged after every session as ``preference/holdout_accuracy``
    """

    segment_length: int = 50
    selection: str = "disagreement"
    uniform_fraction: float = 0.0
    oversample: int = 10
    query_pool_size: int = 2000
    buffer_capacity: int = 10_000
    eval_queries: int = 1000
    holdout_fraction: float = 0.0

    def __post_init__(self) -> None:
        check_range("segment_length", self.segment_length, 2, None, integer=True)
        check_choice("selection", self.selection, SELECTION_METHODS)
        check_range("uniform_fraction", self.uniform_fraction, 0.0, 1.0)
        check_range("oversample", self.oversample, 1, None, integer=True)
        check_range("query_pool_size", self.query_pool_size, 2, None, integer=True)
        check_range("buffer_capacity", self.buffer_capacity, 2, None, integer=True)
        check_range("eval_queries", self.eval_queries, 0, None, integer=True)
        check_range("holdout_fraction", self.holdout_fraction, 0.0, 1.0, high_inclusive=False)
        for name in ("segment_length", "oversample", "query_pool_size", "buffer_capacity", "eval_queries"):
            _set(self, name, int(getattr(self, name)))
        _set(self, "uniform_fraction", float(self.uniform_fraction))
        _set(self, "holdout_fraction", float(self.holdout_fraction))


@dataclass(frozen=True)
class AugmentationConfig:
    """The semi-supervised augmentation of the reward training and its hyperparameters (the paper's names).

    :param augmentation: ``none`` (plain preference learning after Christiano et al.), ``surf`` (pseudo-labels +
        temporal cropping), ``sequel`` (latent interpolation) or another registered one
        (:mod:`sb3_sequel.augment.registry`); the three switches below add or remove its built-in parts
    :param pseudo_labels: SURF pseudo-labels on/off (None: from ``augmentation``)
    :param temporal_crop: temporal cropping on/off (None: from ``augmentation``)
    :param latent_interpolation: SEQUEL query synthesis on/off (None: from ``augmentation``)
    :param tau: confidence threshold τ (None: 0.99 for SURF, 0.9 for SEQUEL, as the paper); see
        :attr:`effective_tau`
    :param mu: unlabeled batch ratio μ (paper: 4)
    :param lambda_u: unlabeled loss weight λ (paper: 1)
    :param delta: interpolation increment δ (paper: 0.025)
    :param crop_window: w, crop lengths are drawn from [l − w, l + w] (SURF: 5); stored segments carry this margin
        on each side only while temporal cropping is on (:attr:`effective_crop_window`)
    :param unlabeled_ratio: SURF's unlabeled pool size per session, as a multiple of the session's queries
    :param synthesized_capacity: the most synthesized pairs kept in D_u
    :param synthesis_judge: which reward model's confidence stops SEQUEL's interpolation (Algorithm 1, line 22):
        ``"trained"`` (default) the model after this session's training, so that it has fitted the labels it judges;
        the pairs join D_u for the following sessions, and the VAE is fine-tuned after the reward training too, on
        the background thread from the second session on (off the agent's critical path). ``"paper"``: Algorithm 1's
        order, the model before it saw the new labels; the queries were picked where that model is least sure
        (disagreement), so its confidence in the label is below τ at the first ζ step and each query gives one pair
    """

    augmentation: str = "none"
    pseudo_labels: bool | None = None
    temporal_crop: bool | None = None
    latent_interpolation: bool | None = None
    tau: float | None = None
    mu: int = 4
    lambda_u: float = 1.0
    delta: float = 0.025
    crop_window: int = 5
    unlabeled_ratio: int = 10
    synthesized_capacity: int = 20_000
    synthesis_judge: str = "trained"

    def __post_init__(self) -> None:
        check_choice("augmentation", self.augmentation, list(AUGMENTATIONS))
        for name in SWITCHES:
            value = getattr(self, name)
            check_bool(name, value, allow_none=True)
            _set(self, name, None if value is None else bool(value))
        check_range("tau", self.effective_tau, 0.5, 1.0, high_inclusive=False)
        check_range("mu", self.mu, 1, None, integer=True)
        check_range("lambda_u", self.lambda_u, 0.0, None, finite=True)
        check_range("delta", self.delta, 0.0, 0.5, low_inclusive=False, high_inclusive=False)
        check_range("crop_window", self.crop_window, 0, None, integer=True)
        margin_part = next((part for part in self.parts if part.needs_margin), None)
        if margin_part is not None and self.crop_window == 0:
            raise ValueError(f"crop_window must be >= 1 when {margin_part.name} is on, got 0")
        check_range("unlabeled_ratio", self.unlabeled_ratio, 1, None, integer=True)
        check_range("synthesized_capacity", self.synthesized_capacity, 1, None, integer=True)
        check_choice("synthesis_judge", self.synthesis_judge, SYNTHESIS_JUDGES)
        if self.tau is not None:
            _set(self, "tau", float(self.tau))
        for name in ("mu", "crop_window", "unlabeled_ratio", "synthesized_capacity"):
            _set(self, name, int(getattr(self, name)))
        _set(self, "lambda_u", float(self.lambda_u))
        _set(self, "delta", float(self.delta))

    @property
    def parts(self) -> tuple[AugmentationPart, ...]:
        """The active parts: the augmentation's, with the switches that are set applied (in the order they run)."""
        return resolve_parts(self)

    def _uses(self, name: str) -> bool:
        return any(part.name == name for part in self.parts)

    @property
    def use_pseudo_labels(self) -> bool:
        """Whether SURF's pseudo-labels are on (``pseudo_labels``, else what ``augmentation`` says)."""
        return self._uses("pseudo_labels")

    @property
    def use_temporal_crop(self) -> bool:
        """Whether temporal cropping is on (``temporal_crop``, else what ``augmentation`` says)."""
        return self._uses("temporal_crop")

    @property
    def use_latent_interpolation(self) -> bool:
        """Whether SEQUEL's query synthesis is on (``latent_interpolation``, else what ``augmentation`` says)."""
        return self._uses("latent_interpolation")

    @property
    def effective_tau(self) -> float:
        """τ: ``tau``, else the paper's default of the active parts (0.9 with latent interpolation, else 0.99)."""
        return default_tau(self.parts) if self.tau is None else self.tau

    @property
    def effective_crop_window(self) -> int:
        """The margin w stored on each side of the judged steps: ``crop_window`` while a part needs one (temporal
        cropping), else 0."""
        return self.crop_window if any(part.needs_margin for part in self.parts) else 0


#: The reward ensemble's sizes, by ``reward_profile``: SURF's (and PEBBLE's / B-Pref's) ensemble, and one sized for
#: CPUs whose accuracy on fresh queries matches it (``benchmarks/ensemble_size.py``, README "Design choices") at
#: a quarter of the per-step inference and a seventh of the training time on a CPU core.
REWARD_PROFILES: dict[str, dict[str, Any]] = {
    "surf": {"hidden_sizes": (256, 256, 256), "reward_batch_size": 128, "max_reward_steps": 100},
    "cpu": {"hidden_sizes": (64, 64, 64), "reward_batch_size": 64, "max_reward_steps": 50},
}


@dataclass(frozen=True)
class RewardConfig:
    """The reward ensemble and its training per session.

    :param n_members: reward ensemble size
    :param reward_profile: the sizes ``hidden_sizes``, ``reward_batch_size`` and ``max_reward_steps`` take when they
        are None: ``"surf"`` (SURF's 3 × 3×256, batch 128, ≤ 100 steps a session), ``"cpu"`` (3 × 3×64, batch 64,
        ≤ 50 steps) or ``"auto"``: ``"surf"`` when ``device`` is a GPU, ``"cpu"`` on a CPU (the default
        ``device="cpu"``). The env pays the reward model at every step, where a 3×256 ensemble costs a CPU ~4× the
        time of a 3×64 one, with the same accuracy on fresh queries (see :data:`REWARD_PROFILES`)
    :param hidden_sizes: hidden widths of each reward network (None: the profile's)
    :param reward_lr: Adam learning rate of the reward model
    :param reward_batch_size: labeled pairs per reward gradient step (None: the profile's)
    :param reward_epochs: passes over D_l per session (SURF/PEBBLE: 50), stopped early once the training accuracy
        reaches ``reward_target_accuracy``
    :param max_reward_steps: cap on reward gradient steps per session: it bounds the wall-clock cost of a session
        (one step of a 3 × 3×256 ensemble on 128 pairs of 50 steps takes ~0.5 s on one CPU core, ~5× that with μ = 4
        unlabeled pairs per labeled one); None: the profile's
    :param reward_input_scaling: before each session's training, standardize every input dimension of the reward
        networks by its mean and deviation over the labeled steps (:meth:`~sb3_sequel.RewardModel.scale_inputs`,
        which keeps the reward the env pays unchanged at that moment). Off by default (SURF and B-Pref feed raw
        observations, and the benchmark tables were measured so); observations whose entries differ in scale by
        orders of magnitude need it (Reacher-v5, see the README)
    :param reward_target_accuracy: a session's reward training stops early once its accuracy on the labeled batch
        reaches this (in (0.5, 1]); 1.0 trains the whole budget (``reward_epochs`` up to ``max_reward_steps``) unless
        every label is fitted, as SURF and PEBBLE train theirs
    :param reward_normalization: after each session's training, scale the reward the env pays so that its standard
        deviation over the real steps of the most recent segments of D_σ (the policy's latest behaviour) is 1, as
        Christiano et al. (2017) normalize r̂ after each update; the centring of the paid reward stays as it is
        (:mod:`sb3_sequel.reward_model`). Off by default: each session's reward arrives at its own scale
    """

    n_members: int = 3
    reward_profile: str = "auto"
    hidden_sizes: tuple[int, ...] | None = None
    reward_lr: float = 3e-4
    reward_batch_size: int | None = None
    reward_epochs: float = 50.0
    max_reward_steps: int | None = None
    reward_input_scaling: bool = False
    reward_target_accuracy: float = 0.97
    reward_normalization: bool = False

    def __post_init__(self) -> None:
        check_range("n_members", self.n_members, 1, None, integer=True)
        check_bool("reward_input_scaling", self.reward_input_scaling)
        check_bool("reward_normalization", self.reward_normalization)
        check_range("reward_target_accuracy", self.reward_target_accuracy, 0.5, 1.0, low_inclusive=False, finite=True)
        _set(self, "reward_target_accuracy", float(self.reward_target_accuracy))
        check_choice("reward_profile", self.reward_profile, ["auto", *REWARD_PROFILES])
        check_range("reward_lr", self.reward_lr, 0.0, None, low_inclusive=False, finite=True)
        check_range("reward_epochs", self.reward_epochs, 0.0, None, low_inclusive=False, finite=True)
        for name in ("reward_batch_size", "max_reward_steps"):
            if getattr(self, name) is not None:
                check_range(name, getattr(self, name), 1, None, integer=True)
                _set(self, name, int(getattr(self, name)))
        if self.hidden_sizes is not None:
            _set(self, "hidden_sizes", check_sizes("hidden_sizes", self.hidden_sizes))
        _set(self, "n_members", int(self.n_members))
        _set(self, "reward_lr", float(self.reward_lr))
        _set(self, "reward_epochs", float(self.reward_epochs))

    def profile_for(self, device: Any) -> str:
        """The profile ``reward_profile`` names on ``device`` (``"auto"``: ``"surf"`` on a GPU, ``"cpu"`` on a CPU)."""
        if self.reward_profile != "auto":
            return self.reward_profile
        return "cpu" if resolve_device(device).type == "cpu" else "surf"

    def sizes_for(self, device: Any) -> RewardSizes:
        """``hidden_sizes``, ``reward_batch_size`` and ``max_reward_steps`` as used on ``device``: each as given,
        or the profile's where None."""
        name = self.profile_for(device)
        profile = REWARD_PROFILES[name]
        return RewardSizes(name, **{k: profile[k] if getattr(self, k) is None else getattr(self, k) for k in profile})


class RewardSizes(NamedTuple):
    """The reward ensemble's sizes as used (:meth:`RewardConfig.sizes_for`)."""

    profile: str
    hidden_sizes: tuple[int, ...]
    reward_batch_size: int
    max_reward_steps: int


@dataclass(frozen=True)
class VAEConfig:
    """SEQUEL's segment VAE (:class:`~sb3_sequel.vae.SegmentVAE`) and its fit per session.

    :param vae_latent_dim: latent channels per 4 steps of the segment VAE (its time-local "conv" latent: 32 × ⌈L/4⌉
        numbers per segment)
    :param vae_beta: β of the VAE loss (Eq. 5)
    :param vae_epochs: VAE fine-tuning epochs over D_σ per session
    :param vae_max_steps: cap on VAE gradient steps per session (3× epochs and steps for the first fit); with the
        defaults a session's fit and synthesis take ~10-12 s on one CPU core (Hopper, Walker2d, HalfCheetah, 50-step
        segments; ``benchmarks/session_budget.py``) and the held-out error reaches ~0.2 within ~1,000 steps
        (``benchmarks/vae_quality.py``). At 100 the reward's accuracy on fresh queries stayed where it was (−0.06
        points [−0.18, +0.05], Hopper, Walker2d, HalfCheetah, two seeds) and a fast-PPO SEQUEL run took 1.77× plain
        PPO's time instead of 2.31×, but the synthesized labels agreed less often with the true return on Hopper (0.87
        against 0.90) and HalfCheetah (``benchmarks/session_budget.py``, README "What the preference loop costs"): the
        measured choice for a CPU-only run, not the default
    :param vae_stop_error: a session's fit stops early once the VAE's error on the held-out segments of D_σ (every
        ``VAE_HELDOUT``-th one, never trained on; checked every ``SegmentVAE.CHECK_EVERY`` = 25 steps) is at most
        this (None, the default: always the whole budget). At 0.1 the VAE's fine-tunes on Hopper and HalfCheetah
        took 25-94 steps instead of 300 from the third session on, with the same reward accuracy on fresh queries
        (−0.03 points) but synthesized labels that agree less often with the true return on Hopper (0.88 against
        0.93: the VAE stopped at a held-out error of 0.08, not 0.03); ``benchmarks/session_budget.py``, README
    :param vae_max_error: synthesize only while the VAE's reconstruction error on D_σ (MSE in normalized units,
        decoding the encoder mean; 1 is what predicting the mean segment gets) is at most this: a decoder that
        cannot reproduce segments yet would turn labeled queries into noise carrying confident labels
    """

    vae_latent_dim: int = 32
    vae_beta: float = 0.1
    vae_epochs: int = 50
    vae_max_steps: int = 300
    vae_stop_error: float | None = None
    vae_max_error: float = 0.5

    def __post_init__(self) -> None:
        check_range("vae_latent_dim", self.vae_latent_dim, 1, None, integer=True)
        check_range("vae_beta", self.vae_beta, 0.0, None, finite=True)
        check_range("vae_epochs", self.vae_epochs, 1, None, integer=True)
        check_range("vae_max_steps", self.vae_max_steps, 1, None, integer=True)
        check_range("vae_max_error", self.vae_max_error, 0.0, None, low_inclusive=False)
        if self.vae_stop_error is not None:
            check_range("vae_stop_error", self.vae_stop_error, 0.0, None, low_inclusive=False, finite=True)
            _set(self, "vae_stop_error", float(self.vae_stop_error))
        for name in ("vae_latent_dim", "vae_epochs", "vae_max_steps"):
            _set(self, name, int(getattr(self, name)))
        _set(self, "vae_beta", float(self.vae_beta))
        _set(self, "vae_max_error", float(self.vae_max_error))


@dataclass(frozen=True)
class RunConfig:
    """Where a run writes, how it is seeded and what it reports.

    :param relabel_buffer: relabel an off-policy replay buffer with the new reward after each session
    :param reward_per_rollout: with an on-policy algorithm, compute a rollout's learned rewards in one batch at its
        end instead of one forward per step (the same rewards; :mod:`sb3_sequel.rollout_reward` says when it applies);
        False: step by step, for a callback that reads ``locals["rewards"]`` during the rollout
    :param save_path: run directory for reward model, VAE and preference data; ``"auto"`` uses ``preference/`` in
        the folder of the training env's Monitor files (RL Zoo's run directory), else in the logger's folder (or
        ``./runs/preference-<time>``); None saves nothing
    :param seed: seed of the reward model, the VAE and the query draws
    :param device: torch device of the reward model and VAE
    :param true_reward: a diagnostic, never seen by the learner: ``"auto"`` (the env's, where
        :mod:`sb3_sequel.true_reward` knows it) or one of its env ids computes the true return of synthesized and
        pseudo-labeled pairs from their features, and each session logs how often their labels agree with it
        (``preference/synthesized_label_agreement``, ``preference/pseudo_label_agreement``); None: off
    :param verbose: 0 silent, 1 one line per session
    """

    relabel_buffer: bool = True
    reward_per_rollout: bool = True
    save_path: str | None = "auto"
    seed: int = 0
    device: str = "cpu"
    true_reward: str | None = None
    verbose: int = 1

    def __post_init__(self) -> None:
        check_range("seed", self.seed, 0, 2**63 - 8, integer=True)  # seed + 7 seeds a torch generator
        if self.true_reward is not None:
            check_choice("true_reward", self.true_reward, ["auto", *TRUE_REWARDS])
        if self.save_path is not None and not isinstance(self.save_path, (str, os.PathLike)):
            raise ValueError(f"save_path must be a folder (str or path), 'auto' or None, got {self.save_path!r}")
        check_bool("relabel_buffer", self.relabel_buffer)
        check_bool("reward_per_rollout", self.reward_per_rollout)
        resolve_device(self.device)  # fail here, not at the first session
        _set(self, "seed", int(self.seed))
        _set(self, "save_path", None if self.save_path is None else os.fspath(self.save_path))
        _set(self, "relabel_buffer", bool(self.relabel_buffer))
        _set(self, "reward_per_rollout", bool(self.reward_per_rollout))


#: The groups of :class:`PreferenceConfig`, in the order their values are checked.
GROUPS: dict[str, type] = {
    "run": RunConfig,
    "schedule": ScheduleConfig,
    "queries": QueryConfig,
    "augmentation": AugmentationConfig,
    "reward": RewardConfig,
    "vae": VAEConfig,
}
#: Flat setting → the group that holds it.
GROUP_OF: dict[str, str] = {f.name: group for group, cls in GROUPS.items() for f in dataclasses.fields(cls)}


@dataclass(frozen=True)
class PreferenceConfig:
    """Every setting of a preference run, one frozen group of each kind (see the module docstring).

    Checks between groups: ``crop_window`` is below ``segment_length``; ``selection="disagreement"`` needs two or
    more ensemble members (with one the spread is always 0 and the pick would silently be uniform).
    """

    schedule: ScheduleConfig = field(default_factory=ScheduleConfig)
    queries: QueryConfig = field(default_factory=QueryConfig)
    augmentation: AugmentationConfig = field(default_factory=AugmentationConfig)
    reward: RewardConfig = field(default_factory=RewardConfig)
    vae: VAEConfig = field(default_factory=VAEConfig)
    run: RunConfig = field(default_factory=RunConfig)

    def __post_init__(self) -> None:
        for group, cls in GROUPS.items():
            if not isinstance(getattr(self, group), cls):
                raise ValueError(f"{group} must be a {cls.__name__}, got {type(getattr(self, group)).__name__}")
        check_range("crop_window", self.augmentation.crop_window, 0, self.queries.segment_length - 1, integer=True)
        if self.queries.selection == "disagreement" and self.reward.n_members < 2:
            raise ValueError(
                "selection='disagreement' ranks queries by the spread of the ensemble's members and needs n_members of "
                f"2 or more, got n_members={self.reward.n_members}; use selection 'entropy' or 'uniform' with one member"
            )

    @classmethod
    def from_flat(cls, **flat: Any) -> PreferenceConfig:
        """The config of flat settings (the callback's keyword arguments, YAML keys); missing ones take their default.

        :raises TypeError: for a key that is no setting
        :raises ValueError: naming the first setting whose value is wrong
        """
        unknown = sorted(str(k) for k in flat if k not in GROUP_OF)
        if unknown:
            raise TypeError(f"{', '.join(map(repr, unknown))} is no setting of a preference run")
        groups: dict[str, Any] = {}
        for group, group_cls in GROUPS.items():
            if group == "augmentation" and "crop_window" in flat:  # with its bound, before the group's own checks
                segment_length = groups["queries"].segment_length
                check_range("crop_window", flat["crop_window"], 0, segment_length - 1, integer=True)
            groups[group] = group_cls(**{k: v for k, v in flat.items() if GROUP_OF[k] == group})
        return cls(**groups)

    def to_dict(self) -> dict[str, Any]:
        """The flat settings (every key, as :meth:`from_flat` takes them; tuples as lists, for YAML and JSON)."""
        out = {}
        for group in GROUPS:
            for name, value in dataclasses.asdict(getattr(self, group)).items():
                out[name] = list(value) if isinstance(value, tuple) else value
        return out

    def replace(self, **flat: Any) -> PreferenceConfig:
        """A copy with some flat settings changed, checked as a new config."""
        return PreferenceConfig.from_flat(**{**self.to_dict(), **flat})

    def get(self, name: str) -> Any:
        """The value of one flat setting."""
        if name not in GROUP_OF:
            raise KeyError(f"{name!r} is no setting of a preference run")
        return getattr(getattr(self, GROUP_OF[name]), name)

    @functools.cached_property
    def reward_sizes(self) -> RewardSizes:
        """``hidden_sizes``, ``reward_batch_size`` and ``max_reward_steps`` as the reward model uses them on
        ``device`` (:meth:`RewardConfig.sizes_for`)."""
        return self.reward.sizes_for(self.run.device)

    def check_episode_limit(self, limit: int | None, env_id: str | None) -> None:
        """Refuse stored segments longer than an episode of the env (see :func:`check_episode_limit`)."""
        check_episode_limit(self.stored_length, self.stored_margin, limit, env_id)

    @property
    def stored_margin(self) -> int:
        """Steps stored on each side of the judged ones (the crop margin w while cropping is on, else 0)."""
        return self.augmentation.effective_crop_window

    @property
    def stored_length(self) -> int:
        """Steps stored per segment: ``segment_length`` plus the crop margin on each side."""
        return self.queries.segment_length + 2 * self.stored_margin


def check_episode_limit(stored_length: int, margin: int, limit: int | None, env_id: str | None) -> None:
    """Refuse segments of ``stored_length`` steps (the judged ones and ``margin`` on each side) longer than an episode.

    :param limit: the env's ``max_episode_steps`` (None: no limit, nothing to check)
    :param env_id: the env's id, for the message
    """
    if limit is not None and stored_length > limit:
        raise ValueError(
            f"segment_length + 2 * crop_window = {stored_length} is longer than an episode of {env_id} ({limit} steps), "
            f"the environment's episode limit; choose segment_length <= {limit - 2 * margin}"
        )


#: settings read back as they are used, where they differ from the value given: τ's default resolved, the crop
#: margin 0 while no part needs one
RESOLVED = {
    "tau": "augmentation.effective_tau",
    "crop_window": "stored_margin",
    **{name: f"reward_sizes.{name}" for name in REWARD_PROFILES["surf"]},
}


def _setting_attribute(name: str) -> property:
    read = RESOLVED.get(name)

    def get(self: Any) -> Any:
        return self.config.get(name) if read is None else operator.attrgetter(read)(self.config)

    def put(self: Any, value: Any) -> None:
        self.config = self.config.replace(**{name: value})

    return property(get, put, doc=f"The ``{name}`` setting (:mod:`sb3_sequel.config`).")


def add_setting_attributes(cls: type, skip: tuple[str, ...] = ()) -> None:
    """Give ``cls``, whose objects hold a :class:`PreferenceConfig` as ``config``, an attribute per flat setting
    (but ``skip``): read from the config (those of :data:`RESOLVED` as they are used), assigned by replacing the
    config with a checked copy (``callback.max_feedback = 60``)."""
    for name in GROUP_OF:
        if name not in skip:
            setattr(cls, name, _setting_attribute(name))


def add_forwarded_attributes(cls: type, paths: Iterable[str], settable: bool = True) -> None:
    """Give ``cls`` an attribute per dotted ``path`` (``"learner.dataset"``): read from, and assigned to, where
    the path leads; the attribute is named after the path's last part."""
    for path in paths:
        owner, _, name = path.rpartition(".")

        def put(self: Any, value: Any, owner: str = owner, name: str = name) -> None:
            setattr(operator.attrgetter(owner)(self), name, value)

        setattr(cls, name, property(operator.attrgetter(path), put if settable else None, doc=f"``self.{path}``."))


def check_settings(settings: Mapping[str, Any]) -> PreferenceConfig:
    """Check the keyword arguments of a :class:`~sb3_sequel.PreferenceCallback` without building it.

    The settings go into a :class:`PreferenceConfig`; ``teacher`` must name a teacher (a preset, a dict of arguments,
    a :class:`~sb3_sequel.teachers.Teacher` or None) and ``resume_from`` a run with a checkpoint. Keys that are neither
    (the arguments of a subclass) are left to their owner.

    :raises ValueError: naming the first wrong setting
    """
    from sb3_sequel.checkpoint import check_resumable
    from sb3_sequel.teachers import make_teacher

    config = PreferenceConfig.from_flat(**{k: v for k, v in settings.items() if k in GROUP_OF})
    make_teacher(settings.get("teacher"), seed=config.run.seed)
    check_resumable(settings.get("resume_from"))
    return config
