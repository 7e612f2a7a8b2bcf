"""Augmentations by name: the parts each one switches on, behind one protocol.

A *part* is one piece of the reward training's augmentation (:class:`AugmentationPart`): SURF's pseudo-labels
(:class:`PseudoLabelPart`), SURF's temporal crop (:class:`TemporalCropPart`) or SEQUEL's latent interpolation
(:class:`LatentInterpolationPart`). Its hooks run at fixed points of a feedback session, in the order of the active
parts (latent interpolation, pseudo-labels, temporal crop, then parts of their own):

- :meth:`~AugmentationPart.setup`, once the learner knows its spaces (SEQUEL builds its VAE);
- :meth:`~AugmentationPart.before_queries`, before the teacher is asked (the ``"paper"`` judge fits the VAE);
- :meth:`~AugmentationPart.after_answers`, once the answers are in D_l: add unlabeled sources to the session's
  training, or work to run after it (:attr:`~sb3_sequel.session.Session.deferred`);
- :meth:`~AugmentationPart.crop`, the transformation of every training batch (at most one part has one).

An *augmentation* (:class:`Augmentation`) is a name, the method name used by the CLI, ``run_info.json`` and the plots,
and its parts; ``augmentation="surf"`` picks one, and the switches ``pseudo_labels``, ``temporal_crop`` and
``latent_interpolation`` add or remove the built-in parts. A new one is one line::

    register(Augmentation("crop", parts=("temporal_crop",)))               # SURF's crop alone
    register(Augmentation("mirror", parts=(MirrorPart(),)))                # a part of its own

The host of the hooks is the :class:`~sb3_sequel.learner.PreferenceLearner` (:class:`AugmentationHost` lists what the
parts use of it).
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np

if TYPE_CHECKING:
    import torch

    from sb3_sequel.augment.latent_interpolation import SynthesizedPool
    from sb3_sequel.config import AugmentationConfig, PreferenceConfig
    from sb3_sequel.reward_model import RewardModel
    from sb3_sequel.segments import Segments
    from sb3_sequel.session import Session
    from sb3_sequel.trainer import Crop

#: τ where no active part has a default of its own (SURF's 0.99).
DEFAULT_TAU = 0.99
#: The callback settings that switch a built-in part on or off, in the callback's argument order.
SWITCHES = ("pseudo_labels", "temporal_crop", "latent_interpolation")


class AugmentationHost(Protocol):
    """What the parts use of the object that runs them (the learner)."""

    config: PreferenceConfig
    rng: np.random.Generator
    torch_generator: torch.Generator
    reward_model: RewardModel | None
    vae: Any
    synthesized: SynthesizedPool

    @property
    def segment_length(self) -> int:
        """l, the steps the teacher judges."""

    @property
    def margin(self) -> int:
        """w, the steps stored on each side of the judged ones."""

    def build_vae(self) -> Any:
        """A new segment VAE for the stored segments."""

    def vae_segments(self) -> tuple[Segments, Segments | None]:
        """D_σ for the VAE: the segments it trains on, and held-out ones (or None)."""

    def fit_vae(self, trained: Segments, unseen: Segments | None = None) -> dict[str, float]:
        """Fine-tune the VAE for a session; returns what to log."""

    def synthesize(self, seg0: Segments, seg1: Segments, labels: np.ndarray) -> dict[str, float]:
        """Interpolate labeled queries into D_u; returns what to log."""

    def true_labels(self, f0: Any, m0: Any, f1: Any, m1: Any) -> np.ndarray | None:
        """The true reward's labels of pairs of stored segments (the diagnostic), or None when it is off."""


class AugmentationPart:
    """One part of an augmentation; the hooks do nothing unless a part overrides them (see the module docstring).

    :param name: the part's name in :data:`PARTS` and in :attr:`Augmentation.parts`
    :param short: appended to a method's name when a switch sets the part against its augmentation (``sequel+crop``)
    :param default_tau: τ while the part is on (None: no opinion; the lowest default of the active parts wins)
    :param needs_margin: stored segments carry ``crop_window`` steps on each side while the part is on
    """

    name: str = "part"
    short: str = "part"
    default_tau: float | None = None
    needs_margin: bool = False

    def setup(self, host: AugmentationHost) -> None:
        """Called once the host's models exist (its spaces are known)."""

    def before_queries(self, host: AugmentationHost, session: Session) -> None:
        """Called before the session's queries are selected and asked."""

    def after_answers(self, host: AugmentationHost, session: Session) -> None:
        """Called once the session's answers are in D_l, before its reward training."""

    def crop(self, host: AugmentationHost) -> Crop | None:
        """The transformation of every training batch (None: the central window is used)."""
        return None

    def __repr__(self) -> str:
        return f"{type(self).__name__}()"


class LatentInterpolationPart(AugmentationPart):
    """SEQUEL (Algorithm 1): a VAE over segments, and interpolated queries in D_u judged by the reward model.

    With ``synthesis_judge="paper"`` the VAE is fitted before the queries and the new answers are interpolated
    before the reward training, judged by the model that has not seen them; with ``"trained"`` both run after the
    training (:attr:`~sb3_sequel.session.Session.deferred`), judged by the model that has. Synthesis is skipped while
    the VAE's reconstruction error is above ``vae_max_error``.
    """

    name = "latent_interpolation"
    short = "interp"
    default_tau = 0.9

    def setup(self, host: AugmentationHost) -> None:
        if host.vae is None:
            host.vae = host.build_vae()

    def before_queries(self, host: AugmentationHost, session: Session) -> None:
        data = host.vae_segments() if host.vae is not None else None
        session.notes[self.name] = {"vae_data": data, "ready": False}
        if data is not None and host.config.augmentation.synthesis_judge == "paper":  # Algorithm 1, line 8
            session.stats.update(host.fit_vae(*data))
            ready = session.stats["vae_reconstruction_error"] <= host.config.vae.vae_max_error
            session.notes[self.name]["ready"] = ready

    def after_answers(self, host: AugmentationHost, session: Session) -> None:
        notes = session.notes[self.name]
        answers = session.answers if session.answers is not None and len(session.answers) else None
        # what this session synthesized: nothing unless synthesis runs below
        host.synthesized.last_stats = {"synthesized_pairs": 0.0, "synthesized_per_query": 0.0, "zeta_reached": 0.0}
        session.stats["synthesis_skipped"] = 0.0
        if host.config.augmentation.synthesis_judge == "paper" and answers is not None:
            if notes["ready"]:  # Algorithm 1's order: judged by the model before it saw the labels
                session.stats.update(host.synthesize(answers.seg0, answers.seg1, answers.labels))
            else:  # the decoder cannot yet reproduce segments: its queries would be noise
                session.stats["synthesis_skipped"] = 1.0
        elif notes["vae_data"] is not None:
            data = notes["vae_data"]
            session.deferred.append(lambda: _fit_and_synthesize(host, data, answers))
        session.sources.append(host.synthesized)


def _fit_and_synthesize(host: AugmentationHost, data: tuple[Any, Any], answers: Any) -> dict[str, float]:
    """``synthesis_judge="trained"``: fine-tune the VAE, then interpolate the session's answers with the model that
    has just fitted them (they join D_u for the following sessions)."""
    out = host.fit_vae(*data)
    if answers is not None:
        if out["vae_reconstruction_error"] <= host.config.vae.vae_max_error:
            out.update(host.synthesize(answers.seg0, answers.seg1, answers.labels))
        else:  # the decoder cannot yet reproduce segments: its queries would be noise
            out["synthesis_skipped"] = 1.0
    return out


class PseudoLabelPart(AugmentationPart):
    """SURF (Eq. 3): an unlabeled pool of uniformly drawn pairs of recent segments, labeled by the model in training."""

    name = "pseudo_labels"
    short = "pl"
    default_tau = 0.99

    def after_answers(self, host: AugmentationHost, session: Session) -> None:
        from sb3_sequel.augment.pseudo_label import PseudoLabeler, uniform_pool

        pool, augmentation = session.pool, host.config.augmentation
        n_pairs = augmentation.unlabeled_ratio * session.n_queries
        unlabeled = uniform_pool(pool.features(), pool.mask, n_pairs, host.rng)
        truth = host.true_labels(unlabeled.f0, unlabeled.m0, unlabeled.f1, unlabeled.m1)
        tau = augmentation.effective_tau
        session.sources.append(PseudoLabeler(unlabeled, tau, host.segment_length, host.margin, true_labels=truth))


class TemporalCropPart(AugmentationPart):
    """SURF's temporal crop: every training pair is cut to a random window of [l − w, l + w] steps."""

    name = "temporal_crop"
    short = "crop"
    needs_margin = True

    def crop(self, host: AugmentationHost) -> Crop | None:
        from sb3_sequel.augment.temporal_crop import TemporalCrop

        return TemporalCrop(host.segment_length, host.margin, host.torch_generator)


#: The built-in parts, by name, in the order their hooks run.
PARTS: dict[str, AugmentationPart] = {
    part.name: part for part in (LatentInterpolationPart(), PseudoLabelPart(), TemporalCropPart())
}


@dataclass(frozen=True)
class Augmentation:
    """A named augmentation: what ``augmentation=<name>`` switches on.

    :param name: the value of the ``augmentation`` setting
    :param parts: names of built-in parts (:data:`PARTS`) and parts of its own (:class:`AugmentationPart` objects)
    :param method: its name in the CLI's ``--method``, ``run_info.json`` and the plots (None: ``name``)
    """

    name: str
    parts: tuple[str | AugmentationPart, ...] = ()
    method: str | None = None

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not self.name:
            raise ValueError(f"an augmentation needs a name, got {self.name!r}")
        for part in self.parts:
            if not (isinstance(part, AugmentationPart) or part in PARTS):
                raise ValueError(f"augmentation {self.name!r}: {part!r} is no part (built-in parts: {list(PARTS)})")
        # a built-in part given as its object is named, so that its switch applies to it
        named = tuple(p.name if isinstance(p, AugmentationPart) and PARTS.get(p.name) is p else p for p in self.parts)
        object.__setattr__(self, "parts", named)

    @property
    def method_name(self) -> str:
        return self.method or self.name

    def switches(self) -> dict[str, bool]:
        """Which built-in parts it switches on, by switch name."""
        names = {p for p in self.parts if isinstance(p, str)}
        return {switch: switch in names for switch in SWITCHES}


AUGMENTATIONS: dict[str, Augmentation] = {}


def register(augmentation: Augmentation, replace: bool = False) -> Augmentation:
    """Make ``augmentation`` available as ``augmentation=<its name>`` (and as ``--method <its method name>``).

    :param replace: allow replacing a registered one of the same name
    """
    if not isinstance(augmentation, Augmentation):
        raise ValueError(f"register takes an Augmentation, got {type(augmentation).__name__}")
    if not replace:
        if augmentation.name in AUGMENTATIONS:
            raise ValueError(f"an augmentation named {augmentation.name!r} is registered already")
        taken = {a.method_name: a.name for a in AUGMENTATIONS.values()}
        if augmentation.method_name in taken:
            raise ValueError(f"the method name {augmentation.method_name!r} is {taken[augmentation.method_name]!r}'s")
    AUGMENTATIONS[augmentation.name] = augmentation
    return augmentation


def unregister(name: str) -> None:
    """Remove a registered augmentation (a test's, say)."""
    AUGMENTATIONS.pop(name, None)


register(Augmentation("none", method="pref"))  # plain preference learning after Christiano et al.
register(Augmentation("surf", parts=("pseudo_labels", "temporal_crop")))
register(Augmentation("sequel", parts=("latent_interpolation",)))


def resolve_parts(config: AugmentationConfig) -> tuple[AugmentationPart, ...]:
    """The active parts of an augmentation config: its augmentation's, with the switches that are set applied."""
    entry = AUGMENTATIONS[config.augmentation]
    on = {switch: getattr(config, switch) for switch in SWITCHES}
    on = {switch: entry.switches()[switch] if value is None else bool(value) for switch, value in on.items()}
    built_in = [part for name, part in PARTS.items() if on.get(name, False)]
    return (*built_in, *(p for p in entry.parts if isinstance(p, AugmentationPart)))


def default_tau(parts: tuple[AugmentationPart, ...]) -> float:
    """τ of the paper for these parts: the lowest default among them (SEQUEL's 0.9), else :data:`DEFAULT_TAU`."""
    defaults = [p.default_tau for p in parts if p.default_tau is not None]
    return min(defaults) if defaults else DEFAULT_TAU


def method_of(settings: Mapping[str, Any]) -> str:
    """The method name of callback settings: the augmentation's, with ``+short``/``-short`` for each switch set
    against it (``sequel+crop``); an unregistered augmentation keeps its own name."""
    augmentation = settings.get("augmentation", "none")
    entry = AUGMENTATIONS.get(augmentation) if isinstance(augmentation, str) else None
    method = str(augmentation) if entry is None else entry.method_name
    defaults = dict.fromkeys(SWITCHES, False) if entry is None else entry.switches()
    for switch in SWITCHES:
        value = settings.get(switch)
        if value is not None and bool(value) != defaults[switch]:
            method += ("+" if value else "-") + PARTS[switch].short
    return method


class DerivedMapping(Mapping[str, Any]):
    """A read-only mapping computed from the registry each time it is read, so that it never falls behind it."""

    def __init__(self, build: Callable[[], dict[str, Any]]) -> None:
        self._build = build

    def __getitem__(self, key: str) -> Any:
        return self._build()[key]

    def __iter__(self) -> Iterator[str]:
        return iter(self._build())

    def __len__(self) -> int:
        return len(self._build())

    def __repr__(self) -> str:
        return repr(self._build())


#: method name → augmentation (the CLI's ``--method``; ``true`` has no preference loop at all)
METHODS: Mapping[str, str | None] = DerivedMapping(
    lambda: {**{a.method_name: a.name for a in AUGMENTATIONS.values()}, "true": None}
)
#: augmentation → method name
METHOD_OF_AUGMENTATION: Mapping[str, str] = DerivedMapping(lambda: {a.name: a.method_name for a in AUGMENTATIONS.values()})
