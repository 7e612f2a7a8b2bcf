"""Teachers answer preference queries: scripted (B-Pref noise model), human (browser) or recorded."""

from sb3_sequel.teachers.base import EQUAL, LEFT, RIGHT, SKIP, Teacher
from sb3_sequel.teachers.factory import make_teacher
from sb3_sequel.teachers.recorded import RecordedTeacher
from sb3_sequel.teachers.scripted import PRESETS, ScriptedTeacher


def __getattr__(name: str):  # HumanTeacher needs the optional `human` extra (fastapi, uvicorn, pillow): import on use
    if name == "HumanTeacher":
        from sb3_sequel.teachers.human import HumanTeacher

        return HumanTeacher
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = [
    "EQUAL",
    "LEFT",
    "PRESETS",
    "RIGHT",
    "SKIP",
    "HumanTeacher",
    "RecordedTeacher",
    "ScriptedTeacher",
    "Teacher",
    "make_teacher",
]
