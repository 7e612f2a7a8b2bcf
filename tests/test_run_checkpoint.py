"""``RunCheckpoint``: the checkpoints of a run without a PreferenceCallback (the true-reward reference)."""

import json
import os

import gymnasium as gym
import pytest
import torch
from stable_baselines3 import PPO
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

from sb3_sequel import RunCheckpoint, zoo
from sb3_sequel.checkpoint import load_agent, read_manifest


def _venv():
    return DummyVecEnv([lambda: Monitor(gym.make("Pendulum-v1"))])


def _agent(venv):
    return PPO("MlpPolicy", venv, n_steps=256, batch_size=64, n_epochs=1, policy_kwargs=dict(net_arch=[16]), seed=0,
               device="cpu")  # fmt: skip


class _KillAt(BaseCallback):
    """Stops learn() at a timestep that is not a rollout end: the steps after the last checkpoint are lost."""

    def __init__(self, at):
        super().__init__()
        self.at = at

    def _on_step(self):
        return self.num_timesteps < self.at


def test_checkpoints_every_checkpoint_freq_timesteps_and_a_resumed_learn_runs_only_what_was_left(tmp_path):
    venv = VecNormalize(_venv())
    venv.seed(0)
    agent = _agent(venv)
    agent.learn(2048, callback=[RunCheckpoint(tmp_path, checkpoint_freq=512), _KillAt(1100)])
    manifest = read_manifest(str(tmp_path / "checkpoint"))
    # rollouts start at 0, 256, ..., 1024 (1280 never came): checkpoints at 512 and 1024, generation 1 the last
    assert (manifest["generation"], manifest["num_timesteps"], manifest["previous"]["num_timesteps"]) == (1, 1024, 512)
    assert sorted(manifest["files"]) == ["agent", "state", "vecnormalize"]
    saved = {k: v.clone() for k, v in agent.policy.state_dict().items()}  # the agent at 1100, not the checkpoint's

    resumed = load_agent(tmp_path, PPO, _venv(), device="cpu")
    assert resumed.num_timesteps == 1024
    # the statistics at 1024: the first reset's observation and 1,024 steps' (1e-4: VecNormalize's initial count)
    assert resumed.get_vec_normalize_env().obs_rms.count == pytest.approx(1025 + 1e-4)
    changed = [k for k, v in resumed.policy.state_dict().items() if not torch.equal(v, saved[k])]
    assert changed == []  # written after PPO trained on the rollout that ended at 1024: the weights of 1100
    counted = []

    class Count(BaseCallback):  # the rollout ends of the resumed learn()
        def _on_rollout_end(self):
            counted.append(self.model.num_timesteps)

        def _on_step(self):
            return True

    checkpoint = RunCheckpoint(tmp_path, checkpoint_freq=512, resume_from=tmp_path)
    resumed.learn(2048, callback=[checkpoint, Count()])  # learn() restarts the counter; the checkpoint puts it back
    assert checkpoint.restored_timesteps == 1024 and resumed.num_timesteps == 2048
    assert counted == [1280, 1536, 1792, 2048]  # only the 1,024 timesteps that were left
    manifest = read_manifest(str(tmp_path / "checkpoint"))
    assert (manifest["generation"], manifest["num_timesteps"]) == (2, 1536)  # none after the last rollout
    left = sorted(os.listdir(tmp_path / "checkpoint"))  # the two newest generations only
    assert left == ["agent-000001.zip", "agent-000002.zip", "manifest.json", "state-000001.pt", "state-000002.pt",
                    "vecnormalize-000001.pkl", "vecnormalize-000002.pkl"]  # fmt: skip


def test_a_fresh_learn_starts_its_own_clock_and_auto_finds_the_monitor_folder(tmp_path):
    venv = DummyVecEnv([lambda: Monitor(gym.make("Pendulum-v1"), str(tmp_path / "0"))])
    checkpoint = RunCheckpoint(checkpoint_freq=256)
    _agent(venv).learn(768, callback=checkpoint)
    assert checkpoint.save_path == str(tmp_path) and checkpoint.restored_timesteps is None
    manifest = json.loads((tmp_path / "checkpoint" / "manifest.json").read_text())
    assert (manifest["generation"], manifest["num_timesteps"]) == (1, 512)  # at the starts of rollouts 2 and 3
    assert "vecnormalize" not in manifest["files"]  # none to save


def test_a_fresh_run_refuses_a_folder_with_another_runs_checkpoint_and_a_learn_again_continues_its_own(tmp_path):
    first = RunCheckpoint(tmp_path, checkpoint_freq=256)
    agent = _agent(_venv())
    agent.learn(768, callback=first)
    before = (tmp_path / "checkpoint" / "manifest.json").read_bytes()
    with pytest.raises(ValueError, match=r"already holds the checkpoint of a run \(at 512 timesteps\): continue it"):
        _agent(_venv()).learn(768, callback=RunCheckpoint(tmp_path, checkpoint_freq=256))
    assert (tmp_path / "checkpoint" / "manifest.json").read_bytes() == before  # before: rotated away in two writes
    agent.learn(512, callback=first, reset_num_timesteps=False)  # the same callback goes on with its own
    assert read_manifest(str(tmp_path / "checkpoint"))["num_timesteps"] == 1024


@pytest.mark.parametrize("freq", [0, -5, 2.5, "20000", True])
def test_checkpoint_freq_must_be_a_positive_integer(freq):
    with pytest.raises(ValueError, match=f"checkpoint_freq must be a positive integer \\(timesteps\\), got {freq!r}"):
        RunCheckpoint("runs/x", checkpoint_freq=freq)


def test_auto_without_a_monitor_file_writes_into_the_sb3_logger_s_folder(tmp_path, monkeypatch):
    monkeypatch.setenv("SB3_LOGDIR", str(tmp_path / "sb3"))  # where SB3's logger puts a run without tensorboard
    venv = DummyVecEnv([lambda: gym.make("Pendulum-v1")])  # no Monitor file
    checkpoint = RunCheckpoint(checkpoint_freq=256)
    agent = _agent(venv)
    agent.learn(512, callback=checkpoint)
    assert checkpoint.save_path == agent.logger.get_dir() == str(tmp_path / "sb3")
    assert read_manifest(str(tmp_path / "sb3" / "checkpoint"))["num_timesteps"] == 256


def test_the_yaml_entry_is_checked():
    entry = {"policy": "MlpPolicy", "callback": [{"sb3_sequel.RunCheckpoint": {"checkpoint_frq": 100}}]}
    with pytest.raises(zoo.PreferenceConfigError, match="has no setting 'checkpoint_frq' \\(did you mean 'checkpoint_freq'"):
        zoo.resolve_hyperparams(entry)
    both = {"policy": "MlpPolicy", "vec_env_wrapper": "sb3_sequel.PreferenceRewardWrapper",
            "callback": ["sb3_sequel.RunCheckpoint", "sb3_sequel.PreferenceCallback"]}  # fmt: skip
    with pytest.raises(zoo.PreferenceConfigError, match="RunCheckpoint beside a PreferenceCallback, which checkpoints"):
        zoo.resolve_hyperparams(both)
    twice = {"policy": "MlpPolicy", "callback": ["sb3_sequel.RunCheckpoint", "sb3_sequel.RunCheckpoint"]}
    with pytest.raises(zoo.PreferenceConfigError, match="lists sb3_sequel.RunCheckpoint 2 times"):
        zoo.resolve_hyperparams(twice)
    alone = zoo.resolve_hyperparams({"callback": "sb3_sequel.RunCheckpoint"})
    assert alone["callback"] == ["sb3_sequel.RunCheckpoint"]
