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


def _by_feature(feature, n=64, length=10, seed=0):
    """Pairs whose label says: more of ``feature`` is better (the other features are noise)."""
    rng = np.random.default_rng(seed)
    f0 = rng.normal(size=(n, length, 5)).astype(np.float32)
    f1 = rng.normal(size=(n, length, 5)).astype(np.float32)
    labels = (f1[..., feature].sum(1) > f0[..., feature].sum(1)).astype(np.float32)
    mask = np.ones((n, length), dtype=np.float32)
    return PairTensors.from_numpy(f0, mask, f1, mask.copy(), labels)


def _feature_effect(model, feature):
    """Predicted reward of +1 minus -1 on ``feature`` (all else 0), ensemble mean."""
    obs = np.zeros((2, 3), np.float32)
    act = np.zeros((2, 2), np.float32)
    (obs if feature < 3 else act)[:, feature % 3] = [1.0, -1.0]
    r = model.predict_reward(obs, act)
    return float(r[0] - r[1])


class _FixedSource:
    """An unlabeled source serving fixed pairs (what D_u is to the trainer)."""

    def __init__(self, pairs):
        self.pairs = pairs

    def batch(self, model, size):
        return self.pairs.gather(model.member_indices(len(self.pairs), size))


@pytest.mark.parametrize("lambda_u", [0.0, 1.0])
def test_the_unlabeled_loss_trains_the_model_with_weight_lambda_u(lambda_u):
    # D_l: equal-preference answers only, which carry no direction; D_u says feature 1 is better. With λ = 1 the
    # model learns feature 1 from D_u alone; with λ = 0, D_u must not move it (its loss is still reported)
    labeled = _by_feature(0)
    labeled.labels.fill_(0.5)
    model = RewardModel(3, 2, hidden_sizes=[32], seed=0, batch_size=32, lr=3e-3)
    trainer = RewardTrainer(model, segment_length=10, max_steps=60, min_steps=60, target_accuracy=2.0, mu=1,
                            lambda_u=lambda_u)  # fmt: skip
    out = trainer.train(labeled, [_FixedSource(_by_feature(1))])
    effect = _feature_effect(model, 1)
    # the reported loss is Eq. 4 averaged over members: L_l + λ·L_u
    assert out["loss"] == pytest.approx(out["loss_labeled"] + lambda_u * out["loss_unlabeled"], rel=0.02)
    # measured on seeds 0-4 of this setup: λ = 1 gives 0.38-0.55, λ = 0 gives |effect| ≤ 0.02
    if lambda_u:
        assert effect > 0.25, effect
    else:
        assert abs(effect) < 0.1, effect


def test_concat_batches_joins_sources_along_the_batch_and_fills_missing_weights_with_ones():
    from sb3_sequel.reward_model import PairBatch
    from sb3_sequel.trainer import concat_batches

    def batch(n, weights=None, valid=False):
        f = torch.arange(2 * n * 4 * 3, dtype=torch.float32).view(2, n, 4, 3) + 100 * n
        m = torch.ones(2, n, 4)
        m[:, :, -1] = 0.0 if n == 3 else 0.75  # masks that differ between sources and between σ0 and σ1
        v0 = torch.full((2, n, 4), 0.5) if valid else None
        v1 = torch.full((2, n, 4), 0.25) if valid else None
        return PairBatch(f, m, f + 1, m * 0.5, torch.full((2, n), float(n % 2)), weights, v0, v1)

    one = batch(3)
    assert concat_batches([one]) is one
    a, b = batch(3, weights=torch.full((2, 3), 0.25), valid=True), batch(2)
    out = concat_batches([a, b])
    assert out.f0.shape == (2, 5, 4, 3)
    torch.testing.assert_close(out.f0, torch.cat([a.f0, b.f0], dim=1))
    torch.testing.assert_close(out.f1, torch.cat([a.f1, b.f1], dim=1))
    torch.testing.assert_close(out.labels, torch.cat([a.labels, b.labels], dim=1))
    torch.testing.assert_close(out.weights, torch.cat([a.weights, torch.ones(2, 2)], dim=1))
    torch.testing.assert_close(out.m0, torch.cat([a.m0, b.m0], dim=1))
    torch.testing.assert_close(out.m1, torch.cat([a.m1, b.m1], dim=1))
    torch.testing.assert_close(out.v0, torch.cat([a.v0, torch.ones(2, 2, 4)], dim=1))  # a mask-shaped fill
    torch.testing.assert_close(out.v1, torch.cat([a.v1, torch.ones(2, 2, 4)], dim=1))
    assert concat_batches([batch(3), batch(2)]).weights is None and concat_batches([batch(3), batch(2)]).v1 is None
    # a compacted source (3 of its 10 pairs kept) beside a whole one (2 pairs): the loss averages over 12 pairs
    import dataclasses

    small = dataclasses.replace(batch(3, weights=torch.ones(2, 3)), n_total=10)
    assert concat_batches([small, batch(2)]).n_total == 12
    assert concat_batches([batch(2), small]).n_total == 12
    assert concat_batches([small, dataclasses.replace(batch(2), n_total=7)]).n_total == 17
    assert concat_batches([batch(3), batch(2)]).n_total is None  # nothing compacted: the batch's own size


def test_compacting_a_masked_unlabeled_batch_keeps_the_loss_and_the_gradient():
    import copy

    from sb3_sequel.augment.pseudo_label import compact
    from sb3_sequel.reward_model import PairBatch

    torch.manual_seed(0)
    f0, f1 = torch.randn(3, 40, 6, 5), torch.randn(3, 40, 6, 5)
    m = torch.ones(3, 40, 6)
    m[:, :5, 4:] = 0.0  # some absorbing steps
    labels = (torch.rand(3, 40) > 0.5).float()
    weights = (torch.rand(3, 40) > 0.8).float()
    weights[1] = 0.0  # one member accepts nothing
    full = PairBatch(f0, m, f1, m.clone(), labels, weights)
    small = compact(full)
    k = int(weights.sum(1).max())
    assert small.labels.shape == (3, k) and small.n_total == 40 and small.f0.shape == (3, k, 6, 5)
    assert torch.equal(small.weights.sum(1), weights.sum(1))  # every accepted pair kept, per member
    for member in (0, 2):  # the accepted pairs of each member, in their order
        keep = weights[member] > 0
        n_kept = int(keep.sum())
        torch.testing.assert_close(small.f1[member, :n_kept], f1[member, keep])
        torch.testing.assert_close(small.labels[member, :n_kept], labels[member, keep])
    labeled = PairBatch(f0[:, :8], m[:, :8], f1[:, :8], m[:, :8].clone(), labels[:, :8])
    a = RewardModel(4, 1, n_members=3, hidden_sizes=[16], seed=0, lr=1e-2)
    b = copy.deepcopy(a)
    out_a, out_b = a.train_step(labeled, full), b.train_step(labeled, small)
    assert out_b["loss_unlabeled"] == pytest.approx(out_a["loss_unlabeled"], rel=1e-5)
    assert out_b["loss"] == pytest.approx(out_a["loss"], rel=1e-5)
    for pa, pb in zip(a.ensemble.parameters(), b.ensemble.parameters()):
        torch.testing.assert_close(pa, pb, rtol=1e-4, atol=1e-6)
    # nothing accepted anywhere: one pair of weight 0 per member; a batch that keeps everything stays as it is
    none = compact(PairBatch(f0, m, f1, m, labels, torch.zeros(3, 40)))
    assert none.labels.shape == (3, 1) and float(none.weights.sum()) == 0.0 and none.n_total == 40
    assert compact(PairBatch(f0, m, f1, m, labels, torch.ones(3, 40))).n_total is None
