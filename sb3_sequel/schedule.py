"""When feedback sessions happen, and the reward training that runs beside the agent."""

from __future__ import annotations

import ctypes
import ctypes.util
import io
import multiprocessing
import os
import signal
import sys
import threading
import time
import traceback
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field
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


def _same(value: Any) -> Any:
    return value


@dataclass
class Stage:
    """One part of a session's background work.

    :param run: the work; returns numbers to log
    :param export: (process worker) run in the worker after ``run`` with what it returned: everything ``run``
        changed, as an object ``torch.save`` can write
    :param apply: (process worker) run in the agent's process with what ``export`` returned; returns what ``run``
        returned
    :param name: what the stage does, for messages about a worker that does not answer
    """

    run: Callable[[], dict[str, float]]
    export: Callable[[dict[str, float]], Any] = _same
    apply: Callable[[Any], dict[str, float]] = _same
    name: str = "the session's background work"


#: Seconds between two looks at a worker process the agent waits for (is it alive, is it stopped?).
POLL_SECONDS = 0.5
#: A worker stopped (SIGSTOP, ``kill -STOP``, a debugger) this long while the agent waits for it is reported.
STOPPED_REPORT_SECONDS = 2.0
#: The agent reports a wait for a worker that runs but has not answered after this long, and again every as long.
SLOW_REPORT_SECONDS = 600.0


def process_state(pid: int) -> str | None:
    """The one-letter state of process ``pid`` in ``/proc`` (``"T"``: stopped, ``"Z"``: a zombie; None where there is
    no ``/proc`` or no such process)."""
    try:
        with open(f"/proc/{pid}/stat", "rb") as f:
            stat = f.read().decode(errors="replace")
    except OSError:
        return None
    return stat.rsplit(")", 1)[-1].split()[0] if ")" in stat else None


def die_with_parent(parent_pid: int) -> None:
    """Make the calling (forked) process get SIGKILL when the process that forked it dies (Linux ``prctl``
    ``PR_SET_PDEATHSIG``); where that is not available, or the parent already died before it was set, exit now."""
    if sys.platform.startswith("linux"):
        try:
            libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
            libc.prctl(1, signal.SIGKILL, 0, 0, 0)  # PR_SET_PDEATHSIG = 1
        except (OSError, AttributeError):  # no libc to call: the write to the closed pipe still fails (EPIPE)
            pass
    if os.getppid() != parent_pid:  # the parent died between the fork and the prctl
        os._exit(1)


@dataclass
class PendingSession:
    """A session whose work runs in the background (a thread, or a forked worker process), stage after stage.

    :param session: the session
    :param switch_at: the timestep from which its reward (the first stage's) takes over; the agent waits there if
        that stage is not done
    :param stages: the work, in order
    :param results: what the stages returned, as far as they were joined
    :param thread: the thread and an event per stage, set when the stage is done (thread worker)
    :param process: the worker process and the end of the pipe its results come through (process worker)
    :param error: what a stage raised, if one did
    """

    session: Session
    switch_at: int
    stages: list[Stage]
    results: list[dict[str, float]] = field(default_factory=list)
    thread: tuple[threading.Thread, list[threading.Event]] | None = None
    process: tuple[Any, Any] | None = None
    error: BaseException | None = None
    #: thread worker: what each stage returned, and what the stage after them raised, set by the thread
    done: list[dict[str, float]] = field(default_factory=list)
    failed: BaseException | None = None


class WorkerError(RuntimeError):
    """What a session's work raised in the worker process (its traceback is the message)."""


class BackgroundTraining:
    """Runs one session's work at a time beside the agent (on the machine's second core), while the agent keeps
    collecting with the last published reward; the new reward takes over at a fixed timestep, so runs stay
    deterministic.

    The work comes in stages: the first trains the reward (what the agent needs at the switch), the later ones
    (SEQUEL's VAE fit and synthesis) prepare the next session and may go on after the switch, until the next
    session or the end of training needs them. The stages run on a thread or in a forked worker process
    (``worker``). The thread shares the interpreter lock with the agent: with small networks both spend much of their
    time in Python, so each waits for the other. The process has its own: it starts as a copy of the agent's process
    (fork: nothing is pickled on the way in), runs with one torch thread, and sends back what each stage changed
    (its ``export``), which the stage's ``apply`` puts into the agent's process when the stage is joined; both
    workers give the same numbers.

    :param worker: "thread" or "process" (:func:`resolve_worker`)
    """

    def __init__(self, worker: str = "thread") -> None:
        if worker not in ("thread", "process"):
            raise ValueError(f"worker must be 'thread' or 'process', got {worker!r}")
        self.worker = worker
        self.pending: PendingSession | None = None

    def start(self, session: Session, stages: list[Stage], switch_at: int) -> None:
        """Start the ``stages`` of ``session``'s work in the background; the first one's reward takes over at
        ``switch_at``."""
        if self.pending is not None:
            raise RuntimeError("a session is training already: join it first")
        if not stages:
            raise ValueError("stages must hold at least one stage")
        pending = PendingSession(session, switch_at, list(stages))
        if self.worker == "process":
            context = multiprocessing.get_context("fork")
            receiver, sender = context.Pipe(duplex=False)
            for stream in (sys.stdout, sys.stderr):  # else the worker writes the agent's buffered output a second time
                stream.flush()
            process = context.Process(target=_worker_main, args=(pending.stages, sender, receiver, os.getpid()),
                                      name="sb3-sequel-worker", daemon=True)  # fmt: skip
            process.start()
            sender.close()
            pending.process = (process, receiver)
        else:
            events = [threading.Event() for _ in stages]
            thread = threading.Thread(target=_thread_main, args=(pending, events), name="sb3-sequel-reward-training",
                                      daemon=True)  # fmt: skip
            pending.thread = (thread, events)
            thread.start()
        self.pending = pending

    def due(self, timestep: int) -> bool:
        """Whether a pending session's reward is to take over at ``timestep`` (and has not yet)."""
        return self.pending is not None and not self.pending.results and timestep >= self.pending.switch_at

    def reward_taken_over(self) -> bool:
        """Whether the pending session's reward was joined (:meth:`join_reward`)."""
        return self.pending is not None and bool(self.pending.results)

    def finished(self) -> bool:
        """Whether every later stage of the pending session, whose reward was taken over, is done: it can be joined
        without waiting (the process worker's results that arrived are taken in here; nothing before the reward's)."""
        pending = self.pending
        if pending is None or not pending.results:
            return False
        if pending.thread is not None:
            return all(event.is_set() for event in pending.thread[1])
        assert pending.process is not None
        receiver = pending.process[1]
        try:
            while pending.error is None and len(pending.results) < len(pending.stages) and receiver.poll():
                result = self._receive(pending)
                if result is not None:
                    pending.results.append(pending.stages[len(pending.results)].apply(result))
        except BaseException as exc:  # raised at the join
            pending.error = exc
        return pending.error is not None or len(pending.results) == len(pending.stages)

    def join_reward(self) -> tuple[Session, dict[str, float], float]:
        """Wait for the pending session's first stage (its reward): (the session, what the stage returned, seconds
        waited).

        :raises RuntimeError: when the work failed (the error it raised is the cause); the session is dropped
        """
        wait = time.perf_counter()
        pending = self._join(1)
        return pending.session, dict(pending.results[0]), time.perf_counter() - wait

    def join(self) -> tuple[Session, dict[str, float], float]:
        """Wait for every stage: (the session, what the stages returned, merged, seconds waited).

        :raises RuntimeError: when the work failed (the error it raised is the cause)
        """
        wait = time.perf_counter()
        pending = self._join(None)
        self.pending = None
        if pending.process is not None:
            pending.process[1].close()
            pending.process[0].join()
        merged: dict[str, float] = {}
        for result in pending.results:
            merged.update(result)
        return pending.session, merged, time.perf_counter() - wait

    def _join(self, stages: int | None) -> PendingSession:
        pending = self.pending
        assert pending is not None
        wanted = len(pending.stages) if stages is None else stages
        try:
            while len(pending.results) < wanted and pending.error is None:  # (an error taken in by finished())
                k = len(pending.results)
                if pending.thread is not None:
                    pending.thread[1][k].wait()
                    if k >= len(pending.done):  # stage k raised
                        pending.error = pending.failed
                        break
                    pending.results.append(pending.done[k])
                else:
                    result = self._receive(pending)
                    if result is None:  # stage k raised, or the worker died (pending.error)
                        break
                    pending.results.append(pending.stages[k].apply(result))
        except KeyboardInterrupt:
            # Ctrl-C while the agent waits: the session is given up (its answers are on disk already) and the worker
            # ended, even a stopped one, so that the run can end at once; a later join has nothing to wait for
            self.pending = None
            if pending.process is not None:
                _end_worker(*pending.process)
            raise
        except BaseException as exc:
            pending.error = exc
        if len(pending.results) < wanted:
            assert pending.error is not None
            self.pending = None
            if pending.process is not None:
                pending.process[1].close()
                pending.process[0].join()
            raise RuntimeError(
                f"reward training of session {pending.session.index} failed ({_first_line(pending.error)}); "
                "the preference data on disk is complete"
            ) from pending.error
        return pending

    @staticmethod
    def _receive(pending: PendingSession) -> Any:
        """The next stage's export from the worker (None, with ``pending.error`` set, when it failed or died)."""
        assert pending.process is not None
        process, receiver = pending.process
        _wait_for_worker(pending, process, receiver)
        try:
            message = receiver.recv_bytes()
        except EOFError:
            process.join()
            pending.error = WorkerError(f"the worker process ended with exit code {process.exitcode} and sent nothing")
            return None
        # the bytes come from this process's own fork through a pipe, not from a file
        kind, payload = torch.load(io.BytesIO(message), weights_only=False)
        if kind == "error":
            pending.error = WorkerError(payload)
            return None
        return payload


def _first_line(error: BaseException) -> str:
    """The last line of a worker's traceback (the exception), or the error's own message: one line for the terminal."""
    text = str(error).strip()
    lines = [line for line in text.splitlines() if line.strip()]
    return lines[-1].strip() if lines else type(error).__name__


def _end_worker(process: Any, receiver: Any) -> None:
    """Kill a worker process (stopped or not) and collect it."""
    receiver.close()
    if process.is_alive():
        os.kill(process.pid, signal.SIGKILL)  # delivered to a stopped process too
    process.join(timeout=10)


def _wait_for_worker(pending: PendingSession, process: Any, receiver: Any) -> None:
    """Wait until the worker has sent something (or ended), looking at it every :data:`POLL_SECONDS`: a worker that
    is stopped, or that has not answered for :data:`SLOW_REPORT_SECONDS`, is reported (once per state) with the
    session and the stage it is in; Ctrl-C interrupts the wait (raised to the caller)."""
    stage = pending.stages[min(len(pending.results), len(pending.stages) - 1)]
    started, reported_stop, reported_slow = time.monotonic(), False, 0
    while not receiver.poll(POLL_SECONDS):
        if not process.is_alive():
            return  # recv then reads what it sent before it ended, or EOF
        waited = time.monotonic() - started
        where = f"the worker process (pid {process.pid}) of session {pending.session.index}, in {stage.name}"
        if process_state(process.pid) == "T":
            if not reported_stop and waited >= STOPPED_REPORT_SECONDS:
                warnings.warn(f"{where}, is stopped (SIGSTOP?): the agent waits for it; "
                              f"`kill -CONT {process.pid}` lets it go on, Ctrl-C ends the run", stacklevel=4)  # fmt: skip
                reported_stop = True
        elif waited >= SLOW_REPORT_SECONDS * (reported_slow + 1):
            reported_slow += 1
            warnings.warn(f"{where}, has not answered for {waited:.0f} s: the agent waits for it", stacklevel=4)


def _thread_main(pending: PendingSession, events: list[threading.Event]) -> None:
    try:
        for stage, event in zip(pending.stages, events):
            pending.done.append(stage.run())
            event.set()
    except BaseException as exc:  # re-raised in the agent's thread when that stage is joined
        pending.failed = exc
    finally:
        for event in events:
            event.set()


def _worker_main(stages: list[Stage], sender: Any, receiver: Any, parent_pid: int) -> None:
    """The worker process: run each stage and send what it changed, then leave without running the agent's exit
    hooks (its open files, loggers and servers are the agent's).

    It dies with the agent's process: it gets SIGKILL when that process ends (:func:`die_with_parent`), and it closes
    its copy of the pipe's reading end, so a write after the agent is gone fails instead of blocking for ever. Either
    way the descriptors it inherited (the labeling server's socket, ``human/.lock``, the run directory's lock) are
    released with it."""
    code = 0
    try:
        die_with_parent(parent_pid)
        receiver.close()
        # Ctrl-C in a terminal reaches the whole process group: the interrupt is the agent's to handle (RL Zoo then
        # ends training, which joins this session and saves it), so the worker finishes its session
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        torch.set_num_threads(1)  # the agent has the other core; a forked OpenMP pool of several threads would hang
        for stage in stages:
            try:
                message: tuple[str, Any] = ("result", stage.export(stage.run()))
            except BaseException:
                message, code = ("error", traceback.format_exc()), 1
            buffer = io.BytesIO()
            torch.save(message, buffer)
            sender.send_bytes(buffer.getvalue())
            if code:
                break
        sender.close()
    finally:
        os._exit(code)
