"""One feedback session's reward training: labeled batches from D_l, unlabeled batches from the augmentations.

Every gradient step draws, for each ensemble member, its own labeled batch of ``batch_size`` pairs (each member sees
its own shuffle of D_l) and, for every active unlabeled source, μ × ``batch_size`` pairs; the loss is Eq. 4,
``L_CE(D_l) + λ · L_CE(D_u)`` (computed in :meth:`sb3_sequel.reward_model.RewardModel.train_step`).
"""

from __future__ import annotations

import copy
import math
from typing import Protocol

import numpy as np
import torch

from sb3_sequel.reward_model import PairBatch, RewardModel


class PairTensors:
    """D_l (or any fixed set of pairs) as torch tensors, gathered per member into :class:`PairBatch` es.

    :param f0: (N, S, D) features of σ0
    :param m0: (N, S) masks of σ0 (1 real step, 0 absorbing; soft values allowed)
    :param f1: (N, S, D) features of σ1
    :param m1: (N, S) masks of σ1
    :param labels: (N,) labels, 1 = σ1 preferred
    """

    def __init__(self, f0: torch.Tensor, m0: torch.Tensor, f1: torch.Tensor, m1: torch.Tensor, labels: torch.Tensor) -> None:
        self.f0, self.m0, self.f1, self.m1, self.labels = f0, m0.float(), f1, m1.float(), labels.float()

    @classmethod
    def from_numpy(cls, f0: np.ndarray, m0: np.ndarray, f1: np.ndarray, m1: np.ndarray, labels: np.ndarray) -> PairTensors:
        t = torch.as_tensor
        return cls(
            t(f0, dtype=torch.float32),
            t(m0, dtype=torch.float32),
            t(f1, dtype=torch.float32),
            t(m1, dtype=torch.float32),
            t(labels, dtype=torch.float32),
        )

    def __len__(self) -> int:
        return int(self.labels.shape[0])

    @property
    def stored_length(self) -> int:
        return int(self.f0.shape[1])

    def gather(self, idx: torch.Tensor, device: torch.device | str | None = None) -> PairBatch:
        """idx (M, B) → a batch with features (M, B, S, D), on ``device`` (None: where the pairs are).

        The pairs stay where they were built (the CPU); only each drawn batch goes to the reward model's device."""
        idx = idx.to(self.labels.device)
        if device is None:
            return PairBatch(self.f0[idx], self.m0[idx], self.f1[idx], self.m1[idx], self.labels[idx])
        f0, m0, f1, m1, labels = (t[idx].to(device) for t in (self.f0, self.m0, self.f1, self.m1, self.labels))
        return PairBatch(f0, m0, f1, m1, labels)


def central_window(batch: PairBatch, crop_window: int, segment_length: int) -> PairBatch:
    """The central ``segment_length`` steps of segments stored with ``crop_window`` steps of margin on each side."""
    if crop_window == 0 and batch.f0.shape[-2] == segment_length:
        return batch
    sl = slice(crop_window, crop_window + segment_length)
    return PairBatch(
        batch.f0[..., sl, :],
        batch.m0[..., sl],
        batch.f1[..., sl, :],
        batch.m1[..., sl],
        batch.labels,
        batch.weights,
        n_total=batch.n_total,
    )


class UnlabeledSource(Protocol):
    """A source of unlabeled (pseudo-labeled or synthesized) pairs for the λ-term of Eq. 4."""

    name: str

    def batch(self, model: RewardModel, batch_size: int) -> PairBatch | None:
        """Per-member batch of ``batch_size`` pairs (features (M, B, L, D)), or None when the source is empty."""

    def stats(self) -> dict[str, float]:
        """Numbers to log under ``preference/`` after the session."""


class Crop(Protocol):
    def __call__(self, batch: PairBatch) -> PairBatch: ...


class NonFiniteTrainingError(ValueError):
    """Reward training met NaN/inf (in the data or the loss); the model was restored to its last good state."""


def _finite_batch(batch: PairBatch) -> bool:
    return all(bool(torch.isfinite(t).all()) for t in (batch.f0, batch.f1, batch.labels) if t is not None)


class RewardTrainer:
    """Runs the gradient steps of one session.

    :param model: the reward model
    :param segment_length: the length l the teacher judged
    :param crop_window: the margin w stored on each side of the judged steps (0 when cropping is off)
    :param epochs: passes over D_l per session (the number of steps is ``ceil(epochs × |D_l| / batch_size)``)
    :param max_steps: cap on gradient steps per session (bounds the wall-clock cost of a session)
    :param min_steps: floor on gradient steps per session
    :param target_accuracy: stop early once the training accuracy on a full pass reaches this value
    :param mu: unlabeled batch ratio μ
    :param lambda_u: unlabeled loss weight λ
    """

    def __init__(
        self,
        model: RewardModel,
        segment_length: int,
        crop_window: int = 0,
        epochs: float = 10.0,
        max_steps: int = 60,
        min_steps: int = 5,
        target_accuracy: float = 0.97,
        mu: int = 4,
        lambda_u: float = 1.0,
    ) -> None:
        self.model = model
        self.segment_length = segment_length
        self.crop_window = crop_window
        self.epochs = epochs
        self.max_steps = max_steps
        self.min_steps = min_steps
        self.target_accuracy = target_accuracy
        self.mu = mu
        self.lambda_u = lambda_u

    def n_steps(self, n_labeled: int) -> int:
        return int(min(self.max_steps, max(self.min_steps, math.ceil(self.epochs * n_labeled / self.model.batch_size))))

    def train(self, labeled: PairTensors, sources: list[UnlabeledSource], crop: Crop | None = None) -> dict[str, float]:
        """Train for one session and return the mean losses and accuracy of the last steps."""
        n = len(labeled)
        if n == 0:
            return {}
        batch_size = min(self.model.batch_size, n) if not sources else self.model.batch_size
        steps = self.n_steps(n)
        history: list[dict[str, float]] = []
        window = max(1, math.ceil(n / batch_size))
        # the last good model: a non-finite step puts it back (never leave NaN weights behind, silently or not)
        good = copy.deepcopy((self.model.ensemble.state_dict(), self.model.optimizer.state_dict(), self.model.n_updates))
        for step in range(steps):
            idx = self.model.member_indices(n, batch_size)
            lab = labeled.gather(idx, self.model.device)
            lab = crop(lab) if crop is not None else central_window(lab, self.crop_window, self.segment_length)
            unl = self._unlabeled(sources, self.mu * batch_size, crop)
            result = self.model.train_step(lab, unl, self.lambda_u)
            weights_finite = all(bool(torch.isfinite(p).all()) for p in self.model.ensemble.parameters())
            if not (math.isfinite(result.get("loss", 0.0)) and weights_finite):
                self.model.ensemble.load_state_dict(good[0])
                self.model.optimizer.load_state_dict(good[1])
                self.model.n_updates = good[2]
                self.model.publish()
                where = (
                    "labeled"
                    if not _finite_batch(lab)
                    else "unlabeled"
                    if unl is not None and not _finite_batch(unl)
                    else None
                )
                cause = f"the {where} pairs hold NaN or infinite values" if where else "the loss or the weights diverged"
                raise NonFiniteTrainingError(
                    f"reward training gave a non-finite loss at step {step + 1} of this session ({cause}); the reward "
                    "model was put back as it was before the session"
                )
            history.append(result)
            recent = history[-window:]
            if (
                len(history) >= max(self.min_steps, window)
                and np.mean([h["train_accuracy"] for h in recent]) >= self.target_accuracy
            ):
                break
        tail = history[-window:]
        out = {k: float(np.mean([h[k] for h in tail if k in h])) for k in tail[-1]}
        out["reward_steps"] = float(len(history))
        return out

    def _unlabeled(self, sources: list[UnlabeledSource], size: int, crop: Crop | None) -> PairBatch | None:
        batches = [b for b in (s.batch(self.model, size) for s in sources) if b is not None]
        if not batches:
            return None
        batches = [crop(b) if crop is not None else central_window(b, self.crop_window, self.segment_length) for b in batches]
        return concat_batches(batches)


def concat_batches(batches: list[PairBatch]) -> PairBatch:
    """Join per-member batches along the batch dimension (all must have the same segment length)."""
    if len(batches) == 1:
        return batches[0]

    def cat(name: str, like: str | None = None) -> torch.Tensor | None:
        values = [getattr(b, name) for b in batches]
        if all(v is None for v in values):
            return None
        fill = [torch.ones_like(getattr(b, like or "labels")) if v is None else v for b, v in zip(batches, values)]
        return torch.cat(fill, dim=1)

    compacted = any(b.n_total is not None for b in batches)
    return PairBatch(
        torch.cat([b.f0 for b in batches], dim=1),
        torch.cat([b.m0 for b in batches], dim=1),
        torch.cat([b.f1 for b in batches], dim=1),
        torch.cat([b.m1 for b in batches], dim=1),
        torch.cat([b.labels for b in batches], dim=1),
        cat("weights"),
        cat("v0", "m0"),
        cat("v1", "m1"),
        sum(b.labels.shape[1] if b.n_total is None else b.n_total for b in batches) if compacted else None,
    )
