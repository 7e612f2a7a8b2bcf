"""Where ``sb3-sequel train`` takes hyperparameters from: our YAML, RL Zoo's tuned entries, or SB3's defaults."""

import gymnasium as gym
import pytest
import yaml

from sb3_sequel import cli, hyperparams

OURS = cli.our_conf_file("ppo")


def test_our_entry_comes_first():
    source = hyperparams.find("Hopper-v5", "ppo", OURS)
    assert source.kind == "sb3-sequel" and source.file == OURS and source.key == "Hopper-v5"
    assert source.entry["gamma"] == 0.999  # RL Zoo's tuned Hopper, as our file says


def test_rl_zoo_tuned_entry_for_an_env_we_do_not_list():
    source = hyperparams.find("CartPole-v1", "ppo", OURS)
    assert source.kind == "rl-zoo" and source.key == "CartPole-v1"
    assert source.file.endswith("rl_zoo3/hyperparams/ppo.yml")
    assert (source.entry["n_envs"], source.entry["gamma"], source.entry["learning_rate"]) == (8, 0.98, "lin_0.001")


def test_another_version_of_the_same_task_is_used_and_said():
    assert hyperparams.same_task_key("InvertedDoublePendulum-v5", ["InvertedDoublePendulum-v2", "Hopper-v4"]) == (
        "InvertedDoublePendulum-v2"
    )
    assert hyperparams.same_task_key("Hopper-v5", ["Hopper-v1", "Hopper-v4", "HopperBulletEnv-v0"]) == "Hopper-v4"
    assert hyperparams.same_task_key("Pendulum", ["Pendulum-v1"]) is None
    source = hyperparams.find("InvertedDoublePendulum-v5", "ppo", OURS)
    assert source.kind == "rl-zoo" and source.key == "InvertedDoublePendulum-v2"
    assert "another version than InvertedDoublePendulum-v5" in source.describe("InvertedDoublePendulum-v5")


def test_an_empty_entry_in_our_file_is_named(tmp_path):
    ours = tmp_path / "ppo.yml"
    ours.write_text("Hopper-v5:\n")  # before: a bare TypeError from dict(None)
    with pytest.raises(ValueError, match=r"the entry 'Hopper-v5' must be a mapping of hyperparameters .* got None"):
        hyperparams.find("Hopper-v5", "ppo", str(ours))


def test_sb3_defaults_when_rl_zoo_has_no_entry():
    source = hyperparams.find("MountainCarContinuous-v0-nonexistent", "ppo", OURS)
    assert source.kind == "sb3-defaults" and source.key == "default"
    assert source.entry == {"n_timesteps": 1e6, "policy": "MlpPolicy"}
    assert hyperparams.find("Hopper-v5", "no-such-algo", None) is None


def test_preference_part_is_added_around_what_rl_zoo_had():
    block = hyperparams.read_yaml(OURS)[hyperparams.PREFERENCE_BLOCK]
    entry = {"policy": "MlpPolicy", "vec_env_wrapper": "their.Wrapper", "callback": [{"their.Callback": {"a": 1}}]}
    out = hyperparams.add_preference(entry, block, "Pendulum-v1")
    assert out["vec_env_wrapper"] == [hyperparams.WRAPPER, "their.Wrapper"]
    assert out["callback"][0] == {"their.Callback": {"a": 1}}
    assert out["callback"][1] == {hyperparams.CALLBACK: block}
    assert entry["vec_env_wrapper"] == "their.Wrapper"  # the input is not changed
    # ARS ranks its candidates by a Monitor's returns: a VecMonitor over our wrapper records the learned reward's
    ars = hyperparams.add_preference(entry, block, "Pendulum-v1", "ars")
    assert ars["vec_env_wrapper"] == [hyperparams.WRAPPER, hyperparams.VEC_MONITOR, "their.Wrapper"]


def test_short_episodes_get_half_an_episode_and_dict_observations_a_multi_input_policy():
    import gymnasium_robotics  # noqa: F401  (registers FetchReach)

    out = hyperparams.add_preference({"policy": "MlpPolicy"}, {"segment_length": 50}, "FetchReach-v4")
    assert gym.spec("FetchReach-v4").max_episode_steps == 50
    assert out["callback"][-1][hyperparams.CALLBACK]["segment_length"] == 25
    assert out["policy"] == "MultiInputPolicy"
    out = hyperparams.add_preference({"policy": "MlpPolicy"}, {"segment_length": 50}, "Pendulum-v1")
    assert out["callback"][-1][hyperparams.CALLBACK]["segment_length"] == 50 and out["policy"] == "MlpPolicy"


def test_written_entry_is_what_rl_zoo_reads(tmp_path):
    source = hyperparams.find("CartPole-v1", "ppo", OURS)
    path = hyperparams.write_entry(tmp_path / "ppo-CartPole-v1.yml", "CartPole-v1", source.entry, source)
    with open(path) as f:
        assert yaml.safe_load(f) == {"CartPole-v1": source.entry}


@pytest.mark.parametrize("bad", ["[1, 2]", "just text"])
def test_a_file_that_is_not_a_mapping_is_refused(tmp_path, bad):
    path = tmp_path / "bad.yml"
    path.write_text(bad)
    with pytest.raises(ValueError, match="must map env ids to settings"):
        hyperparams.read_yaml(path)
