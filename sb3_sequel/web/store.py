"""The on-disk state of human labeling: sessions of queries, their answers, and their clips.

Layout under ``RUN_DIR/human/`` (one folder per feedback session)::

    session_0000/
      queries.npz     seg0_* / seg1_* arrays of Segments (obs, actions, rewards, mask, states): written atomically
      answers.jsonl   one JSON object per answer, appended, flushed and fsynced before the answer is acknowledged
      meta.json       {"format": "sb3_sequel.human_session", "version": 1, "session", "n_queries", "segment_length",
                       "env_id", "env_kwargs", "task", "teacher", "created"}: written atomically, last, so a folder
                       without it is an interrupted creation and is ignored
      closed.json     written when the training loop took the labels (``reason``: complete / timeout / closed)
      q0003_0.webp    clip of query 3, left segment (σ0); ``_1`` is the right one (σ1); rendered on demand

An answer line is ``{"query": 3, "choice": "left", "label": 0.0, "time": <unix>, "response_seconds": 4.2}`` with
choice/label left/0, right/1, equal/0.5 and skip/null. The first answer of a query counts: the server refuses a
second one (409), and an answer whose write failed (a full disk) is truncated back before the failure is reported,
so every line on disk was acknowledged and none was refused. A torn last line (the
process was killed while writing it) is skipped by readers and ended with a newline before the next append, so at most
the answer being written is lost. A query is *pending* while its session is not closed and it has no answer.

Only one process serves a run directory at a time (an exclusive ``flock`` on ``human/.lock``, released by the
kernel even when the process is killed).
"""

from __future__ import annotations

import errno
import fcntl
import io
import json
import math
import os
import re
import threading
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from sb3_sequel.segments import Segments
from sb3_sequel.utils import atomic_write_bytes, atomic_write_json, checked_npz

FORMAT_NAME = "sb3_sequel.human_session"
FORMAT_VERSION = 1
#: The answers a person can give, and the label each one becomes (NaN: skipped, the query is dropped).
CHOICES: dict[str, float] = {"left": 0.0, "right": 1.0, "equal": 0.5, "skip": math.nan}
#: the members of a session's ``queries.npz`` (render states are optional); any other is refused
QUERY_MEMBERS = frozenset(f"{s}{k}" for s in ("seg0_", "seg1_") for k in ("obs", "actions", "rewards", "mask", "states"))
SESSION_RE = re.compile(r"^session_(\d{4,})$")
CLIP_RE = re.compile(r"^q(\d{4,})_([01])\.(webp|gif)$")


class AnswerRejected(Exception):
    """An answer that must change nothing; ``status`` is the HTTP status that says why (404 unknown, 409 conflict)."""

    def __init__(self, status: int, message: str) -> None:
        super().__init__(message)
        self.status = status
        self.message = message


@dataclass
class Session:
    """One feedback session on disk: its queries' metadata and the answers given so far."""

    index: int
    path: Path
    meta: dict[str, Any]
    answers: dict[int, dict[str, Any]] = field(default_factory=dict)
    closed: dict[str, Any] | None = None
    _segments: tuple[Segments, Segments] | None = None
    _first_pending: int = 0

    @property
    def name(self) -> str:
        return self.path.name

    @property
    def n_queries(self) -> int:
        return int(self.meta["n_queries"])

    def pending(self) -> list[int]:
        if self.closed is not None:
            return []
        return [q for q in range(self.n_queries) if q not in self.answers]

    def pending_count(self) -> int:
        """``len(self.pending())`` without listing them (the server asks it at every request)."""
        return 0 if self.closed is not None else self.n_queries - len(self.answers)

    def first_pending(self) -> int | None:
        """The lowest query without an answer (None when there is none or the session is closed); amortized O(1):
        answers only ever get added, so every query below the last one found stays answered."""
        if self.closed is not None:
            return None
        q = self._first_pending
        while q < self.n_queries and q in self.answers:
            q += 1
        self._first_pending = q
        return q if q < self.n_queries else None

    def segments(self) -> tuple[Segments, Segments]:
        """(σ0, σ1) of all queries, read from ``queries.npz`` once."""
        if self._segments is None:
            arrays = checked_npz(self.path / "queries.npz", QUERY_MEMBERS)
            left, right = (
                Segments(
                    arrays[p + "obs"],
                    arrays[p + "actions"],
                    arrays[p + "rewards"],
                    arrays[p + "mask"],
                    arrays.get(p + "states"),
                )
                for p in ("seg0_", "seg1_")
            )
            self._segments = (left, right)
        return self._segments

    def labels(self) -> np.ndarray:
        """(n_queries,) labels: 0 / 0.5 / 1 for answered queries, NaN for skipped and unanswered ones."""
        out = np.full(self.n_queries, np.nan)
        for q, answer in self.answers.items():
            out[q] = np.nan if answer["label"] is None else float(answer["label"])
        return out

    def clip_path(self, query: int, side: int, suffix: str) -> Path:
        return self.path / f"q{query:04d}_{side}{suffix}"


def _valid_answer(record: Any) -> str | None:
    """Why a line of ``answers.jsonl`` is not an answer (None when it is one)."""
    if not isinstance(record, dict):
        return "not a JSON object"
    if not isinstance(record.get("query"), int) or isinstance(record.get("query"), bool) or record["query"] < 0:
        return f"'query' must be a non-negative integer, got {record.get('query')!r}"
    choice = record.get("choice")
    if choice not in CHOICES:
        return f"'choice' must be one of {sorted(CHOICES)}, got {choice!r}"
    if "label" not in record:
        return "no 'label'"
    expected = CHOICES[choice]
    label = record["label"]
    if not (label is None if math.isnan(expected) else isinstance(label, (int, float)) and label == expected):
        return f"'label' {label!r} does not match the choice {choice!r}"
    when = record.get("time")
    if isinstance(when, bool) or not isinstance(when, (int, float)) or not math.isfinite(when):
        return f"'time' must be a finite number, got {when!r}"
    return None


def _read_answers(path: Path) -> dict[int, dict[str, Any]]:
    """The answers of ``answers.jsonl`` (the first answer to each query counts).

    A line cut short by a killed process (the last one, without its newline) is ignored; any other line that is
    not a whole, consistent answer is skipped with a warning that gives its line number, so that one bad line never
    stops training nor counts as an answer.
    """
    answers: dict[int, dict[str, Any]] = {}
    if not path.exists():
        return answers
    with open(path, "rb") as f:
        lines = f.read().split(b"\n")
    for number, line in enumerate(lines, start=1):
        if not line.strip():
            continue
        torn = number == len(lines)  # no newline after it: the write was cut
        try:
            record = json.loads(line)
        except (json.JSONDecodeError, UnicodeDecodeError, RecursionError):
            if not torn:
                warnings.warn(f"{path}:{number}: skipped a line that is not JSON", stacklevel=2)
            continue
        problem = _valid_answer(record)
        if problem is not None:
            if not torn:
                warnings.warn(f"{path}:{number}: skipped a malformed answer ({problem})", stacklevel=2)
            continue
        answers.setdefault(record["query"], record)
    return answers


def _open_for_append(path: Path) -> int:
    """Open ``answers.jsonl`` for appending (a descriptor, no buffer: each answer is one ``write`` of its whole line),
    first ending a torn last line left by a killed process; a symbolic link is refused (``O_NOFOLLOW``), so no answer
    is ever appended to a file outside the run directory.

    The torn line is ended, not cut off: a record that is complete but lacks only its newline stays valid, and a
    fragment becomes a line of its own that readers skip.
    """
    try:
        fd = os.open(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT | os.O_NOFOLLOW | os.O_CLOEXEC, 0o644)
    except OSError as exc:
        if exc.errno == errno.ELOOP:
            why = "the session's answer file is a symbolic link; answers are not written through it"
            raise AnswerRejected(500, why) from None
        raise
    if os.fstat(fd).st_size > 0:
        with open(path, "rb") as f:
            f.seek(-1, os.SEEK_END)
            torn = f.read(1) != b"\n"
        if torn:
            _append(fd, b"\n")
    return fd


def _append(fd: int, data: bytes) -> None:
    """Append ``data`` durably (one ``write``, then ``fsync``), or leave the file exactly as it was and raise: a write
    that fails or is cut short (a full disk) is truncated back, so no byte of it waits in a buffer to reach the disk
    with a later answer.

    :raises OSError: what the write or the fsync raised (ENOSPC for a short write)
    """
    size = os.fstat(fd).st_size
    try:
        written = os.write(fd, data)
        if written != len(data):
            raise OSError(errno.ENOSPC, f"only {written} of {len(data)} bytes were written")
        os.fsync(fd)
    except OSError:
        try:
            os.ftruncate(fd, size)
            os.fsync(fd)
        except OSError:  # the truncation of a file that only grew cannot fail for want of space; nothing else to do
            pass
        raise


class LabelStore:
    """All labeling sessions of one run directory, safe to use from the web server's threads and the training loop.

    :param root: the ``RUN_DIR/human`` folder (created if missing)
    :param budget: total feedback budget shown as overall progress (None: unknown)
    :param lock: take the exclusive lock on the folder (one serving process per run directory)
    """

    def __init__(self, root: str | os.PathLike, budget: int | None = None, lock: bool = True) -> None:
        self.root = Path(root).resolve()
        self.root.mkdir(parents=True, exist_ok=True)
        self.budget = budget
        self._lock_file = None
        if lock:
            try:  # O_NOFOLLOW: a link named .lock must not make (or lock) a file outside the run directory
                fd = os.open(self.root / ".lock", os.O_WRONLY | os.O_CREAT | os.O_NOFOLLOW | os.O_CLOEXEC, 0o644)
            except OSError as exc:
                if exc.errno == errno.ELOOP:
                    raise ValueError(f"{self.root / '.lock'} is a symbolic link; remove it") from None
                raise
            self._lock_file = os.fdopen(fd, "a")  # held until close()
            try:
                fcntl.flock(self._lock_file, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError:
                self._lock_file.close()
                self._lock_file = None
                raise RuntimeError(f"another sb3-sequel process is serving labeling sessions of {self.root}") from None
        self.cond = threading.Condition()
        #: sessions that the server shows (None: every open session, for offline labeling)
        self.serving: set[int] | None = None
        self.sessions: dict[int, Session] = {}
        #: answers.jsonl of each session answered in, open for appending (descriptors: no buffer shared by answers)
        self._writers: dict[int, int] = {}
        #: kinds of write failure already logged (each is logged once, not once per answer)
        self._failures_logged: set[str] = set()
        self._shown_at: dict[tuple[int, int], float] = {}
        for child in sorted(self.root.iterdir()):
            m = SESSION_RE.match(child.name)
            if m and (child / "meta.json").exists():
                session = self._load_session(int(m.group(1)), child)
                if session is not None:
                    self.sessions[session.index] = session

    def _load_session(self, index: int, path: Path) -> Session | None:
        try:
            meta = json.loads((path / "meta.json").read_text())
        except (OSError, json.JSONDecodeError, UnicodeDecodeError, RecursionError):
            return None
        if meta.get("format") != FORMAT_NAME or meta.get("version") != FORMAT_VERSION:
            return None
        answers = {q: a for q, a in _read_answers(path / "answers.jsonl").items() if 0 <= q < int(meta["n_queries"])}
        closed = None
        if (path / "closed.json").exists():
            try:
                closed = json.loads((path / "closed.json").read_text())
            except (json.JSONDecodeError, UnicodeDecodeError, RecursionError):
                closed = {"reason": "unknown"}
        return Session(index, path, meta, answers, closed)

    def close(self) -> None:
        with self.cond:
            for writer in self._writers.values():
                os.close(writer)
            self._writers.clear()
        if self._lock_file is not None:
            fcntl.flock(self._lock_file, fcntl.LOCK_UN)
            self._lock_file.close()
            self._lock_file = None

    # ------------------------------------------------------------------------------------------------ sessions
    def create_session(self, seg0: Segments, seg1: Segments, **meta: Any) -> Session:
        """Write a new session (queries first, metadata last) and return it; it is pending from then on."""
        n = len(seg0)
        if len(seg1) != n or n == 0:
            raise ValueError(f"a session needs the same positive number of left and right segments, got {n} and {len(seg1)}")
        if seg0.length != seg1.length:
            raise ValueError(f"left and right segments must have the same length, got {seg0.length} and {seg1.length}")
        with self.cond:
            existing = [int(m.group(1)) for c in self.root.iterdir() if (m := SESSION_RE.match(c.name))]
            index = max(existing, default=-1) + 1
            path = self.root / f"session_{index:04d}"
            path.mkdir()
            buf = io.BytesIO()
            arrays: dict[str, Any] = {**seg0.as_dict("seg0_"), **seg1.as_dict("seg1_")}
            np.savez(buf, **arrays)
            atomic_write_bytes(path / "queries.npz", buf.getvalue())
            atomic_write_bytes(path / "answers.jsonl", b"")
            full_meta = {
                "format": FORMAT_NAME,
                "version": FORMAT_VERSION,
                "session": index,
                "n_queries": n,
                "segment_length": seg0.length,
                "created": time.time(),
                **meta,
            }
            atomic_write_json(path / "meta.json", full_meta)
            session = Session(index, path, full_meta, _segments=(seg0, seg1))
            self.sessions[index] = session
            self.cond.notify_all()
            return session

    def find_resumable(self, seg0: Segments, seg1: Segments) -> Session | None:
        """The newest open session holding exactly these queries (a restarted run asking the same again), or None."""
        with self.cond:
            for session in sorted(self.sessions.values(), key=lambda s: -s.index):
                if session.closed is not None or session.n_queries != len(seg0):
                    continue
                a, b = session.segments()
                if all(
                    np.array_equal(x, y)
                    for x, y in (
                        (a.obs, seg0.obs),
                        (b.obs, seg1.obs),
                        (a.actions, seg0.actions),
                        (b.actions, seg1.actions),
                        (a.mask, seg0.mask),
                        (b.mask, seg1.mask),
                    )
                ):
                    return session
        return None

    def close_session(self, session: Session, reason: str) -> np.ndarray:
        """Mark a session as consumed (its unanswered queries stop being pending) and return its labels
        (:meth:`Session.labels`), read under the same lock: every answer the server acknowledged before the close is
        in them, and every answer after it is refused (409)."""
        with self.cond:
            labels = session.labels()
            session.closed = {"reason": reason, "time": time.time(), "answered": len(session.answers)}
            atomic_write_json(session.path / "closed.json", session.closed)
            writer = self._writers.pop(session.index, None)
            if writer is not None:
                os.close(writer)
            self.cond.notify_all()
            return labels

    # ------------------------------------------------------------------------------------------------ queries
    def pending(self) -> list[tuple[Session, int]]:
        """(session, query) pairs still to be answered, oldest session first, among the sessions being served."""
        with self.cond:
            out: list[tuple[Session, int]] = []
            for index in sorted(self.sessions):
                if self.serving is None or index in self.serving:
                    session = self.sessions[index]
                    out.extend((session, q) for q in session.pending())
            return out

    def next_query(self) -> tuple[Session, int] | None:
        """The next pending query (and remember when it was shown, for the response time)."""
        with self.cond:
            for index in sorted(self.sessions):
                if self.serving is None or index in self.serving:
                    session = self.sessions[index]
                    query = session.first_pending()
                    if query is not None:
                        self._shown_at.setdefault((session.index, query), time.time())
                        return session, query
            return None

    def answer(self, session_index: int, query: int, choice: str, source: str = "web") -> dict[str, Any]:
        """Record an answer durably (one write of its line, then fsync) before returning it.

        No message repeats a value of the request (a query id may be thousands of digits long).

        :raises AnswerRejected: (nothing is written) for an unknown session or query, a closed session, a session not
            being served, an already answered query or an unknown choice; with status 500 when the write failed (a
            full disk, a write-protected folder): ``answers.jsonl`` is then exactly as it was before
        """
        if choice not in CHOICES:
            raise AnswerRejected(422, f"choice must be one of {sorted(CHOICES)}")
        with self.cond:
            session = self.sessions.get(session_index)
            if session is not None and session.closed is not None:  # it was served: the person is told it closed
                raise AnswerRejected(409, f"this session is closed (reason: {session.closed.get('reason')})")
            if session is None or (self.serving is not None and session_index not in self.serving):
                raise AnswerRejected(404, "no such session is being labeled")
            if not 0 <= query < session.n_queries:
                raise AnswerRejected(404, f"the session has no such query (it has {session.n_queries})")
            if query in session.answers:
                raise AnswerRejected(409, "this query is already answered")
            label = CHOICES[choice]
            now = time.time()
            record = {
                "query": query,
                "choice": choice,
                "label": None if math.isnan(label) else label,
                "time": now,
                "source": source,
            }
            shown = self._shown_at.pop((session_index, query), None)
            if shown is not None:
                record["response_seconds"] = round(now - shown, 3)
            path = session.path / "answers.jsonl"
            try:
                writer = self._writers.get(session_index)
                if writer is None:
                    writer = self._writers[session_index] = _open_for_append(path)
                _append(writer, (json.dumps(record, sort_keys=True) + "\n").encode())
            except OSError as exc:
                if shown is not None:  # shown again: the response time still counts from the first showing
                    self._shown_at[(session_index, query)] = shown
                kind = errno.errorcode.get(exc.errno or 0, type(exc).__name__)
                if kind not in self._failures_logged:
                    self._failures_logged.add(kind)
                    warnings.warn(f"{path}: an answer could not be written ({exc.strerror or exc}); nothing of it "
                                  "was kept (further failures of this kind are not logged)", stacklevel=2)  # fmt: skip
                raise AnswerRejected(500, f"the answer could not be saved ({exc.strerror or kind}); nothing was "
                                          "recorded: answer again once the problem is fixed") from None  # fmt: skip
            session.answers[query] = record
            self.cond.notify_all()
            return record

    def wait(self, session: Session, timeout: float | None) -> bool:
        """Block until every query of ``session`` is answered (True) or ``timeout`` seconds passed (False)."""
        deadline = None if timeout is None else time.monotonic() + timeout
        with self.cond:
            while session.pending():
                left = None if deadline is None else deadline - time.monotonic()
                if left is not None and left <= 0:
                    return False
                self.cond.wait(timeout=1.0 if left is None else min(left, 1.0))
            return True

    def progress(self, session: Session | None = None) -> dict[str, Any]:
        """Counts for the page: this session's answered/total and the overall answered/asked/budget."""
        with self.cond:
            out: dict[str, Any] = {
                "overall_answered": sum(len(s.answers) for s in self.sessions.values()),
                "overall_asked": sum(s.n_queries for s in self.sessions.values()),
                "overall_budget": self.budget,
                "pending": sum(
                    s.pending_count() for i, s in self.sessions.items() if self.serving is None or i in self.serving
                ),
            }
            if session is not None:
                out.update(
                    {"session": session.index, "session_answered": len(session.answers), "session_total": session.n_queries}
                )
            return out
