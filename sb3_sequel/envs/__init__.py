"""Environments shipped with sb3-sequel and the Meta-World aliases, registered with gymnasium by :func:`register_envs`
(``import sb3_sequel`` calls it: registering imports no env's code)."""

from __future__ import annotations

from typing import Any

import gymnasium as gym

__all__ = ["METAWORLD_TASKS", "SocialNavEnv", "make_metaworld", "metaworld_id", "register_envs"]

#: The Meta-World tasks of the paper, registered as ``MetaWorld-<task>`` (see :func:`register_envs`).
METAWORLD_TASKS = ("door-close-v3", "drawer-close-v3", "window-close-v3", "reach-v3")


def metaworld_id(task: str) -> str:
    """The gymnasium id under which a Meta-World task is registered, e.g. ``MetaWorld-door-close-v3``."""
    return f"MetaWorld-{task}"


def make_metaworld(env_name: str, **kwargs: Any) -> gym.Env:
    """One Meta-World MT1 task, through gymnasium's ``Meta-World/MT1`` (500 steps per episode)."""
    import metaworld  # noqa: F401  (registers Meta-World/MT1)

    return gym.make("Meta-World/MT1", env_name=env_name, **kwargs)


def register_envs() -> None:
    """Register ``SocialNav-v0`` (250 steps per episode) and the Meta-World aliases ``MetaWorld-<task>`` (RL Zoo names
    runs and YAML entries by env id, and ``Meta-World/MT1`` with ``env_kwargs`` would give all four tasks the same
    name); calling it again does nothing."""
    if "SocialNav-v0" not in gym.registry:
        gym.register(
            id="SocialNav-v0",
            entry_point="sb3_sequel.envs.social_nav:SocialNavEnv",
            max_episode_steps=250,
        )
    for task in METAWORLD_TASKS:
        env_id = metaworld_id(task)
        if env_id not in gym.registry:
            gym.register(
                id=env_id,
                entry_point="sb3_sequel.envs:make_metaworld",
                kwargs={"env_name": task},
                max_episode_steps=500,
                disable_env_checker=True,  # the inner gym.make already checks
            )


def __getattr__(name: str) -> Any:
    if name == "SocialNavEnv":  # its module imports the env's code: only when asked for
        from sb3_sequel.envs.social_nav import SocialNavEnv

        return SocialNavEnv
    raise AttributeError(f"module 'sb3_sequel.envs' has no attribute {name!r}")
