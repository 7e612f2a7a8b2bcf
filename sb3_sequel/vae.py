"""The segment VAE of SEQUEL (Eq. 5): encoder q_phi(z | sigma) and decoder p_theta(sigma | z) over whole segments.

A segment is given as ``features`` of shape (N, L, D), one row ``[obs, action]`` per step, and a ``mask`` of shape (N, L)
that is 1 on real steps and 0 on the absorbing padding after an episode terminated early. The VAE reconstructs both,
so decoded (synthesized) segments carry a soft mask in [0, 1] (Algorithm 1, lines 14-20).
"""

from __future__ import annotations

import io
import math
import os
import warnings
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from sb3_sequel.utils import atomic_write_bytes, check_int, check_range, resolve_device, safe_torch_load

ArrayLike = np.ndarray | torch.Tensor

# Floor on the per-dimension std (original units): a dimension that is constant over D_sigma must not blow up.
STD_FLOOR = 1e-2
# Bounds on the encoder's log-variance, so that exp() stays finite early in training.
LOGVAR_MIN, LOGVAR_MAX = -12.0, 6.0
# Segments per forward pass in encode/decode: bounds the activation memory for very large inputs.
INFERENCE_CHUNK = 8192
# Largest layer size accepted: beyond it torch's storage size computation overflows.
MAX_SIZE = 2**31 - 1
FORMAT_VERSION = 1
#: "conv": a latent column per 4 steps (time-local, the default); "dense": one latent vector per segment
ARCHITECTURES = ("conv", "dense")


def _check_float(name: str, value: Any, minimum: float, strict: bool) -> float:
    if isinstance(value, (np.integer, np.floating)):
        value = value.item()
    check_range(name, value, low=minimum, low_inclusive=not strict)
    if not math.isfinite(value):
        raise ValueError(f"{name} must be finite, got {value!r}")
    return float(value)


def _upsampler(c: int, d: int) -> nn.Sequential:
    """The decoder's last layers, shared by both architectures: time upsampled 4x, then D features + 1 mask logit."""
    return nn.Sequential(
        nn.ConvTranspose1d(c, c, kernel_size=4, stride=2, padding=1),
        nn.SiLU(),
        nn.ConvTranspose1d(c, c, kernel_size=4, stride=2, padding=1),
        nn.SiLU(),
        nn.Conv1d(c, d + 1, kernel_size=3, padding=1),
    )


class SegmentVAE(nn.Module):
    """
    Variational autoencoder over fixed-length trajectory segments (SEQUEL, Eq. 5), with its own Adam optimizer.

    The module holds the encoder, the decoder, the per-dimension normalization statistics (buffers), an Adam optimizer
    and a private ``torch.Generator`` that drives weight init, shuffling and the reparameterization noise, so that a
    seeded VAE is reproducible independently of the global torch RNG.

    Architecture (all widths derive from ``hidden_dim``; ``c = hidden_dim // 4`` channels):

    - input: per step the normalized features times the mask, plus the mask itself as a channel, i.e. ``D + 1``
      channels over ``L`` time steps (padding steps are all-zero, so their zero-filled features carry no weight);
    - encoder: ``Conv1d(D+1, c, 4, stride 2)`` -> ``Conv1d(c, c, 4, stride 2)`` (time downsampled 4x), then
      ``"conv"`` (default): the input padded (as absorbing steps) to ``4 * ceil(L/4)`` steps and ``Conv1d(c,
      2 * latent_dim, 1)``, so ``mu`` and ``logvar`` hold ``latent_dim`` channels for each group of 4 steps
      (``z_dim = latent_dim * ceil(L/4)``); ``"dense"``: flatten -> ``Linear(hidden_dim)`` ->
      ``Linear(2 * latent_dim)`` (``z_dim = latent_dim``);
    - decoder: ``"conv"``: ``Conv1d(latent_dim, c, 1)``; ``"dense"``: ``Linear(hidden_dim)`` ->
      ``Linear(c * ceil(L/4))``; then two ``ConvTranspose1d(c, c, 4, stride 2)`` -> ``Conv1d(c, D+1, 3)``, cropped to
      ``L`` steps: ``D`` feature means (normalized units) and one mask logit per step. SiLU activations everywhere
      (smooth, so decoded segments vary smoothly along latent interpolations).

    Why the time-local latent: with one vector per segment, the fully connected layers memorize D_σ (on real
    HalfCheetah segments the dense VAE's error on segments it was not trained on *rose* while its training error
    fell); a latent column per 4 steps is decoded by the same convolution everywhere, so what it learns about local
    dynamics transfers to unseen segments, and interpolating two latents blends the two segments step by step.

    A 1-D convolution over time shares weights across steps and sees local dynamics, which an MLP over the flattened
    segment would have to learn once per step; the strided layers keep the cost low (about 1 MFLOP per segment to
    encode and 2 to decode at L=50, D=14, hidden_dim=256), so synthesizing thousands of segments takes a fraction of a
    second on one CPU thread.

    Loss per segment (Eq. 5), with ``x`` the normalized features, ``m`` the mask, ``x_hat``/``l_hat`` the decoder's
    feature means and mask logits for a reparameterized ``z ~ q(z|sigma)``:

    ``recon = 0.5 * sum_t m_t * sum_d (x_hat - x)^2 + sum_t BCE(l_hat_t, m_t)``  (Gaussian NLL with unit variance in
    normalized units, up to constants, over real steps only, plus the Bernoulli NLL of the mask over all steps);
    ``kl = sum_j 0.5 * (mu_j^2 + exp(logvar_j) - 1 - logvar_j)``; ``loss = recon + beta * kl``.

    Each term is summed within a segment (as in Eq. 5) and averaged over the segments of a minibatch (the paper sums;
    the mean only rescales the gradient by 1/N, which Adam absorbs, and keeps ``lr`` independent of ``batch_size``).

    Normalization: ``feature_mean``/``feature_std`` are the mask-weighted mean and std of each feature dimension over
    the real steps of the data passed to :meth:`fit` (the whole D_sigma in Algorithm 1, line 8), with the std floored
    at ``STD_FLOOR``. They are recomputed on every :meth:`fit` call while the network is fine-tuned, not restarted:
    D_sigma grows by a fraction per session, so the statistics move little between sessions. Before the first fit
    they are 0 and 1 (the buffer ``normalization_fitted`` tells which).

    :param feature_dim: size D of one step's feature vector (flattened obs + action), >= 1.
    :param segment_length: number of steps L per segment, >= 4 (the encoder downsamples time by 4).
    :param latent_dim: latent channels per 4 steps (``"conv"``) or the size of z (``"dense"``), >= 1. Default 32
        (conv): 32 x 13 numbers for a 50-step segment of ~15-25 features per step, a 2-3x compression per step; with
        16 channels the held-out error stayed ~0.26 after 1,000 fitting steps on HalfCheetah, with 32 it reached 0.17.
    :param hidden_dim: width of the fully connected layers (the convolutions use ``hidden_dim // 4`` channels), >= 4.
    :param beta: weight of the KL term, >= 0. Default 0.1: with unit-variance Gaussian NLL, ``beta`` equals the
        decoder variance assumed in normalized units, i.e. a noise std of ~0.32 feature stds. ``beta = 1`` (the plain
        ELBO) assumes noise as large as the data's spread and blurs reconstructions towards the mean segment; a
        much smaller beta lets q(z|sigma) drift away from N(0, I) and leaves holes between encodings, where
        interpolated queries would decode to implausible segments. 0.1 keeps reconstructions close (the tests ask
        for ~3x closer to the own segment than to another one) while the KL stays active.
    :param lr: Adam learning rate, > 0.
    :param batch_size: segments per gradient step, >= 1.
    :param device: torch device (``"auto"`` picks CUDA when available, as in SB3).
    :param seed: seed of the private generator (weight init, shuffling, reparameterization noise), or None for a
        non-deterministic seed.
    :param architecture: ``"conv"`` (time-local latent, the default) or ``"dense"`` (one latent vector per segment,
        the only one of earlier versions: their files load as such).
    """

    feature_mean: torch.Tensor
    feature_std: torch.Tensor
    n_updates: torch.Tensor
    normalization_fitted: torch.Tensor
    #: gradient steps between two measurements of :meth:`fit`'s ``stop_error``
    CHECK_EVERY = 25

    def __init__(
        self,
        feature_dim: int,
        segment_length: int,
        latent_dim: int = 32,
        hidden_dim: int = 256,
        beta: float = 0.1,
        lr: float = 3e-3,
        batch_size: int = 128,
        device: str | torch.device = "cpu",
        seed: int | None = None,
        architecture: str = "conv",
    ) -> None:
        super().__init__()
        if architecture not in ARCHITECTURES:
            raise ValueError(f"architecture must be one of {list(ARCHITECTURES)}, got {architecture!r}")
        self.architecture = architecture
        self.feature_dim = check_int("feature_dim", feature_dim, 1, MAX_SIZE)
        self.segment_length = check_int("segment_length", segment_length, 4, MAX_SIZE)
        self.latent_dim = check_int("latent_dim", latent_dim, 1, MAX_SIZE)
        self.hidden_dim = check_int("hidden_dim", hidden_dim, 4, MAX_SIZE)
        self.beta = _check_float("beta", beta, 0.0, strict=False)
        self.lr = _check_float("lr", lr, 0.0, strict=True)
        self.batch_size = check_int("batch_size", batch_size, 1)
        if seed is not None:
            self.seed: int | None = check_int("seed", seed, 0)
        else:
            self.seed = None
        self.device = resolve_device(device)

        d, c, length = self.feature_dim, self.hidden_dim // 4, self.segment_length
        # Encoder output length: each Conv1d(k=4, s=2, p=1) maps T -> floor(T / 2).
        self._enc_steps = (length // 2) // 2
        # Decoder start length: two ConvTranspose1d(k=4, s=2, p=1) map T -> 4T >= L, then crop to L.
        self._dec_steps = math.ceil(length / 4)
        self._channels = c
        # "conv": the input is padded (as absorbing steps) to 4 * ceil(L / 4) steps, so that the latent has one column
        # per 4 steps and the decoder gives back at least L
        self._padded_length = 4 * self._dec_steps
        #: size of z: latent_dim for "dense", latent_dim channels x ceil(L / 4) steps for "conv"
        self.z_dim = self.latent_dim if architecture == "dense" else self.latent_dim * self._dec_steps

        # Layers are re-initialized from the private generator below; fork_rng keeps their default init from
        # advancing the global torch RNG, so building a VAE does not change the rest of a seeded run.
        with torch.random.fork_rng(devices=[]):
            self.encoder_conv = nn.Sequential(
                nn.Conv1d(d + 1, c, kernel_size=4, stride=2, padding=1),
                nn.SiLU(),
                nn.Conv1d(c, c, kernel_size=4, stride=2, padding=1),
                nn.SiLU(),
            )
        if architecture == "conv":
            with torch.random.fork_rng(devices=[]):
                self.encoder_head = nn.Conv1d(c, 2 * self.latent_dim, kernel_size=1)
                self.decoder_head = nn.Sequential(nn.Conv1d(self.latent_dim, c, kernel_size=1), nn.SiLU())
                self.decoder_conv = _upsampler(c, d)
        else:
            self._build_dense(d, c)
        self._finish_init()

    def _build_dense(self, d: int, c: int) -> None:
        """The encoder and decoder heads of the "dense" architecture (one latent vector per segment)."""
        with torch.random.fork_rng(devices=[]):
            self.encoder_fc = nn.Sequential(
                nn.Linear(c * self._enc_steps, self.hidden_dim),
                nn.SiLU(),
                nn.Linear(self.hidden_dim, 2 * self.latent_dim),
            )
            self.decoder_fc = nn.Sequential(
                nn.Linear(self.latent_dim, self.hidden_dim),
                nn.SiLU(),
                nn.Linear(self.hidden_dim, c * self._dec_steps),
                nn.SiLU(),
            )
            self.decoder_conv = _upsampler(c, d)

    def _finish_init(self) -> None:
        d = self.feature_dim
        self.register_buffer("feature_mean", torch.zeros(d))
        self.register_buffer("feature_std", torch.ones(d))
        self.register_buffer("normalization_fitted", torch.zeros((), dtype=torch.bool))
        self.register_buffer("n_updates", torch.zeros((), dtype=torch.long))

        self._generator = torch.Generator(device=self.device)
        if self.seed is None:
            self._generator.seed()
        else:
            self._generator.manual_seed(self.seed)
        self._init_weights()
        self.to(self.device)
        self.optimizer = torch.optim.Adam(self.parameters(), lr=self.lr)

    # ------------------------------------------------------------------ construction / persistence

    def _init_weights(self) -> None:
        # PyTorch's default init (kaiming-uniform with a = sqrt(5), bias U(+-1/sqrt(fan_in))), drawn from the private
        # generator instead of the global RNG.
        init_generator = torch.Generator(device="cpu")
        init_generator.manual_seed(int(torch.randint(0, 2**62, (1,), generator=self._generator, device=self.device)))
        for module in self.modules():
            if isinstance(module, (nn.Linear, nn.Conv1d, nn.ConvTranspose1d)):
                nn.init.kaiming_uniform_(module.weight, a=math.sqrt(5), generator=init_generator)
                fan_in, _ = nn.init._calculate_fan_in_and_fan_out(module.weight)
                bound = 1.0 / math.sqrt(fan_in) if fan_in > 0 else 0.0
                if module.bias is not None:
                    nn.init.uniform_(module.bias, -bound, bound, generator=init_generator)

    def _init_kwargs(self) -> dict[str, Any]:
        return {
            "feature_dim": self.feature_dim,
            "segment_length": self.segment_length,
            "latent_dim": self.latent_dim,
            "hidden_dim": self.hidden_dim,
            "beta": self.beta,
            "lr": self.lr,
            "batch_size": self.batch_size,
            "device": str(self.device),
            "seed": self.seed,
            "architecture": self.architecture,
        }

    def save(self, path: str | os.PathLike[str]) -> None:
        """
        Save weights, normalization statistics, constructor arguments, optimizer and generator state, atomically.

        The bytes go to a temporary file in the same directory, fsynced and moved over ``path`` with ``os.replace``
        (:func:`sb3_sequel.utils.atomic_write_bytes`), so a crash never leaves a truncated file behind.

        :param path: destination file.
        """
        buffer = io.BytesIO()
        torch.save(self.state(), buffer)
        atomic_write_bytes(path, buffer.getvalue())

    def state(self) -> dict[str, Any]:
        """What :meth:`save` writes: weights, normalization statistics, constructor arguments, optimizer and generator
        state."""
        return {
            "format_version": FORMAT_VERSION,
            "init_kwargs": self._init_kwargs(),
            "state_dict": self.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "generator_state": self._generator.get_state(),
            "generator_device": self.device.type,
        }

    def assign(self, state: dict[str, Any], source: str = "the state") -> None:
        """Take over the weights, statistics, optimizer and generator of :meth:`state` (a VAE of the same
        constructor arguments), in place.

        :param source: what ``state`` is, for the warning when its generator was on another device
        """
        self.load_state_dict(state["state_dict"])
        self.optimizer.load_state_dict(state["optimizer"])
        if state["generator_device"] == self.device.type:
            self._generator.set_state(state["generator_state"])
        else:
            warnings.warn(
                f"{source} was saved on {state['generator_device']}, loaded on {self.device.type}: "
                "the random stream restarts from the seed, so continued training will differ from the original run",
                stacklevel=3,
            )

    @classmethod
    def load(cls, path: str | os.PathLike[str], device: str | torch.device = "cpu") -> SegmentVAE:
        """
        Load a VAE written by :meth:`save`; training resumes exactly where it stopped.

        :param path: file written by :meth:`save`.
        :param device: device to load onto (overrides the saved one).
        :return: the restored VAE.
        """
        payload = safe_torch_load(path, "VAE")
        version = payload.get("format_version") if isinstance(payload, dict) else None
        if version != FORMAT_VERSION:
            raise ValueError(f"{path} has VAE format_version {version!r}, this code reads version {FORMAT_VERSION}")
        kwargs = dict(payload["init_kwargs"])
        kwargs["device"] = device
        kwargs.setdefault("architecture", "dense")  # files of versions that had only the dense VAE
        vae = cls(**kwargs)
        vae.assign(payload, source=str(path))
        return vae

    # ------------------------------------------------------------------ input handling

    def _as_tensors(self, features: ArrayLike, mask: ArrayLike) -> tuple[torch.Tensor, torch.Tensor]:
        """Validate shapes and values, return float32 tensors on the VAE's device (original units)."""
        features_t = torch.as_tensor(features, dtype=torch.float32, device=self.device)
        mask_t = torch.as_tensor(mask, device=self.device).to(torch.float32)
        expected = (self.segment_length, self.feature_dim)
        if features_t.ndim != 3 or tuple(features_t.shape[1:]) != expected:
            raise ValueError(
                f"features must have shape (N, segment_length={expected[0]}, feature_dim={expected[1]}), "
                f"got {tuple(features_t.shape)}"
            )
        if tuple(mask_t.shape) != tuple(features_t.shape[:2]):
            raise ValueError(
                f"mask must have shape {tuple(features_t.shape[:2])} (N, segment_length), got {tuple(mask_t.shape)}"
            )
        if not bool(torch.isfinite(features_t).all()):
            raise ValueError("features must be finite, got NaN or inf values")
        if not bool(((mask_t >= 0.0) & (mask_t <= 1.0)).all()):  # NaN fails both comparisons: refused too
            bad = mask_t[~((mask_t >= 0.0) & (mask_t <= 1.0))]
            raise ValueError(f"mask values must lie in [0, 1], got {bad[:3].tolist()}")
        return features_t, mask_t

    def _normalize(self, features: torch.Tensor) -> torch.Tensor:
        return (features - self.feature_mean) / self.feature_std

    def update_normalization(self, features: ArrayLike, mask: ArrayLike) -> None:
        """
        Recompute the per-dimension mean and std (floored at ``STD_FLOOR``) over the real steps of the given segments.

        :meth:`fit` calls this on its data first; call it directly to measure an untrained VAE in the same units.

        :param features: (N, L, D) segments in original units.
        :param mask: (N, L) step weights in [0, 1].
        """
        features_t, mask_t = self._as_tensors(features, mask)
        weight = mask_t.unsqueeze(-1)
        total = float(mask_t.sum())
        if total <= 0.0:
            raise ValueError("mask must contain at least one real step (mask > 0) to compute normalization statistics")
        mean = (features_t * weight).sum(dim=(0, 1)) / total
        var = (((features_t - mean) ** 2) * weight).sum(dim=(0, 1)) / total
        self.feature_mean.copy_(mean)
        self.feature_std.copy_(var.sqrt().clamp_min(STD_FLOOR))
        self.normalization_fitted.fill_(True)

    # ------------------------------------------------------------------ networks (normalized units)

    def _encode_normalized(self, x: torch.Tensor, mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        inputs = torch.cat([x * mask.unsqueeze(-1), mask.unsqueeze(-1)], dim=-1).transpose(1, 2)  # (N, D+1, L)
        if self.architecture == "conv":
            inputs = F.pad(inputs, (0, self._padded_length - self.segment_length))  # padding: zero, mask 0 (absorbing)
            mu, logvar = self.encoder_head(self.encoder_conv(inputs)).chunk(2, dim=1)  # (N, latent_dim, ceil(L/4))
            return mu.flatten(1), logvar.flatten(1).clamp(LOGVAR_MIN, LOGVAR_MAX)
        hidden = self.encoder_conv(inputs).flatten(1)
        mu, logvar = self.encoder_fc(hidden).chunk(2, dim=-1)
        return mu, logvar.clamp(LOGVAR_MIN, LOGVAR_MAX)

    def _decode_normalized(self, z: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        if self.architecture == "conv":
            hidden = self.decoder_head(z.view(-1, self.latent_dim, self._dec_steps))
        else:
            hidden = self.decoder_fc(z).view(-1, self._channels, self._dec_steps)
        out = self.decoder_conv(hidden)[:, :, : self.segment_length].transpose(1, 2)  # (N, L, D+1)
        return out[..., : self.feature_dim], out[..., self.feature_dim]

    def _noise(self, shape: torch.Size, generator: torch.Generator | None) -> torch.Tensor:
        generator = self._generator if generator is None else generator
        return torch.randn(shape, generator=generator, device=generator.device).to(self.device)

    def _losses(self, x: torch.Tensor, mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Per-segment recon NLL, KL and feature squared error sum (all shape (N,)), one reparameterized z each."""
        mu, logvar = self._encode_normalized(x, mask)
        z = mu + self._noise(mu.shape, None) * torch.exp(0.5 * logvar)
        x_hat, mask_logit = self._decode_normalized(z)
        squared = ((x_hat - x) ** 2 * mask.unsqueeze(-1)).sum(dim=(1, 2))
        mask_nll = F.binary_cross_entropy_with_logits(mask_logit, mask, reduction="none").sum(dim=1)
        recon = 0.5 * squared + mask_nll
        kl = 0.5 * (mu.pow(2) + logvar.exp() - 1.0 - logvar).sum(dim=1)
        return recon, kl, squared

    # ------------------------------------------------------------------ training

    @torch.enable_grad()  # also when the algorithm runs its callbacks under no_grad (sb3-contrib ARS)
    def fit(
        self,
        features: ArrayLike,
        mask: ArrayLike,
        epochs: int = 10,
        max_steps: int | None = None,
        *,
        stop_error: float | None = None,
        check: tuple[ArrayLike, ArrayLike] | None = None,
    ) -> dict[str, float]:
        """
        Fine-tune the VAE on the given segments (all of D_sigma, Algorithm 1 line 8) with Eq. 5.

        The normalization statistics are first recomputed over these segments; the weights and the optimizer state
        carry over from earlier calls. Each epoch visits the segments once in a random order (private generator).
        With ``stop_error`` and ``check`` (features and mask of segments to measure), the fit stops early once the
        :meth:`reconstruction_error` on ``check`` is at most ``stop_error``, measured every :attr:`CHECK_EVERY` steps.

        :param features: (N, L, D) segments in original units.
        :param mask: (N, L) 1 on real steps, 0 on padding (floats in [0, 1] are accepted as weights).
        :param epochs: passes over the data, >= 1. Default 10: the VAE is fine-tuned every session on a dataset that
            grows slowly, so a few passes per session suffice after the first one.
        :param max_steps: optional cap on gradient steps for this call (>= 1), to bound the time per session.
        :param stop_error: stop once the error on ``check`` is at most this (> 0; None: no early stop)
        :param check: the segments ``stop_error`` is measured on, ``(features, mask)`` (segments not trained on)
        :return: ``recon``, ``kl``, ``loss`` (per-segment sums as in the loss, averaged over the segments seen in
            the last, possibly partial, epoch), ``mse`` (feature squared error per real step and dimension, in
            normalized units, over the same batches), ``steps`` (gradient steps taken) and, with ``check``,
            ``check_error`` (the last error measured on it).
        """
        epochs = check_int("epochs", epochs, 1)
        if max_steps is not None:
            max_steps = check_int("max_steps", max_steps, 1)
        if stop_error is not None:
            _check_float("stop_error", stop_error, 0.0, strict=True)
            if check is None:
                raise ValueError("stop_error needs check: the (features, mask) of the segments it is measured on")
        features_t, mask_t = self._as_tensors(features, mask)
        n_segments = features_t.shape[0]
        if n_segments == 0:
            raise ValueError("features must contain at least one segment, got N = 0")
        self.update_normalization(features_t, mask_t)
        x_all = self._normalize(features_t)

        self.train()
        steps, stopped, check_error, checked_at = 0, False, 0.0, -1
        sums = {"recon": 0.0, "kl": 0.0, "loss": 0.0, "squared": 0.0, "segments": 0.0, "real": 0.0}
        for _ in range(epochs):
            sums = dict.fromkeys(sums, 0.0)
            order = torch.randperm(n_segments, generator=self._generator, device=self._generator.device).to(self.device)
            for start in range(0, n_segments, self.batch_size):
                index = order[start : start + self.batch_size]
                x, m = x_all[index], mask_t[index]
                recon, kl, squared = self._losses(x, m)
                loss = recon + self.beta * kl
                self.optimizer.zero_grad(set_to_none=True)
                loss.mean().backward()
                self.optimizer.step()
                self.n_updates += 1
                steps += 1
                sums["recon"] += float(recon.detach().sum())
                sums["kl"] += float(kl.detach().sum())
                sums["loss"] += float(loss.detach().sum())
                sums["squared"] += float(squared.detach().sum())
                sums["segments"] += len(index)
                sums["real"] += float(m.sum())
                if stop_error is not None and steps % self.CHECK_EVERY == 0:
                    check_error, checked_at = self.reconstruction_error(*check), steps  # type: ignore[misc]
                    stopped = check_error <= stop_error
                if stopped or (max_steps is not None and steps >= max_steps):
                    break
            if stopped or (max_steps is not None and steps >= max_steps):
                break
        self.eval()
        n_seen = max(sums["segments"], 1.0)
        out = {
            "recon": sums["recon"] / n_seen,
            "kl": sums["kl"] / n_seen,
            "loss": sums["loss"] / n_seen,
            "mse": sums["squared"] / max(sums["real"] * self.feature_dim, 1.0),
            "steps": float(steps),
        }
        if check is not None:
            out["check_error"] = check_error if checked_at == steps else self.reconstruction_error(*check)
        return out

    # ------------------------------------------------------------------ inference (no_grad, batched)

    @torch.no_grad()
    def encode(self, features: ArrayLike, mask: ArrayLike) -> tuple[torch.Tensor, torch.Tensor]:
        """
        Parameters of q(z | sigma) for a batch of segments.

        :param features: (N, L, D) segments in original units, numpy or torch.
        :param mask: (N, L) step weights in [0, 1].
        :return: ``mu`` and ``logvar``, each (N, z_dim), on the VAE's device.
        """
        features_t, mask_t = self._as_tensors(features, mask)
        x = self._normalize(features_t)
        mus, logvars = [], []
        for start in range(0, max(x.shape[0], 1), INFERENCE_CHUNK):
            mu, logvar = self._encode_normalized(x[start : start + INFERENCE_CHUNK], mask_t[start : start + INFERENCE_CHUNK])
            mus.append(mu)
            logvars.append(logvar)
        return torch.cat(mus), torch.cat(logvars)

    @torch.no_grad()
    def sample_latent(self, features: ArrayLike, mask: ArrayLike, generator: torch.Generator | None = None) -> torch.Tensor:
        """
        Draw ``z ~ q(z | sigma)`` by reparameterization, ``z = mu + eps * exp(logvar / 2)`` (Algorithm 1, line 14).

        :param features: (N, L, D) segments in original units.
        :param mask: (N, L) step weights in [0, 1].
        :param generator: source of ``eps``; defaults to the VAE's private generator.
        :return: (N, z_dim) latent samples.
        """
        mu, logvar = self.encode(features, mask)
        return mu + self._noise(mu.shape, generator) * torch.exp(0.5 * logvar)

    @torch.no_grad()
    def decode(self, z: ArrayLike) -> tuple[torch.Tensor, torch.Tensor]:
        """
        Decode latents into segments in original units (Algorithm 1, lines 19-20), using the decoder means.

        The loss trains features on real steps only, so the features of a step whose mask probability is near 0 are
        an untrained extrapolation, like the zero-filled features of real padding they carry no information: weight
        steps by the returned mask wherever real padding would be weighted by its mask.

        :param z: (N, z_dim) latents, numpy or torch.
        :return: ``features`` (N, L, D) and ``mask`` (N, L), the probability that each step is real, in [0, 1].
        """
        z_t = torch.as_tensor(z, dtype=torch.float32, device=self.device)
        if z_t.ndim != 2 or z_t.shape[1] != self.z_dim:
            raise ValueError(f"z must have shape (N, z_dim={self.z_dim}), got {tuple(z_t.shape)}")
        features_out, masks_out = [], []
        for start in range(0, max(z_t.shape[0], 1), INFERENCE_CHUNK):
            x_hat, mask_logit = self._decode_normalized(z_t[start : start + INFERENCE_CHUNK])
            features_out.append(x_hat * self.feature_std + self.feature_mean)
            masks_out.append(torch.sigmoid(mask_logit))
        return torch.cat(features_out), torch.cat(masks_out)

    @torch.no_grad()
    def reconstruction_error(self, features: ArrayLike, mask: ArrayLike) -> float:
        """
        Mean squared error, in normalized units per real step and dimension, of decoding the encoder mean (for logging).

        :param features: (N, L, D) segments in original units.
        :param mask: (N, L) step weights in [0, 1].
        :return: the mask-weighted MSE.
        """
        features_t, mask_t = self._as_tensors(features, mask)
        total = float(mask_t.sum())
        if total <= 0.0:
            raise ValueError("mask must contain at least one real step (mask > 0) to measure a reconstruction error")
        x = self._normalize(features_t)
        squared = 0.0
        for start in range(0, x.shape[0], INFERENCE_CHUNK):
            xb, mb = x[start : start + INFERENCE_CHUNK], mask_t[start : start + INFERENCE_CHUNK]
            mu, _ = self._encode_normalized(xb, mb)
            x_hat, _ = self._decode_normalized(mu)
            squared += float((((x_hat - xb) ** 2) * mb.unsqueeze(-1)).sum())
        return squared / (total * self.feature_dim)
