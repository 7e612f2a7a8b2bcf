"""Teachers answer preference queries: scripted (B-Pref noise model), human (browser) or recorded."""

from sb3_sequel.teachers.base import EQUAL, LEFT, RIGHT, SKIP, Teacher
from sb3_sequel.teachers.scripted import PRESETS, ScriptedTeacher

__all__ = ["EQUAL", "LEFT", "PRESETS", "RIGHT", "SKIP", "ScriptedTeacher", "Teacher"]
