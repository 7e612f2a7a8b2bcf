"""Tests of the segment VAE (Eq. 5) on real Hopper-v5 segments."""

from __future__ import annotations

import os
import time

import gymnasium as gym
import numpy as np
import pytest
import torch

from sb3_sequel.vae import SegmentVAE

torch.set_num_threads(1)

SEGMENT_LENGTH = 50
FEATURE_DIM = 14  # Hopper: 11 obs + 3 actions
# Small network and enough steps (~900 Adam steps) that the test VAE converges in a few seconds on one CPU thread.
SMALL = dict(hidden_dim=64, batch_size=64)
TRAIN_EPOCHS = 150


def hopper_segments(n_episodes: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Cut episodes of a seeded random policy into 50-step [obs, action] segments, padding early terminations.

    The policy is smooth random noise (AR(1), rho = 0.9) with a per-episode scale in [0.05, 1]: strong actions make
    Hopper fall within ~20 steps, weak ones keep it up for 100+, so the data mixes full and padded segments.
    """
    env = gym.make("Hopper-v5")
    rng = np.random.default_rng(seed)
    features, masks = [], []
    for _ in range(n_episodes):
        obs, _ = env.reset(seed=int(rng.integers(2**31)))
        scale = rng.uniform(0.05, 1.0)
        noise = rng.normal(0.0, 0.6, 3)
        rows = []
        while True:
            noise = 0.9 * noise + np.sqrt(1 - 0.9**2) * rng.normal(0.0, 0.6, 3)
            action = np.clip(scale * noise, -1.0, 1.0).astype(np.float32)
            rows.append(np.concatenate([obs, action]))
            obs, _, terminated, truncated, _ = env.step(action)
            if terminated or truncated or len(rows) >= 4 * SEGMENT_LENGTH:
                break
        episode = np.asarray(rows, dtype=np.float32)
        for start in range(0, len(episode), SEGMENT_LENGTH):
            chunk = episode[start : start + SEGMENT_LENGTH]
            if len(chunk) < 5:
                continue
            segment = np.zeros((SEGMENT_LENGTH, FEATURE_DIM), dtype=np.float32)
            mask = np.zeros(SEGMENT_LENGTH, dtype=bool)
            segment[: len(chunk)] = chunk
            mask[: len(chunk)] = True
            features.append(segment)
            masks.append(mask)
    env.close()
    return np.stack(features), np.stack(masks)


@pytest.fixture(scope="module")
def data() -> dict[str, np.ndarray]:
    features, mask = hopper_segments(400, seed=0)
    heldout_features, heldout_mask = hopper_segments(100, seed=1)
    # The fixture must contain both kinds of segments for the mask test to mean something.
    padded = mask.sum(1) < SEGMENT_LENGTH
    assert padded.sum() > 100 and (~padded).sum() > 20
    return {"features": features, "mask": mask, "heldout_features": heldout_features, "heldout_mask": heldout_mask}


@pytest.fixture(scope="module")
def trained(data: dict[str, np.ndarray]) -> dict:
    vae = SegmentVAE(FEATURE_DIM, SEGMENT_LENGTH, seed=0, **SMALL)
    # Same normalization as after fitting, so that errors before and after are in the same units.
    vae.update_normalization(data["features"], data["mask"])
    before = vae.reconstruction_error(data["features"], data["mask"])
    before_heldout = vae.reconstruction_error(data["heldout_features"], data["heldout_mask"])
    stats = vae.fit(data["features"], data["mask"], epochs=TRAIN_EPOCHS)
    return {"vae": vae, "before": before, "before_heldout": before_heldout, "stats": stats}


def small_vae(seed: int | None = 0) -> SegmentVAE:
    return SegmentVAE(FEATURE_DIM, SEGMENT_LENGTH, seed=seed, **SMALL)


def params(vae: SegmentVAE) -> dict[str, torch.Tensor]:
    return {k: v.detach().clone() for k, v in vae.state_dict().items()}


def assert_same_params(a: dict[str, torch.Tensor], b: dict[str, torch.Tensor]) -> None:
    assert a.keys() == b.keys()
    for key in a:
        assert torch.equal(a[key], b[key]), key


# ---------------------------------------------------------------------------- learning


def test_reconstruction_error_drops(trained: dict, data: dict[str, np.ndarray]) -> None:
    vae = trained["vae"]
    after = vae.reconstruction_error(data["features"], data["mask"])
    after_heldout = vae.reconstruction_error(data["heldout_features"], data["heldout_mask"])
    # Untrained: ~1.0 (decoder outputs ~0 in normalized units); trained: ~0.22 on training data.
    # Held out: ~0.74 untrained, ~0.21 trained.
    assert trained["before"] > 0.8
    assert after < 0.5 * trained["before"]
    assert after_heldout < 0.6 * trained["before_heldout"]
    # fit reports the same quantity (with sampled z, so a little higher) for its last epoch.
    assert trained["stats"]["mse"] == pytest.approx(after, rel=0.3)


def gaussian_kl(mu: torch.Tensor, logvar: torch.Tensor) -> torch.Tensor:
    """KL(N(mu, exp(logvar)) || N(0, I)) per segment, by torch.distributions (not the VAE's own formula)."""
    q = torch.distributions.Normal(mu.double(), torch.exp(0.5 * logvar.double()))
    prior = torch.distributions.Normal(torch.zeros_like(q.loc), torch.ones_like(q.scale))
    return torch.distributions.kl_divergence(q, prior).sum(1)


def test_fit_statistics(trained: dict, data: dict[str, np.ndarray]) -> None:
    stats = trained["stats"]
    assert set(stats) >= {"recon", "kl", "loss"}
    assert all(np.isfinite(v) for v in stats.values())
    assert stats["loss"] == pytest.approx(stats["recon"] + trained["vae"].beta * stats["kl"], rel=1e-5)
    # One step on one full batch (64 segments = batch_size) of a copy: fit reports the KL of the encoder's Gaussians
    # before that step, which must be the closed form computed from encode()'s mean and log-variance.
    vae = small_vae()
    vae.load_state_dict(trained["vae"].state_dict())
    features, mask = data["features"][:64], data["mask"][:64]
    vae.update_normalization(features, mask)  # what fit does first
    expected = gaussian_kl(*vae.encode(features, mask)).mean().item()
    assert vae.fit(features, mask, epochs=1, max_steps=1)["kl"] == pytest.approx(expected, rel=1e-5)
    # the last epoch's reported KL is the data's KL under the final weights (measured 97.1 vs 99.3), and the trained
    # posterior carries information about the segment: ~92-99 nats, an untrained encoder gives ~7
    final = gaussian_kl(*trained["vae"].encode(data["features"], data["mask"])).mean().item()
    assert stats["kl"] == pytest.approx(final, rel=0.1)
    assert final > 50.0


def test_decoded_mean_is_closest_to_own_segment(trained: dict, data: dict[str, np.ndarray]) -> None:
    vae = trained["vae"]
    features, mask = data["features"], data["mask"]
    mu, _ = vae.encode(features, mask)
    decoded, _ = vae.decode(mu)
    assert decoded.shape == features.shape
    x = (torch.as_tensor(features) - vae.feature_mean) / vae.feature_std
    x_hat = (decoded - vae.feature_mean) / vae.feature_std
    m = torch.as_tensor(mask, dtype=torch.float32)
    other = torch.randperm(len(features), generator=torch.Generator().manual_seed(1))
    both = m * m[other]  # compare on steps that are real in both segments
    keep = both.sum(1) > 0
    own_mse = (((x_hat - x) ** 2).sum(-1) * both).sum(1)[keep] / both.sum(1)[keep]
    other_mse = (((x_hat - x[other]) ** 2).sum(-1) * both).sum(1)[keep] / both.sum(1)[keep]
    # Measured ~7.4x (98% of segments closer to their own); the own segment must be at least 3x closer on average.
    assert other_mse.mean() >= 3.0 * own_mse.mean()
    assert (other_mse > own_mse).float().mean() > 0.9


def test_decoded_mask_matches_padding(trained: dict, data: dict[str, np.ndarray]) -> None:
    vae = trained["vae"]
    features, mask = data["features"], data["mask"]
    padded = mask.sum(1) < SEGMENT_LENGTH
    mu, _ = vae.encode(features[padded], mask[padded])
    _, decoded_mask = vae.decode(mu)
    assert float(decoded_mask.min()) >= 0.0 and float(decoded_mask.max()) <= 1.0
    agreement = ((decoded_mask.numpy() > 0.5) == mask[padded]).mean()
    assert agreement > 0.95  # measured ~0.99


def test_fine_tuning_continues_from_trained_weights(trained: dict, data: dict[str, np.ndarray]) -> None:
    vae = small_vae()
    vae.load_state_dict(trained["vae"].state_dict())  # a copy, so the shared fixture stays untouched
    n_updates = int(vae.n_updates)
    stats = vae.fit(data["features"], data["mask"], epochs=1, max_steps=3)
    assert int(vae.n_updates) == n_updates + 3
    # A restarted network would be back at ~1.0; a fine-tuned one keeps its low error.
    assert stats["mse"] < 0.5 * trained["before"]


# ---------------------------------------------------------------------------- normalization and inputs


def test_normalization_uses_real_steps_only(data: dict[str, np.ndarray]) -> None:
    features, mask = data["features"][:100], data["mask"][:100]
    vae = small_vae()
    vae.update_normalization(features, mask)
    real = features[mask]
    np.testing.assert_allclose(vae.feature_mean.numpy(), real.mean(0), rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(vae.feature_std.numpy(), np.maximum(real.std(0), 1e-2), rtol=1e-3, atol=1e-5)
    # Garbage in the padding changes neither the statistics nor the encoding.
    noisy = features.copy()
    noisy[~mask] = 1e3
    mu, logvar = vae.encode(features, mask)
    vae.update_normalization(noisy, mask)
    np.testing.assert_allclose(vae.feature_mean.numpy(), real.mean(0), rtol=1e-4, atol=1e-5)
    mu_noisy, logvar_noisy = vae.encode(noisy, mask)
    torch.testing.assert_close(mu, mu_noisy)
    torch.testing.assert_close(logvar, logvar_noisy)


def test_encode_accepts_numpy_and_torch(data: dict[str, np.ndarray]) -> None:
    features, mask = data["features"][:20], data["mask"][:20]
    vae = small_vae()
    mu_np, logvar_np = vae.encode(features, mask)
    mu_t, logvar_t = vae.encode(torch.as_tensor(features), torch.as_tensor(mask, dtype=torch.float32))
    assert mu_np.shape == (20, vae.z_dim) and logvar_np.shape == (20, vae.z_dim)
    torch.testing.assert_close(mu_np, mu_t)
    torch.testing.assert_close(logvar_np, logvar_t)
    assert not mu_np.requires_grad


def test_sample_latent_reparameterization(data: dict[str, np.ndarray]) -> None:
    features, mask = data["features"][:4], data["mask"][:4]
    vae = small_vae()
    mu, logvar = vae.encode(features, mask)
    z1 = vae.sample_latent(features, mask, generator=torch.Generator().manual_seed(7))
    z2 = vae.sample_latent(features, mask, generator=torch.Generator().manual_seed(7))
    torch.testing.assert_close(z1, z2)
    eps = torch.randn(mu.shape, generator=torch.Generator().manual_seed(7))
    torch.testing.assert_close(z1, mu + eps * torch.exp(0.5 * logvar))
    z3 = vae.sample_latent(features, mask)  # private generator
    assert z3.shape == mu.shape and not torch.equal(z1, z3)


# ---------------------------------------------------------------------------- persistence and determinism


def test_save_load_round_trip_resumes_exactly(tmp_path, data: dict[str, np.ndarray]) -> None:
    features, mask = data["features"][:128], data["mask"][:128]
    vae = small_vae()
    vae.fit(features, mask, epochs=1, max_steps=2)
    path = tmp_path / "vae.pt"
    vae.save(path)
    assert os.listdir(tmp_path) == ["vae.pt"]  # no temporary file left behind
    loaded = SegmentVAE.load(path)
    assert_same_params(params(vae), params(loaded))
    assert loaded.hidden_dim == vae.hidden_dim and loaded.beta == vae.beta and loaded.seed == vae.seed

    mu, logvar = vae.encode(features, mask)
    mu_l, logvar_l = loaded.encode(features, mask)
    assert torch.equal(mu, mu_l) and torch.equal(logvar, logvar_l)
    for a, b in zip(vae.decode(mu), loaded.decode(mu_l), strict=True):
        assert torch.equal(a, b)

    # Optimizer moments and the random stream were saved: both continue identically.
    stats = vae.fit(features, mask, epochs=2)
    stats_l = loaded.fit(features, mask, epochs=2)
    assert stats == stats_l
    assert_same_params(params(vae), params(loaded))


def test_seeded_training_is_deterministic(data: dict[str, np.ndarray]) -> None:
    features, mask = data["features"][:128], data["mask"][:128]
    torch.manual_seed(123)  # the global RNG must not matter
    a = small_vae(seed=3)
    a.fit(features, mask, epochs=2)
    torch.manual_seed(456)
    b = small_vae(seed=3)
    b.fit(features, mask, epochs=2)
    assert_same_params(params(a), params(b))
    c = small_vae(seed=4)
    assert not torch.equal(c.encoder_conv[0].weight, small_vae(seed=3).encoder_conv[0].weight)
    # Building, training and sampling use only the private generator: the global torch RNG is untouched.
    global_state = torch.get_rng_state()
    d = small_vae(seed=5)
    d.fit(features, mask, max_steps=1)
    d.sample_latent(features, mask)
    assert torch.equal(global_state, torch.get_rng_state())


# ---------------------------------------------------------------------------- validation


@pytest.mark.parametrize(
    "name, value",
    [
        ("feature_dim", 0),
        ("feature_dim", 2.5),
        ("segment_length", 3),
        ("latent_dim", 0),
        ("hidden_dim", 2),
        ("beta", -0.1),
        ("beta", float("inf")),
        ("lr", 0.0),
        ("lr", float("nan")),
        ("batch_size", 0),
        ("seed", -1),
        ("device", "not-a-device"),
    ],
)
def test_bad_constructor_arguments(name: str, value: object) -> None:
    kwargs: dict = {"feature_dim": FEATURE_DIM, "segment_length": SEGMENT_LENGTH, **SMALL, name: value}
    with pytest.raises(ValueError, match=name):
        SegmentVAE(**kwargs)


def test_bad_fit_arguments(data: dict[str, np.ndarray]) -> None:
    features, mask = data["features"][:16], data["mask"][:16]
    vae = small_vae()
    with pytest.raises(ValueError, match="feature_dim"):
        vae.fit(features[..., :-1], mask)
    with pytest.raises(ValueError, match="segment_length"):
        vae.fit(features[:, :-1], mask[:, :-1])
    with pytest.raises(ValueError, match="mask"):
        vae.fit(features, mask[:, :-1])
    with pytest.raises(ValueError, match=r"mask values must lie in \[0, 1\], got \[2.0"):
        vae.fit(features, mask * 2.0)
    nan_mask = mask.astype(np.float32)
    nan_mask[0, 0] = np.nan  # before: passed (NaN compares False) and wrote NaN into the weights for good
    with pytest.raises(ValueError, match=r"mask values must lie in \[0, 1\], got \[nan\]"):
        vae.fit(features, nan_mask)
    with pytest.raises(ValueError, match="epochs"):
        vae.fit(features, mask, epochs=0)
    with pytest.raises(ValueError, match="max_steps"):
        vae.fit(features, mask, max_steps=0)
    with pytest.raises(ValueError, match="z"):
        vae.decode(torch.zeros(3, vae.z_dim + 1))
    with pytest.raises(ValueError, match=r"stop_error must be in \(0.0, inf\), got 0.0"):
        vae.fit(features, mask, stop_error=0.0, check=(features, mask))
    with pytest.raises(ValueError, match="stop_error needs check"):
        vae.fit(features, mask, stop_error=0.1)
    assert int(vae.n_updates) == 0


def test_a_fit_stops_at_the_first_check_below_stop_error(data: dict[str, np.ndarray]) -> None:
    """``stop_error``: the error on the check segments is measured every CHECK_EVERY steps, and the fit stops at the
    first measurement at or below it; the result reports the steps and that measurement. The checks draw no random
    numbers: the stopped fit is the plain fit of as many steps."""
    features, mask = data["features"], data["mask"]
    check = (data["heldout_features"], data["heldout_mask"])
    every = SegmentVAE.CHECK_EVERY

    def plain(steps: int) -> float:
        vae = small_vae()
        vae.fit(features, mask, epochs=10**6, max_steps=steps)
        return vae.reconstruction_error(*check)

    start, later = plain(every), plain(4 * every)
    assert later < start * 0.8
    target = (start + later) / 2
    out = small_vae().fit(features, mask, epochs=10**6, max_steps=8 * every, stop_error=target, check=check)
    steps = int(out["steps"])
    assert steps % every == 0 and every < steps <= 4 * every
    assert out["check_error"] == plain(steps) <= target < plain(steps - every)
    # not reached: the whole budget, and the error measured after its last step
    rest = small_vae().fit(features, mask, epochs=10**6, max_steps=30, stop_error=1e-9, check=check)
    assert rest["steps"] == 30 and rest["check_error"] == plain(30) > 1e-9


# ---------------------------------------------------------------------------- speed (batching asserted, time printed)


def test_encode_decode_speed(data: dict[str, np.ndarray], monkeypatch: pytest.MonkeyPatch) -> None:
    """What makes encode/decode fast is batching: one network call per INFERENCE_CHUNK segments, giving the same
    values as segment-by-segment calls. That is asserted; the time is only printed (the CPU is shared)."""
    import sb3_sequel.vae as vae_module

    vae = SegmentVAE(FEATURE_DIM, SEGMENT_LENGTH, seed=0)  # default size (hidden_dim=256)
    vae.update_normalization(data["features"], data["mask"])
    index = np.arange(2000) % len(data["features"])
    features, mask = data["features"][index], data["mask"][index]
    calls = {"encode": 0, "decode": 0}

    def counted(name, network):
        def call(*args):
            calls[name] += 1
            return network(*args)

        return call

    monkeypatch.setattr(vae, "_encode_normalized", counted("encode", vae._encode_normalized))
    monkeypatch.setattr(vae, "_decode_normalized", counted("decode", vae._decode_normalized))
    vae.decode(vae.encode(features[:8], mask[:8])[0])  # warm-up
    timings = []
    for _ in range(3):  # best of 3: the CPU is shared
        calls.update(encode=0, decode=0)
        start = time.perf_counter()
        mu, logvar = vae.encode(features, mask)
        decoded, decoded_mask = vae.decode(mu)
        timings.append(time.perf_counter() - start)
        assert calls == {"encode": 1, "decode": 1}  # 2000 segments < INFERENCE_CHUNK: one call each
    print(f"\nencode+decode of 2000 segments of {SEGMENT_LENGTH}x{FEATURE_DIM}: {min(timings) * 1e3:.0f} ms (1 thread)")
    assert decoded.shape == (2000, SEGMENT_LENGTH, FEATURE_DIM) and decoded_mask.shape == (2000, SEGMENT_LENGTH)
    error = vae.reconstruction_error(features, mask)

    # segment by segment (every 25th): the same numbers as the batch
    for i in range(0, 2000, 25):
        mu_i, logvar_i = vae.encode(features[i : i + 1], mask[i : i + 1])
        torch.testing.assert_close(mu_i, mu[i : i + 1], rtol=1e-5, atol=1e-5)
        torch.testing.assert_close(logvar_i, logvar[i : i + 1], rtol=1e-5, atol=1e-5)
        decoded_i, decoded_mask_i = vae.decode(mu[i : i + 1])
        torch.testing.assert_close(decoded_i, decoded[i : i + 1], rtol=1e-5, atol=1e-5)
        torch.testing.assert_close(decoded_mask_i, decoded_mask[i : i + 1], rtol=1e-5, atol=1e-5)

    # in chunks of 512 (as for more than INFERENCE_CHUNK segments): 4 calls each, the same numbers
    monkeypatch.setattr(vae_module, "INFERENCE_CHUNK", 512)
    calls.update(encode=0, decode=0)
    mu_c, logvar_c = vae.encode(features, mask)
    decoded_c, decoded_mask_c = vae.decode(mu)
    assert calls == {"encode": 4, "decode": 4}
    for got, want in ((mu_c, mu), (logvar_c, logvar), (decoded_c, decoded), (decoded_mask_c, decoded_mask)):
        torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-5)
    assert vae.reconstruction_error(features, mask) == pytest.approx(error, rel=1e-5)


def test_the_default_vae_reconstructs_segments_it_was_not_trained_on():
    """Real HalfCheetah segments (random policy): the time-local latent generalizes, the dense one memorizes.

    Measured (seed 0, 300 steps): conv 0.175 train / 0.199 held-out; dense 0.69 / 0.93 (1.0: the mean segment).
    """
    import gymnasium as gym

    env = gym.make("HalfCheetah-v5")
    env.action_space.seed(0)
    obs, _ = env.reset(seed=0)
    rows = []
    for _ in range(20_000):
        action = env.action_space.sample()
        next_obs, _, terminated, truncated, _ = env.step(action)
        rows.append(np.concatenate([obs, action]))
        obs = env.reset()[0] if terminated or truncated else next_obs
    features = np.asarray(rows, np.float32).reshape(400, 50, -1)
    mask = np.ones((400, 50), np.float32)
    errors = {}
    for architecture, kwargs in (("conv", {}), ("dense", {"latent_dim": 16, "lr": 1e-3})):
        vae = SegmentVAE(features.shape[-1], 50, seed=0, architecture=architecture, **kwargs)
        vae.fit(features[:320], mask[:320], epochs=1000, max_steps=300)
        errors[architecture] = vae.reconstruction_error(features[320:], mask[320:])
    assert errors["conv"] <= 0.3
    assert errors["dense"] >= 0.6


def test_a_vae_file_of_the_dense_only_version_still_loads(tmp_path):
    vae = SegmentVAE(FEATURE_DIM, SEGMENT_LENGTH, seed=0, architecture="dense", latent_dim=4, hidden_dim=32)
    vae.save(tmp_path / "vae.pt")
    payload = torch.load(tmp_path / "vae.pt", weights_only=True)
    del payload["init_kwargs"]["architecture"]  # what the earlier version wrote
    torch.save(payload, tmp_path / "old.pt")
    old = SegmentVAE.load(tmp_path / "old.pt")
    assert old.architecture == "dense" and old.z_dim == 4
    with pytest.raises(ValueError, match=r"architecture must be one of \['conv', 'dense'\], got 'mlp'"):
        SegmentVAE(FEATURE_DIM, SEGMENT_LENGTH, architecture="mlp")
