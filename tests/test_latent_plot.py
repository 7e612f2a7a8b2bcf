"""The latent-space picture (paper Fig. 4) of a small SocialNav run directory."""

from __future__ import annotations

from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch
from PIL import Image

import sb3_sequel  # noqa: F401 - registers SocialNav-v0
from sb3_sequel.dataset import PreferenceDataset
from sb3_sequel.latent_plot import latent_figure_data, latent_main, tsne
from sb3_sequel.segments import Segments
from sb3_sequel.teachers import ScriptedTeacher
from sb3_sequel.vae import SegmentVAE

torch.set_num_threads(1)
LENGTH = 16


def social_nav_segments(n_episodes: int, seed: int) -> Segments:
    """Consecutive LENGTH-step windows of SocialNav episodes driven by a smooth random heading."""
    env = gym.make("SocialNav-v0")
    rng = np.random.default_rng(seed)
    obs_w, act_w, rew_w = [], [], []
    for episode in range(n_episodes):
        obs, _ = env.reset(seed=seed * 1000 + episode)
        heading, speed = rng.uniform(-0.8, 0.8), rng.uniform(0.4, 1.0)
        rows = []
        for _ in range(4 * LENGTH):
            heading += rng.normal(0.0, 0.15)
            action = (speed * np.array([np.cos(heading), np.sin(heading)])).astype(np.float32)
            next_obs, reward, terminated, truncated, _ = env.step(action)
            rows.append((obs, action, reward))
            obs = next_obs
            if terminated or truncated:
                break
        for start in range(0, len(rows) - LENGTH + 1, LENGTH):
            window = rows[start : start + LENGTH]
            obs_w.append([r[0] for r in window])
            act_w.append([r[1] for r in window])
            rew_w.append([r[2] for r in window])
    obs_a, act_a, rew_a = np.array(obs_w, np.float32), np.array(act_w, np.float32), np.array(rew_w, np.float32)
    return Segments(obs_a, act_a, rew_a, np.ones(rew_a.shape, bool))


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory) -> Path:
    """A run directory as a SEQUEL run leaves it: vae.pt fitted on real segments, and labeled queries."""
    folder = tmp_path_factory.mktemp("socialnav-run")
    segments = social_nav_segments(10, seed=0)
    vae = SegmentVAE(segments.obs.shape[-1] + 2, LENGTH, latent_dim=4, hidden_dim=32, batch_size=20, seed=0)
    vae.fit(segments.features(), segments.mask, epochs=100)
    vae.save(folder / "vae.pt")
    order = np.random.default_rng(0).permutation(len(segments))
    half = len(segments) // 2
    seg0, seg1 = segments[order[:half]], segments[order[half : 2 * half]]
    dataset = PreferenceDataset(LENGTH, segments.obs.shape[-1], 2)
    dataset.add(seg0, seg1, ScriptedTeacher.oracle().label(seg0, seg1), teacher="scripted:oracle")
    dataset.save(folder / "preferences")
    return folder


def test_latent_main_writes_the_figure(run_dir: Path, tmp_path: Path) -> None:
    out = tmp_path / "fig4.png"
    assert latent_main([str(run_dir), "--out", str(out), "--pairs", "2"]) == 0
    with Image.open(out) as image:
        assert image.format == "PNG"
        width, height = image.size
        assert width > 2 * height > 400  # a t-SNE panel and one path panel per pair, side by side
        assert np.asarray(image.convert("L")).std() > 10  # something is drawn
    assert latent_main([str(run_dir)]) == 0 and (run_dir / "latent.png").exists()


def test_figure_data_follows_eq_6_and_7(run_dir: Path) -> None:
    vae = SegmentVAE.load(run_dir / "vae.pt")
    dataset = PreferenceDataset.load(run_dir / "preferences")
    data = latent_figure_data(vae, dataset, n_pairs=3, steps=2, delta=0.025, max_points=40)
    kind, pair, emb = data["kind"], data["pair"], data["embedding"]
    n_bg = min(40, 2 * len(dataset))
    assert emb.shape == (n_bg + 3 * 6, 2) and np.isfinite(emb).all()
    np.testing.assert_allclose(data["zetas"], [0.025, 0.05])
    for k, info in enumerate(data["paths"]):
        assert dataset.labels[info["query"]] != 0.5  # "equal" pairs have no preferred side
        idx = np.flatnonzero(pair == k)
        pref, other = emb[idx[kind[idx] == "preferred"][0]], emb[idx[kind[idx] == "other"][0]]
        near = emb[idx[kind[idx] == "from_preferred"][0]]  # ζ = δ: 2.5 % of the way from the preferred segment
        assert np.linalg.norm(near - pref) < np.linalg.norm(near - other)
        # The original path of the preferred segment is the one the dataset holds on that side.
        side = 0 if info["label"] == 0.0 else 1
        np.testing.assert_array_equal(info["preferred"], dataset.segments(side).obs[info["query"], :, :2])
        assert all(xy.ndim == 2 and xy.shape[1] == 2 for xy in info["from_preferred"] + info["from_other"])


def test_tsne_keeps_clusters_apart() -> None:
    rng = np.random.default_rng(0)
    centres = rng.normal(0.0, 5.0, (3, 6))
    x = np.concatenate([c + rng.normal(size=(30, 6)) for c in centres])
    y = tsne(x, perplexity=15, seed=1)
    d = ((y[:, None] - y[None]) ** 2).sum(-1)
    np.fill_diagonal(d, np.inf)
    labels = np.repeat(np.arange(3), 30)
    assert (labels[d.argmin(1)] == labels).mean() == 1.0


def test_missing_files_and_bad_arguments(run_dir: Path, tmp_path: Path) -> None:
    assert latent_main([str(tmp_path)]) == 2
    vae = SegmentVAE.load(run_dir / "vae.pt")
    dataset = PreferenceDataset.load(run_dir / "preferences")
    with pytest.raises(ValueError, match="0.5"):
        latent_figure_data(vae, dataset, steps=20, delta=0.025)
    with pytest.raises(ValueError, match="dims"):
        latent_figure_data(vae, dataset, dims=(0, 99))
    with pytest.raises(ValueError, match=r"dims \(0, -1\) must index the observation, 0 to "):
        latent_figure_data(vae, dataset, dims=(0, -1))  # before: an action dimension in the decoded paths
