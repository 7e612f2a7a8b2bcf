"""The settings of a run as frozen, checked groups, and the callback's keyword arguments that map onto them."""

import dataclasses
import functools
import inspect

import pytest

from sb3_sequel import PreferenceCallback, zoo
from sb3_sequel.config import GROUP_OF, NOT_SETTINGS, PreferenceConfig, check_settings


def test_the_config_has_every_callback_setting_with_the_callback_default():
    parameters = inspect.signature(PreferenceCallback).parameters
    defaults = {k: p.default for k, p in parameters.items() if k not in NOT_SETTINGS}
    flat = PreferenceConfig().to_dict()
    assert flat == {k: list(v) if isinstance(v, tuple) else v for k, v in defaults.items()}
    assert set(GROUP_OF) == set(defaults)


def test_flat_settings_round_trip_and_resolve_in_their_groups():
    config = PreferenceConfig.from_flat(augmentation="surf", hidden_sizes=[64.0, "32"], max_feedback=100, save_path=None)
    assert PreferenceConfig.from_flat(**config.to_dict()) == config
    assert config.reward.hidden_sizes == (64, 32) and config.schedule.max_feedback == 100
    assert config.augmentation.tau is None and config.augmentation.effective_tau == 0.99
    assert config.stored_length == 50 + 2 * 5 and config.stored_margin == 5
    sequel = config.replace(augmentation="sequel")
    assert (sequel.augmentation.effective_tau, sequel.stored_margin) == (0.9, 0)
    assert config.augmentation.augmentation == "surf"  # replace made a copy
    with pytest.raises(dataclasses.FrozenInstanceError):
        config.schedule.max_feedback = 5  # type: ignore[misc]


@pytest.mark.parametrize(
    ("flat", "message"),
    [
        ({"lambda_u": -0.5}, r"^lambda_u must be in \[0.0, inf\), got -0.5"),
        ({"crop_window": 60}, r"^crop_window must be in \[0, 49\], got 60"),
        ({"max_feedback": 10}, r"^max_feedback \(10\) must be at least queries_per_session \(50\)"),
        ({"background_lag": 30_000}, r"^background_lag must be in \[0, 20000\], got 30000"),
        ({"hidden_sizes": []}, r"^hidden_sizes must be a non-empty list of positive widths, got \[\]"),
        ({"reward_input_scaling": "false"}, r"^reward_input_scaling must be True or False, got 'false'"),
        ({"vae_stop_error": 0}, r"^vae_stop_error must be in \(0.0, inf\), got 0"),
        ({"vae_stop_error": float("inf")}, r"^vae_stop_error must be a finite number, got inf"),
    ],
)
def test_a_wrong_value_is_named_by_the_config_and_by_the_callback(flat, message):
    with pytest.raises(ValueError, match=message):
        PreferenceConfig.from_flat(**flat)
    with pytest.raises(ValueError, match=message):
        PreferenceCallback(**flat)
    with pytest.raises(TypeError, match="'tua' is no setting"):
        PreferenceConfig.from_flat(tua=0.9)


def test_assigning_a_setting_of_the_callback_replaces_its_config_with_a_checked_copy():
    cb = PreferenceCallback(augmentation="sequel", save_path=None, verbose=0)
    first = cb.config
    cb.vae_max_error = 0.25
    assert cb.config is not first and cb.config.vae.vae_max_error == 0.25 == cb.vae_max_error
    with pytest.raises(ValueError, match="queries_per_session"):
        cb.queries_per_session = 5000  # above max_feedback: refused, the config stays as it was
    assert cb.config.schedule.queries_per_session == 50
    assert cb.tau == 0.9 and cb.crop_window == 0  # resolved, as the callback uses them
    cb.tau = 0.8
    assert cb.tau == 0.8 and cb.config.to_dict()["tau"] == 0.8


def test_check_settings_covers_teacher_and_resume_from(tmp_path):
    assert check_settings({"teacher": "mistake", "tau": 0.95}).augmentation.tau == 0.95
    with pytest.raises(ValueError, match="preset must be one of"):
        check_settings({"teacher": "grumpy"})
    with pytest.raises(ValueError, match="holds no checkpoint"):
        check_settings({"resume_from": str(tmp_path)})


def test_zoo_checks_entries_without_building_a_callback(monkeypatch):
    @functools.wraps(PreferenceCallback.__init__)  # the same signature: the key checks still read it
    def refuse(self, *args, **kwargs):
        raise AssertionError("a callback was built to check settings")

    monkeypatch.setattr(PreferenceCallback, "__init__", refuse)
    entry = {
        "policy": "MlpPolicy",
        "vec_env_wrapper": "sb3_sequel.PreferenceRewardWrapper",
        "callback": [{"sb3_sequel.PreferenceCallback": {"augmentation": "sequel", "teacher": "noisy"}}],
    }
    resolved = zoo.resolve_hyperparams(entry, seed=3, env_id="Pendulum-v1")
    assert zoo.preference_settings(resolved)["seed"] == 3
    with pytest.raises(zoo.PreferenceConfigError, match="tau must be in"):
        zoo.resolve_hyperparams({**entry, "preference": {"tau": 2.0}})

    class Trial:
        def suggest_categorical(self, name, choices):
            return choices[0]

        def suggest_float(self, name, low, high, log=False):
            return low

    assert set(zoo.suggest_preference_params(Trial(), {"augmentation": "sequel"})) == {
        "queries_per_session",
        "tau",
        "lambda_u",
        "delta",
    }


def test_the_reward_ensemble_is_sized_by_its_profile_and_auto_follows_the_device(monkeypatch):
    import torch

    import sb3_sequel.config as config_module

    cpu = PreferenceConfig.from_flat()
    assert cpu.reward.hidden_sizes is None and cpu.reward.reward_profile == "auto"  # held as given
    assert tuple(cpu.reward_sizes) == ("cpu", (64, 64, 64), 64, 50)
    surf = PreferenceConfig.from_flat(reward_profile="surf")
    assert tuple(surf.reward_sizes) == ("surf", (256, 256, 256), 128, 100)
    # a size given explicitly wins over the profile's, the others stay the profile's
    mixed = PreferenceConfig.from_flat(reward_profile="surf", hidden_sizes=[32, 32], max_reward_steps=7)
    assert tuple(mixed.reward_sizes) == ("surf", (32, 32), 128, 7)
    # "auto" on a GPU is SURF's ensemble (the device check itself is what a CUDA machine would answer)
    monkeypatch.setattr(config_module, "resolve_device", lambda device: torch.device("cuda", 0))
    assert PreferenceConfig.from_flat().reward.sizes_for("cuda").profile == "surf"
    monkeypatch.undo()
    # the callback builds its reward model with the sizes in use, and reports them as its settings
    cb = PreferenceCallback(save_path=None, verbose=0)
    assert (cb.hidden_sizes, cb.reward_batch_size, cb.max_reward_steps) == ((64, 64, 64), 64, 50)
    cb.learner.build(3, 2)
    assert (cb.learner.reward_model.hidden_sizes, cb.learner.reward_model.batch_size) == ((64, 64, 64), 64)
    with pytest.raises(ValueError, match=r"reward_profile must be one of \['auto', 'surf', 'cpu'\], got 'big'"):
        PreferenceCallback(reward_profile="big", save_path=None)


def test_disagreement_selection_with_one_member_is_refused_naming_both_settings():
    with pytest.raises(ValueError, match=r"selection='disagreement' .* needs n_members of 2 or more, got n_members=1"):
        PreferenceConfig.from_flat(n_members=1)
    for selection in ("entropy", "uniform"):  # a single member can still rank by its own uncertainty, or not at all
        assert PreferenceConfig.from_flat(n_members=1, selection=selection).reward.n_members == 1
