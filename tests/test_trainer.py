"""Reward training never leaves non-finite weights behind: it stops with an error and restores the last good model."""

import numpy as np
import pytest
import torch

from sb3_sequel import PreferenceDataset, RewardModel
from sb3_sequel.offline import reward_fit_main
from sb3_sequel.segments import Segments
from sb3_sequel.trainer import NonFiniteTrainingError, PairTensors, RewardTrainer


def _pairs(n=32, length=10, obs_dim=3, act_dim=2, seed=0):
    rng = np.random.default_rng(seed)
    f0 = rng.normal(size=(n, length, obs_dim + act_dim)).astype(np.float32)
    f1 = rng.normal(size=(n, length, obs_dim + act_dim)).astype(np.float32)
    labels = (f1[..., 0].sum(1) > f0[..., 0].sum(1)).astype(np.float32)
    mask = np.ones((n, length), dtype=np.float32)
    return f0, mask, f1, mask.copy(), labels


def _weights(model):
    return [p.detach().clone() for p in model.ensemble.parameters()]


def test_a_nan_in_the_labeled_pairs_stops_training_and_keeps_the_last_good_model():
    model = RewardModel(3, 2, hidden_sizes=[16], seed=0)
    trainer = RewardTrainer(model, segment_length=10, max_steps=5)
    good = PairTensors.from_numpy(*_pairs())
    trainer.train(good, [])
    before, updates = _weights(model), model.n_updates
    assert updates > 0
    f0, m0, f1, m1, labels = _pairs(seed=1)
    f0[:, 4, 1] = np.nan  # every pair: whichever batch is drawn holds it
    with pytest.raises(NonFiniteTrainingError, match=r"step 1 of this session \(the labeled pairs hold NaN or infinite"):
        trainer.train(PairTensors.from_numpy(f0, m0, f1, m1, labels), [])
    for a, b in zip(before, _weights(model)):
        torch.testing.assert_close(a, b, rtol=0, atol=0)
    assert model.n_updates == updates
    obs, act = np.zeros((4, 3), np.float32), np.zeros((4, 2), np.float32)
    assert np.isfinite(model.predict_reward(obs, act)).all()  # the published (env-side) weights too


def test_weights_that_become_non_finite_are_put_back(monkeypatch):
    model = RewardModel(3, 2, hidden_sizes=[16], seed=0)
    trainer = RewardTrainer(model, segment_length=10, max_steps=5, min_steps=5, target_accuracy=2.0)
    pairs = PairTensors.from_numpy(*_pairs())
    before = _weights(model)
    original, calls = model.train_step, []

    def step(*args, **kwargs):  # an optimizer step that overflows on the third call
        out = original(*args, **kwargs)
        calls.append(1)
        if len(calls) == 3:
            with torch.no_grad():
                next(model.ensemble.parameters()).fill_(float("inf"))
        return out

    monkeypatch.setattr(model, "train_step", step)
    with pytest.raises(NonFiniteTrainingError, match=r"step 3 of this session \(the loss or the weights diverged\)"):
        trainer.train(pairs, [])
    for a, b in zip(before, _weights(model)):
        torch.testing.assert_close(a, b, rtol=0, atol=0)
    assert model.n_updates == 0


def _dataset_with_nan(path, n=12, length=10):
    rng = np.random.default_rng(0)

    def segments():
        obs = rng.normal(size=(n, length, 3)).astype(np.float32)
        return Segments(
            obs, rng.normal(size=(n, length, 2)).astype(np.float32), obs[..., 0].copy(), np.ones((n, length), bool)
        )

    ds = PreferenceDataset(length, 3, 2)
    s0, s1 = segments(), segments()
    s0.obs[5, 2, 1] = np.nan
    ds.add(s0, s1, (s1.rewards.sum(1) > s0.rewards.sum(1)).astype(np.float32), teacher="oracle")
    ds.save(path)
    return ds


def test_reward_fit_refuses_a_dataset_with_nan_and_drops_it_on_request(tmp_path, capsys):
    _dataset_with_nan(tmp_path / "prefs")
    out = tmp_path / "rm.pt"
    assert reward_fit_main([str(tmp_path / "prefs"), "--out", str(out), "--epochs", "2", "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "prefs.npz: array 'seg0_obs' holds NaN or infinite values (1 of 12 queries, the first is query 5)" in err
    assert not out.exists()
    with pytest.warns(UserWarning, match="left out 1 of 12 queries"):
        code = reward_fit_main([str(tmp_path / "prefs"), "--out", str(out), "--epochs", "2", "--quiet", "--drop-invalid"])
    assert code == 0
    model = RewardModel.load(out)
    assert all(torch.isfinite(p).all() for p in model.ensemble.parameters()) and model.n_updates > 0
    assert len(PreferenceDataset.load(tmp_path / "prefs", drop_invalid=True)) == 11
