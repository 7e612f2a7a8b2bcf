"""Environments shipped with sb3-sequel, registered with gymnasium by :func:`register_envs`."""

import gymnasium as gym

from sb3_sequel.envs.social_nav import SocialNavEnv

__all__ = ["SocialNavEnv", "register_envs"]


def register_envs() -> None:
    """Register ``SocialNav-v0`` (250 steps per episode) with gymnasium; calling it again does nothing."""
    if "SocialNav-v0" not in gym.registry:
        gym.register(
            id="SocialNav-v0",
            entry_point="sb3_sequel.envs.social_nav:SocialNavEnv",
            max_episode_steps=250,
        )
