"""SAC from preferences on a small env in 20k steps: Pendulum-v1, a session every 2,000 steps, 200 labels.

    python examples/sac_pendulum.py --seeds 0 1 2 --out benchmarks/results/sac_pendulum

Off-policy agents need three things from the preference loop that PPO does not: sessions counted in steps that fit
a short run (RL Zoo's SAC entry for Pendulum trains for 20,000 steps; the paper's session every 20,000 steps would be
one session), the replay buffer relabelled with each new reward model (``relabel_buffer=True``, the default, as
PEBBLE does: old transitions must not train the critic on an outdated reward), and a first session early, before
the critic has learned from a reward of zeros. Each run here is paired with true-reward SAC of the same seed.
"""

from __future__ import annotations

import argparse
import csv
import os
import sys

import gymnasium as gym
import numpy as np
import torch
from stable_baselines3 import SAC
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import DummyVecEnv

from sb3_sequel import PreferenceCallback, PreferenceRewardWrapper

#: the preference settings for a 20k-step off-policy run (the rest are the callback's defaults)
PREFERENCE = dict(feedback_freq=2_000, queries_per_session=20, max_feedback=200, segment_length=25, min_segments=10,
                  eval_queries=200, relabel_buffer=True)  # fmt: skip


def run(seed: int, preferences: bool, timesteps: int = 20_000, save_path: str | None = None) -> float:
    """Train SAC (RL Zoo's Pendulum-v1 settings: learning rate 1e-3) and return the true return of its last 10
    training episodes."""
    env = DummyVecEnv([lambda: Monitor(gym.make("Pendulum-v1"))])
    env.seed(seed)
    callback = None
    if preferences:
        env = PreferenceRewardWrapper(env)
        callback = PreferenceCallback(seed=seed, save_path=save_path, verbose=0, **PREFERENCE)
    model = SAC("MlpPolicy", env, learning_rate=1e-3, seed=seed, verbose=0)
    model.learn(timesteps, callback=callback)
    monitor = env.venv.envs[0] if preferences else env.envs[0]
    returns = monitor.get_episode_rewards()  # Monitor sits below the wrapper: the true reward
    return float(np.mean(returns[-10:]))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--timesteps", type=int, default=20_000)
    parser.add_argument("--out", default=None, help="folder for sac_pendulum.csv (default: print only)")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)  # small networks: a second thread only waits
    rows = []
    for seed in args.seeds:
        for arm in ("true", "pref"):
            save = None if args.out is None else os.path.join(args.out, "runs", f"{arm}_seed{seed}")
            final = run(seed, arm == "pref", args.timesteps, save)
            rows.append({"seed": seed, "arm": arm, "timesteps": args.timesteps, "final_true_return": round(final, 1)})
            print(f"seed {seed} {arm}: true return of the last 10 episodes {final:.1f}", flush=True)
    if args.out:
        os.makedirs(args.out, exist_ok=True)
        with open(os.path.join(args.out, "sac_pendulum.csv"), "w", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=list(rows[0]))
            writer.writeheader()
            writer.writerows(rows)
    return 0


if __name__ == "__main__":
    sys.exit(main())
