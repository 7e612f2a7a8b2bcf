"""sb3-sequel: preference-based reinforcement learning for Stable-Baselines3 (SEQUEL, SURF, plain preferences)."""

from sb3_sequel.callback import PreferenceCallback
from sb3_sequel.dataset import PreferenceDataset
from sb3_sequel.reward_model import RewardModel
from sb3_sequel.segments import Segments
from sb3_sequel.teachers import ScriptedTeacher, Teacher
from sb3_sequel.version import __version__
from sb3_sequel.wrapper import PreferenceRewardWrapper

try:  # the SocialNav environment registers itself with gymnasium on import
    from sb3_sequel.envs import register_envs

    register_envs()
except ImportError:  # pragma: no cover - only while the envs package is being built
    pass

__all__ = [
    "PreferenceCallback",
    "PreferenceDataset",
    "PreferenceRewardWrapper",
    "RewardModel",
    "ScriptedTeacher",
    "Segments",
    "Teacher",
    "__version__",
]
