"""When feedback sessions happen, and the reward training that runs beside the agent."""

from __future__ import annotations

import io
import multiprocessing
import os
import sys
import threading
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import torch

from sb3_sequel.config import ScheduleConfig
from sb3_sequel.session import Session
from sb3_sequel.utils import resolve_device


class Schedule:
    """A first session as soon as ``min_segments`` segments exist, then one every ``feedback_freq`` timesteps, until
    the budget is spent.

    :param next_session_at: the first timestep at which the next session may run
    """

    def __init__(self, next_session_at: int = 0) -> None:
        self.next_session_at = next_session_at

    def due(self, config: ScheduleConfig, timestep: int, n_segments: int, labels_left: int) -> bool:
        """Whether a session runs now."""
        return labels_left > 0 and timestep >= self.next_session_at and n_segments >= config.min_segments

    def advance(self, config: ScheduleConfig, timestep: int) -> None:
        """A session ran at ``timestep``: the next one waits ``feedback_freq`` timesteps."""
        self.next_session_at = timestep + config.feedback_freq


def resolve_worker(worker: str, device: str | torch.device) -> str:
    """The worker ``background_worker`` stands for with models on ``device``: "process" or "thread".

    :raises ValueError: for "process" where it cannot run (no fork, or models on a GPU: CUDA does not survive a fork)
    """
    forkable = "fork" in multiprocessing.get_all_start_methods()
    on_cpu = resolve_device(device).type == "cpu"
    if worker == "auto":
        return "process" if forkable and on_cpu and sys.platform.startswith("linux") else "thread"
    if worker == "process" and not (forkable and on_cpu):
        why = "this platform cannot fork a process" if not forkable else f"the models are on {device}, not the CPU"
        raise ValueError(f"background_worker='process' cannot run here ({why}); use 'thread' or 'auto'")
    return worker


@dataclass
class PendingSession:
    """A session whose reward training runs in the background (a thread, or a forked worker process).

    :param session: the session
    :param switch_at: the timestep from which its reward takes over (the agent waits there if it is not trained yet)
    :param thread: the training thread (thread worker)
    :param process: the worker process, the end of the pipe its result comes through, and what applies the result
        (process worker)
    :param result: what the training returned, once it is done
    :param error: what the training raised, if it did
    """

    session: Session
    switch_at: int
    thread: threading.Thread | None = None
    process: tuple[Any, Any, Callable[[Any], dict[str, float]]] | None = None
    result: dict[str, float] | None = None
    error: BaseException | None = None


class WorkerError(RuntimeError):
    """What a session's training raised in the worker process (its traceback is the message)."""


class BackgroundTraining:
    """Runs one session's reward training at a time beside the agent (on the machine's second core), while the agent
    keeps collecting with the last published reward; the new reward takes over at a fixed timestep, so runs stay
    deterministic.

    The training runs on a thread or in a forked worker process (``worker``). The thread shares the interpreter lock
    with the agent: with small networks both spend much of their time in Python, so each waits for the other. The
    process has its own: it starts as a copy of the agent's process (fork: nothing is pickled on the way in), trains
    with one torch thread, and sends back what the training changed (``export``'s bytes), which ``apply`` puts into
    the agent's process at the join; both workers give the same numbers.

    :param worker: "thread" or "process" (:func:`resolve_worker`)
    """

    def __init__(self, worker: str = "thread") -> None:
        if worker not in ("thread", "process"):
            raise ValueError(f"worker must be 'thread' or 'process', got {worker!r}")
        self.worker = worker
        self.pending: PendingSession | None = None

    def start(
        self,
        session: Session,
        train: Callable[[], dict[str, float]],
        switch_at: int,
        export: Callable[[dict[str, float]], Any] | None = None,
        apply: Callable[[Any], dict[str, float]] | None = None,
    ) -> None:
        """Start ``train`` (the session's training) in the background.

        :param export: (process worker) run in the worker after ``train`` with what it returned: everything the
            training changed, as an object ``torch.save`` can write
        :param apply: (process worker) run at the join in the agent's process with what ``export`` returned; returns
            what ``train`` returned
        """
        if self.pending is not None:
            raise RuntimeError("a session is training already: join it first")
        if self.worker == "process":
            if export is None or apply is None:
                raise ValueError("the process worker needs export and apply")
            self._start_process(session, train, switch_at, export, apply)
            return

        def work() -> None:
            assert pending is not None
            try:
                pending.result = train()
            except BaseException as exc:  # re-raised in the main thread at the join
                pending.error = exc

        thread = threading.Thread(target=work, name="sb3-sequel-reward-training", daemon=True)
        pending = PendingSession(session, switch_at, thread)
        self.pending = pending
        thread.start()

    def due(self, timestep: int) -> bool:
        """Whether a pending session's reward is to take over at ``timestep``."""
        return self.pending is not None and timestep >= self.pending.switch_at

    def join(self) -> tuple[Session, dict[str, float], float]:
        """Wait for the pending training: (its session, what it returned, seconds waited).

        :raises RuntimeError: when the training failed (the error it raised is the cause)
        """
        pending = self.pending
        assert pending is not None
        wait = time.perf_counter()
        if pending.process is not None:
            self._join_process(pending)
        else:
            assert pending.thread is not None
            pending.thread.join()
        self.pending = None
        if pending.error is not None:
            raise RuntimeError("reward training failed; the preference data on disk is complete") from pending.error
        assert pending.result is not None
        return pending.session, pending.result, time.perf_counter() - wait

    # ------------------------------------------------------------------------------------------------ process
    def _start_process(
        self,
        session: Session,
        train: Callable[[], dict[str, float]],
        switch_at: int,
        export: Callable[[dict[str, float]], Any],
        apply: Callable[[Any], dict[str, float]],
    ) -> None:
        context = multiprocessing.get_context("fork")
        receiver, sender = context.Pipe(duplex=False)
        for stream in (sys.stdout, sys.stderr):  # else the worker writes the agent's buffered output a second time
            stream.flush()
        process = context.Process(
            target=_worker_main, args=(train, export, sender), name="sb3-sequel-reward-training", daemon=True
        )
        process.start()
        sender.close()
        self.pending = PendingSession(session, switch_at, process=(process, receiver, apply))

    def _join_process(self, pending: PendingSession) -> None:
        assert pending.process is not None
        process, receiver, apply = pending.process
        try:
            message = receiver.recv_bytes()  # before the join: a big result fills the pipe until it is read
        except EOFError:
            message = None
        finally:
            receiver.close()
        process.join()
        if message is None:
            pending.error = WorkerError(f"the worker process ended with exit code {process.exitcode} and sent nothing")
            return
        # the bytes come from this process's own fork through a pipe, not from a file
        kind, payload = torch.load(io.BytesIO(message), weights_only=False)
        if kind == "error":
            pending.error = WorkerError(payload)
            return
        try:
            pending.result = apply(payload)
        except BaseException as exc:
            pending.error = exc


def _worker_main(train: Callable[[], dict[str, float]], export: Callable[[dict[str, float]], Any], sender: Any) -> None:
    """The worker process: train, export what changed, send it, and leave without running the agent's exit hooks
    (its open files, loggers and servers are the agent's)."""
    code = 0
    try:
        torch.set_num_threads(1)  # the agent has the other core; a forked OpenMP pool of several threads would hang
        try:
            message: tuple[str, Any] = ("result", export(train()))
        except BaseException:
            message, code = ("error", traceback.format_exc()), 1
        buffer = io.BytesIO()
        torch.save(message, buffer)
        sender.send_bytes(buffer.getvalue())
        sender.close()
    finally:
        os._exit(code)
