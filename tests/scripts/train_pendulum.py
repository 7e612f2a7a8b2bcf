"""A small real training run used by the kill-and-resume test: `python train_pendulum.py RUN_DIR TOTAL [--resume]`."""

import sys

import gymnasium as gym
import torch
from stable_baselines3 import PPO
from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

from sb3_sequel import PreferenceCallback, PreferenceRewardWrapper
from sb3_sequel.checkpoint import load_agent

torch.set_num_threads(1)
run_dir, total = sys.argv[1], int(sys.argv[2])
venv = PreferenceRewardWrapper(DummyVecEnv([lambda: gym.make("Pendulum-v1")]))
if "--resume" in sys.argv:
    callback = PreferenceCallback.load(run_dir)
    model = load_agent(run_dir, PPO, venv)
    model.learn(total - model.num_timesteps, callback=callback, reset_num_timesteps=False)
else:
    model = PPO(
        "MlpPolicy",
        VecNormalize(venv, norm_reward=False),
        n_steps=256,
        batch_size=64,
        seed=0,
        policy_kwargs=dict(net_arch=[16]),
    )
    callback = PreferenceCallback(
        "mistake",
        max_feedback=120,
        queries_per_session=20,
        feedback_freq=512,
        segment_length=20,
        hidden_sizes=[16],
        eval_queries=50,
        holdout_fraction=0.25,
        min_segments=5,
        save_path=run_dir,
        seed=0,
        augmentation="sequel",
        vae_max_steps=5,
        max_reward_steps=5,
    )
    model.learn(total, callback=callback)
print("done", flush=True)
