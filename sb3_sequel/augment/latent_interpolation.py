"""SEQUEL's query synthesis (Algorithm 1, lines 13-23): interpolate labeled pairs in the VAE's latent space.

For every new labeled query (σ0, σ1, y) with y ∈ {0, 1}:

- z0 ~ q_φ(z|σ0), z1 ~ q_φ(z|σ1) (reparameterized samples);
- for ζ = δ, 2δ, … (always ζ < 0.5: at 0.5 both points coincide)
  z⁰ = (1 − ζ) z0 + ζ z1 and z¹ = (1 − ζ) z1 + ζ z0 (Eq. 6, 7), decoded to (σ̂0, σ̂1) and stored in D_u with the
  *original* label y;
- the loop stops after the first pair whose confidence **in the direction of the label** is below τ: the ensemble
  mean of P[σ̂1 ≻ σ̂0] for y = 1 and of P[σ̂0 ≻ σ̂1] for y = 0. That pair is stored too (repeat … until).

Queries labeled "equal" (y = 0.5) are not interpolated: the stopping rule has no direction for them, and two
segments pulled towards each other carry no new information about which is better.

Everything is batched: one encoder call for all queries, one decoder call (chunked) for every (query, ζ) pair and
one reward-model call for all of them; the per-query stopping point is then a vectorized first-index search.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import torch

from sb3_sequel.reward_model import PairBatch, RewardModel
from sb3_sequel.trainer import PairTensors


def zeta_schedule(delta: float) -> np.ndarray:
    """ζ = δ, 2δ, … strictly below 0.5."""
    if not 0 < delta < 0.5:
        raise ValueError(f"delta must be in (0, 0.5), got {delta}")
    k = math.ceil(0.5 / delta - 1e-9) - 1
    return delta * np.arange(1, max(k, 1) + 1)


def steps_to_keep(confidence: np.ndarray, tau: float) -> np.ndarray:
    """Per query, how many of the ζ steps to store: up to and including the first with confidence < τ.

    :param confidence: (Q, K) confidence in the label's direction at ζ = δ … Kδ
    :return: (Q,) counts in [1, K]
    """
    below = confidence < tau
    first = np.where(below.any(axis=1), below.argmax(axis=1), confidence.shape[1] - 1)
    return first + 1


def synthesize(
    vae: Any,
    model: RewardModel,
    f0: np.ndarray,
    m0: np.ndarray,
    f1: np.ndarray,
    m1: np.ndarray,
    labels: np.ndarray,
    tau: float,
    delta: float,
    generator: torch.Generator | None = None,
    chunk: int = 4096,
) -> tuple[PairTensors, dict[str, float]]:
    """Synthesize the interpolated queries of a session's new labeled queries.

    :param vae: a fitted :class:`~sb3_sequel.vae.SegmentVAE`
    :param model: the reward model whose confidence decides where to stop
    :param f0: (Q, S, D) features of σ0 (same for ``f1``), ``m0``/``m1`` (Q, S) masks, ``labels`` (Q,)
    :return: the synthesized pairs (soft decoded masks) and statistics for logging
    """
    labels = np.asarray(labels, dtype=np.float32)
    decided = np.flatnonzero(labels != 0.5)
    zetas = zeta_schedule(delta)
    k = len(zetas)
    empty = PairTensors.from_numpy(f0[:0], m0[:0], f1[:0], m1[:0], labels[:0])
    if len(decided) == 0:
        return empty, {"synthesized_pairs": 0.0, "synthesized_per_query": 0.0, "zeta_reached": 0.0}
    y = labels[decided]
    with torch.no_grad():
        both_f = np.concatenate([f0[decided], f1[decided]])
        both_m = np.concatenate([m0[decided], m1[decided]])
        z = vae.sample_latent(both_f, both_m, generator=generator)
        q = len(decided)
        z0, z1 = z[:q], z[q:]
        zeta = torch.as_tensor(zetas, dtype=z.dtype).view(1, k, 1)
        zi0 = ((1 - zeta) * z0[:, None] + zeta * z1[:, None]).reshape(q * k, -1)
        zi1 = ((1 - zeta) * z1[:, None] + zeta * z0[:, None]).reshape(q * k, -1)
        dec_f0, dec_m0, dec_f1, dec_m1 = [], [], [], []
        for s in range(0, q * k, chunk):
            a_f, a_m = vae.decode(zi0[s : s + chunk])
            b_f, b_m = vae.decode(zi1[s : s + chunk])
            dec_f0.append(a_f.float())
            dec_m0.append(a_m.float())
            dec_f1.append(b_f.float())
            dec_m1.append(b_m.float())
        g0, h0, g1, h1 = (torch.cat(x) for x in (dec_f0, dec_m0, dec_f1, dec_m1))
    p1 = model.preference_probs(g0, h0, g1, h1).mean(0).reshape(q, k)
    confidence = np.where(y[:, None] == 1.0, p1, 1.0 - p1)
    keep_n = steps_to_keep(confidence, tau)
    keep = (np.arange(k)[None, :] < keep_n[:, None]).reshape(-1)
    sel = torch.as_tensor(np.flatnonzero(keep))
    pair_labels = torch.as_tensor(np.repeat(y, k)[keep])
    pairs = PairTensors(g0[sel], h0[sel], g1[sel], h1[sel], pair_labels)
    stats = {
        "synthesized_pairs": float(keep.sum()),
        "synthesized_per_query": float(keep_n.mean()),
        "zeta_reached": float(zetas[keep_n - 1].mean()),
    }
    return pairs, stats


class SynthesizedPool:
    """D_u for SEQUEL: the synthesized pairs of all sessions, in a FIFO of bounded capacity.

    :param capacity: the most synthesized pairs kept (oldest dropped first)
    """

    name = "latent_interpolation"

    def __init__(self, capacity: int = 20_000) -> None:
        self.capacity = capacity
        self.pairs: PairTensors | None = None
        self.last_stats: dict[str, float] = {}

    def __len__(self) -> int:
        return 0 if self.pairs is None else len(self.pairs)

    def add(self, pairs: PairTensors) -> None:
        if len(pairs) == 0:
            return
        if self.pairs is None or len(self.pairs) == 0:
            merged = pairs
        else:
            old = self.pairs
            merged = PairTensors(
                torch.cat([old.f0, pairs.f0]), torch.cat([old.m0, pairs.m0]), torch.cat([old.f1, pairs.f1]),
                torch.cat([old.m1, pairs.m1]), torch.cat([old.labels, pairs.labels]),
            )
        if len(merged) > self.capacity:
            sl = slice(len(merged) - self.capacity, None)
            merged = PairTensors(merged.f0[sl], merged.m0[sl], merged.f1[sl], merged.m1[sl], merged.labels[sl])
        self.pairs = merged

    def batch(self, model: RewardModel, batch_size: int) -> PairBatch | None:
        if self.pairs is None or len(self.pairs) == 0:
            return None
        return self.pairs.gather(model.member_indices(len(self.pairs), batch_size))

    def stats(self) -> dict[str, float]:
        return {"D_u_size": float(len(self)), **self.last_stats}

    def state(self) -> dict[str, Any]:
        p = self.pairs
        return {"capacity": self.capacity, "pairs": None if p is None else {k: getattr(p, k) for k in ("f0", "m0", "f1", "m1", "labels")}}

    def load_state(self, state: dict[str, Any]) -> None:
        self.capacity = state["capacity"]
        p = state["pairs"]
        self.pairs = None if p is None else PairTensors(p["f0"], p["m0"], p["f1"], p["m1"], p["labels"])
