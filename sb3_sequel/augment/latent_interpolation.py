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

Everything is batched: one encoder call for all queries; then the ζ steps in blocks of ``block`` (4), each block
one (chunked) decoder call and one reward-model call for every query still running, so the cost follows the number
of pairs actually stored rather than 19 × the queries; the stopping point is a vectorized first-index search.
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
    block: int = 4,
    return_confidence: bool = False,
    keep_stopping_pair: bool = True,
    judged: tuple[int, int] | None = None,
) -> tuple[PairTensors, dict[str, float]] | tuple[PairTensors, dict[str, float], np.ndarray]:
    """Synthesize the interpolated queries of a session's new labeled queries.

    :param vae: a fitted :class:`~sb3_sequel.vae.SegmentVAE`
    :param model: the reward model whose confidence decides where to stop
    :param f0: (Q, S, D) features of σ0 (same for ``f1``), ``m0``/``m1`` (Q, S) masks, ``labels`` (Q,)
    :param keep_stopping_pair: store the first pair below τ too (Algorithm 1's repeat-until, the default); False
        stores only the pairs the judge was confident about (measured: their labels agree with the true return far
        more often, at one pair fewer per query; see the README's SEQUEL section)
    :param return_confidence: also return each stored pair's confidence in its label's direction (the last pair of
        each query is the one below τ, unless the walk reached ζ < 0.5 confidently)
    :param judged: (first step, number of steps) of the window the teacher judged, where segments are stored with a
        crop margin on each side: the judge's P[σ̂0 ≻ σ̂1] sums the reward over those steps, as the training and
        SURF's pseudo-labels do (None: every step); the stored pairs keep their whole length
    :return: the synthesized pairs (soft decoded masks) and statistics for logging (``synthesized_below_tau``: the
        share of stored pairs whose confidence is below τ)
    """
    labels = np.asarray(labels, dtype=np.float32)
    decided = np.flatnonzero(labels != 0.5)
    zetas = zeta_schedule(delta)
    k = len(zetas)
    empty = PairTensors.from_numpy(f0[:0], m0[:0], f1[:0], m1[:0], labels[:0])
    if len(decided) == 0:
        nothing = {"synthesized_pairs": 0.0, "synthesized_per_query": 0.0, "zeta_reached": 0.0}
        return (empty, nothing, np.zeros(0)) if return_confidence else (empty, nothing)
    y = labels[decided]
    with torch.no_grad():
        both_f = np.concatenate([f0[decided], f1[decided]])
        both_m = np.concatenate([m0[decided], m1[decided]])
        z = vae.sample_latent(both_f, both_m, generator=generator)
    q = len(decided)
    z0, z1 = z[:q], z[q:]
    confidence = np.full((q, k), np.nan)
    parts: list[tuple[np.ndarray, np.ndarray, tuple[torch.Tensor, ...]]] = []
    active = np.arange(q)
    # ζ steps are evaluated in blocks, each block batched over every query still running: most queries stop within
    # the first steps (their confidence drops below τ), so the later blocks only decode the few that go on.
    for first in range(0, k, block):
        if len(active) == 0:
            break
        steps = np.arange(first, min(first + block, k))
        zeta = torch.as_tensor(zetas[steps], dtype=z.dtype, device=z.device).view(1, len(steps), 1)
        a, b = z0[active][:, None], z1[active][:, None]
        zi0 = ((1 - zeta) * a + zeta * b).reshape(len(active) * len(steps), -1)  # Eq. 6
        zi1 = ((1 - zeta) * b + zeta * a).reshape(len(active) * len(steps), -1)  # Eq. 7
        decoded = _decode(vae, zi0, zi1, chunk)
        window = decoded if judged is None else _window(decoded, *judged)
        p1 = model.preference_probs(*window).mean(0).reshape(len(active), len(steps))
        confidence[active[:, None], steps[None, :]] = np.where(y[active, None] == 1.0, p1, 1.0 - p1)
        parts.append((np.repeat(active, len(steps)), np.tile(steps, len(active)), decoded))
        active = active[~(confidence[active][:, steps] < tau).any(axis=1)]
    keep_n = steps_to_keep(confidence, tau)
    if not keep_stopping_pair:  # drop each query's last pair where it is below τ (a walk to ζ < 0.5 keeps all)
        keep_n = keep_n - (confidence[np.arange(q), keep_n - 1] < tau)
    query_ids = np.concatenate([p[0] for p in parts])
    step_ids = np.concatenate([p[1] for p in parts])
    sel = torch.as_tensor(np.flatnonzero(step_ids < keep_n[query_ids]))
    # D_u is kept on the CPU, as D_l (and as a checkpoint restores it); each drawn batch goes to the model's device
    g0, h0, g1, h1 = (torch.cat([p[2][i] for p in parts]).cpu()[sel] for i in range(4))
    pairs = PairTensors(g0, h0, g1, h1, torch.as_tensor(y[query_ids[sel.numpy()]]))
    kept_confidence = confidence[query_ids[sel.numpy()], step_ids[sel.numpy()]]
    stats = {
        "synthesized_pairs": float(len(pairs)),
        "synthesized_per_query": float(keep_n.mean()),
        "zeta_reached": float(np.where(keep_n > 0, zetas[np.maximum(keep_n, 1) - 1], 0.0).mean()),
        "synthesized_below_tau": float((kept_confidence < tau).mean()) if len(kept_confidence) else 0.0,
    }
    return (pairs, stats, kept_confidence) if return_confidence else (pairs, stats)


def _window(decoded: tuple[torch.Tensor, ...], first: int, length: int) -> tuple[torch.Tensor, ...]:
    """Steps ``first`` … ``first + length − 1`` of decoded (features, mask, features, mask)."""
    steps = slice(first, first + length)
    return tuple(t[:, steps] for t in decoded)


def _decode(
    vae: Any, zi0: torch.Tensor, zi1: torch.Tensor, chunk: int
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Decode both interpolated latents in chunks: (features σ̂0, mask σ̂0, features σ̂1, mask σ̂1)."""
    out: list[list[torch.Tensor]] = [[], [], [], []]
    with torch.no_grad():
        for s in range(0, zi0.shape[0], chunk):
            a_f, a_m = vae.decode(zi0[s : s + chunk])
            b_f, b_m = vae.decode(zi1[s : s + chunk])
            for lst, t in zip(out, (a_f, a_m, b_f, b_m)):
                lst.append(t.float())
    f0, m0, f1, m1 = (torch.cat(x) for x in out)
    return f0, m0, f1, m1


class SynthesizedPool:
    """D_u for SEQUEL: the synthesized pairs of all sessions, in a FIFO of bounded capacity.

    :param capacity: the most synthesized pairs kept (oldest dropped first)
    """

    name = "latent_interpolation"

    def __init__(self, capacity: int = 20_000) -> None:
        self.capacity = capacity
        self.pairs: PairTensors | None = None
        self.last_stats: dict[str, float] = {}
        #: pairs added since the pool was made (or since the run began, once restored), dropped ones included
        self.total_added = 0

    def __len__(self) -> int:
        return 0 if self.pairs is None else len(self.pairs)

    def add(self, pairs: PairTensors) -> None:
        if len(pairs) == 0:
            return
        self.total_added += len(pairs)
        if self.pairs is None or len(self.pairs) == 0:
            merged = pairs
        else:
            old = self.pairs
            merged = PairTensors(
                torch.cat([old.f0, pairs.f0]),
                torch.cat([old.m0, pairs.m0]),
                torch.cat([old.f1, pairs.f1]),
                torch.cat([old.m1, pairs.m1]),
                torch.cat([old.labels, pairs.labels]),
            )
        if len(merged) > self.capacity:
            sl = slice(len(merged) - self.capacity, None)
            merged = PairTensors(merged.f0[sl], merged.m0[sl], merged.f1[sl], merged.m1[sl], merged.labels[sl])
        self.pairs = merged

    def added_since(self, total_added: int) -> PairTensors:
        """The pairs added after the pool had taken ``total_added`` in all (those it still holds), oldest first:
        adding them to a copy of the pool as it was then makes it this pool."""
        new = min(self.total_added - total_added, len(self))
        if new < 0:
            raise ValueError(f"total_added must be at most {self.total_added} (this pool's), got {total_added}")
        p = self.pairs
        if p is None or new == 0:
            return PairTensors(*(torch.zeros(0) for _ in range(5)))
        sl = slice(len(p) - new, None)
        return PairTensors(p.f0[sl], p.m0[sl], p.f1[sl], p.m1[sl], p.labels[sl])

    def batch(self, model: RewardModel, batch_size: int) -> PairBatch | None:
        if self.pairs is None or len(self.pairs) == 0:
            return None
        return self.pairs.gather(model.member_indices(len(self.pairs), batch_size), model.device)

    def stats(self) -> dict[str, float]:
        return {"D_u_size": float(len(self)), **self.last_stats}

    def state(self) -> dict[str, Any]:
        p = self.pairs
        return {
            "capacity": self.capacity,
            "pairs": None if p is None else {k: getattr(p, k) for k in ("f0", "m0", "f1", "m1", "labels")},
            "total_added": self.total_added,
        }

    def load_state(self, state: dict[str, Any]) -> None:
        self.capacity = state["capacity"]
        p = state["pairs"]
        self.pairs = None if p is None else PairTensors(p["f0"], p["m0"], p["f1"], p["m1"], p["labels"])
        self.total_added = int(state.get("total_added", len(self)))  # checkpoints of 0.x count what they hold
