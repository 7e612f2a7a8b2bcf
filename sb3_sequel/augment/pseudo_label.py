"""SURF's pseudo-labels (Eq. 3): confident predictions of the reward model on unlabeled pairs."""

from __future__ import annotations

import numpy as np
import torch

from sb3_sequel.reward_model import PairBatch, RewardModel
from sb3_sequel.selection import random_pairs
from sb3_sequel.trainer import PairTensors, central_window


class PseudoLabeler:
    """An unlabeled pool of uniformly drawn segment pairs, labeled on the fly by the model being trained.

    At every gradient step each member draws its own μB pairs; the member's own prediction p = P[σ1 ≻ σ0] on the
    *uncropped* (central) segments gives ŷ = 1 if p > 0.5 else 0 (Eq. 3), and the pair enters the loss only where
    max(p, 1 − p) ≥ τ (weight 1, else 0). The masked loss is averaged over the whole unlabeled batch (SURF). Labels
    are recomputed at every step, so they follow the model as it trains. The batch handed to training keeps only
    the accepted pairs (as many per member as the member that accepted most, padded with pairs of weight 0) with
    ``n_total`` = μB: the loss and its gradient are those of the whole masked batch, without the forward and
    backward passes of pairs that weigh 0 (early in training, most of them).

    :param pool: the unlabeled pairs (labels are ignored)
    :param tau: confidence threshold τ in [0.5, 1)
    :param segment_length: l
    :param crop_window: w (the central window is used for labeling)
    :param true_labels: (pool size,) the labels the true reward gives each pool pair (1, 0, NaN for ties), for the
        diagnostic ``pseudo_label_agreement`` only (see :mod:`sb3_sequel.true_reward`)
    """

    name = "pseudo_label"

    def __init__(
        self, pool: PairTensors, tau: float, segment_length: int, crop_window: int, true_labels: np.ndarray | None = None
    ) -> None:
        self.pool = pool
        self.tau = tau
        self.segment_length = segment_length
        self.crop_window = crop_window
        self.true_labels = None if true_labels is None else torch.as_tensor(np.asarray(true_labels, dtype=np.float32))
        self._accepted = 0.0
        self._seen = 0.0
        self._agreed = 0.0
        self._judged = 0.0

    def batch(self, model: RewardModel, batch_size: int) -> PairBatch | None:
        if len(self.pool) == 0:
            return None
        idx = model.member_indices(len(self.pool), batch_size)
        raw = self.pool.gather(idx, model.device)
        with torch.no_grad():
            p = torch.sigmoid(central_window(raw, self.crop_window, self.segment_length).logits(model.ensemble))
        labels, weights = pseudo_labels(p, self.tau)
        self._accepted += float(weights.sum())
        self._seen += float(weights.numel())
        if self.true_labels is not None:
            truth = self.true_labels[idx].to(labels.device)
            judged = (weights > 0) & ~torch.isnan(truth)
            self._judged += float(judged.sum())
            self._agreed += float((judged & (labels == truth)).sum())
        return compact(PairBatch(raw.f0, raw.m0, raw.f1, raw.m1, labels, weights))

    def stats(self) -> dict[str, float]:
        rate = self._accepted / self._seen if self._seen else float("nan")
        out = {"pseudo_label_acceptance": rate, "unlabeled_pool_size": float(len(self.pool))}
        if self.true_labels is not None:
            out["pseudo_label_agreement"] = self._agreed / self._judged if self._judged else float("nan")
        return out


def compact(batch: PairBatch) -> PairBatch:
    """``batch`` (with 0/1 ``weights`` (M, N)) reduced to each member's pairs of weight 1, first, in their order: k =
    the most any member accepted (at least 1) pairs per member, with ``n_total`` = N so the loss is unchanged."""
    assert batch.weights is not None
    n = batch.labels.shape[-1]
    k = max(1, int(batch.weights.sum(dim=-1).max()))
    if k >= n:
        return batch
    order = torch.argsort(-batch.weights, dim=-1, stable=True)[:, :k]  # accepted pairs first, each member its own

    def take(t: torch.Tensor) -> torch.Tensor:
        idx = order.view(*order.shape, *([1] * (t.dim() - 2))).expand(*order.shape, *t.shape[2:])
        return torch.gather(t, 1, idx)

    return PairBatch(take(batch.f0), take(batch.m0), take(batch.f1), take(batch.m1), take(batch.labels),
                     take(batch.weights), n_total=n)  # fmt: skip


def pseudo_labels(p: torch.Tensor, tau: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Eq. 3: labels ŷ (1 where P[σ1 ≻ σ0] > 0.5) and the 0/1 mask of pairs whose confidence is ≥ τ."""
    labels = (p > 0.5).float()
    weights = (torch.maximum(p, 1 - p) >= tau).float()
    return labels, weights


def uniform_pool(features: np.ndarray, mask: np.ndarray, n_pairs: int, rng: np.random.Generator) -> PairTensors:
    """``n_pairs`` uniformly drawn pairs of distinct segments as an unlabeled pool."""
    i, j = random_pairs(len(features), n_pairs, rng)
    return PairTensors.from_numpy(features[i], mask[i], features[j], mask[j], np.zeros(n_pairs, np.float32))
