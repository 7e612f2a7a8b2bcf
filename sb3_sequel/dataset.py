"""The labeled preference data D_l, and its on-disk format.

Format (version 1), readable with numpy and json alone:

- ``<name>.npz`` holds the arrays, all with the query index first:
  ``seg0_obs``/``seg1_obs`` (N, L, obs_dim) float32, ``seg0_actions``/``seg1_actions`` (N, L, act_dim) float32,
  ``seg0_rewards``/``seg1_rewards`` (N, L) float32 true rewards (NaN-free; 0 on absorbing steps),
  ``seg0_mask``/``seg1_mask`` (N, L) bool, optionally ``seg0_states``/``seg1_states`` render states,
  ``labels`` (N,) float32 in {0, 0.5, 1} (1 = σ1 preferred), ``timesteps`` (N,) int64 (env steps when asked),
  ``sessions`` (N,) int64, ``times`` (N,) float64 (unix time of the answer), ``teacher_ids`` (N,) int64 indexing
  ``teachers`` in the JSON.
- ``<name>.json`` holds ``{"format": "sb3_sequel.preferences", "version": 1, "n_queries": N, "segment_length": L,
  "obs_dim": …, "act_dim": …, "teachers": [names…], "spaces": {…}}``.

Both files are written atomically; the JSON is written last and its ``n_queries`` must match the arrays.
"""

from __future__ import annotations

import io
import json
import os
import time
from typing import Any

import numpy as np

from sb3_sequel.segments import Segments
from sb3_sequel.utils import atomic_write_bytes, atomic_write_json

FORMAT_NAME = "sb3_sequel.preferences"
FORMAT_VERSION = 1


class PreferenceDataset:
    """A growing set of labeled queries (σ0, σ1, y) with who answered and when.

    :param length: stored segment length
    :param obs_dim: flattened observation size
    :param act_dim: flattened action size
    :param spaces: optional description of the env spaces (kept in the metadata)
    """

    def __init__(self, length: int, obs_dim: int, act_dim: int, spaces: dict[str, Any] | None = None) -> None:
        self.length = length
        self.obs_dim = obs_dim
        self.act_dim = act_dim
        self.spaces = spaces
        self._parts: list[dict[str, np.ndarray]] = []
        self._cache: dict[str, np.ndarray] | None = None
        self.teachers: list[str] = []

    def __len__(self) -> int:
        return sum(len(p["labels"]) for p in self._parts)

    def add(
        self,
        seg0: Segments,
        seg1: Segments,
        labels: np.ndarray,
        teacher: str = "unknown",
        timestep: int = 0,
        session: int = 0,
        times: np.ndarray | None = None,
    ) -> None:
        """Append queries with their labels; NaN (skipped) labels must be removed before."""
        labels = np.asarray(labels, dtype=np.float32)
        n = len(labels)
        if len(seg0) != n or len(seg1) != n:
            raise ValueError(f"got {len(seg0)} and {len(seg1)} segments for {n} labels")
        if n and not np.all(np.isin(labels, (0.0, 0.5, 1.0))):
            raise ValueError(f"labels must be 0, 0.5 or 1 (skipped queries must be dropped first), got {np.unique(labels)}")
        if seg0.length != self.length or seg1.length != self.length:
            raise ValueError(f"segments must have length {self.length}, got {seg0.length} and {seg1.length}")
        if n == 0:
            return
        if teacher not in self.teachers:
            self.teachers.append(teacher)
        part = {**seg0.as_dict("seg0_"), **seg1.as_dict("seg1_")}
        part["labels"] = labels
        part["timesteps"] = np.full(n, timestep, dtype=np.int64)
        part["sessions"] = np.full(n, session, dtype=np.int64)
        part["times"] = np.full(n, time.time(), dtype=np.float64) if times is None else np.asarray(times, dtype=np.float64)
        part["teacher_ids"] = np.full(n, self.teachers.index(teacher), dtype=np.int64)
        self._parts.append(part)
        self._cache = None

    def arrays(self) -> dict[str, np.ndarray]:
        """All arrays, concatenated (cached until the next :meth:`add`)."""
        if self._cache is None:
            if not self._parts:
                self._cache = self._empty()
            else:
                keys = set.intersection(*(set(p) for p in self._parts))
                self._cache = {k: np.concatenate([p[k] for p in self._parts]) for k in sorted(keys)}
                self._parts = [self._cache]
        return self._cache

    def _empty(self) -> dict[str, np.ndarray]:
        out: dict[str, np.ndarray] = {}
        for s in ("seg0_", "seg1_"):
            out[s + "obs"] = np.zeros((0, self.length, self.obs_dim), np.float32)
            out[s + "actions"] = np.zeros((0, self.length, self.act_dim), np.float32)
            out[s + "rewards"] = np.zeros((0, self.length), np.float32)
            out[s + "mask"] = np.zeros((0, self.length), bool)
        out["labels"] = np.zeros(0, np.float32)
        for k in ("timesteps", "sessions", "teacher_ids"):
            out[k] = np.zeros(0, np.int64)
        out["times"] = np.zeros(0, np.float64)
        return out

    def segments(self, which: int) -> Segments:
        a = self.arrays()
        p = f"seg{which}_"
        return Segments(a[p + "obs"], a[p + "actions"], a[p + "rewards"], a[p + "mask"], a.get(p + "states"))

    @property
    def labels(self) -> np.ndarray:
        return self.arrays()["labels"]

    # ------------------------------------------------------------------------------------------------ on disk
    def metadata(self) -> dict[str, Any]:
        return {
            "format": FORMAT_NAME,
            "version": FORMAT_VERSION,
            "n_queries": len(self),
            "segment_length": self.length,
            "obs_dim": self.obs_dim,
            "act_dim": self.act_dim,
            "teachers": list(self.teachers),
            "spaces": self.spaces,
        }

    def save(self, path: str | os.PathLike) -> None:
        """Write ``path.npz`` and ``path.json`` (``path`` without suffix) atomically."""
        base = os.fspath(path).removesuffix(".npz").removesuffix(".json")
        buf = io.BytesIO()
        np.savez(buf, **self.arrays())
        atomic_write_bytes(base + ".npz", buf.getvalue())
        atomic_write_json(base + ".json", self.metadata())

    @classmethod
    def load(cls, path: str | os.PathLike) -> PreferenceDataset:
        """Read a dataset written by :meth:`save`; truncated, corrupted or foreign files raise ValueError."""
        base = os.fspath(path).removesuffix(".npz").removesuffix(".json")
        try:
            with open(base + ".json") as f:
                meta = json.load(f)
        except json.JSONDecodeError as exc:
            raise ValueError(f"{base}.json is not valid JSON (truncated or corrupted): {exc}") from exc
        if meta.get("format") != FORMAT_NAME:
            raise ValueError(f"{base}.json is not an sb3-sequel preference dataset (format={meta.get('format')!r})")
        if meta.get("version") != FORMAT_VERSION:
            raise ValueError(f"{base}.json has format version {meta.get('version')}, this sb3-sequel reads {FORMAT_VERSION}")
        try:
            with np.load(base + ".npz") as data:
                arrays = {k: data[k] for k in data.files}
        except Exception as exc:
            raise ValueError(f"{base}.npz is not a readable preference array file (truncated or corrupted): {exc}") from exc
        if len(arrays.get("labels", [])) != meta["n_queries"]:
            raise ValueError(
                f"{base}.npz holds {len(arrays.get('labels', []))} queries but {base}.json says {meta['n_queries']}"
            )
        ds = cls(meta["segment_length"], meta["obs_dim"], meta["act_dim"], meta.get("spaces"))
        ds.teachers = list(meta["teachers"])
        if meta["n_queries"]:
            ds._parts = [arrays]
        return ds
