"""The reward ensemble r̂_ψ(s, a) and its Bradley-Terry training (Eq. 1, 2 and the semi-supervised Eq. 4).

Conventions used everywhere in the package:

- a query is a pair of segments (σ0, σ1) with a label y ∈ {0, 0.5, 1}; y = 1 means σ1 is preferred;
- ``p = P[σ1 ≻ σ0] = sigmoid(R̂(σ1) − R̂(σ0))`` where R̂ is the segment's predicted return (Eq. 1);
- the cross-entropy of Eq. 2 is ``−[y log p + (1 − y) log(1 − p)]``.

Absorbing steps (padding after an episode terminated, see :mod:`sb3_sequel.segments`) get a learned reward
``r̂_abs`` per member. The wrapper pays ``r̂(s, a) − r̂_abs``: the Bradley-Terry model is unchanged by this shift
(both segments have the same length), and the absorbing state is then worth exactly 0, which is what a policy
receives after its episode ends. Dying early is therefore neither rewarded nor punished by the sign of the
reward, only by what the labels said about segments that end in a fall (the seals library and Christiano et al.
(2017) remove termination signals for the same reason).

An env whose episodes never terminate (HalfCheetah, Swimmer, Reacher: only time limits) gives no absorbing step, so
``r̂_abs`` is never trained and the offset of ``r̂`` is whatever the Bradley-Terry training left (it does not see it).
That offset is not harmless: on Swimmer-v5 (γ = 0.9999) PPO on a frozen learned reward whose per-step reward
correlates 0.91 with the true one reached a true return of 3.3 in 300k steps, and on the same reward minus its mean
over random-policy steps 301 (``benchmarks/frozen_reward.py``). So until a labeled segment has ended in a
termination, the wrapper pays ``r̂(s, a)`` minus each member's mean reward over the real steps of its last labeled
batch (measured after every gradient step): the reward is centred on what the policy does now. Once a labeled
segment has terminated, the absorbing reward is the offset for good, as above.

Input scaling (``reward_input_scaling``, off by default): the networks see raw observations, and an observation
whose entries differ in scale by orders of magnitude (Reacher-v5: joint velocities up to ~125 beside a
fingertip-to-target vector within ±0.4) is hard for them to fit. :meth:`RewardModel.scale_inputs` standardizes
each input dimension by its mean and standard deviation over the real steps of the labeled segments; once the model
has been trained it changes the first layer too, so that the function the ensemble computes is unchanged at that
moment. The env's snapshot folds the scaling into the first layer's weights (no extra work when paying).
"""

from __future__ import annotations

import copy
import io
import math
import os
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from sb3_sequel.segments import Segments
from sb3_sequel.utils import atomic_write_bytes, check_range, check_sizes, resolve_device, safe_torch_load


class EnsembleLinear(nn.Module):
    """M independent linear layers evaluated as one batched matmul."""

    def __init__(self, n_members: int, in_features: int, out_features: int, generator: torch.Generator) -> None:
        super().__init__()
        bound = 1.0 / math.sqrt(in_features)
        self.weight = nn.Parameter((torch.rand(n_members, in_features, out_features, generator=generator) * 2 - 1) * bound)
        self.bias = nn.Parameter((torch.rand(n_members, 1, out_features, generator=generator) * 2 - 1) * bound)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        # x: (M, B, in) or (B, in), broadcast to every member
        if x.dim() == 2:
            return torch.matmul(x, self.weight) + self.bias
        return torch.baddbmm(self.bias, x, self.weight)


class RewardEnsemble(nn.Module):
    """M reward networks r̂_m(s, a) = tanh(MLP([s, a])), fused so that one call evaluates all members."""

    def __init__(
        self,
        input_dim: int,
        n_members: int = 3,
        hidden_sizes: tuple[int, ...] = (256, 256, 256),
        seed: int = 0,
    ) -> None:
        super().__init__()
        gen = torch.Generator().manual_seed(seed)
        sizes = (input_dim, *hidden_sizes, 1)
        self.layers = nn.ModuleList(EnsembleLinear(n_members, a, b, gen) for a, b in zip(sizes[:-1], sizes[1:]))
        # Absorbing-state reward, kept in (-1, 1) like the step rewards.
        self.absorbing_logit = nn.Parameter(torch.zeros(n_members))
        # What the paid reward is measured from (see the module's docstring): set by RewardModel.train_step; in the
        # state dict, so saved, restored and sent back from a worker process with the weights.
        self.register_buffer("terminations_seen", torch.zeros((), dtype=torch.bool))
        self.register_buffer("step_mean", torch.zeros(n_members))
        # The input standardization x ↦ (x − input_shift) · input_scale (identity until RewardModel.scale_inputs).
        self.register_buffer("input_shift", torch.zeros(input_dim))
        self.register_buffer("input_scale", torch.ones(input_dim))
        self.n_members = n_members

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Per-member step rewards: x (B, D) or (M, B, D) → (M, B)."""
        h = (x - self.input_shift) * self.input_scale
        for layer in self.layers[:-1]:
            h = F.leaky_relu(layer(h))
        return torch.tanh(self.layers[-1](h)).squeeze(-1)

    def absorbing_reward(self) -> torch.Tensor:
        return torch.tanh(self.absorbing_logit)

    def paid_offset(self) -> torch.Tensor:
        """(M,) what each member's paid reward is measured from: the absorbing reward once a labeled segment has ended
        in a termination, else the member's mean reward over the real steps of its last labeled batch."""
        return self.absorbing_reward() if bool(self.terminations_seen) else self.step_mean

    def segment_returns(self, features: torch.Tensor, mask: torch.Tensor, valid: torch.Tensor | None = None) -> torch.Tensor:
        """Predicted returns R̂ of segments.

        :param features: (N, L, D) shared by all members, or (M, N, L, D) one batch per member
        :param mask: (N, L) or (M, N, L), 1 on real steps, 0 on absorbing steps (soft values allowed, e.g. decoded)
        :param valid: optional (N, L) or (M, N, L) 0/1 weights of the steps that belong to the segment at all
            (temporal cropping marks the steps outside the crop with 0)
        :return: (M, N)
        """
        m = self.n_members
        if features.dim() == 3:
            n, length, d = features.shape
            r = self.forward(features.reshape(n * length, d)).reshape(m, n, length)
        else:
            _, n, length, d = features.shape
            r = self.forward(features.reshape(m, n * length, d)).reshape(m, n, length)
        r_abs = self.absorbing_reward().view(m, 1, 1)
        mask = mask.to(r.dtype)
        step = mask * r + (1.0 - mask) * r_abs
        if valid is not None:
            step = step * valid
        return step.sum(-1)


def preference_logits(
    model: RewardEnsemble,
    f0: torch.Tensor,
    m0: torch.Tensor,
    f1: torch.Tensor,
    m1: torch.Tensor,
    v0: torch.Tensor | None = None,
    v1: torch.Tensor | None = None,
) -> torch.Tensor:
    """logit of P[σ1 ≻ σ0] per member, (M, N): both segments go through the network in one call."""
    feats = torch.cat([f0, f1], dim=-3)
    masks = torch.cat([m0, m1], dim=-2)
    valid = None if v0 is None or v1 is None else torch.cat([v0, v1], dim=-2)
    returns = model.segment_returns(feats, masks, valid)
    n = f0.shape[-3]
    return returns[:, n:] - returns[:, :n]


def bradley_terry_loss(
    logits: torch.Tensor, labels: torch.Tensor, weights: torch.Tensor | None = None, n_total: int | None = None
) -> torch.Tensor:
    """Eq. 2 per member: mean over the batch of −[y log p + (1 − y) log(1 − p)], p = sigmoid(logits).

    :param logits: (M, N)
    :param labels: (N,) or (M, N) in [0, 1]
    :param weights: optional (N,) or (M, N) per-pair weights (e.g. the pseudo-label confidence mask); the
        weighted sum is divided by N, the full batch size, not by the sum of weights
    :param n_total: the batch size to divide by when the batch holds only its pairs of non-zero weight (see
        :attr:`PairBatch.n_total`); None: N
    :return: (M,)
    """
    labels = labels.expand_as(logits)
    ce = F.binary_cross_entropy_with_logits(logits, labels, reduction="none")
    if weights is not None:
        ce = ce * weights.expand_as(logits)
    return ce.mean(dim=-1) if n_total is None else ce.sum(dim=-1) / n_total


@dataclass(frozen=True, eq=False)
class RewardSnapshot:
    """The reward of an ensemble at one moment, as read-only numpy arrays: what an environment pays.

    The env's hot path evaluates one row per env, where numpy's matrix-vector products are several times faster than
    torch's; and a snapshot never changes, so the ensemble can train on another thread while the env pays it.

    :param layers: (weight (M, in, out), bias (M, 1, out)) of every layer
    :param offset: (M,) what each member's reward is paid from (:meth:`RewardEnsemble.paid_offset`)
    :param version: the ensemble's ``n_updates`` when the snapshot was taken
    :param scale: what the centred reward is multiplied by (``reward_normalization``; 1: as the ensemble gives it)
    """

    layers: tuple[tuple[np.ndarray, np.ndarray], ...]
    offset: np.ndarray
    version: int
    scale: float = 1.0

    @classmethod
    def of(cls, ensemble: RewardEnsemble, version: int, paid_scale: float = 1.0) -> RewardSnapshot:
        """A snapshot of ``ensemble``'s current weights, paying its centred reward times ``paid_scale``."""
        with torch.no_grad():
            weights = [layer.weight for layer in ensemble.layers]
            biases = [layer.bias for layer in ensemble.layers]
            # the input scaling folded into the first layer: ((x − s) · c) W + b = x (c W) + (b − (s · c) W)
            shift, scale = ensemble.input_shift, ensemble.input_scale
            weights[0] = scale[:, None] * weights[0]
            biases[0] = biases[0] - torch.matmul(shift * scale, ensemble.layers[0].weight).unsqueeze(1)
            layers = tuple((_frozen(w), _frozen(b)) for w, b in zip(weights, biases))
            offset = ensemble.paid_offset().cpu().numpy().astype(np.float32)
        offset.setflags(write=False)
        return cls(layers, offset, version, float(paid_scale))

    def member_rewards(self, x: np.ndarray) -> np.ndarray:
        """(M, B) rewards minus the paid offset of every member for (B, obs_dim + act_dim) rows."""
        h = x
        last = len(self.layers) - 1
        for i, (w, b) in enumerate(self.layers):
            h = h @ w + b  # (B, in) @ (M, in, out) broadcasts to (M, B, out)
            if i < last:
                h = np.maximum(h, 0.01 * h)
        out = np.tanh(h[..., 0]) - self.offset[:, None]
        if self.scale != 1.0:
            out *= np.float32(self.scale)
        return out

    def predict(self, obs: np.ndarray, actions: np.ndarray) -> np.ndarray:
        """Ensemble-mean reward minus the paid offset for a batch of flat (obs, action) rows: (B,) float32."""
        x = np.concatenate([np.asarray(obs, dtype=np.float32), np.asarray(actions, dtype=np.float32)], axis=1)
        return self.member_rewards(x).sum(axis=0) * np.float32(1.0 / len(self.offset))


def _frozen(parameter: torch.Tensor) -> np.ndarray:
    array = parameter.detach().cpu().numpy().copy()
    array.setflags(write=False)
    return array


@dataclass
class PairBatch:
    """Torch tensors of a batch of queries, per member: features (M, N, L, D), masks (M, N, L), labels (M, N).

    ``weights`` are per-pair loss weights (the pseudo-label confidence mask); ``v0``/``v1`` mark with 1 the steps
    inside a temporal crop (None: all steps count). ``n_total`` is the number of pairs the weighted loss averages over
    when the batch keeps only the pairs of non-zero weight of a larger one (None: N): the loss is the same, and the
    pairs of weight 0 cost no forward and backward pass.
    """

    f0: torch.Tensor
    m0: torch.Tensor
    f1: torch.Tensor
    m1: torch.Tensor
    labels: torch.Tensor
    weights: torch.Tensor | None = None
    v0: torch.Tensor | None = None
    v1: torch.Tensor | None = None
    n_total: int | None = None

    def logits(self, model: RewardEnsemble) -> torch.Tensor:
        return preference_logits(model, self.f0, self.m0, self.f1, self.m1, self.v0, self.v1)


class RewardModel:
    """The learned reward: an ensemble, its optimizer, and the Bradley-Terry training loop.

    :param obs_dim: flattened observation size
    :param act_dim: flattened action size
    :param n_members: ensemble size (SURF/B-Pref: 3)
    :param hidden_sizes: hidden layer widths of every member (SURF/B-Pref: 3 × 256)
    :param lr: Adam learning rate (SURF/B-Pref: 3e-4)
    :param batch_size: labeled pairs per gradient step (SURF/B-Pref: 128)
    :param seed: seed of the initial weights and of the per-member shuffles
    :param device: torch device
    :param space_description: description of the env spaces the model was trained for (checked on load)
    """

    def __init__(
        self,
        obs_dim: int,
        act_dim: int,
        n_members: int = 3,
        hidden_sizes: tuple[int, ...] | list[int] = (256, 256, 256),
        lr: float = 3e-4,
        batch_size: int = 128,
        seed: int = 0,
        device: str | torch.device = "cpu",
        space_description: dict[str, Any] | None = None,
    ) -> None:
        if obs_dim < 1 or act_dim < 0:
            raise ValueError(f"obs_dim must be >= 1 and act_dim >= 0, got obs_dim={obs_dim}, act_dim={act_dim}")
        if n_members < 1:
            raise ValueError(f"n_members must be >= 1, got {n_members}")
        hidden_sizes = check_sizes("hidden_sizes", hidden_sizes)
        if not lr > 0:
            raise ValueError(f"lr must be > 0, got {lr}")
        if batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        check_range("seed", seed, 0, 2**63 - 2, integer=True)  # torch seeds are unsigned 64-bit; seed + 1 is used too
        seed = int(seed)
        device = resolve_device(device)
        self.obs_dim = obs_dim
        self.act_dim = act_dim
        self.n_members = n_members
        self.hidden_sizes = hidden_sizes
        self.lr = lr
        self.batch_size = batch_size
        self.seed = seed
        self.device = torch.device(device)
        self.space_description = space_description
        self.ensemble = RewardEnsemble(obs_dim + act_dim, n_members, hidden_sizes, seed).to(self.device)
        self.optimizer = torch.optim.Adam(self.ensemble.parameters(), lr=lr)
        self.generator = torch.Generator().manual_seed(seed + 1)
        self.n_updates = 0
        #: what the paid (centred) reward is multiplied by (``reward_normalization``: :meth:`normalize_scale`)
        self.paid_scale = 1.0
        #: the last published weights (:meth:`publish`); an env pays these while the model trains
        self.snapshot = self.publish()

    @property
    def input_dim(self) -> int:
        return self.obs_dim + self.act_dim

    # ----------------------------------------------------------------------------------------------- inference
    def publish(self) -> RewardSnapshot:
        """Take a :class:`RewardSnapshot` of the current weights as :attr:`snapshot` (a new object: whoever holds the
        previous one keeps paying it) and return it."""
        self.snapshot = RewardSnapshot.of(self.ensemble, self.n_updates, self.paid_scale)
        return self.snapshot

    def normalize_scale(self, obs: np.ndarray, actions: np.ndarray) -> tuple[float, float]:
        """Set :attr:`paid_scale` so that the paid reward's standard deviation over the rows (flat obs, action) is 1
        (Christiano et al. normalize r̂ after each update); returns (the deviation before, the new scale). Rows
        whose reward does not vary (a deviation below 1e-6) leave the scale as it was."""
        unscaled = RewardSnapshot.of(self.ensemble, self.n_updates).predict(obs, actions)
        std = float(np.std(unscaled)) if len(unscaled) else 0.0
        if std > 1e-6:
            self.paid_scale = float(min(max(1.0 / std, 1e-3), 1e3))
        return std, self.paid_scale

    def predict_reward(self, obs: np.ndarray, actions: np.ndarray) -> np.ndarray:
        """Ensemble-mean reward minus the paid offset of the current weights (published first when they changed
        since the last snapshot) for a batch of flat (obs, action) rows: (B,) float32."""
        if self.snapshot.version != self.n_updates:
            self.publish()
        return self.snapshot.predict(obs, actions)

    def predict_reward_chunked(self, obs: np.ndarray, actions: np.ndarray, chunk: int = 65536) -> np.ndarray:
        """:meth:`predict_reward` for many rows (e.g. relabelling a replay buffer), in chunks to bound memory."""
        out = np.empty(obs.shape[0], dtype=np.float32)
        for start in range(0, obs.shape[0], chunk):
            sl = slice(start, start + chunk)
            out[sl] = self.predict_reward(obs[sl], actions[sl])
        return out

    def _tensor(self, x: np.ndarray | torch.Tensor) -> torch.Tensor:
        if isinstance(x, torch.Tensor):
            return x.to(self.device, torch.float32)
        return torch.as_tensor(np.asarray(x, dtype=np.float32), device=self.device)

    @torch.no_grad()
    def preference_probs(
        self,
        f0: np.ndarray | torch.Tensor,
        m0: np.ndarray | torch.Tensor,
        f1: np.ndarray | torch.Tensor,
        m1: np.ndarray | torch.Tensor,
        chunk: int = 1024,
    ) -> np.ndarray:
        """P[σ1 ≻ σ0] per member for N pairs of segment features (N, L, D) and masks (N, L): (M, N)."""
        n = f0.shape[0]
        out = np.empty((self.n_members, n), dtype=np.float32)
        for s in range(0, n, chunk):
            sl = slice(s, s + chunk)
            logits = preference_logits(
                self.ensemble, self._tensor(f0[sl]), self._tensor(m0[sl]), self._tensor(f1[sl]), self._tensor(m1[sl])
            )
            out[:, sl] = torch.sigmoid(logits).cpu().numpy()
        return out

    def segment_probs(self, seg0: Segments, seg1: Segments) -> np.ndarray:
        """P[σ1 ≻ σ0] per member for two :class:`Segments` batches: (M, N)."""
        return self.preference_probs(seg0.features(), seg0.mask, seg1.features(), seg1.mask)

    def accuracy(self, seg0: Segments, seg1: Segments, labels: np.ndarray) -> float:
        """Fraction of non-equal labels that the ensemble mean predicts correctly (ties y = 0.5 are left out)."""
        labels = np.asarray(labels, dtype=np.float32)
        keep = labels != 0.5
        if not keep.any():
            return float("nan")
        p = self.segment_probs(seg0[np.flatnonzero(keep)], seg1[np.flatnonzero(keep)]).mean(0)
        return float(np.mean((p > 0.5) == (labels[keep] > 0.5)))

    # ------------------------------------------------------------------------------------------------ training
    @torch.no_grad()
    def scale_inputs(self, features: torch.Tensor, mask: torch.Tensor, min_std: float = 1e-6) -> None:
        """Standardize each input dimension by its mean and standard deviation over the real steps of ``features``
        (N, L, D) (``mask`` (N, L) > 0.5). Once the model has been trained, the function the ensemble computes is
        kept: the first layer is changed so that every input gives the reward it gave before (the env's reward does
        not jump between sessions). Before its first gradient step the weights are left as initialized: an untrained
        first layer is meant for standardized inputs, and keeping its function would carry the raw scales over into
        its weights. A dimension whose deviation is below ``min_std`` is only shifted. The Adam moments of the first
        layer's weights are rescaled with its inputs (its gradients scale with them): Adam goes on with the steps it
        would take had it trained on the new scale, rather than steps shrunk or grown until its second moments adapt
        (β₂ = 0.999: ~1,000 steps)."""
        rows = self._tensor(features).reshape(-1, self.input_dim)[self._tensor(mask).reshape(-1) > 0.5]
        if rows.shape[0] < 2:
            return
        ens, first = self.ensemble, self.ensemble.layers[0]
        shift = rows.mean(0)
        std = rows.std(0)
        scale = torch.where(std > min_std, 1.0 / std.clamp(min=min_std), torch.ones_like(std))
        if self.n_updates > 0:
            old_shift, old_scale = ens.input_shift.clone(), ens.input_scale.clone()
            # ((x − s_o) c_o) W_o + b_o = ((x − s_n) c_n) W_n + b_n: W_n = (c_o / c_n) W_o, b_n = b_o + ((s_n − s_o) c_o) W_o
            first.bias.add_(torch.matmul((shift - old_shift) * old_scale, first.weight).unsqueeze(1))
            first.weight.mul_((old_scale / scale)[:, None])
            moments = self.optimizer.state.get(first.weight, {})
            if "exp_avg" in moments:  # the gradient of W_n is (c_n / c_o) times that of W_o, row by row
                ratio = (scale / old_scale)[:, None]
                moments["exp_avg"].mul_(ratio)
                moments["exp_avg_sq"].mul_(ratio**2)
        ens.input_shift.copy_(shift)
        ens.input_scale.copy_(scale)

    def member_indices(self, n_pairs: int, batch_size: int) -> torch.Tensor:
        """(M, batch) indices: every member draws its own batch (its own shuffle of the data)."""
        return torch.randint(0, n_pairs, (self.n_members, batch_size), generator=self.generator)

    @torch.enable_grad()  # also when the algorithm runs its callbacks under no_grad (sb3-contrib ARS)
    def train_step(self, labeled: PairBatch, unlabeled: PairBatch | None = None, lambda_u: float = 1.0) -> dict[str, float]:
        """One Adam step on Eq. 4: L = L_CE(D_l) + λ · L_CE(D_u), summed over members."""
        self.ensemble.train()
        logits_l = labeled.logits(self.ensemble)
        loss_l = bradley_terry_loss(logits_l, labeled.labels, labeled.weights)
        loss = loss_l.sum()
        info = {"loss_labeled": float(loss_l.detach().mean())}
        if unlabeled is not None:
            logits_u = unlabeled.logits(self.ensemble)
            loss_u = bradley_terry_loss(logits_u, unlabeled.labels, unlabeled.weights, unlabeled.n_total)
            loss = loss + lambda_u * loss_u.sum()
            info["loss_unlabeled"] = float(loss_u.detach().mean())
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        self.optimizer.step()
        self.n_updates += 1
        with torch.no_grad():
            self._measure_offset(labeled)
            agree = ((logits_l > 0) == (labeled.labels > 0.5)).float()
            decided = (labeled.labels != 0.5).float().expand_as(agree)
            info["train_accuracy"] = float((agree * decided).sum() / decided.sum().clamp(min=1))
        info["loss"] = float(loss.detach()) / self.n_members
        return info

    #: labeled pairs per member whose real steps give the mean reward a non-terminating env is paid from
    OFFSET_PAIRS = 16

    def _measure_offset(self, labeled: PairBatch) -> None:
        """After a gradient step: note whether a labeled segment ended in a termination, and each member's mean reward
        (new weights) over the real steps of its first :attr:`OFFSET_PAIRS` labeled pairs (no draw, no gradient): with
        a temporal crop, the real steps inside the crop, those the loss saw."""
        ens = self.ensemble
        if not bool(ens.terminations_seen) and bool((labeled.m0 < 0.5).any() or (labeled.m1 < 0.5).any()):
            ens.terminations_seen.fill_(True)
        if bool(ens.terminations_seen):
            return
        k = self.OFFSET_PAIRS
        feats = torch.cat([labeled.f0[..., :k, :, :], labeled.f1[..., :k, :, :]], dim=-3)  # ([M,] 2k, L, D)
        real = torch.cat([labeled.m0[..., :k, :], labeled.m1[..., :k, :]], dim=-2).to(feats.dtype)
        if labeled.v0 is not None and labeled.v1 is not None:  # a temporal crop: only the steps inside it count
            real = real * torch.cat([labeled.v0[..., :k, :], labeled.v1[..., :k, :]], dim=-2).to(feats.dtype)
        if feats.dim() == 3:  # one batch for all members
            r, real = ens(feats.reshape(-1, feats.shape[-1])), real.reshape(1, -1)
        else:
            r, real = ens(feats.reshape(feats.shape[0], -1, feats.shape[-1])), real.reshape(feats.shape[0], -1)
        ens.step_mean.copy_((r * real).sum(-1) / real.sum(-1).clamp(min=1.0))  # r: (M, rows)

    # ----------------------------------------------------------------------------------------------- save/load
    def config(self) -> dict[str, Any]:
        """The constructor's arguments but the device."""
        return {
            "obs_dim": self.obs_dim,
            "act_dim": self.act_dim,
            "n_members": self.n_members,
            "hidden_sizes": list(self.hidden_sizes),
            "lr": self.lr,
            "batch_size": self.batch_size,
            "seed": self.seed,
            "space_description": self.space_description,
        }

    def state(self) -> dict[str, Any]:
        return {
            "format": "sb3_sequel.reward_model",
            "version": 1,
            "config": self.config(),
            "ensemble": self.ensemble.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "generator": self.generator.get_state(),
            "n_updates": self.n_updates,
            **({"paid_scale": self.paid_scale} if self.paid_scale != 1.0 else {}),  # written when it was changed
        }

    def save(self, path: str | os.PathLike) -> None:
        """Write weights, optimizer state and config atomically (temporary file, fsync, rename)."""
        buf = io.BytesIO()
        torch.save(self.state(), buf)
        atomic_write_bytes(path, buf.getvalue())

    @classmethod
    def from_state(cls, state: dict[str, Any], device: str | torch.device = "cpu") -> RewardModel:
        """The model :meth:`state` describes, sharing no tensor with it (Adam's ``load_state_dict`` keeps the moment
        tensors it is given: a model built from a live model's state would otherwise move both models' moments)."""
        model = cls(**state["config"], device=device)
        model.assign(state)
        model.publish()
        return model

    def assign(self, state: dict[str, Any]) -> None:
        """Take over the weights, optimizer, generator and update count of :meth:`state` (a model of the same config),
        in place, sharing no tensor with it; the published snapshot is left as it was.

        :raises ValueError: when ``state`` is of a model of another config
        """
        config = self.config()
        if state["config"] != config:
            raise ValueError(f"the state is of a reward model with config {state['config']}, this one has {config}")
        ensemble = dict(state["ensemble"])
        if "terminations_seen" not in ensemble:  # written before the offset was measured: paid from r̂_abs, as then
            ensemble["terminations_seen"] = torch.ones((), dtype=torch.bool)
            ensemble["step_mean"] = torch.zeros(self.n_members)
        if "input_shift" not in ensemble:  # written before input scaling existed: unscaled inputs
            ensemble["input_shift"] = torch.zeros(self.input_dim)
            ensemble["input_scale"] = torch.ones(self.input_dim)
        self.ensemble.load_state_dict(ensemble)
        self.optimizer.load_state_dict(copy.deepcopy(state["optimizer"]))
        self.generator.set_state(state["generator"])
        self.n_updates = int(state["n_updates"])
        self.paid_scale = float(state.get("paid_scale", 1.0))

    @classmethod
    def load(cls, path: str | os.PathLike, device: str | torch.device = "cpu") -> RewardModel:
        """Load a reward model written by :meth:`save`; a truncated or foreign file raises a clear ValueError."""
        state = safe_torch_load(path, "reward model")
        if not isinstance(state, dict) or state.get("format") != "sb3_sequel.reward_model":
            raise ValueError(f"{path} is not an sb3-sequel reward model file")
        if state.get("version") != 1:
            raise ValueError(f"{path} is a reward model of format version {state.get('version')!r}; this version reads 1")
        return cls.from_state(state, device)

    def check_compatible(self, space_description: dict[str, Any]) -> None:
        """Raise ValueError when this model was trained for other observation/action spaces."""

        def kinds(desc: dict[str, Any] | None) -> tuple[str, str] | None:
            # "Box(-1.0, 1.0, (3,), float32)" -> "Box": bounds may differ between versions of a task, the kind may not
            if not desc or "observation_space" not in desc or "action_space" not in desc:
                return None
            return str(desc["observation_space"]).split("(")[0], str(desc["action_space"]).split("(")[0]

        mine, theirs = kinds(self.space_description), kinds(space_description)
        if (
            self.obs_dim != space_description["obs_dim"]
            or self.act_dim != space_description["act_dim"]
            or (mine is not None and theirs is not None and mine != theirs)
        ):
            raise ValueError(
                "the reward model was trained for observation/action spaces "
                f"{self.space_description or (self.obs_dim, self.act_dim)} but the environment has "
                f"{space_description['observation_space']} / {space_description['action_space']} "
                f"(flat sizes {space_description['obs_dim']} / {space_description['act_dim']})"
            )
