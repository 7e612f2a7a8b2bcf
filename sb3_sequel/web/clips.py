"""Renders the clips of pending queries in one background thread, in the order a person will see them."""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from sb3_sequel.render import RenderFn, clip_suffix, ended_frame, write_clip
from sb3_sequel.web.store import LabelStore, Session

logger = logging.getLogger(__name__)


class ClipUnavailable(RuntimeError):
    """A clip that could not be drawn (its segments unreadable, the disk full, ...) or whose worker has stopped."""


#: Frame rate of clips whose renderer does not say (``render.fps``).
DEFAULT_FPS = 10.0


class ClipWorker:
    """Draws clips ahead of the person labeling, and on demand when the page asks for one not drawn yet.

    All drawing happens on this worker's single thread, because an OpenGL (MuJoCo) context belongs to the thread
    that created it. It renders every pending clip in order (the next queries first); a request from the page jumps
    the queue. A segment that cannot be drawn gets a still frame that says why, so the person can skip it.

    :param store: the sessions to draw
    :param renderer_for: the render function for a session's segments (called on the worker thread)
    :param on_stop: called on the worker thread when it stops (to free the renderers' OpenGL contexts there)
    """

    def __init__(
        self,
        store: LabelStore,
        renderer_for: Callable[[Session], RenderFn],
        on_stop: Callable[[], None] | None = None,
    ) -> None:
        self.store = store
        self.renderer_for = renderer_for
        self.on_stop = on_stop
        self.suffix = clip_suffix()
        self._cond = threading.Condition()
        self._urgent: list[tuple[int, int, int]] = []
        self._done: set[tuple[int, int, int]] = set()
        #: why a clip could not be drawn; a new request for it tries again, the prefetching does not
        self._failed: dict[tuple[int, int, int], str] = {}
        self._stop = False
        self._thread: threading.Thread | None = None

    def start(self) -> None:
        if self._thread is None:
            self._stop = False
            self._thread = threading.Thread(target=self._run, name="sb3-sequel-clips", daemon=True)
            self._thread.start()

    def stop(self) -> None:
        with self._cond:
            self._stop = True
            self._cond.notify_all()
        if self._thread is not None:
            self._thread.join(timeout=30)
            self._thread = None

    def path(self, session: Session, query: int, side: int) -> Path:
        return session.clip_path(query, side, self.suffix)

    def get(self, session: Session, query: int, side: int, timeout: float = 300.0) -> Path:
        """The clip file, drawing it first if needed (blocks up to ``timeout`` seconds)."""
        key = (session.index, query, side)
        target = self.path(session, query, side)
        if target.exists():
            return target
        deadline = time.monotonic() + timeout
        with self._cond:
            self._failed.pop(key, None)
            if key not in self._urgent:
                self._urgent.append(key)
            self._cond.notify_all()
            while not target.exists():
                if key in self._failed:
                    raise ClipUnavailable(f"clip {target.name} of {session.name} could not be drawn: {self._failed[key]}")
                if self._thread is None or not self._thread.is_alive():
                    raise ClipUnavailable(f"clip {target.name} of {session.name}: the clip worker has stopped")
                left = deadline - time.monotonic()
                if left <= 0:
                    raise TimeoutError(f"clip {target.name} of {session.name} was not drawn within {timeout:.0f} s")
                self._cond.wait(timeout=min(left, 0.5))
        return target

    def _next_job(self) -> tuple[int, int, int] | None:
        with self._cond:
            while self._urgent:
                key = self._urgent.pop(0)
                if key not in self._done:
                    return key
        for session, query in self.store.pending():
            for side in (0, 1):
                key = (session.index, query, side)
                if key not in self._done and key not in self._failed:
                    if self.path(session, query, side).exists():
                        self._done.add(key)
                    else:
                        return key
        return None

    def _run(self) -> None:
        try:
            self._loop()
        finally:
            if self.on_stop is not None:
                self.on_stop()

    def _loop(self) -> None:
        while True:
            with self._cond:
                if self._stop:
                    return
            key = self._next_job()
            if key is None:
                with self._cond:
                    if not self._stop and not self._urgent:
                        self._cond.wait(timeout=0.5)
                continue
            try:
                self._draw(*key)
            except Exception as exc:  # its segments unreadable, the disk full: said to whoever waits, and the worker goes on
                logger.warning("cannot draw clip %s: %s: %s", key, type(exc).__name__, exc)
                with self._cond:
                    self._failed[key] = f"{type(exc).__name__}: {exc}"
                    self._cond.notify_all()
                continue
            with self._cond:
                self._done.add(key)
                self._cond.notify_all()

    def _draw(self, session_index: int, query: int, side: int) -> None:
        session = self.store.sessions[session_index]
        target = self.path(session, query, side)
        if target.exists():
            return
        segment = session.segments()[side][query]
        try:
            render = self.renderer_for(session)
            frames = render(segment)
            fps = float(getattr(render, "fps", DEFAULT_FPS))
        except Exception as exc:  # a clip that cannot be drawn must not stop the others
            logger.warning("cannot draw %s of %s: %s", target.name, session.name, exc)
            frames = ended_frame(None, (120, 240, 3), "cannot render this segment")[None]
            fps = DEFAULT_FPS
        write_clip(np.asarray(frames, dtype=np.uint8), target, fps)
