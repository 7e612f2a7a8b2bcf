"""When feedback sessions happen, and the reward training that runs beside the agent."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

from sb3_sequel.config import ScheduleConfig
from sb3_sequel.session import Session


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


@dataclass
class PendingSession:
    """A session whose reward training runs on the background thread.

    :param session: the session
    :param switch_at: the timestep from which its reward takes over (the agent waits there if it is not trained yet)
    :param thread: the training thread
    :param result: what the training returned, once it is done
    :param error: what the training raised, if it did
    """

    session: Session
    switch_at: int
    thread: threading.Thread
    result: dict[str, float] | None = None
    error: BaseException | None = None


class BackgroundTraining:
    """Runs one session's reward training at a time on a thread (the machine's second core), while the agent keeps
    collecting with the last published reward; the new reward takes over at a fixed timestep, so runs stay
    deterministic."""

    def __init__(self) -> None:
        self.pending: PendingSession | None = None

    def start(self, session: Session, train: Callable[[], dict[str, float]], switch_at: int) -> None:
        """Start ``train`` (the session's training) on the thread."""
        if self.pending is not None:
            raise RuntimeError("a session is training already: join it first")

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
        pending.thread.join()
        self.pending = None
        if pending.error is not None:
            raise RuntimeError("reward training failed; the preference data on disk is complete") from pending.error
        assert pending.result is not None
        return pending.session, pending.result, time.perf_counter() - wait
