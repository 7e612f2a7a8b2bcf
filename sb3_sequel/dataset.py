"""The labeled preference data D_l, and its on-disk format.

On-disk format, version 1
=========================

A dataset is two files side by side, ``<name>.npz`` (the arrays) and ``<name>.json`` (what they mean). Both are
readable without sb3-sequel::

    import json, numpy as np
    meta = json.load(open("preferences.json"))
    assert meta["format"] == "sb3_sequel.preferences" and meta["version"] == 1
    data = np.load("preferences.npz")  # no pickle inside: allow_pickle stays False
    obs0, act0, obs1, act1, y = data["seg0_obs"], data["seg0_actions"], data["seg1_obs"], data["seg1_actions"], data["labels"]
    who = [meta["teachers"][i] for i in data["teacher_ids"]]

``<name>.json`` is one object:

- ``format``: always ``"sb3_sequel.preferences"``; ``version``: the integer 1;
- ``n_queries``: N, the number of labeled queries (it must equal the length of every array);
- ``segment_length``: L, the *stored* steps per segment; ``crop_window`` (optional, default 0): w, the teacher judged
  the central steps ``w … L − w − 1`` (the margin lets SURF's temporal crop move; 0 means the whole segment);
- ``obs_dim`` / ``act_dim``: the flat observation / action sizes (see :mod:`sb3_sequel.spaces`: Box spaces
  reshaped, Discrete and MultiDiscrete one-hot encoded, MultiBinary as 0/1, Dict/Tuple concatenated in key / index order);
- ``teachers``: the list of names of who or what answered (``"human"``, ``"scripted:oracle"``, ...);
- ``spaces``: the env's spaces, ``{"observation_space": repr, "action_space": repr, "obs_dim", "act_dim"}``, or null;
- ``created_by`` (optional): the sb3-sequel version that wrote the file.

``<name>.npz`` is an uncompressed ``np.savez`` archive; the first axis of every array is the query index i:

====================================  ======================  =========================================================
array                                 shape, dtype            meaning
====================================  ======================  =========================================================
``seg0_obs``, ``seg1_obs``            (N, L, obs_dim) f4      flat observations s_t of σ0 and σ1
``seg0_actions``, ``seg1_actions``    (N, L, act_dim) f4      flat actions a_t, as the env received them
``seg0_rewards``, ``seg1_rewards``    (N, L) f4               the env's true rewards (0 on absorbing steps), for analysis
``seg0_mask``, ``seg1_mask``          (N, L) bool             True on real steps; False on absorbing padding after the
                                                              episode terminated (obs and actions are 0 there)
``seg0_states``, ``seg1_states``      (N, L, k) f8, optional  render states (physics state per step), both or neither
``labels``                            (N,) f4                 y: 0 = σ0 preferred, 1 = σ1 preferred, 0.5 = equal
                                                              (skipped queries are never stored)
``timesteps``                         (N,) i8                 env steps of training when the query was asked
``sessions``                          (N,) i8                 feedback session (0-based) that asked it
``times``                             (N,) f8                 unix time (seconds) of the answer
``teacher_ids``                       (N,) i8                 index into the JSON's ``teachers``
====================================  ======================  =========================================================

Versioning: a reader checks ``format`` and ``version``. Additions that a version-1 reader can safely ignore (a new
optional JSON key, a new array) keep version 1; any change that a version-1 reader would misread raises the version,
and :meth:`PreferenceDataset.load` refuses versions it does not know with an error that names both.

Writing: the ``.npz`` is written first and the ``.json`` last, each atomically (temporary file, fsync, rename), so a
crash leaves whole files; a crash between the two leaves a ``.npz`` with more queries than the ``.json`` says:
:meth:`~PreferenceDataset.load` then loads the newer ``.npz`` with a warning when its teachers are among the
``.json``'s (nothing else can differ between two saves of one dataset), and reports any other disagreement.
:meth:`~PreferenceDataset.save` refuses to replace files that are not a readable dataset (a truncated or foreign
file may be the only copy of someone's labels) unless ``overwrite=True``.

:meth:`~PreferenceDataset.export` writes the same data for other tools: a CSV with one row per query (labels and
metadata, no segments) or a JSON-lines file with one self-contained query per line (segments included).
"""

from __future__ import annotations

import csv
import io
import json
import os
import time
import warnings
from typing import Any

import numpy as np

from sb3_sequel.segments import Segments, pad_last_axis
from sb3_sequel.utils import atomic_write_bytes, atomic_write_json, check_choice, check_int, check_range, checked_npz
from sb3_sequel.version import __version__

FORMAT_NAME = "sb3_sequel.preferences"
FORMAT_VERSION = 1
#: versions :meth:`PreferenceDataset.load` reads
READABLE_VERSIONS = (1,)
#: per-segment arrays (prefixed by ``seg0_`` / ``seg1_``), with their dtype and the number of axes after (N, L)
SEGMENT_ARRAYS = {"obs": (np.float32, 1), "actions": (np.float32, 1), "rewards": (np.float32, 0), "mask": (np.bool_, 0)}
#: per-query arrays and their dtype
QUERY_ARRAYS = {
    "labels": np.float32,
    "timesteps": np.int64,
    "sessions": np.int64,
    "times": np.float64,
    "teacher_ids": np.int64,
}
EXPORT_FORMATS = ("csv", "jsonl")
#: the members a dataset's ``.npz`` may hold (render states are optional); any other is refused on load
DATASET_MEMBERS = frozenset([f"{s}{k}" for s in ("seg0_", "seg1_") for k in (*SEGMENT_ARRAYS, "states")] + list(QUERY_ARRAYS))


def dataset_base(path: str | os.PathLike) -> str:
    """``path`` without its suffix: ``prefs``, ``prefs.npz`` and ``prefs.json`` name one dataset."""
    return os.fspath(path).removesuffix(".npz").removesuffix(".json")


def dataset_files(path: str | os.PathLike) -> list[str]:
    """The files of a dataset at ``path`` (with or without suffix) that exist: ``.npz``, ``.json``, both or none."""
    base = dataset_base(path)
    return [base + suffix for suffix in (".npz", ".json") if os.path.exists(base + suffix)]


def _stat(path: str) -> tuple[int, int, int] | None:
    try:
        st = os.stat(path)
    except FileNotFoundError:
        return None
    return (st.st_size, st.st_mtime_ns, st.st_ino)


class PreferenceDataset:
    """A growing set of labeled queries (σ0, σ1, y) with who answered and when (the paper's D_l).

    :param length: stored segment length L (``segment_length + 2 * crop_window`` in the callback)
    :param obs_dim: flattened observation size, >= 1
    :param act_dim: flattened action size, >= 0
    :param spaces: optional description of the env spaces (:meth:`sb3_sequel.spaces.SpaceFlattener.describe`), kept in
        the metadata and checked by :meth:`merge`
    :param crop_window: w, the margin on each side of the steps the teacher judged, in [0, (L - 1) // 2]
    """

    def __init__(
        self,
        length: int,
        obs_dim: int,
        act_dim: int,
        spaces: dict[str, Any] | None = None,
        crop_window: int = 0,
    ) -> None:
        self.length = check_int("length", length, 1)
        self.obs_dim = check_int("obs_dim", obs_dim, 1)
        self.act_dim = check_int("act_dim", act_dim, 0)
        if spaces is not None and not isinstance(spaces, dict):
            raise ValueError(f"spaces must be a dict describing the env spaces or None, got {type(spaces).__name__}")
        self.spaces = spaces
        self.crop_window = check_int("crop_window", crop_window, 0, (self.length - 1) // 2)
        self._parts: list[dict[str, np.ndarray]] = []
        self._cache: dict[str, np.ndarray] | None = None
        self.teachers: list[str] = []
        # (npz, json) file signatures of what this object last wrote or read, per base path: save() trusts those
        self._known_files: dict[str, tuple[Any, Any]] = {}

    def __len__(self) -> int:
        return sum(len(p["labels"]) for p in self._parts)

    def __repr__(self) -> str:
        return (
            f"PreferenceDataset({len(self)} queries, length={self.length}, obs_dim={self.obs_dim}, "
            f"act_dim={self.act_dim}, crop_window={self.crop_window}, teachers={self.teachers})"
        )

    @property
    def segment_length(self) -> int:
        """l, the number of steps the teacher judged (the stored length minus the crop margins)."""
        return self.length - 2 * self.crop_window

    def _like(self) -> PreferenceDataset:
        """An empty dataset with the same shape, spaces and teachers."""
        out = PreferenceDataset(self.length, self.obs_dim, self.act_dim, self.spaces, self.crop_window)
        out.teachers = list(self.teachers)
        return out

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
        labels = np.asarray(labels, dtype=np.float32).reshape(-1)
        n = len(labels)
        if len(seg0) != n or len(seg1) != n:
            raise ValueError(f"got {len(seg0)} and {len(seg1)} segments for {n} labels")
        if n and not np.all(np.isin(labels, (0.0, 0.5, 1.0))):
            raise ValueError(f"labels must be 0, 0.5 or 1 (skipped queries must be dropped first), got {np.unique(labels)}")
        if seg0.length != self.length or seg1.length != self.length:
            raise ValueError(f"segments must have length {self.length}, got {seg0.length} and {seg1.length}")
        for seg in (seg0, seg1):
            if seg.obs.shape[-1] != self.obs_dim or seg.actions.shape[-1] != self.act_dim:
                raise ValueError(
                    f"segments must have obs_dim {self.obs_dim} and act_dim {self.act_dim}, "
                    f"got {seg.obs.shape[-1]} and {seg.actions.shape[-1]}"
                )
        if not isinstance(teacher, str):
            raise ValueError(f"teacher must be a name (str), got {teacher!r}")
        if times is not None:
            times = np.asarray(times, dtype=np.float64).reshape(-1)
            if len(times) != n:
                raise ValueError(f"got {len(times)} times for {n} labels")
            if not np.isfinite(times).all():
                raise ValueError(f"times must be finite unix times, got {times[~np.isfinite(times)][:3]}")

        if n == 0:
            return
        if teacher not in self.teachers:
            self.teachers.append(teacher)
        part = {**seg0.as_dict("seg0_"), **seg1.as_dict("seg1_")}
        states = [part.get("seg0_states"), part.get("seg1_states")]
        if any(s is not None for s in states) and (
            any(s is None for s in states) or np.shape(states[0])[2:] != np.shape(states[1])[2:]
        ):  # render states are a query's only when both segments have them (alike): else neither keeps them
            part.pop("seg0_states", None)
            part.pop("seg1_states", None)
        for key, value in part.items():
            part[key] = np.asarray(
                value,
                dtype=np.float64
                if key.endswith("states")
                else SEGMENT_ARRAYS[key.removeprefix("seg0_").removeprefix("seg1_")][0],
            )
        part["labels"] = labels
        part["timesteps"] = np.full(n, timestep, dtype=np.int64)
        part["sessions"] = np.full(n, session, dtype=np.int64)
        part["times"] = np.full(n, time.time(), dtype=np.float64) if times is None else times
        part["teacher_ids"] = np.full(n, self.teachers.index(teacher), dtype=np.int64)
        self._parts.append(part)
        self._cache = None

    def arrays(self) -> dict[str, np.ndarray]:
        """All arrays, concatenated (cached until the next :meth:`add`).

        Render states are kept only when every batch of queries has them, for both segments; batches whose states
        are of different widths (a run resumed from a checkpoint recorded before the render state carried the
        episode's layout) are padded with NaN, "not recorded", as :class:`~sb3_sequel.segments.SegmentBuffer` does.
        """
        if self._cache is None:
            if not self._parts:
                self._cache = self._empty()
            else:
                keys = set.intersection(*(set(p) for p in self._parts))
                self._cache = {k: _concatenate([p[k] for p in self._parts], k) for k in sorted(keys)}
                self._parts = [self._cache]
        return self._cache

    def _empty(self) -> dict[str, np.ndarray]:
        out: dict[str, np.ndarray] = {}
        for s in ("seg0_", "seg1_"):
            out[s + "obs"] = np.zeros((0, self.length, self.obs_dim), np.float32)
            out[s + "actions"] = np.zeros((0, self.length, self.act_dim), np.float32)
            out[s + "rewards"] = np.zeros((0, self.length), np.float32)
            out[s + "mask"] = np.zeros((0, self.length), bool)
        for k, dtype in QUERY_ARRAYS.items():
            out[k] = np.zeros(0, dtype)
        return out

    def segments(self, which: int) -> Segments:
        """σ0 (``which=0``) or σ1 (``which=1``) of every query, with the stored length L."""
        check_choice("which", which, (0, 1))
        a = self.arrays()
        p = f"seg{which}_"
        return Segments(a[p + "obs"], a[p + "actions"], a[p + "rewards"], a[p + "mask"], a.get(p + "states"))

    @property
    def labels(self) -> np.ndarray:
        return self.arrays()["labels"]

    def query_teachers(self) -> list[str]:
        """The name of who answered each query."""
        return [self.teachers[i] for i in self.arrays()["teacher_ids"]]

    def info(self) -> dict[str, Any]:
        """A JSON-able summary: sizes, label counts, answers per teacher, sessions and the time span."""
        a = self.arrays()
        labels = a["labels"]
        counts = np.bincount(a["teacher_ids"], minlength=len(self.teachers))
        return {
            "n_queries": len(self),
            "segment_length": self.segment_length,
            "stored_length": self.length,
            "crop_window": self.crop_window,
            "obs_dim": self.obs_dim,
            "act_dim": self.act_dim,
            "labels": {
                "seg0_preferred": int(np.sum(labels == 0.0)),
                "seg1_preferred": int(np.sum(labels == 1.0)),
                "equal": int(np.sum(labels == 0.5)),
            },
            "teachers": {name: int(c) for name, c in zip(self.teachers, counts, strict=True)},
            "sessions": sorted({int(s) for s in a["sessions"]}),
            "first_answer": float(a["times"].min()) if len(labels) else None,
            "last_answer": float(a["times"].max()) if len(labels) else None,
            "has_render_states": "seg0_states" in a,
            "spaces": self.spaces,
        }

    # ----------------------------------------------------------------------------------------- combine / split
    def subset(self, indices: np.ndarray | list[int]) -> PreferenceDataset:
        """The queries at ``indices`` (in that order), with the same teachers list and metadata."""
        idx = np.asarray(indices)
        if idx.dtype == bool or (idx.size and not np.issubdtype(idx.dtype, np.integer)):
            raise ValueError(f"indices must be integers, got dtype {idx.dtype}")
        idx = idx.astype(np.int64).reshape(-1)
        n = len(self)
        if idx.size and (idx.min() < -n or idx.max() >= n):
            raise ValueError(f"indices must be in [0, {n}), got values from {idx.min()} to {idx.max()}")
        out = self._like()
        if idx.size:
            out._parts = [{k: v[idx] for k, v in self.arrays().items()}]
        return out

    def split(self, fraction: float = 0.2, seed: int = 0) -> tuple[PreferenceDataset, PreferenceDataset]:
        """Hold out ``round(fraction × N)`` queries drawn uniformly with ``seed``: returns (train, held_out).

        Both parts keep the original query order. The paper holds out 20% of the collected queries to measure the
        reward model's accuracy.
        """
        check_range("fraction", fraction, 0.0, 1.0)
        seed = check_int("seed", seed, 0)
        n = len(self)
        n_held = int(round(fraction * n))
        held = np.zeros(n, dtype=bool)
        held[np.random.default_rng(seed).permutation(n)[:n_held]] = True
        return self.subset(np.flatnonzero(~held)), self.subset(np.flatnonzero(held))

    @classmethod
    def merge(cls, *datasets: PreferenceDataset) -> PreferenceDataset:
        """One dataset with the queries of all ``datasets``, in the order given.

        All must have the same stored length, crop window, obs/act sizes and (where both describe them) the same
        spaces. Teacher names are merged by name (first appearance first) and the teacher ids remapped. Render states
        are kept only when every dataset has them with the same size.
        """
        if not datasets:
            raise ValueError("merge needs at least one PreferenceDataset")
        for i, ds in enumerate(datasets):
            if not isinstance(ds, PreferenceDataset):
                raise ValueError(f"merge takes PreferenceDataset objects, argument {i} is a {type(ds).__name__}")
        first = datasets[0]
        spaces = next((ds.spaces for ds in datasets if ds.spaces is not None), None)
        for i, ds in enumerate(datasets[1:], start=1):
            for attr in ("length", "crop_window", "obs_dim", "act_dim"):
                if getattr(ds, attr) != getattr(first, attr):
                    raise ValueError(
                        f"cannot merge datasets with different {attr}: dataset 0 has {getattr(first, attr)}, "
                        f"dataset {i} has {getattr(ds, attr)}"
                    )
            if ds.spaces is not None and spaces is not None and ds.spaces != spaces:
                raise ValueError(
                    f"cannot merge datasets recorded in different spaces: {spaces} and, in dataset {i}, {ds.spaces}"
                )
        out = cls(first.length, first.obs_dim, first.act_dim, spaces, first.crop_window)
        parts = []
        for ds in datasets:
            if len(ds) == 0:
                continue
            a = dict(ds.arrays())
            ids = np.empty(len(ds.teachers), dtype=np.int64)
            for j, name in enumerate(ds.teachers):
                if name not in out.teachers:
                    out.teachers.append(name)
                ids[j] = out.teachers.index(name)
            a["teacher_ids"] = ids[a["teacher_ids"]]
            parts.append(a)
        state_shapes = {p["seg0_states"].shape[2:] if "seg0_states" in p else None for p in parts}
        if len(state_shapes) > 1:  # some lack states or their sizes differ: drop them all
            parts = [{k: v for k, v in p.items() if not k.endswith("_states")} for p in parts]
        out._parts = parts
        return out

    # ------------------------------------------------------------------------------------------------ on disk
    def metadata(self) -> dict[str, Any]:
        return {
            "format": FORMAT_NAME,
            "version": FORMAT_VERSION,
            "n_queries": len(self),
            "segment_length": self.length,
            "crop_window": self.crop_window,
            "obs_dim": self.obs_dim,
            "act_dim": self.act_dim,
            "teachers": list(self.teachers),
            "spaces": self.spaces,
            "created_by": f"sb3-sequel {__version__}",
        }

    def state(self) -> dict[str, Any]:
        """The whole dataset as plain data (metadata and arrays), e.g. to keep it inside a checkpoint."""
        return {"metadata": self.metadata(), "arrays": dict(self.arrays())}

    @classmethod
    def from_state(cls, state: dict[str, Any]) -> PreferenceDataset:
        """The dataset of :meth:`state`, checked as :meth:`load` checks files."""
        meta, arrays = state["metadata"], state["arrays"]
        ds = cls(meta["segment_length"], meta["obs_dim"], meta["act_dim"], meta["spaces"], meta.get("crop_window", 0))
        ds.teachers = list(meta["teachers"])
        arrays = _checked_arrays("the dataset state", dict(arrays), {**meta, "n_queries": len(arrays["labels"])})
        if len(arrays["labels"]):
            ds._parts = [arrays]
        return ds

    def _signature(self, base: str) -> tuple[Any, Any]:
        return _stat(base + ".npz"), _stat(base + ".json")

    def take_over(self, path: str | os.PathLike) -> None:
        """Make sure :meth:`save` may write to ``path``, before any answer depends on it: nothing there, the files
        this object wrote or loaded, or a readable dataset without answers (a run that ended before its first
        session leaves one) are fine, and the last are then replaced by the next save. Anything else raises
        ValueError: answers this object did not write (``overwrite`` would destroy them), or files that are not a
        readable dataset."""
        base = dataset_base(path)
        key, signature = os.path.abspath(base), self._signature(base)
        if signature == (None, None) or self._known_files.get(key) == signature:
            return
        try:
            there = PreferenceDataset.load(base)
        except (ValueError, OSError) as exc:
            raise ValueError(f"{base}.npz/.json are not a readable preference dataset ({exc}): move them away first") from exc
        if len(there):
            raise ValueError(f"{base}.npz/.json hold another preference dataset ({len(there)} queries)")
        self._known_files[key] = signature

    def save(self, path: str | os.PathLike, overwrite: bool = False) -> None:
        """Write ``path.npz`` and ``path.json`` (``path`` with or without suffix) atomically.

        Files this object wrote or loaded are replaced silently (the callback saves after every session). Anything
        else already at ``path`` raises ValueError unless ``overwrite=True``: another dataset (it may be the only
        copy of someone's answers), or files that are not one (truncated, corrupted, foreign, or one of the two).
        """
        base = dataset_base(path)
        key = os.path.abspath(base)
        signature = self._signature(base)
        if not overwrite and signature != (None, None) and self._known_files.get(key) != signature:
            try:
                there = PreferenceDataset.load(base)
            except (ValueError, OSError) as exc:
                raise ValueError(
                    f"refusing to overwrite {base}.npz/.json: the files there are not a readable preference dataset "
                    f"({exc}); move them away or pass overwrite=True"
                ) from exc
            raise ValueError(
                f"refusing to overwrite {base}.npz/.json: it holds another preference dataset ({len(there)} queries) "
                "that this one did not write or load; choose another path, or pass overwrite=True to replace it"
            )
        buf = io.BytesIO()
        np.savez(buf, **self.arrays())  # type: ignore[arg-type]  # numpy stubs read ** as allow_pickle
        atomic_write_bytes(base + ".npz", buf.getvalue())
        atomic_write_json(base + ".json", self.metadata())
        self._known_files[key] = self._signature(base)

    @classmethod
    def load(cls, path: str | os.PathLike, drop_invalid: bool = False) -> PreferenceDataset:
        """Read a dataset written by :meth:`save` (any readable version).

        A missing file raises FileNotFoundError; a truncated, corrupted, inconsistent or foreign file, or one of an
        unknown (future) format version, raises ValueError saying which file and what is wrong. So do NaN or infinite
        values in the segments or answer times (naming the array and the first bad query), unless ``drop_invalid``:
        then those queries are left out (with a warning that counts them) and the rest is loaded; the files on disk
        are not changed.
        """
        base = dataset_base(path)
        meta = _read_metadata(base)
        if not os.path.exists(base + ".npz"):
            raise FileNotFoundError(f"{base}.json exists but its arrays {base}.npz are missing")
        try:  # members checked first: no unknown array, none larger than its header says
            arrays = checked_npz(base + ".npz", DATASET_MEMBERS)
        except ValueError as exc:
            raise ValueError(f"{base}.npz is not a readable preference array file (truncated or corrupted): {exc}") from exc
        meta = _newer_arrays(base, arrays, meta)
        ds = cls(meta["segment_length"], meta["obs_dim"], meta["act_dim"], meta["spaces"], meta["crop_window"])
        ds.teachers = list(meta["teachers"])
        arrays = _checked_arrays(base, arrays, meta)
        bad = _invalid_rows(arrays)
        if bad.any():
            if not drop_invalid:
                key = next(k for k in sorted(arrays) if _row_invalid(arrays[k]).any())
                first = int(np.flatnonzero(_row_invalid(arrays[key]))[0])
                raise ValueError(
                    f"{base}.npz: array {key!r} holds NaN or infinite values ({int(bad.sum())} of {len(bad)} queries, "
                    f"the first is query {first}); load it with drop_invalid=True (sb3-sequel reward-fit --drop-invalid) "
                    "to leave those queries out"
                )
            left_out = f"left out {int(bad.sum())} of {len(bad)} queries with NaN or infinite values"
            warnings.warn(f"{base}.npz: {left_out}", stacklevel=2)
            arrays = {k: v[~bad] for k, v in arrays.items()}
        if len(arrays["labels"]):
            ds._parts = [arrays]
        if not bad.any():  # a dataset with rows left out is not what is on disk: save() must not replace it silently
            ds._known_files[os.path.abspath(base)] = ds._signature(base)
        return ds

    # ------------------------------------------------------------------------------------------------ export
    def export(self, path: str | os.PathLike, format: str | None = None, overwrite: bool = False) -> str:
        """Write the queries for other tools; returns the path written. ``format`` defaults to ``path``'s suffix.
        An existing file at ``path`` is a ValueError unless ``overwrite=True``, and a dataset's own ``.npz`` or
        ``.json`` (this one's or another's) is never written over.

        - ``csv``: one row per query, no segments: ``query`` (index into the arrays), ``label``, ``preferred``
          (``seg0``, ``seg1`` or ``equal``), ``teacher``, ``timestep``, ``session``, ``time`` (unix seconds),
          ``time_utc`` (ISO 8601), ``seg0_return`` / ``seg1_return`` (true returns), ``seg0_steps`` / ``seg1_steps``
          (real, non-absorbing steps). Pair it with the ``.npz`` for the segments.
        - ``jsonl``: one JSON object per line and query, self-contained: ``query``, ``label``, ``teacher``,
          ``timestep``, ``session``, ``time`` and ``seg0`` / ``seg1``, each ``{"obs": [[…] per step], "actions",
          "rewards", "mask"}`` (float32 values written exactly, as decimal doubles). Strict JSON has no NaN or
          infinity: a query holding one (recorded with ``check_finite=False``) is a ValueError naming it, and
          nothing is written.
        """
        path = os.fspath(path)
        if format is None:
            format = os.path.splitext(path)[1].lstrip(".").lower()
        check_choice("format", format, EXPORT_FORMATS)
        if path.endswith((".npz", ".json")) and len(dataset_files(path)) == 2:
            raise ValueError(f"refusing to export over {path}: it is half of the preference dataset {dataset_base(path)}")
        if os.path.exists(path) and not overwrite:
            raise ValueError(f"refusing to overwrite {path}: it exists; choose another path, or pass overwrite=True")
        a = self.arrays()
        teachers = self.query_teachers()
        if format == "csv":
            buf = io.StringIO()
            writer = csv.writer(buf, lineterminator="\n")
            writer.writerow(
                [
                    "query",
                    "label",
                    "preferred",
                    "teacher",
                    "timestep",
                    "session",
                    "time",
                    "time_utc",
                    "seg0_return",
                    "seg1_return",
                    "seg0_steps",
                    "seg1_steps",
                ]
            )
            preferred = {0.0: "seg0", 1.0: "seg1", 0.5: "equal"}
            r0, r1 = a["seg0_rewards"].sum(1, dtype=np.float64), a["seg1_rewards"].sum(1, dtype=np.float64)
            for i in range(len(self)):
                y = float(a["labels"][i])
                t = float(a["times"][i])
                writer.writerow(
                    [
                        i,
                        y,
                        preferred[y],
                        teachers[i],
                        int(a["timesteps"][i]),
                        int(a["sessions"][i]),
                        repr(t),
                        time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(t)),
                        repr(float(r0[i])),
                        repr(float(r1[i])),
                        int(a["seg0_mask"][i].sum()),
                        int(a["seg1_mask"][i].sum()),
                    ]
                )
            data = buf.getvalue().encode()
        else:
            lines = []
            for i in range(len(self)):
                row: dict[str, Any] = {
                    "query": i,
                    "label": float(a["labels"][i]),
                    "teacher": teachers[i],
                    "timestep": int(a["timesteps"][i]),
                    "session": int(a["sessions"][i]),
                    "time": float(a["times"][i]),
                }
                for s in ("seg0", "seg1"):
                    row[s] = {k: a[f"{s}_{k}"][i].tolist() for k in SEGMENT_ARRAYS}
                try:
                    lines.append(json.dumps(row, allow_nan=False))
                except ValueError:
                    raise ValueError(
                        f"query {i} holds a NaN or infinite value, which JSON cannot represent: leave it out "
                        "(subset) or export as csv"
                    ) from None
            data = ("\n".join(lines) + ("\n" if lines else "")).encode()
        atomic_write_bytes(path, data)
        return path


def _read_metadata(base: str) -> dict[str, Any]:
    """The JSON half of a dataset, checked and completed with the defaults of optional keys."""
    name = base + ".json"
    try:
        with open(name, "rb") as f:
            meta = json.loads(f.read().decode("utf-8"))
    except FileNotFoundError:
        raise FileNotFoundError(f"no preference dataset at {base} ({name} does not exist)") from None
    except (UnicodeDecodeError, json.JSONDecodeError, RecursionError) as exc:  # RecursionError: nested too deeply
        raise ValueError(f"{name} is not valid JSON (truncated or corrupted): {exc or 'nested too deeply'}") from None
    if not isinstance(meta, dict) or meta.get("format") != FORMAT_NAME:
        found = meta.get("format") if isinstance(meta, dict) else type(meta).__name__
        raise ValueError(f"{name} is not an sb3-sequel preference dataset (format={found!r}, expected {FORMAT_NAME!r})")
    version = meta.get("version")
    if isinstance(version, bool) or not isinstance(version, int) or version < 1:
        raise ValueError(f"{name} has an invalid format version {version!r}; versions are integers starting at 1")
    if version not in READABLE_VERSIONS:
        raise ValueError(
            f"{name} has format version {version}, written by a newer sb3-sequel; this sb3-sequel ({__version__}) reads "
            f"version(s) {', '.join(map(str, READABLE_VERSIONS))}: upgrade sb3-sequel to read it"
        )
    meta.setdefault("crop_window", 0)
    meta.setdefault("spaces", None)
    for key, low in (("n_queries", 0), ("segment_length", 1), ("obs_dim", 1), ("act_dim", 0), ("crop_window", 0)):
        value = meta.get(key)
        if isinstance(value, bool) or not isinstance(value, int) or value < low:
            raise ValueError(f"{name}: {key!r} must be an integer >= {low}, got {value!r}")
    if 2 * meta["crop_window"] >= meta["segment_length"]:
        raise ValueError(
            f"{name}: crop_window {meta['crop_window']} leaves no judged steps of segment_length {meta['segment_length']}"
        )
    teachers = meta.get("teachers")
    if not isinstance(teachers, list) or not all(isinstance(t, str) for t in teachers):
        raise ValueError(f"{name}: 'teachers' must be a list of names, got {teachers!r}")
    if meta["spaces"] is not None and not isinstance(meta["spaces"], dict):
        raise ValueError(f"{name}: 'spaces' must be an object or null, got {meta['spaces']!r}")
    return meta


def _row_invalid(values: np.ndarray) -> np.ndarray:
    """(N,) True where a float array holds a NaN or an infinity in that query's row."""
    if values.dtype.kind != "f" or len(values) == 0:
        return np.zeros(len(values), dtype=bool)
    return ~np.isfinite(values.reshape(len(values), -1)).all(axis=1)


def _invalid_rows(arrays: dict[str, np.ndarray]) -> np.ndarray:
    """(N,) True for the queries whose segments or answer time hold non-finite values (render states are not
    checked: NaN there marks values not recorded, and they only draw clips)."""
    n = len(arrays["labels"])
    bad = np.zeros(n, dtype=bool)
    for key, value in arrays.items():
        if not key.endswith("_states"):
            bad |= _row_invalid(value)
    return bad


def _concatenate(parts: list[np.ndarray], key: str) -> np.ndarray:
    """``parts`` of the array ``key`` one after another; render states of different widths padded with NaN first."""
    if key.endswith("_states") and len({p.shape[-1] for p in parts}) > 1:
        width = max(p.shape[-1] for p in parts)
        parts = [pad_last_axis(p, width) for p in parts]
    return np.concatenate(parts)


def _newer_arrays(base: str, arrays: dict[str, np.ndarray], meta: dict[str, Any]) -> dict[str, Any]:
    """``meta`` for arrays saved after it: :meth:`PreferenceDataset.save` writes the ``.npz`` first, so a save
    interrupted between its two files leaves a ``.npz`` with more queries than the ``.json`` says. Those arrays are
    the newer, complete ones and are loaded (with a warning) when nothing else can have changed: their teachers are
    among the ``.json``'s. Anything else stays an error (:func:`_checked_arrays`)."""
    labels, ids = arrays.get("labels"), arrays.get("teacher_ids")
    n = meta.get("n_queries")
    if labels is None or ids is None or not isinstance(n, int) or labels.ndim != 1 or len(labels) <= n:
        return meta
    if len(ids) != len(labels) or (len(ids) and not 0 <= int(np.min(ids)) <= int(np.max(ids)) < len(meta["teachers"])):
        return meta
    warnings.warn(
        f"{base}.json says {n} queries but {base}.npz holds {len(labels)}: a save was interrupted between the two "
        f"files; the {len(labels)} queries of the .npz (written first) are loaded, and the next save rewrites both",
        stacklevel=3,
    )
    return {**meta, "n_queries": int(len(labels))}


def _checked_arrays(base: str, arrays: dict[str, np.ndarray], meta: dict[str, Any]) -> dict[str, np.ndarray]:
    """The arrays of a dataset in their canonical dtypes, after checking names, shapes and values against ``meta``."""
    n, length = meta["n_queries"], meta["segment_length"]
    name = base + ".npz"
    scalar = next((key for key in sorted(arrays) if np.ndim(arrays[key]) == 0), None)
    if scalar is not None:
        raise ValueError(f"{name}: array {scalar!r} is a single value, expected one row per query")
    if "labels" in arrays and len(arrays["labels"]) != n:
        raise ValueError(
            f"{name} holds {len(arrays['labels'])} queries but {base}.json says {n} "
            "(the two files come from different saves, e.g. a save interrupted between them)"
        )
    expected: dict[str, tuple[tuple[int, ...], Any]] = {k: ((n,), dtype) for k, dtype in QUERY_ARRAYS.items()}
    for s in ("seg0_", "seg1_"):
        for key, (dtype, extra) in SEGMENT_ARRAYS.items():
            last = {"obs": (meta["obs_dim"],), "actions": (meta["act_dim"],)}.get(key, ())
            expected[s + key] = ((n, length, *last) if extra else (n, length), dtype)
    has_states = ["seg0_states" in arrays, "seg1_states" in arrays]
    if any(has_states):
        if not all(has_states):
            raise ValueError(f"{name} holds render states for only one of the two segments")
        k = arrays["seg0_states"].shape[2:]
        for s in ("seg0_states", "seg1_states"):
            expected[s] = ((n, length, *k), np.float64)
    out = {}
    for key, (shape, dtype) in expected.items():
        if key not in arrays:
            raise ValueError(f"{name} has no array {key!r} (arrays found: {sorted(arrays)})")
        value = arrays[key]
        if value.shape != shape:
            raise ValueError(f"{name}: array {key!r} has shape {value.shape}, expected {shape}")
        kinds = "b" if dtype is np.bool_ else "iu" if np.issubdtype(dtype, np.integer) else "fiu"
        if value.dtype.kind not in kinds:
            raise ValueError(f"{name}: array {key!r} has dtype {value.dtype}, expected {np.dtype(dtype)}")
        out[key] = value.astype(dtype, copy=False)
    if not np.all(np.isin(out["labels"], (0.0, 0.5, 1.0))):
        raise ValueError(f"{name}: labels must be 0, 0.5 or 1, found {np.unique(out['labels'])}")
    ids = out["teacher_ids"]
    if n and (ids.min() < 0 or ids.max() >= len(meta["teachers"])):
        raise ValueError(
            f"{name}: teacher_ids must index the {len(meta['teachers'])} teachers of {base}.json, "
            f"found values from {ids.min()} to {ids.max()}"
        )
    return out
