"""Train a fresh agent on a saved reward model, without asking for a single new label.

    python examples/reuse_reward_model.py logs/ppo/Hopper-v5_1/preference/reward_model.pt --timesteps 200000

Any run leaves ``preference/reward_model.pt`` in its run directory (``sb3-sequel train``, ``rl_zoo3.train`` or the
other examples). No PreferenceCallback here: the reward model stays as it was saved.
"""

from __future__ import annotations

import argparse
import os

import numpy as np
from stable_baselines3 import PPO
from stable_baselines3.common.env_util import make_vec_env

from sb3_sequel import PreferenceRewardWrapper


def main(
    reward_model: str | os.PathLike, timesteps: int = 200_000, env_id: str = "Hopper-v5", seed: int = 0
) -> tuple[PPO, PreferenceRewardWrapper]:
    """Train PPO on ``env_id`` with the learned reward of ``reward_model`` (a saved ``reward_model.pt``)."""
    env = PreferenceRewardWrapper(make_vec_env(env_id, n_envs=4, seed=seed), reward_model=reward_model)
    model = PPO("MlpPolicy", env, n_steps=256, seed=seed, verbose=0)
    model.learn(timesteps)
    returns = env.true_episode_returns
    print(f"mean true return of the last {len(returns)} episodes: {np.mean(returns) if returns else float('nan'):.1f}")
    return model, env


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("reward_model", help="path of a saved reward_model.pt")
    parser.add_argument("--timesteps", type=int, default=200_000)
    parser.add_argument("--env", default="Hopper-v5", help="the env the reward model was learned on")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    main(args.reward_model, args.timesteps, args.env, args.seed)
