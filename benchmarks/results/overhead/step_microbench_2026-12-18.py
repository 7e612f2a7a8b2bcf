"""Per-step cost of the wrapper on Hopper-v5, one env, outside PPO (2026-12-18): plain DummyVecEnv, the wrapper paying a
3 x 3x64 reward snapshot, and with segment recording; then the snapshot's forward alone and a cProfile of 3,000 steps.

Run with the code to measure on the path: ``PYTHONPATH=<checkout> python step_microbench_2026-12-18.py`` (the README
gives the figures for HEAD and for a snapshot of ecf8b74).
"""

import cProfile
import pstats
import time

import gymnasium as gym
import numpy as np
import torch
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import DummyVecEnv

from sb3_sequel import PreferenceRewardWrapper, RewardModel
from sb3_sequel.segments import SegmentBuffer, SegmentRecorder

N = 8000


def bench(venv, tag):
    venv.reset()
    actions = np.random.default_rng(0).uniform(-1, 1, (N, 1, 3)).astype(np.float32)
    start = time.perf_counter()
    for i in range(N):
        venv.step(actions[i])
    print(f"{tag}: {(time.perf_counter() - start) / N * 1e6:.1f} us/step")


def main():
    torch.set_num_threads(1)
    bench(DummyVecEnv([lambda: Monitor(gym.make("Hopper-v5"))]), "plain")
    wrapper = PreferenceRewardWrapper(DummyVecEnv([lambda: Monitor(gym.make("Hopper-v5"))]))
    model = RewardModel(wrapper.flattener.obs_dim, wrapper.flattener.act_dim, n_members=3, hidden_sizes=(64, 64, 64))
    wrapper.set_reward_model(model)
    bench(wrapper, "wrapper+snapshot")
    wrapper.recorder = SegmentRecorder(1, SegmentBuffer(1000, 50, wrapper.flattener.obs_dim, wrapper.flattener.act_dim))
    bench(wrapper, "wrapper+snapshot+recorder")
    x, snapshot = np.zeros((1, wrapper.flattener.input_dim), np.float32), model.snapshot
    start = time.perf_counter()
    for _ in range(N):
        snapshot.member_rewards(x)
    print(f"snapshot.member_rewards: {(time.perf_counter() - start) / N * 1e6:.1f} us")
    profile = cProfile.Profile()
    wrapper.reset()
    profile.enable()
    for _ in range(3000):
        wrapper.step(np.zeros((1, 3), np.float32))
    profile.disable()
    pstats.Stats(profile).sort_stats("tottime").print_stats(16)


if __name__ == "__main__":
    main()
