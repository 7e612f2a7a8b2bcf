"""sb3-sequel: preference-based reinforcement learning for Stable-Baselines3 (SEQUEL, SURF, plain preferences)."""

from sb3_sequel.headless import preload_triton

preload_triton()  # before anything imports MuJoCo: see sb3_sequel.headless

# ruff: noqa: E402  (the imports below come after the preload on purpose)
from sb3_sequel.callback import PreferenceCallback
from sb3_sequel.dataset import PreferenceDataset
from sb3_sequel.envs import register_envs
from sb3_sequel.reward_model import RewardModel
from sb3_sequel.run_checkpoint import RunCheckpoint
from sb3_sequel.segments import Segments
from sb3_sequel.teachers import RecordedTeacher, ScriptedTeacher, Teacher
from sb3_sequel.version import __version__
from sb3_sequel.wrapper import PreferenceRewardWrapper

register_envs()  # SocialNav-v0 is available after `import sb3_sequel` (and with RL Zoo's --gym-packages sb3_sequel)

# Meta-World aliases, and RL Zoo's hooks (enjoy, YAML checks, -optimize) when imported inside an rl_zoo3 process
from sb3_sequel import zoo  # noqa: F401

__all__ = [
    "PreferenceCallback",
    "PreferenceDataset",
    "PreferenceRewardWrapper",
    "RecordedTeacher",
    "RewardModel",
    "RunCheckpoint",
    "ScriptedTeacher",
    "Segments",
    "Teacher",
    "__version__",
]
