"""The augmentation registry: the built-in methods are entries of it, and a new one is one line."""

import gymnasium as gym
import numpy as np
import pytest
from stable_baselines3 import PPO
from stable_baselines3.common.vec_env import DummyVecEnv

from sb3_sequel import PreferenceCallback, PreferenceRewardWrapper, cli, zoo
from sb3_sequel.augment.registry import AUGMENTATIONS, PARTS, Augmentation, AugmentationPart, register, unregister
from sb3_sequel.trainer import PairTensors


class SwappedAnswers(AugmentationPart):
    """Each answered query once more with its sides swapped and its label flipped, as an unlabeled source."""

    name = "swapped_answers"
    short = "swap"

    def after_answers(self, host, session):
        a = session.answers
        pairs = PairTensors.from_numpy(a.seg1.features(), a.seg1.mask, a.seg0.features(), a.seg0.mask, 1 - a.labels)
        session.sources.append(_Swapped(pairs))


class _Swapped:
    name = "swapped_answers"

    def __init__(self, pairs):
        self.pairs, self.batches = pairs, 0

    def batch(self, model, batch_size):
        self.batches += 1
        return self.pairs.gather(model.member_indices(len(self.pairs), batch_size))

    def stats(self):
        return {"swapped_pairs": float(len(self.pairs)), "swapped_batches": float(self.batches)}


@pytest.fixture
def swap():
    entry = register(Augmentation("swap", parts=("temporal_crop", SwappedAnswers())))  # the one line
    yield entry
    unregister("swap")


def test_the_built_in_methods_are_registry_entries():
    assert list(AUGMENTATIONS) == ["none", "surf", "sequel"]
    assert dict(cli.METHODS) == {"pref": "none", "surf": "surf", "sequel": "sequel", "true": None}
    assert dict(zoo.METHOD_OF_AUGMENTATION) == {"none": "pref", "surf": "surf", "sequel": "sequel"}
    with pytest.raises(ValueError, match="registered already"):
        register(Augmentation("surf"))
    with pytest.raises(ValueError, match="is no part"):
        Augmentation("typo", parts=("pseudo_label",))
    assert Augmentation("crop", parts=(PARTS["temporal_crop"],)).parts == ("temporal_crop",)  # its switch applies


def test_a_registered_augmentation_trains_with_its_own_part(swap, tmp_path):
    assert cli.METHODS["swap"] == "swap" and zoo.METHOD_OF_AUGMENTATION["swap"] == "swap"
    entry = {"callback": [{"sb3_sequel.PreferenceCallback": {"augmentation": "swap", "temporal_crop": False}}]}
    assert zoo.method_of(entry) == "swap-crop"
    env = PreferenceRewardWrapper(DummyVecEnv([lambda: gym.make("Pendulum-v1")]))
    model = PPO("MlpPolicy", env, n_steps=256, batch_size=64, n_epochs=1, seed=0, policy_kwargs=dict(net_arch=[16]))
    cb = PreferenceCallback(
        augmentation="swap", max_feedback=20, queries_per_session=10, feedback_freq=256, segment_length=20,
        crop_window=3, hidden_sizes=(16,), eval_queries=20, min_segments=5, max_reward_steps=10,
        background_training=False, save_path=tmp_path, verbose=0,
    )  # fmt: skip
    assert cb.use_temporal_crop and not cb.use_pseudo_labels and cb.stored_length == 26 and cb.tau == 0.99
    model.learn(512, callback=cb)
    assert [int(h["labels_used"]) for h in cb.history] == [10, 20]
    for h in cb.history:  # every gradient step drew a batch of the swapped answers
        assert h["swapped_batches"] == h["reward_steps"] and h["swapped_pairs"] == h["labels_answered"]
    assert cb.dataset.segments(0).obs.shape[1] == 26  # stored with the crop margin its temporal_crop part needs
    assert np.isfinite(cb.history[-1]["loss_unlabeled"])


def test_method_names_say_which_switches_are_set_against_the_augmentation():
    from sb3_sequel.augment.registry import method_of

    assert method_of({}) == "pref"  # augmentation "none" by default
    assert method_of({"augmentation": "sequel", "temporal_crop": True}) == "sequel+crop"
    assert method_of({"augmentation": "surf", "temporal_crop": False, "pseudo_labels": None}) == "surf-crop"
    assert method_of({"augmentation": "surf", "temporal_crop": True}) == "surf"  # set as the augmentation sets it
    assert method_of({"augmentation": "none", "pseudo_labels": 1, "latent_interpolation": 0}) == "pref+pl"
    # an augmentation nobody registered keeps its name, and every switch it is given shows
    assert method_of({"augmentation": "mine", "temporal_crop": True, "pseudo_labels": False}) == "mine+crop"
    assert method_of({"augmentation": 3}) == "3"


def test_registering_needs_an_augmentation_with_a_name_and_a_free_method_name():
    for bad in ("", None):
        with pytest.raises(ValueError, match=rf"^an augmentation needs a name, got {bad!r}$"):
            Augmentation(bad)
    with pytest.raises(ValueError, match=r"^register takes an Augmentation, got str$"):
        register("surf")
    with pytest.raises(ValueError, match=r"^the method name 'surf' is 'surf''s$"):
        register(Augmentation("surf2", method="surf"))
    unregister("never-registered")  # nothing to remove is fine
    assert list(AUGMENTATIONS) == ["none", "surf", "sequel"]


def test_unregister_removes_exactly_the_named_augmentation():
    register(Augmentation("temporary", method="temp"))
    assert "temporary" in AUGMENTATIONS and cli.METHODS["temp"] == "temporary"
    unregister("temporary")
    assert list(AUGMENTATIONS) == ["none", "surf", "sequel"] and "temp" not in cli.METHODS


class _Host:
    """What LatentInterpolationPart asks of its host, recorded: a VAE whose fit reports ``error``."""

    def __init__(self, judge, error, vae=True):
        from sb3_sequel.config import PreferenceConfig

        self.config = PreferenceConfig.from_flat(augmentation="sequel", synthesis_judge=judge, vae_max_error=0.25)
        self.vae, self.error, self.calls = (object() if vae else None), error, []
        self.synthesized = type("Pool", (), {"last_stats": None})()

    def vae_segments(self):
        return ("train", "heldout")

    def fit_vae(self, *data):
        self.calls.append(("fit", data))
        return {"vae_reconstruction_error": self.error}

    def synthesize(self, seg0, seg1, labels):
        self.calls.append(("synthesize", len(labels)))
        return {"synthesized_pairs": 3.0}


def _session(n_answers):
    from sb3_sequel.session import Answers, Session

    session = Session(0, 0, 0.0, None, 5)
    labels = np.zeros(n_answers, np.float32)
    session.answers = Answers(np.zeros((n_answers, 1)), np.zeros((n_answers, 1)), labels)
    return session


@pytest.mark.parametrize(("error", "synthesized"), [(0.25, True), (0.2500001, False)])
def test_the_paper_judge_fits_before_the_queries_and_synthesizes_up_to_the_error_bound(error, synthesized):
    part, host, session = PARTS["latent_interpolation"], _Host("paper", error), _session(4)
    part.before_queries(host, session)
    assert host.calls == [("fit", ("train", "heldout"))] and session.notes["latent_interpolation"]["ready"] is synthesized
    part.after_answers(host, session)
    assert (("synthesize", 4) in host.calls) is synthesized and session.deferred == []
    assert session.stats["synthesis_skipped"] == (0.0 if synthesized else 1.0) and host.synthesized in session.sources
    assert host.synthesized.last_stats == {"synthesized_pairs": 0.0, "synthesized_per_query": 0.0, "zeta_reached": 0.0}


@pytest.mark.parametrize(("error", "synthesized"), [(0.25, True), (0.2500001, False)])
def test_the_trained_judge_defers_fit_and_synthesis_until_after_the_training(error, synthesized):
    part, host, session = PARTS["latent_interpolation"], _Host("trained", error), _session(4)
    part.before_queries(host, session)
    assert host.calls == [] and session.notes["latent_interpolation"] == {"vae_data": ("train", "heldout"), "ready": False}
    part.after_answers(host, session)
    assert host.calls == [] and len(session.deferred) == 1
    out = session.deferred[0]()
    assert host.calls[0] == ("fit", ("train", "heldout")) and (("synthesize", 4) in host.calls) is synthesized
    assert out.get("synthesis_skipped", 0.0) == (0.0 if synthesized else 1.0)


def test_without_answers_or_a_vae_nothing_is_synthesized():
    part = PARTS["latent_interpolation"]
    host, session = _Host("paper", 0.1), _session(0)  # every query skipped
    part.before_queries(host, session)
    part.after_answers(host, session)
    assert ("synthesize", 0) not in host.calls and session.stats["synthesis_skipped"] == 0.0
    out = session.deferred[0]()  # the VAE is still fitted on the new segments
    assert "synthesis_skipped" not in out and [c[0] for c in host.calls] == ["fit", "fit"]
    host, session = _Host("trained", 0.1, vae=False), _session(3)
    part.before_queries(host, session)
    part.after_answers(host, session)
    assert session.notes["latent_interpolation"]["vae_data"] is None and session.deferred == [] and host.calls == []
