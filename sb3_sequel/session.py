"""One feedback session as data: what it asked, what it trains on, and what it logs."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from sb3_sequel.segments import Segments
from sb3_sequel.trainer import PairTensors, UnlabeledSource


@dataclass
class Answers:
    """The queries of a session that entered D_l: σ0, σ1 (stored length) and their labels (0, 0.5 or 1)."""

    seg0: Segments
    seg1: Segments
    labels: np.ndarray

    def __len__(self) -> int:
        return len(self.labels)


@dataclass
class Session:
    """A feedback session between its queries and the end of its reward training.

    :param index: 0-based number of the session
    :param timestep: the env step it started at (recorded with its answers)
    :param started: ``time.perf_counter()`` at its start
    :param pool: the recent segments its queries were drawn from (stored length)
    :param n_queries: queries it asks
    :param stats: what it logs (filled in as it goes)
    :param answers: its answered queries that entered D_l (None until the teacher answered)
    :param sources: the unlabeled sources of its reward training (λ-term of Eq. 4)
    :param labeled: D_l as tensors, for its reward training
    :param deferred: work to run after the reward training, on the same thread (e.g. SEQUEL's VAE fit and synthesis
        judged by the trained model); each returns numbers to log
    :param notes: what the augmentation parts keep between their steps, by part name
    :param eval_queries: the fresh pairs the reward model before the session is judged on (σ0, σ1, the oracle's
        labels), once the reward training takes them up (the training's thread or worker measures them: the agent does
        not wait for it); None: none
    :param source_stats: what each of ``sources`` logs, when its training ran in a worker process (whose sources
        are copies: these objects did not see it); None: ask the sources
    """

    index: int
    timestep: int
    started: float
    pool: Segments
    n_queries: int
    stats: dict[str, float] = field(default_factory=dict)
    answers: Answers | None = None
    sources: list[UnlabeledSource] = field(default_factory=list)
    labeled: PairTensors | None = None
    deferred: list[Callable[[], dict[str, float]]] = field(default_factory=list)
    notes: dict[str, Any] = field(default_factory=dict)
    source_stats: list[dict[str, float]] | None = None
    eval_queries: tuple[Segments, Segments, np.ndarray] | None = None
