"""An sb3-contrib algorithm: TQC on Walker2d from preferences, with VecNormalize above the wrapper.

    python examples/contrib_tqc.py --timesteps 300000

The order of the stack matters: Monitor-wrapped envs → PreferenceRewardWrapper (sees raw observations) →
VecNormalize (normalizes observations and the *learned* reward). Off-policy algorithms store the original,
un-normalized observations and rewards, which is what the callback relabels after each session.
"""

from __future__ import annotations

import argparse
from typing import Any

from sb3_contrib import TQC
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.vec_env import VecNormalize

from sb3_sequel import PreferenceCallback, PreferenceRewardWrapper


def main(
    timesteps: int = 300_000, save_path: str = "runs/tqc_walker", seed: int = 0, **preference_kwargs: Any
) -> tuple[TQC, PreferenceCallback]:
    """Train TQC on Walker2d-v5 with SURF's augmentation; ``preference_kwargs`` go to the callback."""
    env = VecNormalize(PreferenceRewardWrapper(make_vec_env("Walker2d-v5", n_envs=1, seed=seed)))
    callback = PreferenceCallback(augmentation="surf", max_feedback=1000, save_path=save_path, seed=seed, **preference_kwargs)
    # RL Zoo's TQC MuJoCo settings: SB3-contrib defaults with learning_starts 10000
    model = TQC("MlpPolicy", env, learning_starts=10_000, seed=seed, verbose=0)
    model.learn(timesteps, callback=callback)
    model.save(f"{save_path}/agent")
    env.save(f"{save_path}/vecnormalize.pkl")
    return model, callback


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--timesteps", type=int, default=300_000)
    parser.add_argument("--save-path", default="runs/tqc_walker")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    main(args.timesteps, args.save_path, args.seed)
