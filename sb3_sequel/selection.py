"""Which pairs of segments to ask the teacher about."""

from __future__ import annotations

import numpy as np

from sb3_sequel.reward_model import RewardModel
from sb3_sequel.segments import Segments

SELECTION_METHODS = ("uniform", "disagreement", "entropy")


def random_pairs(n_segments: int, n_pairs: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """``n_pairs`` uniformly drawn pairs (i, j) of distinct positions in ``range(n_segments)``."""
    if n_segments < 2:
        raise ValueError(f"need at least 2 segments to form a pair, got {n_segments}")
    i = rng.integers(0, n_segments, n_pairs)
    j = (i + rng.integers(1, n_segments, n_pairs)) % n_segments
    return i, j


def pair_scores(method: str, probs: np.ndarray) -> np.ndarray:
    """Informativeness of candidate pairs from the per-member probabilities P[σ1 ≻ σ0], shape (M, N).

    ``disagreement`` is the std of P across members; ``entropy`` is the mean over members of the binary entropy of P.
    """
    if method == "disagreement":
        return probs.std(axis=0)
    if method == "entropy":
        p = np.clip(probs, 1e-6, 1 - 1e-6)
        return (-(p * np.log(p) + (1 - p) * np.log(1 - p))).mean(axis=0)
    raise ValueError(f"method must be one of {SELECTION_METHODS[1:]} for scoring, got {method!r}")


def select_queries(
    segments: Segments,
    n_queries: int,
    method: str,
    reward_model: RewardModel | None,
    rng: np.random.Generator,
    oversample: int = 10,
    uniform_fraction: float = 0.0,
) -> tuple[np.ndarray, np.ndarray]:
    """Pick ``n_queries`` pairs of positions into ``segments``.

    A ``uniform_fraction`` of the queries is drawn uniformly; the rest are the top-k of ``oversample × k``
    uniformly drawn candidates by ``method`` (uniform selection, or no reward model yet, draws them all uniformly).

    :return: (idx0, idx1) integer arrays of length ``n_queries``
    """
    if method not in SELECTION_METHODS:
        raise ValueError(f"selection must be one of {list(SELECTION_METHODS)}, got {method!r}")
    n_uniform = int(round(uniform_fraction * n_queries))
    n_active = n_queries - n_uniform
    if method == "uniform" or reward_model is None or reward_model.n_updates == 0 or n_active == 0:
        return random_pairs(len(segments), n_queries, rng)
    u0, u1 = random_pairs(len(segments), n_uniform, rng)
    c0, c1 = random_pairs(len(segments), n_active * oversample, rng)
    feats, mask = segments.features(), segments.mask
    probs = reward_model.preference_probs(feats[c0], mask[c0], feats[c1], mask[c1])
    order = np.argsort(-pair_scores(method, probs), kind="stable")
    top = order[_distinct_first(c0[order], c1[order], u0, u1)][:n_active]
    return np.concatenate([u0, c0[top]]), np.concatenate([u1, c1[top]])


def _distinct_first(i: np.ndarray, j: np.ndarray, taken_i: np.ndarray, taken_j: np.ndarray) -> np.ndarray:
    """Positions into the ranked candidates (i, j): the first of each unordered pair not among (taken_i, taken_j),
    in rank order, then the rest in rank order. (i, j) and (j, i) score alike (the spread and entropy of P and
    1 − P are equal), so a pair drawn twice would otherwise be asked twice in one session; only a pool with fewer
    distinct pairs than queries repeats one."""
    n = int(max(i.max(initial=0), j.max(initial=0), taken_i.max(initial=0), taken_j.max(initial=0))) + 1
    key = np.minimum(i, j).astype(np.int64) * n + np.maximum(i, j)
    taken = np.minimum(taken_i, taken_j).astype(np.int64) * n + np.maximum(taken_i, taken_j)
    _, first = np.unique(key, return_index=True)
    fresh = np.zeros(len(key), bool)
    fresh[first] = True
    fresh &= ~np.isin(key, taken)
    return np.concatenate([np.flatnonzero(fresh), np.flatnonzero(~fresh)])
