import math

import numpy as np
import pytest
import torch

from sb3_sequel.reward_model import PairBatch, RewardModel, bradley_terry_loss
from sb3_sequel.segments import Segments


def test_bradley_terry_loss_matches_hand_computation():
    logits = torch.tensor([[2.0, -1.0, 0.5]])  # R1 - R0 per pair, one member
    labels = torch.tensor([1.0, 0.0, 0.5])
    p = [1 / (1 + math.exp(-v)) for v in (2.0, -1.0, 0.5)]
    expected = -(math.log(p[0]) + math.log(1 - p[1]) + 0.5 * math.log(p[2]) + 0.5 * math.log(1 - p[2])) / 3
    assert bradley_terry_loss(logits, labels).item() == pytest.approx(expected, rel=1e-6)


def test_segment_returns_use_the_absorbing_reward_on_padded_steps():
    model = RewardModel(2, 1, n_members=2, hidden_sizes=(8,))
    with torch.no_grad():
        model.ensemble.absorbing_logit.copy_(torch.tensor([0.3, -0.2]))
    feats = torch.randn(1, 4, 3)
    mask = torch.tensor([[1.0, 1.0, 0.0, 0.0]])
    step = model.ensemble(feats[0])  # (M, 4)
    r_abs = torch.tanh(torch.tensor([0.3, -0.2]))
    expected = step[:, :2].sum(1) + 2 * r_abs
    torch.testing.assert_close(model.ensemble.segment_returns(feats, mask)[:, 0], expected)


def _batch(rng, m=3, n=40, length=6, dim=5, terminated=()):
    """A per-member labeled batch; the pairs in ``terminated`` end σ0 in a termination (its last 2 steps absorbing)."""
    f0, f1 = (torch.from_numpy(rng.normal(size=(m, n, length, dim)).astype(np.float32)) for _ in range(2))
    m0, m1 = torch.ones(m, n, length), torch.ones(m, n, length)
    for i in terminated:
        m0[:, i, -2:] = 0.0
        f0[:, i, -2:] = 0.0
    return PairBatch(f0, m0, f1, m1, torch.from_numpy((rng.random((m, n)) > 0.5).astype(np.float32)))


def test_wrapper_reward_is_shifted_by_the_absorbing_reward_once_a_labeled_segment_terminated():
    rng = np.random.default_rng(0)
    model = RewardModel(3, 2, n_members=3, hidden_sizes=(16, 16), lr=1e-2)
    obs, act = rng.normal(size=(5, 3)).astype(np.float32), rng.normal(size=(5, 2)).astype(np.float32)
    x = torch.from_numpy(np.concatenate([obs, act], 1))
    model.train_step(_batch(rng, terminated=(30,)))  # one absorbing step among 40 pairs is enough
    model.train_step(_batch(rng))  # and for good: a later batch without one changes nothing
    assert bool(model.ensemble.terminations_seen) and float(model.ensemble.absorbing_reward().detach().abs().min()) > 0
    with torch.no_grad():
        expected = (model.ensemble(x) - model.ensemble.absorbing_reward()[:, None]).mean(0).numpy()
    np.testing.assert_allclose(model.predict_reward(obs, act), expected, rtol=1e-6)
    np.testing.assert_allclose(model.predict_reward_chunked(obs, act, chunk=2), expected, rtol=1e-6)


def test_without_terminations_the_reward_is_paid_from_each_members_mean_over_its_labeled_steps():
    rng = np.random.default_rng(0)
    model = RewardModel(3, 2, n_members=3, hidden_sizes=(16, 16), lr=1e-2)
    obs, act = rng.normal(size=(5, 3)).astype(np.float32), rng.normal(size=(5, 2)).astype(np.float32)
    x = torch.from_numpy(np.concatenate([obs, act], 1))
    with torch.no_grad():  # untrained: paid from 0, as the absorbing reward starts
        np.testing.assert_allclose(model.predict_reward(obs, act), model.ensemble(x).mean(0).numpy(), rtol=1e-6)
    for _ in range(3):
        batch = _batch(rng)
        model.train_step(batch)
    assert not bool(model.ensemble.terminations_seen)
    with torch.no_grad():  # the last batch's first 16 pairs, both segments, every step: 3 × 192 rows, new weights
        rows = torch.cat([batch.f0[:, :16], batch.f1[:, :16]], dim=1).reshape(3, -1, 5)
        mean = model.ensemble(rows).mean(-1)
        torch.testing.assert_close(model.ensemble.step_mean, mean)
        assert float(mean.abs().min()) > 1e-3  # not 0: the shift is real
        expected = (model.ensemble(x) - mean[:, None]).mean(0).numpy()
    np.testing.assert_allclose(model.predict_reward(obs, act), expected, rtol=1e-5, atol=1e-7)
    # the rows the mean was taken over are paid 0 on average, per member
    paid = model.snapshot.member_rewards(rows[0].numpy())
    assert abs(float(paid[0].mean())) < 1e-5
    # saved, loaded and taken over with the weights
    loaded = RewardModel.from_state(model.state())
    assert not bool(loaded.ensemble.terminations_seen)
    np.testing.assert_array_equal(loaded.predict_reward(obs, act), model.predict_reward(obs, act))


def test_with_a_temporal_crop_the_mean_is_taken_over_the_steps_inside_it():
    rng = np.random.default_rng(1)
    model = RewardModel(3, 2, n_members=3, hidden_sizes=(16, 16), lr=1e-2)
    batch = _batch(rng, length=8)
    v0, v1 = torch.zeros(3, 40, 8), torch.zeros(3, 40, 8)
    v0[..., 1:6] = 1.0  # σ0's crop: steps 1-5; σ1's: steps 3-7
    v1[..., 3:8] = 1.0
    batch.v0, batch.v1 = v0, v1
    model.train_step(batch)
    with torch.no_grad():  # the first 16 pairs' steps inside the crops: 3 × 16 × (5 + 5) rows
        rows = torch.cat([batch.f0[:, :16, 1:6], batch.f1[:, :16, 3:8]], dim=1).reshape(3, -1, 5)
        mean = model.ensemble(rows).mean(-1)
        every_step = model.ensemble(torch.cat([batch.f0[:, :16], batch.f1[:, :16]], dim=1).reshape(3, -1, 5)).mean(-1)
    torch.testing.assert_close(model.ensemble.step_mean, mean)
    assert float((mean - every_step).abs().min()) > 1e-4  # the steps outside the crops would have moved it


def test_a_reward_model_written_before_the_offset_was_measured_pays_as_it_did():
    from pathlib import Path

    path = Path(__file__).parent / "data" / "run_v1_surf" / "reward_model.pt"
    model = RewardModel.load(path)
    assert bool(model.ensemble.terminations_seen)  # paid from its absorbing reward, as when it was written
    obs = np.zeros((2, model.obs_dim), np.float32)
    act = np.zeros((2, model.act_dim), np.float32)
    with torch.no_grad():
        x = torch.zeros(2, model.input_dim)
        expected = (model.ensemble(x) - model.ensemble.absorbing_reward()[:, None]).mean(0).numpy()
    np.testing.assert_allclose(model.predict_reward(obs, act), expected, rtol=1e-6)


def _toy_pairs(n, rng, length=10):
    """Segments whose true step reward is obs[0]; labels from the true returns."""
    obs0, obs1 = rng.normal(size=(n, length, 2)).astype(np.float32), rng.normal(size=(n, length, 2)).astype(np.float32)
    act = np.zeros((n, length, 1), np.float32)
    s0 = Segments(obs0, act, obs0[..., 0], np.ones((n, length), bool))
    s1 = Segments(obs1, act.copy(), obs1[..., 0], np.ones((n, length), bool))
    return s0, s1, (s1.returns() > s0.returns()).astype(np.float32)


def test_training_learns_a_known_reward_and_members_use_their_own_batches():
    rng = np.random.default_rng(0)
    s0, s1, y = _toy_pairs(300, rng)
    model = RewardModel(2, 1, n_members=3, hidden_sizes=(32, 32), lr=3e-3, batch_size=64, seed=0)
    idx = model.member_indices(300, 64)
    assert idx.shape == (3, 64) and not torch.equal(idx[0], idx[1])
    f0, f1 = torch.tensor(s0.features()), torch.tensor(s1.features())
    m0, m1 = torch.tensor(s0.mask, dtype=torch.float32), torch.tensor(s1.mask, dtype=torch.float32)
    yt = torch.tensor(y)
    for _ in range(300):
        i = model.member_indices(300, 64)
        model.train_step(PairBatch(f0[i], m0[i], f1[i], m1[i], yt[i]))
    t0, t1, ty = _toy_pairs(500, np.random.default_rng(1))
    assert model.accuracy(t0, t1, ty) > 0.85  # chance is 0.5; 300 labels of a 2-d linear reward
    # Checked against the true reward r(x) = x·w, w = (1, 0), not through the model's own logits: the learned step
    # reward must rise with r (seeds 0-5 give a Pearson correlation of 0.95-0.97) and ignore x[1] (|corr| < 0.06).
    x = np.random.default_rng(2).normal(size=(2000, 2)).astype(np.float32)
    learned = model.predict_reward(x, np.zeros((2000, 1), np.float32))
    assert np.corrcoef(learned, x @ np.array([1.0, 0.0], np.float32))[0, 1] > 0.9
    assert abs(np.corrcoef(learned, x[:, 1])[0, 1]) < 0.2
    # P[σ1 ≻ σ0] is sigmoid(Σ r̂(σ1) − Σ r̂(σ0)) of each member's own step rewards (all steps real: no absorbing term)
    with torch.no_grad():
        step0 = model.ensemble(torch.from_numpy(t0.features().reshape(-1, 3))).reshape(3, 500, 10).sum(-1).double()
        step1 = model.ensemble(torch.from_numpy(t1.features().reshape(-1, 3))).reshape(3, 500, 10).sum(-1).double()
    by_hand = (1.0 / (1.0 + torch.exp(step0 - step1))).numpy()
    probs = model.preference_probs(t0.features(), t0.mask, t1.features(), t1.mask)
    np.testing.assert_allclose(probs, by_hand, rtol=1e-4, atol=1e-6)
    # the segment with the higher true return gets P > 0.5 (seeds 0-5: mean P 0.80-0.82 where σ1 is better)
    true_better = t1.returns() > t0.returns()
    assert probs.mean(0)[true_better].mean() > 0.7 and probs.mean(0)[~true_better].mean() < 0.3


def test_save_load_round_trip_is_exact(tmp_path):
    model = RewardModel(4, 2, n_members=2, hidden_sizes=(8, 8), seed=3)
    path = tmp_path / "rm.pt"
    model.save(path)
    loaded = RewardModel.load(path)
    x = np.random.randn(7, 4).astype(np.float32), np.random.randn(7, 2).astype(np.float32)
    np.testing.assert_array_equal(model.predict_reward(*x), loaded.predict_reward(*x))
    assert loaded.hidden_sizes == (8, 8) and loaded.n_members == 2


def test_corrupted_file_gives_a_clear_error(tmp_path):
    path = tmp_path / "rm.pt"
    RewardModel(4, 2, hidden_sizes=(8,)).save(path)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(ValueError, match="truncated or corrupted"):
        RewardModel.load(path)


def test_incompatible_spaces_are_refused():
    model = RewardModel(4, 2, hidden_sizes=(8,))
    with pytest.raises(ValueError, match="trained for observation/action spaces"):
        model.check_compatible({"obs_dim": 5, "act_dim": 2, "observation_space": "Box(5)", "action_space": "Box(2)"})
    # the same flat sizes but another kind of space: one-hot Discrete(4) actions are not a Box(4)
    box = {"obs_dim": 3, "act_dim": 4, "observation_space": "Box(-1.0, 1.0, (3,), float32)"}
    trained = RewardModel(3, 4, hidden_sizes=(8,), space_description={**box, "action_space": "Box(-1.0, 1.0, (4,), float32)"})
    trained.check_compatible({**box, "action_space": "Box(-2.0, 2.0, (4,), float32)"})  # other bounds are fine
    with pytest.raises(ValueError, match="Discrete"):
        trained.check_compatible({**box, "action_space": "Discrete(4)"})


@pytest.mark.parametrize(
    "kwargs,name",
    [
        ({"n_members": 0}, "n_members"),
        ({"lr": 0.0}, "lr"),
        ({"hidden_sizes": ()}, "hidden_sizes"),
        ({"batch_size": 0}, "batch_size"),
    ],
)
def test_bad_arguments(kwargs, name):
    with pytest.raises(ValueError, match=name):
        RewardModel(4, 2, **kwargs)


def test_chunked_prediction_equals_one_call_for_any_chunk_size():
    model = RewardModel(4, 2, hidden_sizes=(8,), seed=0)
    rng = np.random.default_rng(0)
    obs, act = rng.normal(size=(23, 4)).astype(np.float32), rng.normal(size=(23, 2)).astype(np.float32)
    whole = model.predict_reward(obs, act)
    for chunk in (1, 5, 23, 100):
        out = model.predict_reward_chunked(obs, act, chunk=chunk)
        assert out.dtype == np.float32 and out.shape == (23,)
        np.testing.assert_allclose(out, whole, rtol=1e-5, atol=1e-6)  # BLAS may sum a smaller batch in another order
    np.testing.assert_allclose(model.predict_reward_chunked(obs, act), whole, rtol=1e-5, atol=1e-6)


def test_a_file_that_is_not_a_reward_model_or_of_another_version_is_named(tmp_path):
    other = tmp_path / "other.pt"
    torch.save({"format": "something.else", "version": 1}, other)
    with pytest.raises(ValueError, match=r"other.pt is not an sb3-sequel reward model file$"):
        RewardModel.load(other)
    newer = tmp_path / "newer.pt"
    state = RewardModel(4, 2, hidden_sizes=(8,)).state()
    torch.save({**state, "version": 2}, newer)
    with pytest.raises(ValueError, match=r"newer.pt is a reward model of format version 2; this version reads 1"):
        RewardModel.load(newer)
    payload = tmp_path / "payload.pt"
    torch.save({"format": "sb3_sequel.reward_model", "x": __import__("collections").OrderedDict}, payload)
    with pytest.raises(ValueError, match="reward model"):
        RewardModel.load(payload)


def test_state_names_its_format_and_version_and_restores_on_the_default_device():
    model = RewardModel(4, 2, hidden_sizes=(8,), seed=1)
    state = model.state()
    assert (state["format"], state["version"]) == ("sb3_sequel.reward_model", 1)
    again = RewardModel.from_state(state)
    assert str(again.device) == "cpu" and again.n_updates == model.n_updates


def test_chunked_prediction_covers_every_row_once_whatever_the_chunk(tmp_path):
    model = RewardModel(3, 1, n_members=2, hidden_sizes=(8,), seed=0)
    rng = np.random.default_rng(0)
    obs, act = rng.normal(size=(23, 3)).astype(np.float32), rng.normal(size=(23, 1)).astype(np.float32)
    whole = model.predict_reward(obs, act)
    for chunk in (1, 5, 23, 100):
        np.testing.assert_allclose(model.predict_reward_chunked(obs, act, chunk=chunk), whole, rtol=1e-6, atol=1e-7)
    (tmp_path / "junk.pt").write_bytes(b"not a torch file")
    with pytest.raises(ValueError, match=r"junk\.pt is not a readable sb3-sequel reward model"):
        RewardModel.load(tmp_path / "junk.pt")


def test_members_start_from_uniform_weights_within_one_over_sqrt_fan_in():
    model = RewardModel(30, 2, n_members=3, hidden_sizes=(64,), seed=0)
    for layer, fan_in in zip(model.ensemble.layers, (32, 64)):
        bound = 1 / math.sqrt(fan_in)
        for p in (layer.weight.detach(), layer.bias.detach()):
            assert float(p.abs().max()) <= bound
            if p.numel() >= 100:  # the whole interval is used
                assert float(p.max()) > 0.8 * bound and float(p.min()) < -0.8 * bound
        assert abs(float(layer.weight.detach().mean())) < 0.1 * bound
    assert torch.equal(model.ensemble.absorbing_logit, torch.zeros(3))  # absorbing reward 0 at the start


def test_one_batch_for_all_members_and_one_batch_per_member_give_the_same_rewards():
    model = RewardModel(3, 1, n_members=2, hidden_sizes=(8, 8), seed=0)
    ens = model.ensemble
    x = torch.randn(5, 4)
    torch.testing.assert_close(ens(x), ens(x.expand(2, 5, 4).contiguous()))
    # segment returns: (M, N, L, D) gives member m the returns of its own batch
    f = torch.randn(2, 3, 6, 4)
    mask = torch.ones(2, 3, 6)
    mask[:, :, 4:] = 0.0
    per_member = ens.segment_returns(f, mask)
    for m in range(2):
        torch.testing.assert_close(per_member[m], ens.segment_returns(f[m], mask[m])[m])
    # steps outside a crop (valid = 0) count for nothing, absorbing ones included
    valid = torch.ones(3, 6)
    valid[:, :2] = 0.0
    r = ens(f[0].reshape(18, 4)).reshape(2, 3, 6)
    r_abs = ens.absorbing_reward().view(2, 1)
    expected = r[:, :, 2:4].sum(-1) + 2 * r_abs
    torch.testing.assert_close(ens.segment_returns(f[0], mask[0], valid), expected)


def test_logits_ignore_crop_marks_unless_both_segments_have_them():
    from sb3_sequel.reward_model import preference_logits

    model = RewardModel(3, 1, n_members=2, hidden_sizes=(8,), seed=0)
    f0, f1 = torch.randn(4, 6, 4), torch.randn(4, 6, 4)
    m = torch.ones(4, 6)
    v = torch.zeros(4, 6)
    plain = preference_logits(model.ensemble, f0, m, f1, m)
    torch.testing.assert_close(preference_logits(model.ensemble, f0, m, f1, m, v, None), plain)
    torch.testing.assert_close(preference_logits(model.ensemble, f0, m, f1, m, None, v), plain)
    torch.testing.assert_close(preference_logits(model.ensemble, f0, m, f1, m, v, v), torch.zeros(2, 4))
    r = model.ensemble.segment_returns(torch.cat([f0, f1]), torch.cat([m, m]))
    torch.testing.assert_close(plain, r[:, 4:] - r[:, :4])  # logit = R1 - R0, σ1 preferred when positive


def test_accuracy_leaves_ties_out_and_an_indifferent_model_predicts_the_first_segment():
    model = RewardModel(2, 1, n_members=2, hidden_sizes=(4,), seed=0)
    with torch.no_grad():
        for p in model.ensemble.parameters():
            p.zero_()  # every return 0: P = 0.5 exactly
    rng = np.random.default_rng(0)
    s = Segments(rng.normal(size=(4, 3, 2)).astype(np.float32), np.zeros((4, 3, 1), np.float32),
                 np.zeros((4, 3), np.float32), np.ones((4, 3), bool))  # fmt: skip
    assert model.accuracy(s[[0, 1]], s[[2, 3]], np.array([0.0, 1.0])) == 0.5  # P = 0.5 is not "σ1 preferred"
    assert model.accuracy(s[[0, 1]], s[[2, 3]], np.array([0.0, 0.5])) == 1.0  # the tie is left out
    assert math.isnan(model.accuracy(s[[0, 1]], s[[2, 3]], np.array([0.5, 0.5])))
    np.testing.assert_array_equal(model.segment_probs(s[[0, 1]], s[[2, 3]]), np.full((2, 2), 0.5, np.float32))


def test_a_train_step_reports_accuracy_on_decided_labels_and_the_loss_per_member():
    from sb3_sequel.reward_model import preference_logits

    model = RewardModel(2, 1, n_members=2, hidden_sizes=(8,), seed=0, lr=1e-3)
    f0, f1 = torch.randn(2, 4, 5, 3), torch.randn(2, 4, 5, 3)
    m = torch.ones(2, 4, 5)
    with torch.no_grad():
        logits = preference_logits(model.ensemble, f0, m, f1, m)
    agree = (logits > 0).float()  # labels that agree with the model where 1, disagree where 0
    labels = torch.tensor([[1.0, 0.5, 0.0, 0.5]]).expand(2, 4).clone()
    labels[:, 0] = agree[:, 0]  # pair 0 agrees, pair 2 disagrees, 1 and 3 are ties
    labels[:, 2] = 1 - agree[:, 2]
    batch = PairBatch(f0, m, f1, m.clone(), labels)
    expected_loss = float(bradley_terry_loss(logits, labels).sum()) / 2
    info = model.train_step(batch)
    assert info["train_accuracy"] == 0.5  # 1 of the 2 decided pairs per member
    assert info["loss"] == pytest.approx(expected_loss, rel=1e-5) and "loss_unlabeled" not in info
    assert info["loss_labeled"] == pytest.approx(expected_loss, rel=1e-5) and model.n_updates == 1
    ties = PairBatch(f0, m, f1, m.clone(), torch.full((2, 4), 0.5))
    assert model.train_step(ties)["train_accuracy"] == 0.0  # no decided pair: 0, not NaN


def test_from_state_restores_the_weights_optimizer_generator_and_update_count():
    model = RewardModel(2, 1, n_members=2, hidden_sizes=(8,), seed=0, lr=1e-3, batch_size=4)
    f = torch.randn(2, 4, 5, 3)
    m = torch.ones(2, 4, 5)
    batch = PairBatch(f, m, f.flip(1), m.clone(), torch.ones(2, 4))
    model.train_step(batch)
    model.member_indices(10, 4)
    again = RewardModel.from_state(model.state())
    assert again.n_updates == 1 and again.batch_size == 4 and again.lr == 1e-3
    assert torch.equal(again.member_indices(10, 4), model.member_indices(10, 4))  # the draws go on identically
    model.train_step(batch)
    again.train_step(batch)  # the same Adam state: the same next step
    for a, b in zip(model.ensemble.parameters(), again.ensemble.parameters()):
        torch.testing.assert_close(a, b, rtol=0, atol=0)
    assert again.snapshot.version == 1  # published as loaded, before the extra step


def _scaled_pairs(n, rng, length=10):
    """Reacher-like scales: the step reward is −|obs[0]| with obs[0] ~ N(0, 0.1²) beside obs[1] ~ N(0, 50²), which
    the reward ignores; labels from the true returns."""
    scale = np.array([0.1, 50.0], np.float32)
    obs0, obs1 = (rng.normal(size=(n, length, 2)).astype(np.float32) * scale for _ in range(2))
    act = np.zeros((n, length, 1), np.float32)
    s0 = Segments(obs0, act, -np.abs(obs0[..., 0]), np.ones((n, length), bool))
    s1 = Segments(obs1, act.copy(), -np.abs(obs1[..., 0]), np.ones((n, length), bool))
    return s0, s1, (s1.returns() > s0.returns()).astype(np.float32)


def _fit(model, s0, s1, y, steps):
    f0, f1 = torch.tensor(s0.features()), torch.tensor(s1.features())
    m0, m1 = torch.tensor(s0.mask, dtype=torch.float32), torch.tensor(s1.mask, dtype=torch.float32)
    for _ in range(steps):
        i = model.member_indices(len(y), model.batch_size)
        model.train_step(PairBatch(f0[i], m0[i], f1[i], m1[i], torch.tensor(y)[i]))


def test_scaled_inputs_fit_a_reward_hidden_beside_a_large_feature():
    rng = np.random.default_rng(0)
    s0, s1, y = _scaled_pairs(400, rng)
    t0, t1, ty = _scaled_pairs(500, np.random.default_rng(1))
    accuracy = {}
    for scaled in (False, True):
        model = RewardModel(2, 1, n_members=3, hidden_sizes=(32, 32), lr=3e-4, batch_size=64, seed=0)
        if scaled:
            features = np.concatenate([s0.features(), s1.features()])
            model.scale_inputs(torch.tensor(features), torch.ones(features.shape[:2]))
            shift, scale = model.ensemble.input_shift.numpy(), model.ensemble.input_scale.numpy()
            np.testing.assert_allclose(shift, features.reshape(-1, 3).mean(0), rtol=1e-4, atol=1e-3)
            # obs[0], obs[1] standardized; the action is constant 0: shifted only, its scale left at 1
            np.testing.assert_allclose(scale[:2], 1.0 / features.reshape(-1, 3)[:, :2].std(0, ddof=1), rtol=1e-3)
            assert scale[2] == 1.0
        _fit(model, s0, s1, y, 300)
        accuracy[scaled] = model.accuracy(t0, t1, ty)
    # data and model seeds 0-2 (held-out pairs of other seeds): 0.47-0.51 raw, 0.94-0.96 standardized; chance is 0.5
    assert accuracy[False] < 0.65 and accuracy[True] > 0.85


def test_scaling_the_inputs_of_a_trained_model_keeps_the_reward_it_pays():
    rng = np.random.default_rng(0)
    s0, s1, y = _scaled_pairs(100, rng)
    model = RewardModel(2, 1, n_members=3, hidden_sizes=(16, 16), lr=1e-2, batch_size=32, seed=0)
    _fit(model, s0, s1, y, 5)
    obs = rng.normal(size=(50, 2)).astype(np.float32) * np.array([0.1, 50.0], np.float32)
    act = rng.normal(size=(50, 1)).astype(np.float32)
    before = model.predict_reward(obs, act)
    with torch.no_grad():
        members_before = model.ensemble(torch.from_numpy(np.concatenate([obs, act], 1)))
    for spread in (1.0, 7.0):  # twice: the second time from scaled inputs
        model.scale_inputs(torch.from_numpy(rng.normal(size=(20, 10, 3)).astype(np.float32) * spread + 3.0),
                           torch.ones(20, 10))  # fmt: skip
        assert float(model.ensemble.input_scale[0]) == pytest.approx(1.0 / spread, rel=0.2)
        with torch.no_grad():
            members = model.ensemble(torch.from_numpy(np.concatenate([obs, act], 1)))
        torch.testing.assert_close(members, members_before, rtol=1e-4, atol=1e-5)
        model.publish()  # the snapshot folds the scaling into its first layer
        np.testing.assert_allclose(model.predict_reward(obs, act), before, rtol=1e-4, atol=1e-5)
    _fit(model, s0, s1, y, 1)  # the scaling is used by training and by the env's snapshot alike
    with torch.no_grad():
        by_hand = model.ensemble(torch.from_numpy(np.concatenate([obs, act], 1))) - model.ensemble.paid_offset()[:, None]
    np.testing.assert_allclose(model.predict_reward(obs, act), by_hand.mean(0).numpy(), rtol=1e-5, atol=1e-6)


def test_after_a_rescaling_adam_takes_the_step_it_would_have_taken_on_the_old_scale():
    """A pure change of scale (same shift) reparametrizes the first layer exactly; with its moments rescaled, Adam's
    next step moves every parameter as much as the unscaled twin's does (with stale moments the first layer's would
    be about half: its gradients halve with the inputs' scale)."""
    s0, s1, y = _scaled_pairs(64, np.random.default_rng(0))
    features = torch.tensor(np.concatenate([s0.features(), s1.features()]))
    mask = torch.ones(features.shape[:2])
    twins = [RewardModel(2, 1, n_members=2, hidden_sizes=(16, 16), lr=1e-3, batch_size=32, seed=0) for _ in range(2)]
    for model in twins:
        model.scale_inputs(features, mask)  # untrained: the statistics only
        _fit(model, s0, s1, y, 20)
    mean = features.reshape(-1, 3).mean(0)
    twins[1].scale_inputs(mean + 2.0 * (features - mean), mask)  # the same shift, half the scale
    scale, twin_scale = twins[1].ensemble.input_scale, twins[0].ensemble.input_scale
    torch.testing.assert_close(scale[:2], twin_scale[:2] / 2, rtol=1e-4, atol=0)  # the action is constant: scale 1
    i = torch.arange(32).expand(2, 32)  # one fixed batch for both
    f0, f1 = torch.tensor(s0.features()), torch.tensor(s1.features())
    m = torch.ones(64, 10)
    steps = []
    for model in twins:
        before = [p.detach().clone() for p in model.ensemble.parameters()]
        model.train_step(PairBatch(f0[i], m[i], f1[i], m[i], torch.tensor(y)[i]))
        steps.append([p.detach() - b for p, b in zip(model.ensemble.parameters(), before)])
    for plain, rescaled in zip(*steps):
        torch.testing.assert_close(rescaled, plain, rtol=2e-3, atol=2e-6)


def test_the_input_scaling_is_saved_and_a_file_without_it_loads_unscaled(tmp_path):
    model = RewardModel(2, 1, n_members=2, hidden_sizes=(8,), seed=0)
    model.scale_inputs(torch.randn(4, 5, 3) * 9.0, torch.ones(4, 5))
    model.save(tmp_path / "rm.pt")
    loaded = RewardModel.load(tmp_path / "rm.pt")
    torch.testing.assert_close(loaded.ensemble.input_scale, model.ensemble.input_scale)
    torch.testing.assert_close(loaded.ensemble.input_shift, model.ensemble.input_shift)
    state = model.state()
    for key in ("input_shift", "input_scale"):
        del state["ensemble"][key]
    old = RewardModel.from_state(state)
    assert torch.equal(old.ensemble.input_shift, torch.zeros(3)) and torch.equal(old.ensemble.input_scale, torch.ones(3))
