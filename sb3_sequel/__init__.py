"""sb3-sequel: preference-based reinforcement learning for Stable-Baselines3 (SEQUEL, SURF, plain preferences).

The public names below are imported when first used (so that ``sb3-sequel --help`` does not wait for torch and SB3);
``import sb3_sequel`` itself registers SocialNav-v0 and the Meta-World aliases with gymnasium and, inside an RL Zoo
process (``--gym-packages sb3_sequel``), plugs in its hooks.
"""

from __future__ import annotations

import sys
from typing import TYPE_CHECKING

from sb3_sequel.headless import preload_triton

preload_triton()  # before anything imports MuJoCo: see sb3_sequel.headless

# ruff: noqa: E402  (the imports below come after the preload on purpose)
from sb3_sequel._lazy import lazy_getattr
from sb3_sequel.envs import register_envs
from sb3_sequel.version import __version__

register_envs()  # SocialNav-v0 and MetaWorld-<task> are available after `import sb3_sequel`

#: the public names, by the module that defines them
_PUBLIC = {
    "PreferenceCallback": "sb3_sequel.callback",
    "PreferenceDataset": "sb3_sequel.dataset",
    "PreferenceRewardWrapper": "sb3_sequel.wrapper",
    "RecordedTeacher": "sb3_sequel.teachers",
    "RewardModel": "sb3_sequel.reward_model",
    "RunCheckpoint": "sb3_sequel.run_checkpoint",
    "ScriptedTeacher": "sb3_sequel.teachers",
    "Segments": "sb3_sequel.segments",
    "Teacher": "sb3_sequel.teachers",
}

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
    "register_envs",
]

if TYPE_CHECKING:
    from sb3_sequel.callback import PreferenceCallback
    from sb3_sequel.dataset import PreferenceDataset
    from sb3_sequel.reward_model import RewardModel
    from sb3_sequel.run_checkpoint import RunCheckpoint
    from sb3_sequel.segments import Segments
    from sb3_sequel.teachers import RecordedTeacher, ScriptedTeacher, Teacher
    from sb3_sequel.wrapper import PreferenceRewardWrapper


__getattr__ = lazy_getattr(__name__, _PUBLIC, globals())


def __dir__() -> list[str]:
    return sorted({*globals(), *_PUBLIC})


if "rl_zoo3" in sys.modules:  # RL Zoo's hooks (enjoy, YAML checks) inside an rl_zoo3 process
    from sb3_sequel import zoo  # noqa: F401
