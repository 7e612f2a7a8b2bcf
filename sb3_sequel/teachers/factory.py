"""A teacher from what a YAML file or a checkpoint can hold: a preset name, a dict of arguments, or None."""

from __future__ import annotations

import inspect
from typing import Any

from sb3_sequel.teachers.base import Teacher
from sb3_sequel.teachers.scripted import ScriptedTeacher


def make_teacher(spec: Teacher | str | dict[str, Any] | None, seed: int = 0) -> Teacher:
    """The teacher ``spec`` names.

    :param spec: a :class:`Teacher` (returned as it is), the name of a :class:`ScriptedTeacher` preset (``"oracle"``,
        ``"mistake"``, ...), a dict of ScriptedTeacher arguments, or None for the noiseless oracle
    :param seed: the seed of a scripted teacher whose dict sets none
    :raises ValueError: naming what is wrong with ``spec``
    """
    if spec is None:
        return ScriptedTeacher(seed=seed)
    if isinstance(spec, str):  # YAML files can only name a preset ...
        return ScriptedTeacher(spec, seed=seed)
    if isinstance(spec, dict):  # ... or give its arguments
        allowed = [p for p in inspect.signature(ScriptedTeacher).parameters if p != "self"]
        unknown = sorted(str(k) for k in spec if k not in allowed)
        if unknown:
            names = ", ".join(map(repr, unknown))
            raise ValueError(f"teacher has no setting {names}; a dict may set: {', '.join(allowed)}")
        return ScriptedTeacher(**{"seed": seed, **spec})
    if not isinstance(spec, Teacher):
        raise ValueError(
            "teacher must be a sb3_sequel Teacher (e.g. ScriptedTeacher()), a ScriptedTeacher preset name or a dict of "
            f"ScriptedTeacher arguments, got {type(spec).__name__}"
        )
    return spec
