"""The teacher interface: whoever answers preference queries (a script, a person, a recording)."""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import Any

import numpy as np

from sb3_sequel.segments import Segments

#: label meaning "σ0 is better"
LEFT = 0.0
#: label meaning "σ1 is better"
RIGHT = 1.0
#: label meaning "both are equally good"
EQUAL = 0.5
#: a skipped query: it is dropped and never enters D_l
SKIP = float("nan")


class Teacher(ABC):
    """Answers queries (σ0, σ1).

    :meth:`label` returns one float per query: 0 (σ0 preferred), 1 (σ1 preferred), 0.5 (equal) or NaN (skipped;
    the query is dropped). A teacher may be told the typical segment return of the current policy through
    :meth:`set_margin`, which the scripted teacher uses for its skip/equal thresholds. :meth:`config` says how to
    build the same teacher again (a checkpoint keeps it, :func:`sb3_sequel.teachers.make_teacher` reads it).
    """

    #: recorded with every answer in the preference data (who/what answered)
    name: str = "teacher"

    @abstractmethod
    def label(self, seg0: Segments, seg1: Segments) -> np.ndarray:
        """Labels for the N queries (seg0[i], seg1[i]): float array (N,) with values in {0, 0.5, 1, NaN}."""

    def set_margin(self, margin: float) -> None:  # noqa: B027 - optional hook
        """Receive the mean true return of recent segments (used by scripted teachers' thresholds)."""

    def set_progress(self, labels_used: int, max_feedback: int) -> None:  # noqa: B027 - optional hook
        """Receive the budget position before each session (a person sees it on the labeling page)."""

    def close(self) -> None:  # noqa: B027 - optional hook
        """Release resources (servers, files)."""

    def config(self) -> dict[str, Any] | None:
        """What builds this teacher again: ``{"type": <a key of sb3_sequel.teachers.TEACHER_TYPES>, **arguments}``
        of plain data (numbers, strings, lists, dicts, arrays), or None when it cannot be rebuilt (it must then be
        given again to continue a run)."""
        return None
