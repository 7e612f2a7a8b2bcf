"""Per-step cost of the wrapper on Hopper-v5, one env, outside PPO (2026-12-20): plain DummyVecEnv; the wrapper
paying a 3 x 3x64 reward snapshot step by step; the same keeping the steps for the rollout's end
(``begin_rollout``/``end_rollout``, 2,048 steps a rollout, its batch forward included); each with segment
recording. Interleaved, ``ROUNDS`` rounds, the median of each.

Run with the code to measure on the path: ``PYTHONPATH=<checkout> python step_microbench_2026-12-20.py``.
"""

import statistics
import time

import gymnasium as gym
import numpy as np
import torch
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import DummyVecEnv

from sb3_sequel import PreferenceRewardWrapper, RewardModel
from sb3_sequel.segments import SegmentBuffer, SegmentRecorder

N, ROLLOUT, ROUNDS = 8192, 2048, 5


def make(mode):
    venv = DummyVecEnv([lambda: Monitor(gym.make("Hopper-v5"))])
    if mode == "plain":
        return venv
    wrapper = PreferenceRewardWrapper(venv)
    fl = wrapper.flattener
    wrapper.publish(RewardModel(fl.obs_dim, fl.act_dim, n_members=3, hidden_sizes=(64, 64, 64)))
    if mode.endswith("recording"):
        wrapper.recorder = SegmentRecorder(1, SegmentBuffer(1000, 50, fl.obs_dim, fl.act_dim))
    return wrapper


def bench(venv, per_rollout):
    venv.reset()
    actions = np.random.default_rng(0).uniform(-1, 1, (N, 1, 3)).astype(np.float32)
    start = time.perf_counter()
    for i in range(N):
        if per_rollout and i % ROLLOUT == 0:
            venv.begin_rollout(ROLLOUT)
        venv.step(actions[i])
        if per_rollout and i % ROLLOUT == ROLLOUT - 1:
            venv.end_rollout()
    return (time.perf_counter() - start) / N * 1e6


def main():
    torch.set_num_threads(1)
    modes = {"plain": ("plain", False), "wrapper, step by step": ("wrapper", False),
             "wrapper, per rollout": ("wrapper", True),
             "wrapper + recording, step by step": ("wrapper recording", False),
             "wrapper + recording, per rollout": ("wrapper recording", True)}  # fmt: skip
    envs = {tag: make(mode) for tag, (mode, _) in modes.items()}
    times = {tag: [] for tag in modes}
    for _ in range(ROUNDS):
        for tag, (_, per_rollout) in modes.items():
            times[tag].append(bench(envs[tag], per_rollout))
    plain = statistics.median(times["plain"])
    for tag, values in times.items():
        median = statistics.median(values)
        print(f"{tag}: {median:.1f} us/step (+{median - plain:.1f}); rounds " + " / ".join(f"{v:.0f}" for v in values))


if __name__ == "__main__":
    main()
