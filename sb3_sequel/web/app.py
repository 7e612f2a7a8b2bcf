"""The FastAPI application of the labeling page, and a uvicorn server that runs it in a background thread.

The HTTP API is documented in :mod:`sb3_sequel.web`.
"""

from __future__ import annotations

import ipaddress
import logging
import secrets
import socket
import threading
import time
from collections import OrderedDict
from importlib import resources
from typing import Any, Literal

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import FileResponse, HTMLResponse, JSONResponse, Response
from pydantic import BaseModel, ConfigDict

from sb3_sequel.web.clips import ClipUnavailable, ClipWorker
from sb3_sequel.web.store import CLIP_RE, SESSION_RE, AnswerRejected, LabelStore

MEDIA_TYPES = {"webp": "image/webp", "gif": "image/gif"}
#: Largest request body accepted (an answer is ~50 bytes); larger ones get 413 without being read.
MAX_BODY_BYTES = 16 * 1024
_NO_STORE = {"Cache-Control": "no-store"}
#: Open connections the server keeps at most; past it, a new connection closes the oldest one that never presented
#: the access token (or itself, when every open one did), so slow or unauthenticated clients cannot take the file
#: descriptors from a person labeling.
MAX_CONNECTIONS = 64
#: Seconds a client has to send a whole request (headers and body), from the connection's start or, on a keep-alive
#: connection, from the request's first bytes; a client slower than that (slowloris) is disconnected.
REQUEST_SECONDS = 10.0


class AnswerIn(BaseModel):
    """Body of ``POST /api/answer``; anything else (extra keys, strings for numbers) is rejected with 422."""

    model_config = ConfigDict(extra="forbid", strict=True)

    session: int
    query: int
    choice: Literal["left", "right", "equal", "skip"]


def _token_of(request: Request) -> str:
    token = request.query_params.get("token") or request.headers.get("x-token") or ""
    auth = request.headers.get("authorization", "")
    if not token and auth.lower().startswith("bearer "):
        token = auth[7:].strip()
    return token


def _printable(value: Any, limit: int = 80) -> str | int:
    """``value`` for an error message: ints as they are, anything else a short, valid UTF-8 string."""
    if isinstance(value, int) and not isinstance(value, bool):
        return value
    text = str(value).encode("utf-8", errors="replace").decode("utf-8")
    return text if len(text) <= limit else text[: limit - 1] + "…"


def _page() -> str:
    return resources.files("sb3_sequel.web").joinpath("static/index.html").read_text(encoding="utf-8")


def create_app(store: LabelStore, clips: ClipWorker, token: str, task: str | None = None) -> FastAPI:
    """The labeling app over ``store``; every request must carry ``token`` (see :mod:`sb3_sequel.web`).

    :param store: the sessions to serve
    :param clips: the worker that draws their clips
    :param token: the access token (compared in constant time)
    :param task: task description shown on the page; None: the one stored with each session
    """
    if len(token) < 16:
        raise ValueError(f"token must be at least 16 characters long, got {len(token)}")
    app = FastAPI(title="sb3-sequel labeling", docs_url=None, redoc_url=None, openapi_url=None)
    page = _page()
    expected = token.encode()

    @app.middleware("http")
    async def check_token(request: Request, call_next: Any) -> Response:
        if not secrets.compare_digest(_token_of(request).encode(), expected):
            return JSONResponse({"detail": "missing or wrong access token"}, status_code=401, headers=_NO_STORE)
        guard = getattr(request.app.state, "connection_guard", None)
        if guard is not None and request.client is not None:  # this connection is a labeler's: never shed
            guard.trust((request.client.host, request.client.port))
        if request.method == "POST":
            length = request.headers.get("content-length")
            if length is None:
                return JSONResponse({"detail": "a Content-Length header is required"}, status_code=411, headers=_NO_STORE)
            if not length.isdigit() or int(length) > MAX_BODY_BYTES:
                detail = f"the request body must be at most {MAX_BODY_BYTES} bytes"
                return JSONResponse({"detail": detail}, status_code=413, headers=_NO_STORE)
        return await call_next(request)

    @app.exception_handler(RequestValidationError)
    async def invalid_body(request: Request, exc: RequestValidationError) -> JSONResponse:
        # never echo the input back: it may be huge, hold NaN/Infinity (not JSON) or lone surrogates (not UTF-8)
        errors = [
            {"loc": [_printable(part) for part in error.get("loc", ())], "msg": _printable(error.get("msg", "")),
             "type": _printable(error.get("type", ""))}
            for error in exc.errors()[:10]
        ]  # fmt: skip
        return JSONResponse({"detail": errors}, status_code=422, headers=_NO_STORE)

    def session_task(meta: dict[str, Any]) -> str:
        return task if task is not None else str(meta.get("task") or "")

    @app.get("/", response_class=HTMLResponse)
    def index() -> HTMLResponse:
        return HTMLResponse(page, headers=_NO_STORE)

    @app.get("/api/query")
    def next_query() -> JSONResponse:
        found = store.next_query()
        if found is None:
            return JSONResponse({"done": True, "task": task or "", "progress": store.progress()}, headers=_NO_STORE)
        session, query = found
        base = f"/clips/{session.name}/"
        body = {
            "done": False,
            "session": session.index,
            "query": query,
            "segment_length": int(session.meta["segment_length"]),
            "task": session_task(session.meta),
            "clips": {side: base + clips.path(session, query, i).name for i, side in enumerate(("left", "right"))},
            "progress": store.progress(session),
        }
        return JSONResponse(body, headers=_NO_STORE)

    @app.post("/api/answer")
    def post_answer(answer: AnswerIn) -> JSONResponse:
        try:
            record = store.answer(answer.session, answer.query, answer.choice)
        except AnswerRejected as exc:
            return JSONResponse({"detail": exc.message}, status_code=exc.status, headers=_NO_STORE)
        session = store.sessions[answer.session]
        return JSONResponse({"ok": True, "answer": record, "progress": store.progress(session)}, headers=_NO_STORE)

    @app.get("/api/status")
    def status() -> JSONResponse:
        sessions = [
            {
                "session": s.index,
                "n_queries": s.n_queries,
                "answered": len(s.answers),
                "pending": s.pending_count(),
                "closed": None if s.closed is None else s.closed.get("reason"),
                "task": session_task(s.meta),
                "env_id": s.meta.get("env_id"),
            }
            for s in sorted(store.sessions.values(), key=lambda s: s.index)
        ]
        return JSONResponse({"progress": store.progress(), "sessions": sessions}, headers=_NO_STORE)

    @app.get("/clips/{path:path}")
    def clip(path: str) -> Response:
        not_found = JSONResponse({"detail": "no such clip"}, status_code=404, headers=_NO_STORE)
        # Resolve first, then require exactly root/session_NNNN/qNNNN_S.<suffix>: no '..', links or absolute paths.
        try:
            target = (store.root / path).resolve()
        except (ValueError, OSError, RuntimeError):  # a NUL byte in the path, a symlink loop
            return not_found
        if target.parent.parent != store.root or not target.is_relative_to(store.root):
            return not_found
        session_match, clip_match = SESSION_RE.match(target.parent.name), CLIP_RE.match(target.name)
        if session_match is None or clip_match is None:
            return not_found
        session = store.sessions.get(int(session_match.group(1)))
        query, side = int(clip_match.group(1)), int(clip_match.group(2))
        if session is None or not 0 <= query < session.n_queries or target != clips.path(session, query, side):
            return not_found
        try:
            found = clips.get(session, query, side)
        except (TimeoutError, ClipUnavailable) as exc:
            return JSONResponse({"detail": str(exc)}, status_code=503, headers=_NO_STORE)
        return FileResponse(
            found, media_type=MEDIA_TYPES[clip_match.group(3)], headers={"Cache-Control": "private, max-age=3600"}
        )

    return app


def is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


class ConnectionGuard:
    """The open connections of a :class:`LabelServer`, oldest first, and which of them presented the access token.

    :param limit: the most connections kept open (:data:`MAX_CONNECTIONS`)
    """

    def __init__(self, limit: int = MAX_CONNECTIONS) -> None:
        self.limit = limit
        self.open: OrderedDict[Any, Any] = OrderedDict()  # peer address → protocol
        self.trusted: set[Any] = set()
        self.shed = 0

    def admit(self, peer: Any, protocol: Any) -> None:
        """Keep ``protocol``'s new connection: while more than ``limit`` are open, close the oldest one that sent part
        of a request and not the rest (a slow client shows itself so); a connection that sent nothing yet is closed
        only past twice the limit (the oldest such one, else the new one). One that presented the token, or whose
        whole request is being answered, is never closed."""
        self.open[peer] = protocol
        self.shed_slow()
        while len(self.open) > 2 * self.limit:
            silent = [p for p, proto in self.open.items() if p not in self.trusted and p != peer and proto.waiting]
            victim = (silent or [peer])[0]
            self.shed += 1
            self.close(victim)
            if victim == peer:
                break

    def shed_slow(self) -> None:
        """Close the oldest connections caught in the middle of a request while more than ``limit`` are open."""
        while len(self.open) > self.limit:
            victim = next((p for p, proto in self.open.items() if proto.partial and p not in self.trusted), None)
            if victim is None:
                return
            self.shed += 1
            self.close(victim)

    def close(self, peer: Any) -> None:
        protocol = self.open.pop(peer, None)
        self.trusted.discard(peer)
        if protocol is not None and not protocol.transport.is_closing():
            protocol.transport.close()

    def trust(self, peer: Any) -> None:
        if peer in self.open:
            self.trusted.add(peer)

    def forget(self, peer: Any) -> None:
        self.open.pop(peer, None)
        self.trusted.discard(peer)


def _guarded_protocol(guard: ConnectionGuard, request_seconds: float) -> type:
    """uvicorn's h11 protocol with a deadline for each whole request and the connection cap of ``guard``."""
    import h11
    from uvicorn.protocols.http.h11_impl import H11Protocol

    class GuardedH11Protocol(H11Protocol):
        _deadline: Any = None
        _peer: Any = None
        #: a request is awaited (not yet whole): the connection may be shed
        waiting = True
        #: part of that request's headers arrived, not all of them
        partial = False

        def connection_made(self, transport: Any) -> None:  # type: ignore[override]
            super().connection_made(transport)
            self._peer = transport.get_extra_info("peername")
            self._arm()
            guard.admit(self._peer, self)

        def data_received(self, data: bytes) -> None:
            super().data_received(data)
            if self.conn.their_state in (h11.DONE, h11.MUST_CLOSE, h11.CLOSED):
                self.waiting = self.partial = False
                if self._deadline is not None:
                    self._deadline.cancel()  # the whole request is in: the app answers it
                    self._deadline = None
            elif self.waiting:
                # caught in the headers (a body that follows its headers is a request on its way, as http.client and
                # browsers send them: the deadline still bounds it)
                self.partial = self.conn.their_state is h11.IDLE
                if self._deadline is None:  # a keep-alive connection's next request began: it has as long
                    self._arm()
                guard.shed_slow()

        def on_response_complete(self) -> None:
            super().on_response_complete()
            # the next request is awaited; idle, uvicorn's keep-alive timeout closes the connection, and once the
            # request's first bytes come, it has request_seconds to come whole (data_received)
            self.waiting, self.partial = True, False

        def connection_lost(self, exc: Exception | None) -> None:
            if self._deadline is not None:
                self._deadline.cancel()
            guard.forget(self._peer)
            super().connection_lost(exc)

        def _arm(self) -> None:
            if self._deadline is not None:
                self._deadline.cancel()
            self._deadline = self.loop.call_later(request_seconds, self._too_slow)

        def _too_slow(self) -> None:
            self._deadline = None
            if not self.transport.is_closing():
                guard.close(self._peer)

    return GuardedH11Protocol


class OncePerKind(logging.Filter):
    """Let through the first record of each kind (logger and message template), so that a storm of one error (a
    client flood, "Too many open files") is one line in the log, not one per event."""

    def __init__(self) -> None:
        super().__init__()
        self.seen: set[tuple[str, str]] = set()

    def filter(self, record: logging.LogRecord) -> bool:
        kind = (record.name, str(record.msg)[:200])
        if kind in self.seen:
            return False
        self.seen.add(kind)
        return True


class LabelServer:
    """Runs an app with uvicorn on a background thread, on a socket bound before start (so port 0 picks a free port).

    It sheds what would starve a person labeling: at most ``max_connections`` open connections (past it, the oldest
    one that never presented the token is closed), and a client gets ``request_seconds`` to send each whole request.
    Errors are logged once per kind.

    :param app: the ASGI app
    :param token: the access token, put into :attr:`url`
    :param host: the address to bind; loopback (127.0.0.1) by default, anything else is reachable by other machines
    :param port: the TCP port, 0 for any free one
    :param max_connections: connections kept open at most (:data:`MAX_CONNECTIONS`)
    :param request_seconds: seconds a client has to send a whole request (:data:`REQUEST_SECONDS`)
    """

    def __init__(self, app: FastAPI, token: str, host: str = "127.0.0.1", port: int = 0,
                 max_connections: int = MAX_CONNECTIONS, request_seconds: float = REQUEST_SECONDS) -> None:  # fmt: skip
        import uvicorn

        if not 0 <= port <= 65535:
            raise ValueError(f"port must be in [0, 65535], got {port}")
        self.token = token
        family = socket.AF_INET6 if ":" in host else socket.AF_INET
        # IPPROTO_TCP explicitly: asyncio turns Nagle's algorithm off (TCP_NODELAY) on accepted connections only for
        # sockets whose proto says TCP; with proto 0 every keep-alive answer waited ~40 ms for the client's ACK
        self.sock = socket.socket(family, socket.SOCK_STREAM, socket.IPPROTO_TCP)
        self.sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.sock.bind((host, port))
        self.sock.listen(128)  # connections made before uvicorn runs wait in the backlog instead of being refused
        self.host = host
        self.port = int(self.sock.getsockname()[1])
        if max_connections < 1 or request_seconds <= 0:
            raise ValueError(
                f"max_connections must be >= 1 and request_seconds > 0, got {max_connections} and {request_seconds}"
            )
        self.guard = ConnectionGuard(max_connections)
        app.state.connection_guard = self.guard
        # backlog: connections accepted per turn of the event loop; uvicorn's 2,048 would take every descriptor a
        # flood brings before the guard sees one (EMFILE, and asyncio then stops accepting for a second)
        config = uvicorn.Config(app, log_level="warning", access_log=False, lifespan="off", timeout_graceful_shutdown=2,
                                http=_guarded_protocol(self.guard, request_seconds), backlog=16)  # fmt: skip
        self.server = uvicorn.Server(config)
        self._log_filter = OncePerKind()
        self._thread: threading.Thread | None = None

    @property
    def url(self) -> str:
        shown = f"[{self.host}]" if ":" in self.host else self.host
        return f"http://{shown}:{self.port}/?token={self.token}"

    def start(self, timeout: float = 30.0) -> None:
        for name in ("asyncio", "uvicorn.error"):
            logging.getLogger(name).addFilter(self._log_filter)
        self._thread = threading.Thread(
            target=self.server.run, kwargs={"sockets": [self.sock]}, name="sb3-sequel-web", daemon=True
        )
        self._thread.start()
        deadline = time.monotonic() + timeout
        while not self.server.started:
            if not self._thread.is_alive() or time.monotonic() > deadline:
                raise RuntimeError(f"the labeling server did not start on {self.host}:{self.port}")
            time.sleep(0.02)

    @property
    def alive(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def stop(self) -> None:
        self.server.should_exit = True
        if self._thread is not None:
            self._thread.join(timeout=10)
            self._thread = None
        self.sock.close()
        for name in ("asyncio", "uvicorn.error"):
            logging.getLogger(name).removeFilter(self._log_filter)


def new_token() -> str:
    """A fresh random access token for the page URL."""
    return secrets.token_urlsafe(24)
