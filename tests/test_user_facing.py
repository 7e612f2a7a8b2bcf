"""What a user sees around the loop: TensorBoard gets every session at its own step, enjoy reports the true
return, runs saved where a user looks."""

import os
import re
import subprocess
import sys

import gymnasium as gym
import pytest
from stable_baselines3 import PPO
from stable_baselines3.common.vec_env import DummyVecEnv

from sb3_sequel import PreferenceCallback, PreferenceRewardWrapper

SMALL = dict(hidden_sizes=(16,), eval_queries=20, segment_length=10, min_segments=4, max_reward_steps=5, verbose=0)


def _scalars(folder, tag):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    (run,) = [os.path.join(folder, d) for d in os.listdir(folder)]
    events = EventAccumulator(run)
    events.Reload()
    return [(e.step, e.value) for e in events.Scalars(tag)]


@pytest.mark.parametrize("background", [True, False])
def test_tensorboard_gets_every_session_at_its_own_timestep_the_last_one_too(background, tmp_path):
    env = PreferenceRewardWrapper(DummyVecEnv([lambda: gym.make("CartPole-v1")]))
    model = PPO("MlpPolicy", env, n_steps=512, batch_size=64, seed=0, tensorboard_log=str(tmp_path / "tb"),
                policy_kwargs=dict(net_arch=[16]))  # fmt: skip
    cb = PreferenceCallback(augmentation="none", max_feedback=100, queries_per_session=20, feedback_freq=1024,
                            background_training=background, save_path=tmp_path / "run", **SMALL)  # fmt: skip
    model.learn(5120, callback=cb)
    assert len(cb.history) == 5
    labels = _scalars(tmp_path / "tb", "preference/labels_used")
    assert labels == [(int(h["timesteps"]), float(h["labels_used"])) for h in cb.history]
    assert [v for _, v in labels] == [20.0, 40.0, 60.0, 80.0, 100.0]
