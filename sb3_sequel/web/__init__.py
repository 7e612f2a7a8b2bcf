"""The labeling web app: a page on 127.0.0.1 where a person compares two looping clips and says which is better.

It is served by :class:`~sb3_sequel.teachers.human.HumanTeacher` during training (its ``label()`` blocks until the
session is answered) and by ``sb3-sequel label RUN_DIR`` for the pending queries of a run directory. Both print a URL
such as ``http://127.0.0.1:PORT/?token=TOKEN``; the page shows the task description, the two segments side by side,
progress, and four answers:

=============================  ==================================  =====================================
answer                         keys                                label
=============================  ==================================  =====================================
left is better (σ0 ≻ σ1)       ←, A, 1                             0
right is better (σ1 ≻ σ0)      →, D, 3                             1
equally good                   ↓, E, 2, =                          0.5
skip (can't tell)              S, 0, space                         dropped (never enters D_l)
=============================  ==================================  =====================================

HTTP API
--------

Every request must carry the access token, as ``?token=TOKEN``, as an ``X-Token: TOKEN`` header or as
``Authorization: Bearer TOKEN``; without it the answer is ``401``. Bodies and answers are JSON.

``GET /api/query``
    The next pending query: ``{"done": false, "session": 0, "query": 3, "segment_length": 50, "task": "...",
    "clips": {"left": "/clips/session_0000/q0003_0.webp", "right": "/clips/session_0000/q0003_1.webp"},
    "progress": {...}}``, or ``{"done": true, "progress": {...}}`` when nothing is pending (during training the next
    session's queries appear later: poll). Asking twice returns the same query until it is answered.

``POST /api/answer`` with ``{"session": 0, "query": 3, "choice": "left" | "right" | "equal" | "skip"}``
    Records the answer on disk (appended to ``answers.jsonl``, flushed and fsynced) *before* replying
    ``200 {"ok": true, "answer": {"query": 3, "choice": "left", "label": 0.0, "time": ..., ...}, "progress": {...}}``.
    Rejected, with nothing written: ``422`` for a malformed body (missing or extra keys, a string or float where an
    integer belongs, an unknown choice), ``404`` for an unknown session or query, ``409`` for a query already
    answered or a session already closed.

``GET /api/status``
    ``{"progress": {...}, "sessions": [{"session": 0, "n_queries": 10, "answered": 4, "pending": 6, "closed": null,
    "task": "...", "env_id": "Hopper-v5"}, ...]}``.

``GET /clips/session_NNNN/qNNNN_S.webp``
    The looping clip of query NNNN, side S (0 = left σ0, 1 = right σ1), drawn on first request if the background
    worker has not drawn it yet (``503`` if that takes too long). Only those files are served: the path is resolved
    and must lie directly in a session folder of the run directory, anything else is ``404``.

``GET /``
    The page itself.

``progress`` is ``{"session": 0, "session_answered": 4, "session_total": 10, "overall_answered": 24,
"overall_asked": 30, "overall_budget": 1000, "pending": 6}`` (``overall_budget`` is null when unknown).

A labeling script therefore loops: ``GET /api/query`` → decide → ``POST /api/answer`` until ``done``.
The on-disk layout is described in :mod:`sb3_sequel.web.store`.
"""

from sb3_sequel.web.app import LabelServer, create_app, new_token
from sb3_sequel.web.clips import ClipWorker
from sb3_sequel.web.store import CHOICES, AnswerRejected, LabelStore, Session

__all__ = ["CHOICES", "AnswerRejected", "ClipWorker", "LabelServer", "LabelStore", "Session", "create_app", "new_token"]
