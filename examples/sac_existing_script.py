"""An existing SAC script with sb3-sequel dropped in: the lines marked ``# sb3-sequel`` are all that changed.

    python examples/sac_existing_script.py --timesteps 300000

SAC's replay buffer keeps the learned reward each transition was collected with; after every feedback session
the callback relabels the whole buffer with the new reward model (``relabel_buffer=True``, as PEBBLE does), so
old transitions never train the critic on an outdated reward.
"""

from __future__ import annotations

import argparse
from typing import Any

from stable_baselines3 import SAC
from stable_baselines3.common.env_util import make_vec_env

from sb3_sequel import PreferenceCallback, PreferenceRewardWrapper  # sb3-sequel


def main(
    timesteps: int = 300_000, save_path: str = "runs/sac_halfcheetah", seed: int = 0, **preference_kwargs: Any
) -> tuple[SAC, PreferenceCallback]:
    """Train SAC on HalfCheetah-v5 from a mistaken teacher's preferences; ``preference_kwargs`` go to the callback."""
    env = make_vec_env("HalfCheetah-v5", n_envs=1, seed=seed)
    env = PreferenceRewardWrapper(env)  # sb3-sequel
    callback = PreferenceCallback(  # sb3-sequel
        teacher="mistake",  # B-Pref's teacher that flips 10% of its answers
        augmentation="sequel",
        max_feedback=1000,
        save_path=save_path,
        seed=seed,
        **preference_kwargs,
    )
    model = SAC("MlpPolicy", env, learning_starts=10_000, seed=seed, verbose=0)  # RL Zoo's MuJoCo setting
    model.learn(timesteps, callback=callback)  # sb3-sequel: callback=
    model.save(f"{save_path}/agent")
    return model, callback


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--timesteps", type=int, default=300_000)
    parser.add_argument("--save-path", default="runs/sac_halfcheetah")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    main(args.timesteps, args.save_path, args.seed)
