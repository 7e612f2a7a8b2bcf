"""A person answers the queries in a browser: the teacher of the paper's human study.

:class:`HumanTeacher` is used by :class:`~sb3_sequel.PreferenceCallback` like the scripted teacher: each
``label()`` call writes the session's queries to ``RUN_DIR/human/session_NNNN/``, serves them on a local page
(:mod:`sb3_sequel.web`, whose docstring lists the HTTP API) and blocks until every query is answered or ``timeout``
seconds passed; unanswered and skipped queries come back as NaN (dropped), never guessed.

``sb3-sequel label RUN_DIR`` (:func:`label_main`) serves the pending queries of a run directory without training, e.g.
after the training process was stopped in the middle of a session. Every answer is on disk before the page moves on,
so a process killed at any moment loses at most the answer being clicked, and a restart shows only what is left.
A restarted run that asks the very same queries again (same segments) resumes the open session instead of asking
twice.

Segments need render states to be drawn: wrap the training env with :func:`sb3_sequel.render.with_render_state`.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
import warnings
import webbrowser
from typing import Any

import numpy as np

from sb3_sequel.dataset import PreferenceDataset
from sb3_sequel.render import RenderFn, SegmentRenderer
from sb3_sequel.segments import Segments
from sb3_sequel.teachers.base import Teacher
from sb3_sequel.web.app import LabelServer, create_app, is_loopback, new_token
from sb3_sequel.web.clips import ClipWorker
from sb3_sequel.web.store import LabelStore, Session


def _print(message: str) -> None:
    print(f"[sb3-sequel] {message}", flush=True)


class HumanTeacher(Teacher):
    """Asks a person through a local web page; ``label()`` blocks while the session is being answered.

    The server starts on the first ``label()`` call and keeps running (same URL) until :meth:`close`; between
    sessions the page waits for the next one by itself.

    :param run_dir: the run directory; sessions, answers and clips go to ``run_dir/human/``
    :param env_id: gymnasium id of the training env, to build the :class:`~sb3_sequel.render.SegmentRenderer`
    :param env_kwargs: keyword arguments the training env was made with (stored, so that ``sb3-sequel label`` can
        rebuild the renderer)
    :param render_fn: draw segments with this instead (one segment → (L, H, W, 3) uint8 frames; an ``fps`` attribute
        sets the clip rate); used on the clip worker's thread only
    :param task: the task description shown above the clips ("prefer the robot that collects stars safely")
    :param timeout: seconds to wait per session; then the unanswered queries are dropped (None: wait forever)
    :param max_feedback: the overall label budget shown as progress (None: read ``run_dir/progress.json`` if any)
    :param host: address to bind; loopback by default (anything else is reachable from other machines)
    :param port: TCP port, 0 for a free one
    :param token: access token of the URL (None: a fresh random one)
    :param width: clip width in pixels (MuJoCo envs)
    :param height: clip height in pixels
    :param fps: clip frame rate (None: the env's, at most 25)
    :param open_browser: open the page in the default browser when the server starts
    :param verbose: print the URL and one line per session
    """

    name = "human"

    def __init__(
        self,
        run_dir: str | os.PathLike,
        env_id: str | None = None,
        env_kwargs: dict[str, Any] | None = None,
        render_fn: RenderFn | None = None,
        task: str = "",
        timeout: float | None = None,
        max_feedback: int | None = None,
        host: str = "127.0.0.1",
        port: int = 0,
        token: str | None = None,
        width: int = 160,
        height: int = 160,
        fps: float | None = None,
        open_browser: bool = False,
        verbose: bool = True,
    ) -> None:
        if env_id is None and render_fn is None:
            raise ValueError("HumanTeacher needs env_id (to build the segment renderer) or render_fn, got neither")
        if timeout is not None and not (math.isfinite(timeout) and timeout > 0):
            raise ValueError(f"timeout must be a positive number of seconds or None, got {timeout!r}")
        if max_feedback is not None and max_feedback < 1:
            raise ValueError(f"max_feedback must be a positive number of labels or None, got {max_feedback!r}")
        if token is not None and len(token) < 16:
            raise ValueError(f"token must be at least 16 characters long, got {len(token)}")
        self.run_dir = os.fspath(run_dir)
        self.env_id = env_id
        self.env_kwargs = dict(env_kwargs or {})
        self.render_fn = render_fn if render_fn is not None else SegmentRenderer(env_id, self.env_kwargs, width, height, fps)
        self.width, self.height, self.fps = width, height, fps
        self._own_renderer = render_fn is None
        self.task = task
        self.timeout = timeout
        self.max_feedback = max_feedback
        self.host = host
        self.port = port
        self.token = token or new_token()
        self.open_browser = open_browser
        self.verbose = verbose
        self.store: LabelStore | None = None
        self.clips: ClipWorker | None = None
        self.server: LabelServer | None = None
        self.last_session: Session | None = None

    def config(self) -> dict[str, Any] | None:
        """The settings of the page, without the access token (a rebuilt teacher gets a fresh one) and None with a
        ``render_fn`` of one's own (a function cannot be stored)."""
        if not self._own_renderer:
            return None
        names = ("run_dir", "env_id", "env_kwargs", "task", "timeout", "max_feedback", "host", "port", "width",
                 "height", "fps", "open_browser", "verbose")  # fmt: skip
        return {"type": "human", **{name: getattr(self, name) for name in names}}

    @property
    def url(self) -> str | None:
        """The page's address (with the token), once the server runs."""
        return None if self.server is None else self.server.url

    def set_progress(self, labels_used: int, max_feedback: int) -> None:
        """Receive the callback's budget, shown on the page as overall progress."""
        self.max_feedback = int(max_feedback)
        if self.store is not None:
            self.store.budget = self.max_feedback

    def start(self) -> str:
        """Open the run directory and start the server (done by the first ``label()``); returns the URL."""
        if self.server is None:
            self.store = LabelStore(os.path.join(self.run_dir, "human"), budget=self.max_feedback or _budget_of(self.run_dir))
            self.store.serving = set()
            render_fn = self.render_fn
            close = getattr(render_fn, "close", None)
            self.clips = ClipWorker(self.store, lambda session: render_fn, on_stop=close if callable(close) else None)
            self.clips.start()
            server = LabelServer(create_app(self.store, self.clips, self.token), self.token, self.host, self.port)
            server.start()
            self.server = server  # only once it answers: `url` is never handed out before
            if self.verbose:
                _print(f"label queries at {self.server.url}")
                if not is_loopback(self.host):
                    _print(f"warning: the labeling server listens on {self.host}, reachable from other machines")
            if self.open_browser:
                webbrowser.open(self.server.url)
        assert self.server is not None
        return self.server.url

    def label(self, seg0: Segments, seg1: Segments) -> np.ndarray:
        n = len(seg0)
        if len(seg1) != n:
            raise ValueError(f"seg0 and seg1 must hold the same number of segments, got {n} and {len(seg1)}")
        if n == 0:
            return np.zeros(0)
        if isinstance(self.render_fn, SegmentRenderer) and (seg0.states is None or seg1.states is None):
            raise ValueError(
                "the queried segments carry no render states, so they cannot be shown to a person; record them by "
                "wrapping the training env with sb3_sequel.render.with_render_state(env)"
            )
        url = self.start()
        assert self.store is not None
        session = self.store.find_resumable(seg0, seg1)
        if session is None:
            self._close_superseded()
            session = self.store.create_session(
                seg0,
                seg1,
                env_id=self.env_id,
                env_kwargs=self.env_kwargs,
                task=self.task,
                teacher=self.name,
            )
        elif self.verbose:
            _print(f"resuming {session.name}: {len(session.answers)} of {n} queries were answered before")
        self.store.serving = {session.index}
        self.last_session = session
        if self.verbose:
            _print(f"{session.name}: {len(session.pending())} queries waiting at {url}")
        complete = self.store.wait(session, self.timeout)
        # read with the close, under the store's lock: an answer that arrives after the timeout is in the labels
        # (the page said "saved") or refused (409), never saved and left out
        labels = self.store.close_session(session, "complete" if complete else "timeout")
        self.store.serving = set()
        if self.verbose:
            skipped = int(np.isnan(labels).sum())
            _print(
                f"{session.name}: {n - skipped} labels, {skipped} skipped or unanswered" + ("" if complete else " (timeout)")
            )
        return labels

    def _close_superseded(self) -> None:
        """Close the sessions a killed run left open whose queries this run does not ask again (a resumed run collects
        other segments): their pending queries stop being served, and a warning names the answers they hold, which
        stay on disk (:func:`answered_dataset` reads them)."""
        assert self.store is not None
        for old in [s for s in self.store.sessions.values() if s.closed is None]:
            answered = len(old.answers)
            self.store.close_session(old, "superseded")
            if answered:
                warnings.warn(
                    f"{old.name} was left open with {answered} answers to queries this run does not ask again (it was "
                    f"restarted); they are kept in {old.path / 'answers.jsonl'}, and "
                    "sb3_sequel.teachers.human.answered_dataset(RUN_DIR) reads them with every other answer",
                    stacklevel=3,
                )

    def close(self) -> None:
        if self.server is not None:
            self.server.stop()
            self.server = None
        if self.clips is not None:
            self.clips.stop()
            self.clips = None
        if self.store is not None:
            self.store.close()
            self.store = None

    def __getstate__(self) -> dict[str, Any]:
        # A saved callback must not try to pickle threads or sockets; the server restarts on the next label().
        state = self.__dict__.copy()
        state.update(store=None, clips=None, server=None, last_session=None)
        return state


def _budget_of(run_dir: str) -> int | None:
    """``max_feedback`` from the callback's ``progress.json`` in the run directory, if there is one."""
    try:
        with open(os.path.join(run_dir, "progress.json")) as f:
            return int(json.load(f)["max_feedback"])
    except (OSError, ValueError, KeyError, TypeError):
        return None


class _SessionRenderers:
    """One SegmentRenderer per (env_id, env_kwargs) found in the sessions' metadata (built on the clip thread)."""

    def __init__(self, width: int, height: int, fps: float | None, env_id: str | None) -> None:
        self.width, self.height, self.fps, self.env_id = width, height, fps, env_id
        self.renderers: dict[str, SegmentRenderer] = {}

    def __call__(self, session: Session) -> RenderFn:
        env_id = self.env_id or session.meta.get("env_id")
        if not env_id:
            raise ValueError(f"{session.name} does not say which env it was recorded in; pass --env-id")
        kwargs = session.meta.get("env_kwargs") or {}
        key = json.dumps([env_id, kwargs], sort_keys=True)
        if key not in self.renderers:
            self.renderers[key] = SegmentRenderer(env_id, kwargs, self.width, self.height, self.fps)
        return self.renderers[key]

    def close(self) -> None:
        for renderer in self.renderers.values():
            renderer.close()


def label_parser(parser: argparse.ArgumentParser | None = None) -> argparse.ArgumentParser:
    """The arguments of ``sb3-sequel label`` (pass a subparser to add them to it)."""
    parser = parser or argparse.ArgumentParser(prog="sb3-sequel label")
    parser.description = "Serve the pending preference queries of a run directory on a local web page."
    parser.add_argument("run_dir", metavar="RUN_DIR", help="run directory holding human/session_*/")
    parser.add_argument("--host", default="127.0.0.1", help="address to bind (default: loopback only)")
    parser.add_argument("--port", type=int, default=0, help="TCP port (default: any free one)")
    parser.add_argument("--token", default=None, help="access token (default: a fresh random one, printed)")
    parser.add_argument("--task", default=None, help="task description to show (default: the one stored per session)")
    parser.add_argument("--env-id", default=None, help="env id to render with (default: the one stored per session)")
    parser.add_argument("--width", type=int, default=160, help="clip width in pixels")
    parser.add_argument("--height", type=int, default=160, help="clip height in pixels")
    parser.add_argument("--fps", type=float, default=None, help="clip frame rate (default: the env's, at most 25)")
    parser.add_argument("--open", action="store_true", help="open the page in the default browser")
    parser.add_argument("--stay", action="store_true", help="keep serving after the last pending query is answered")
    return parser


def label_main(argv: list[str] | None = None) -> int:
    """``sb3-sequel label RUN_DIR``: serve the run's pending queries until all are answered (or Ctrl-C)."""
    args = label_parser().parse_args(argv)
    return run_label(args)


def run_label(args: argparse.Namespace) -> int:
    """Body of ``sb3-sequel label`` for already parsed arguments (see :func:`label_parser`)."""
    root = os.path.join(args.run_dir, "human")
    if not os.path.isdir(root):
        print(f"error: {root} does not exist; no labeling session was ever written to {args.run_dir}", file=sys.stderr)
        return 2
    if args.token is not None and len(args.token) < 16:
        print(f"error: --token must be at least 16 characters long, got {len(args.token)}", file=sys.stderr)
        return 2
    from sb3_sequel import runlock

    try:
        lock = runlock.acquire(args.run_dir, "sb3-sequel label")
    except (RuntimeError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    try:
        store = LabelStore(root, budget=_budget_of(args.run_dir))
    except RuntimeError as exc:
        runlock.release(lock)
        print(f"error: {exc}", file=sys.stderr)
        return 1
    renderers = _SessionRenderers(args.width, args.height, args.fps, args.env_id)
    clips = ClipWorker(store, renderers, on_stop=renderers.close)
    server: LabelServer | None = None
    try:
        pending = store.pending()
        if not pending and not args.stay:
            _print(f"nothing to label in {args.run_dir}")
            return 0
        token = args.token or new_token()
        clips.start()
        server = LabelServer(create_app(store, clips, token, task=args.task), token, args.host, args.port)
        server.start()
        _print(f"{len(pending)} pending queries in {len({s.index for s, _ in pending})} session(s)")
        _print(f"label them at {server.url}")
        if not is_loopback(args.host):
            _print(f"warning: listening on {args.host}, reachable from other machines")
        if args.open:
            webbrowser.open(server.url)
        while (args.stay or store.pending()) and server.alive:
            with store.cond:
                store.cond.wait(timeout=1.0)
        time.sleep(1.5)  # let the page fetch its final "done" answer
        progress = store.progress()
        _print(f"done: {progress['overall_answered']} answers in {args.run_dir}/human")
        return 0
    except KeyboardInterrupt:
        _print("stopped; the answers given so far are saved")
        return 130
    finally:
        if server is not None:
            server.stop()
        clips.stop()
        store.close()
        runlock.release(lock)


def answered_dataset(run_dir: str | os.PathLike) -> PreferenceDataset:
    """The answered, non-skipped queries of a run directory's human sessions as a PreferenceDataset (D_l).

    Each query keeps its session index and answer time; the teacher is recorded as ``human``. Use it to train from
    labels given offline with ``sb3-sequel label`` (e.g. through :class:`~sb3_sequel.teachers.recorded.RecordedTeacher`).
    """
    store = LabelStore(os.path.join(os.fspath(run_dir), "human"), lock=False)
    try:
        dataset: PreferenceDataset | None = None
        for index in sorted(store.sessions):
            session = store.sessions[index]
            y = session.labels()
            keep = np.flatnonzero(~np.isnan(y))
            if not len(keep):
                continue
            s0, s1 = session.segments()
            if dataset is None:
                dataset = PreferenceDataset(s0.length, s0.obs.shape[-1], s0.actions.shape[-1])
            times = np.array([session.answers[int(q)]["time"] for q in keep])
            dataset.add(s0[keep], s1[keep], y[keep], teacher=HumanTeacher.name, session=index, times=times)
        if dataset is None:
            raise ValueError(f"{run_dir} holds no answered human query")
        return dataset
    finally:
        store.close()
