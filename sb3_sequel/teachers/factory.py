"""A teacher from what a YAML file or a checkpoint can hold: a preset name, a dict of arguments, a teacher config."""

from __future__ import annotations

import importlib
import inspect
from typing import Any

from sb3_sequel.teachers.base import Teacher
from sb3_sequel.teachers.scripted import ScriptedTeacher

#: ``"type"`` of a teacher config (:meth:`Teacher.config`) → the class that builds it (``from_config`` if it has one,
#: else its constructor); a class is named by ``module:attribute`` so that optional extras load only when used.
TEACHER_TYPES: dict[str, str] = {
    "scripted": "sb3_sequel.teachers.scripted:ScriptedTeacher",
    "recorded": "sb3_sequel.teachers.recorded:RecordedTeacher",
    "human": "sb3_sequel.teachers.human:HumanTeacher",
}


def _check_settings(cls: type, spec: dict[str, Any]) -> None:
    """A ValueError naming the keys of ``spec`` that ``cls``'s constructor does not take, and those it takes."""
    parameters = inspect.signature(cls).parameters
    if any(p.kind is inspect.Parameter.VAR_KEYWORD for p in parameters.values()):
        return
    allowed = [p for p in parameters if p != "self"]
    unknown = sorted(str(k) for k in spec if k not in allowed)
    if unknown:
        names = ", ".join(map(repr, unknown))
        raise ValueError(f"teacher has no setting {names}; a {cls.__name__} may set: {', '.join(allowed)}")


def _scripted(spec: dict[str, Any], seed: int) -> ScriptedTeacher:
    _check_settings(ScriptedTeacher, spec)
    return ScriptedTeacher(**{"seed": seed, **spec})


def make_teacher(spec: Teacher | str | dict[str, Any] | None, seed: int = 0) -> Teacher:
    """The teacher ``spec`` names.

    :param spec: a :class:`Teacher` (returned as it is), the name of a :class:`ScriptedTeacher` preset (``"oracle"``,
        ``"mistake"``, ...), a dict of ScriptedTeacher arguments, a teacher config (a dict with ``"type"``, see
        :data:`TEACHER_TYPES`), or None for the noiseless oracle
    :param seed: the seed of a scripted teacher whose dict sets none
    :raises ValueError: naming what is wrong with ``spec``
    """
    if spec is None:
        return ScriptedTeacher(seed=seed)
    if isinstance(spec, str):  # YAML files can only name a preset ...
        return ScriptedTeacher(spec, seed=seed)
    if isinstance(spec, dict) and "type" in spec:  # ... or give arguments: of a teacher type (checkpoints) ...
        kind, arguments = spec["type"], {k: v for k, v in spec.items() if k != "type"}
        if kind not in TEACHER_TYPES:
            raise ValueError(f"teacher type must be one of {list(TEACHER_TYPES)}, got {kind!r}")
        if kind == "scripted":
            return _scripted(arguments, seed)
        module, _, name = TEACHER_TYPES[kind].partition(":")
        cls = getattr(importlib.import_module(module), name)
        _check_settings(cls, arguments)
        return cls.from_config(arguments) if hasattr(cls, "from_config") else cls(**arguments)
    if isinstance(spec, dict):  # ... or of a ScriptedTeacher
        return _scripted(spec, seed)
    if not isinstance(spec, Teacher):
        raise ValueError(
            "teacher must be a sb3_sequel Teacher (e.g. ScriptedTeacher()), a ScriptedTeacher preset name or a dict of "
            f"ScriptedTeacher arguments, got {type(spec).__name__}"
        )
    return spec
