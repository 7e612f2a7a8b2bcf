"""A recorded teacher: answers queries from a saved :class:`~sb3_sequel.dataset.PreferenceDataset`.

Two uses:

- **lookup**: :meth:`RecordedTeacher.label` answers any query whose two segments were recorded together, in either
  order (σ1, σ0 gets the flipped label 1 − y). Segments match by content: the exact bytes of their float32
  observations, float32 actions and mask. A query that was never recorded is skipped (NaN) or raises, as chosen by
  ``on_missing``;
- **replay**: :meth:`RecordedTeacher.next_queries` hands out the recorded pairs in their recorded order, for code
  that drives its own loop with them (the callback does not: it picks queries and looks them up; ``position`` is
  not part of a checkpoint).

Queries may be shorter than the recorded segments: the callback shows the teacher the central ``segment_length``
steps of segments stored with a crop margin on each side, so a query of length l is matched against the central l
steps of the recorded segments (length L, with (L − l) even).
"""

from __future__ import annotations

import hashlib
import os
from typing import Any

import numpy as np

from sb3_sequel.dataset import PreferenceDataset
from sb3_sequel.segments import Segments
from sb3_sequel.teachers.base import SKIP, Teacher
from sb3_sequel.utils import check_choice, check_range

ON_MISSING = ("skip", "error")


def segment_keys(segments: Segments) -> list[bytes]:
    """One content digest per segment: its float32 observations, float32 actions and boolean mask, bit for bit."""
    obs = np.ascontiguousarray(segments.obs, dtype=np.float32)
    actions = np.ascontiguousarray(segments.actions, dtype=np.float32)
    mask = np.ascontiguousarray(segments.mask, dtype=bool)
    shape = repr((obs.shape[1:], actions.shape[1:])).encode()
    keys = []
    for i in range(len(obs)):
        h = hashlib.blake2b(shape, digest_size=16)
        h.update(obs[i].tobytes())
        h.update(actions[i].tobytes())
        h.update(mask[i].tobytes())
        keys.append(h.digest())
    return keys


class RecordedTeacher(Teacher):
    """Answers queries with the labels of a recorded dataset (see the module docstring for how queries match).

    When the same pair was recorded more than once (e.g. in merged datasets), the answer that comes last in the
    dataset wins; :attr:`n_conflicts` counts the distinct pairs whose recorded answers disagree (at the query length
    looked up; the most over the lengths used).

    :param dataset: a :class:`~sb3_sequel.dataset.PreferenceDataset` or the path of a saved one
    :param on_missing: what :meth:`label` does with a query that was not recorded: ``"skip"`` answers NaN (the query is
        dropped, as a skipped one), ``"error"`` raises ValueError naming the first such query
    :param name: recorded with every answer in new preference data (default: ``"recorded:"`` + the dataset's teachers)
    """

    def __init__(
        self,
        dataset: PreferenceDataset | str | os.PathLike,
        on_missing: str = "skip",
        name: str | None = None,
    ) -> None:
        #: the file the recording was read from (None: it was given as an object)
        self.source = None if not isinstance(dataset, (str, os.PathLike)) else os.path.abspath(os.fspath(dataset))
        if isinstance(dataset, (str, os.PathLike)):
            dataset = PreferenceDataset.load(dataset)
        if not isinstance(dataset, PreferenceDataset):
            raise ValueError(f"dataset must be a PreferenceDataset or the path of a saved one, got {type(dataset).__name__}")
        check_choice("on_missing", on_missing, ON_MISSING)
        if name is not None and not isinstance(name, str):
            raise ValueError(f"name must be a string or None, got {name!r}")
        self.dataset = dataset
        self.on_missing = on_missing
        self.name = name if name is not None else "recorded:" + "+".join(dataset.teachers or ["empty"])
        self.position = 0
        self.n_answered = 0
        self.n_missing = 0
        self.n_conflicts = 0
        self._index: dict[int, dict[tuple[bytes, bytes], float]] = {}

    def __len__(self) -> int:
        return len(self.dataset)

    def config(self) -> dict[str, Any]:
        """The recording (its file, or its data when it was given as an object), ``on_missing`` and the name."""
        dataset: Any = self.source if self.source is not None else self.dataset.state()
        return {"type": "recorded", "dataset": dataset, "on_missing": self.on_missing, "name": self.name}

    @classmethod
    def from_config(cls, config: dict[str, Any]) -> RecordedTeacher:
        config = dict(config)
        if isinstance(config.get("dataset"), dict):
            config["dataset"] = PreferenceDataset.from_state(config["dataset"])
        return cls(**config)

    # ------------------------------------------------------------------------------------------------ lookup
    def _lookup_table(self, length: int) -> dict[tuple[bytes, bytes], float]:
        """(key σ0, key σ1) → label for queries of ``length`` steps (built on first use, once per length)."""
        if length in self._index:
            return self._index[length]
        stored = self.dataset.length
        if length > stored or (stored - length) % 2:
            raise ValueError(
                f"queries have {length} steps but the recording holds segments of {stored} steps; a query must be the "
                f"whole recorded segment or its centre (length {stored} - 2w)"
            )
        margin = (stored - length) // 2
        keys0 = segment_keys(self.dataset.segments(0).window(margin, length))
        keys1 = segment_keys(self.dataset.segments(1).window(margin, length))
        table: dict[tuple[bytes, bytes], float] = {}
        seen: dict[tuple[bytes, bytes], float] = {}
        conflicts: set[tuple[bytes, bytes]] = set()
        for k0, k1, y in zip(keys0, keys1, self.dataset.labels.tolist(), strict=True):
            # the swapped entry first, so that a pair of identical segments keeps its own answer
            for key, value in (((k1, k0), 1.0 - y), ((k0, k1), y)):
                table[key] = value
            pair = (k0, k1) if k0 <= k1 else (k1, k0)
            canonical = y if k0 <= k1 else 1.0 - y
            if pair in seen and seen[pair] != canonical:
                conflicts.add(pair)
            seen[pair] = canonical
        self.n_conflicts = max(self.n_conflicts, len(conflicts))
        self._index[length] = table
        return table

    def label(self, seg0: Segments, seg1: Segments) -> np.ndarray:
        n = len(seg0)
        if len(seg1) != n:
            raise ValueError(f"seg0 and seg1 must hold the same number of segments, got {n} and {len(seg1)}")
        if n == 0:
            return np.zeros(0, dtype=np.float64)
        for seg in (seg0, seg1):
            if seg.obs.shape[-1] != self.dataset.obs_dim or seg.actions.shape[-1] != self.dataset.act_dim:
                raise ValueError(
                    f"queries have obs_dim {seg.obs.shape[-1]} and act_dim {seg.actions.shape[-1]}, the recording has "
                    f"{self.dataset.obs_dim} and {self.dataset.act_dim}"
                )
        if seg0.length != seg1.length:
            raise ValueError(f"both segments of a query must have the same length, got {seg0.length} and {seg1.length}")
        table = self._lookup_table(seg0.length)
        labels = np.array(
            [table.get(pair, SKIP) for pair in zip(segment_keys(seg0), segment_keys(seg1), strict=True)], dtype=np.float64
        )
        missing = np.isnan(labels)
        if self.on_missing == "error" and missing.any():
            raise ValueError(
                f"{int(missing.sum())} of {n} queries were not recorded (the first is query {int(np.argmax(missing))}); "
                "use on_missing='skip' to drop them"
            )
        self.n_missing += int(missing.sum())
        self.n_answered += int(n - missing.sum())
        return labels

    # ------------------------------------------------------------------------------------------------ replay
    @property
    def remaining(self) -> int:
        """Recorded queries not yet handed out by :meth:`next_queries`."""
        return len(self.dataset) - self.position

    def next_queries(self, n: int) -> tuple[Segments, Segments]:
        """The next ``n`` recorded pairs (σ0, σ1) in recorded order, with the stored length; fewer at the end."""
        if isinstance(n, np.integer):
            n = int(n)
        check_range("n", n, 0, None, integer=True)
        stop = min(self.position + int(n), len(self.dataset))
        idx = np.arange(self.position, stop)
        self.position = stop
        return self.dataset.segments(0)[idx], self.dataset.segments(1)[idx]

    def reset(self) -> None:
        """Start the replay from the first recorded query again."""
        self.position = 0
