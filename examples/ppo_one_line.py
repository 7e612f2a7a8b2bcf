"""Preference-based PPO on Hopper: one line wraps the env, one callback runs the feedback loop (SEQUEL).

    python examples/ppo_one_line.py --timesteps 200000 --save-path runs/ppo_hopper

The scripted oracle answers the queries; the reward model, VAE and labels land in ``<save-path>/``.
"""

from __future__ import annotations

import argparse
import os
from typing import Any

import numpy as np
from stable_baselines3 import PPO

from sb3_sequel import PreferenceCallback, PreferenceRewardWrapper


def main(
    timesteps: int = 200_000, save_path: str = "runs/ppo_hopper", seed: int = 0, **preference_kwargs: Any
) -> tuple[PPO, PreferenceCallback]:
    """Train PPO on Hopper-v5 from preferences; ``preference_kwargs`` go to :class:`PreferenceCallback`."""
    env = PreferenceRewardWrapper("Hopper-v5")  # the one line: Hopper's reward is now the learned one
    callback = PreferenceCallback(
        augmentation="sequel", max_feedback=1000, save_path=save_path, seed=seed, **preference_kwargs
    )
    # RL Zoo's tuned Hopper batch settings (the rest are SB3's defaults)
    model = PPO("MlpPolicy", env, n_steps=512, batch_size=32, seed=seed, verbose=0)
    model.learn(timesteps, callback=callback)
    model.save(os.path.join(save_path, "agent"))
    returns = env.true_episode_returns  # the wrapper keeps Hopper's own return of each episode
    print(
        f"{callback.labels_used} labels in {callback.n_sessions} sessions; "
        f"mean true return of the last {len(returns)} episodes: {np.mean(returns) if returns else float('nan'):.1f}"
    )
    return model, callback


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--timesteps", type=int, default=200_000)
    parser.add_argument("--save-path", default="runs/ppo_hopper")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    main(args.timesteps, args.save_path, args.seed)
