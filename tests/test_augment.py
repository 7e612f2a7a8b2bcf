import math

import numpy as np
import pytest
import torch

from sb3_sequel.augment import PseudoLabeler, SynthesizedPool, TemporalCrop, steps_to_keep, synthesize, zeta_schedule
from sb3_sequel.reward_model import PairBatch, RewardModel
from sb3_sequel.trainer import PairTensors, RewardTrainer


def _ce(logit, y):
    p = 1 / (1 + math.exp(-logit))
    return -(y * math.log(p) + (1 - y) * math.log(1 - p))


def test_semi_supervised_loss_matches_hand_computation():
    """Eq. 4 on a one-member, one-layer ensemble with hand-set weights: L = CE(D_l) + λ CE(D_u)."""
    model = RewardModel(1, 0, n_members=1, hidden_sizes=(1,))
    lin_in, lin_out = model.ensemble.layers
    with torch.no_grad():
        lin_in.weight.fill_(1.0)
        lin_in.bias.zero_()
        lin_out.weight.fill_(1.0)
        lin_out.bias.zero_()

    # step reward r(x) = tanh(leaky_relu(x)); segments of length 2, all steps real
    def batch(x0, x1, y, w=None):
        f0 = torch.tensor(x0, dtype=torch.float32).view(1, -1, 2, 1)
        f1 = torch.tensor(x1, dtype=torch.float32).view(1, -1, 2, 1)
        ones = torch.ones(1, f0.shape[1], 2)
        return PairBatch(
            f0,
            ones,
            f1,
            ones.clone(),
            torch.tensor([y], dtype=torch.float32),
            None if w is None else torch.tensor([w], dtype=torch.float32),
        )

    r = lambda x: math.tanh(x if x > 0 else 0.01 * x)  # noqa: E731
    lab = batch([[0.5, 0.2]], [[0.1, -0.3]], [1.0])
    unl = batch(
        [[0.3, 0.3], [1.0, 0.0], [0.2, 0.1], [-0.5, 0.4]],
        [[0.0, 0.0], [0.5, 0.5], [0.9, 0.9], [0.1, 0.1]],
        [0.0, 1.0, 1.0, 0.0],
        [1.0, 0.0, 1.0, 1.0],
    )
    lambda_u = 0.7
    ret = lambda seg: sum(r(v) for v in seg)  # noqa: E731
    expected_l = _ce(ret([0.1, -0.3]) - ret([0.5, 0.2]), 1.0)
    u0 = [[0.3, 0.3], [1.0, 0.0], [0.2, 0.1], [-0.5, 0.4]]
    u1 = [[0.0, 0.0], [0.5, 0.5], [0.9, 0.9], [0.1, 0.1]]
    yu, wu = [0.0, 1.0, 1.0, 0.0], [1.0, 0.0, 1.0, 1.0]
    expected_u = sum(w * _ce(ret(b) - ret(a), y) for a, b, y, w in zip(u0, u1, yu, wu)) / 4  # averaged over all 4
    info = model.train_step(lab, unl, lambda_u)
    assert info["loss_labeled"] == pytest.approx(expected_l, rel=1e-5)
    assert info["loss_unlabeled"] == pytest.approx(expected_u, rel=1e-5)
    assert info["loss"] == pytest.approx(expected_l + lambda_u * expected_u, rel=1e-5)


class _CountingSource:
    name = "counting"

    def __init__(self, pairs):
        self.pairs, self.requested = pairs, []

    def batch(self, model, batch_size):
        self.requested.append(batch_size)
        return self.pairs.gather(model.member_indices(len(self.pairs), batch_size))

    def stats(self):
        return {}


def test_trainer_draws_mu_times_larger_unlabeled_batches():
    rng = np.random.default_rng(0)
    f = rng.normal(size=(40, 6, 3)).astype(np.float32)
    m = np.ones((40, 6), np.float32)
    pairs = PairTensors.from_numpy(f[:20], m[:20], f[20:], m[20:], (rng.random(20) > 0.5).astype(np.float32))
    model = RewardModel(2, 1, n_members=2, hidden_sizes=(8,), batch_size=16)
    source = _CountingSource(pairs)
    trainer = RewardTrainer(model, segment_length=6, mu=3, max_steps=4, min_steps=4, epochs=1, target_accuracy=2.0)
    out = trainer.train(pairs, [source])
    assert out["reward_steps"] == 4 and source.requested == [48] * 4
    assert "loss_unlabeled" in out


def test_pseudo_labels_keep_exactly_the_confident_pairs():
    """Pool where the model's confidence is known: the step reward is tanh(x) with x = segment constant."""
    model = RewardModel(1, 0, n_members=1, hidden_sizes=(1,))
    lin_in, lin_out = model.ensemble.layers
    with torch.no_grad():
        lin_in.weight.fill_(1.0), lin_in.bias.zero_(), lin_out.weight.fill_(1.0), lin_out.bias.zero_()
    x0 = torch.tensor([0.0, 0.0, 0.9, 0.1, 0.0, 0.6])
    x1 = torch.tensor([0.05, 1.0, 0.0, 0.1, 0.4, 0.0])
    length = 4
    f0, f1 = x0.view(-1, 1, 1).expand(-1, length, 1).clone(), x1.view(-1, 1, 1).expand(-1, length, 1).clone()
    ones = torch.ones(6, length)
    pool = PairTensors(f0, ones, f1, ones.clone(), torch.zeros(6))
    labeler = PseudoLabeler(pool, tau=0.8, segment_length=length, crop_window=0)
    batch = labeler.batch(model, 500)
    r = lambda v: math.tanh(v)  # noqa: E731
    p1 = torch.sigmoid(torch.tensor([length * (r(b) - r(a)) for a, b in zip(x0.tolist(), x1.tolist())]))
    for k in range(batch.f0.shape[1]):
        # which pool pair this batch entry is, read back from the features
        pair = next(i for i in range(6) if x0[i] == batch.f0[0, k, 0, 0] and x1[i] == batch.f1[0, k, 0, 0])
        confident = max(float(p1[pair]), 1 - float(p1[pair])) >= 0.8
        assert batch.weights[0, k].item() == float(confident)
        assert batch.labels[0, k].item() == float(p1[pair] > 0.5)
    kept = {i for i in range(6) if max(float(p1[i]), 1 - float(p1[i])) >= 0.8}
    assert kept == {1, 2, 4, 5}  # return differences ≥ 1.5 (p ≥ 0.82) are kept; ≤ 0.2 are not
    assert 0 < labeler.stats()["pseudo_label_acceptance"] < 1


def test_crop_shares_its_length_and_stays_inside_the_segment():
    l, w = 10, 3
    s = l + 2 * w
    n = 400
    f = torch.arange(s, dtype=torch.float32).view(1, 1, s, 1).expand(1, n, s, 1).clone()
    m = torch.ones(1, n, s)
    batch = PairBatch(f, m, f.clone(), m.clone(), torch.zeros(1, n))
    crop = TemporalCrop(l, w, torch.Generator().manual_seed(0))
    out = crop(batch)
    assert out.f0.shape == (1, n, l + w, 1)
    len0, len1 = out.v0.sum(-1), out.v1.sum(-1)
    assert torch.equal(len0, len1)
    assert len0.min() == l - w and len0.max() == l + w
    for k in range(n):
        n_valid = int(len0[0, k])
        t0 = out.f0[0, k, :n_valid, 0]
        t1 = out.f1[0, k, :n_valid, 0]
        # contiguous and inside [0, s)
        assert torch.all(torch.diff(t0) == 1) and torch.all(torch.diff(t1) == 1)
        assert t0.min() >= 0 and t0.max() <= s - 1 and t1.max() <= s - 1
    # independent offsets
    assert (out.f0[0, :, 0, 0] != out.f1[0, :, 0, 0]).float().mean() > 0.5


@pytest.mark.parametrize("w", [0, 10, 11])
def test_crop_window_outside_one_to_length_minus_one_is_refused(w):
    with pytest.raises(ValueError, match=rf"^crop_window must be in \[1, segment_length - 1\] = \[1, 9\], got {w}$"):
        TemporalCrop(10, w, torch.Generator())
    assert TemporalCrop(10, 1, torch.Generator()).stored_length == 12
    assert TemporalCrop(10, 9, torch.Generator()).stored_length == 28


def test_zeta_schedule_stays_below_one_half():
    z = zeta_schedule(0.025)
    assert z[0] == pytest.approx(0.025) and z.max() < 0.5 and len(z) == 19
    assert zeta_schedule(0.1).tolist() == pytest.approx([0.1, 0.2, 0.3, 0.4])
    with pytest.raises(ValueError, match="delta"):
        zeta_schedule(0.5)
    with pytest.raises(ValueError, match=r"delta must be in \(0, 0.5\), got 0.0"):
        zeta_schedule(0.0)
    assert zeta_schedule(0.3).tolist() == [0.3]  # one step: the next, 0.6, would pass one half


class _LineVAE:
    """z is 1-d; decode(z) puts z into every step's single feature, so decoded segments reveal their ζ."""

    def sample_latent(self, features, mask, generator=None):
        return torch.as_tensor(np.asarray(features)[:, :1, 0], dtype=torch.float32)

    def decode(self, z):
        z = torch.as_tensor(z, dtype=torch.float32)
        return z.view(-1, 1, 1).expand(-1, 3, 1).clone(), torch.ones(z.shape[0], 3)


class _KnownModel:
    """P[σ1 ≻ σ0] = 0.95 while the decoded σ0 is at ζ ≤ 0.1, then 0.6 — i.e. a known function of ζ."""

    def preference_probs(self, f0, m0, f1, m1):
        zeta = np.asarray(f0[:, 0, 0])  # z0 = 0, z1 = 1 → decoded σ0 sits at ζ
        p1 = np.where(zeta <= 0.1 + 1e-6, 0.95, 0.6)
        return p1[None, :]


class _ExactTauModel:
    """P[σ1 ≻ σ0] = 0.75 (exactly τ below) while the decoded σ0 is at ζ ≤ ``until``, then 0.5."""

    def __init__(self, until=0.1):
        self.until = until

    def preference_probs(self, f0, m0, f1, m1):
        zeta = np.asarray(f0[:, 0, 0])
        return np.where(zeta <= self.until + 1e-6, 0.75, 0.5).astype(np.float32)[None, :]


@pytest.mark.parametrize("block", [1, 4])
def test_a_confidence_of_exactly_tau_is_not_below_it(block):
    f0, f1 = np.zeros((1, 3, 1), np.float32), np.ones((1, 3, 1), np.float32)
    m = np.ones((1, 3), np.float32)
    y = np.array([1.0], np.float32)
    # confident (= τ) for ζ = 0.025 … 0.1, below at 0.125: the walk goes on through the τ steps and stops there
    pairs, stats = synthesize(_LineVAE(), _ExactTauModel(), f0, m, f1, m, y, tau=0.75, delta=0.025, block=block)
    np.testing.assert_allclose(pairs.f0[:, 0, 0].numpy(), [0.025, 0.05, 0.075, 0.1, 0.125], atol=1e-6)
    assert stats["synthesized_below_tau"] == pytest.approx(1 / 5)
    # at τ all the way: every ζ step is kept, also without the stopping pair (there is none), none below τ
    for keep in (True, False):
        pairs, stats = synthesize(_LineVAE(), _ExactTauModel(until=1.0), f0, m, f1, m, y, tau=0.75, delta=0.025,
                                  block=block, keep_stopping_pair=keep)  # fmt: skip
        assert len(pairs) == 19 and stats["synthesized_below_tau"] == 0.0, keep
    # nothing kept (y = 0 is below τ at once and its stopping pair is dropped): the share below τ is 0, not NaN
    none, stats = synthesize(_LineVAE(), _ExactTauModel(), f0, m, f1, m, np.array([0.0], np.float32), tau=0.75,
                             delta=0.025, block=block, keep_stopping_pair=False)  # fmt: skip
    assert len(none) == 0 and stats["synthesized_below_tau"] == 0.0 and stats["synthesized_per_query"] == 0.0


class _MarginLineVAE(_LineVAE):
    """As :class:`_LineVAE`, stored with a crop margin of 1 on each side of 3 judged steps: step t holds z + 10·t."""

    def decode(self, z):
        z = torch.as_tensor(z, dtype=torch.float32)
        return (z.view(-1, 1, 1) + 10.0 * torch.arange(5.0).view(1, 5, 1)).clone(), torch.ones(z.shape[0], 5)


class _WindowModel(_KnownModel):
    """:class:`_KnownModel` on the judged window of :class:`_MarginLineVAE`'s segments (its first step holds ζ + 10)."""

    def __init__(self):
        self.lengths = []

    def preference_probs(self, f0, m0, f1, m1):
        self.lengths.append((f0.shape[1], m0.shape[1], f1.shape[1], m1.shape[1]))
        return super().preference_probs(f0 - 10.0, m0, f1 - 10.0, m1)


def test_the_judge_sees_the_judged_window_of_segments_stored_with_a_crop_margin():
    # stored l + 2w = 5 steps, judged the central l = 3 (w = 1): the judge sums over those, as training does
    f0, f1, m = np.zeros((1, 5, 1), np.float32), np.ones((1, 5, 1), np.float32), np.ones((1, 5), np.float32)
    judge = _WindowModel()
    pairs, stats = synthesize(_MarginLineVAE(), judge, f0, m, f1, m, [1.0], tau=0.9, delta=0.025, judged=(1, 3))
    assert set(judge.lengths) == {(3, 3, 3, 3)}
    assert stats["synthesized_pairs"] == 5  # as _KnownModel on the whole of unmargined segments: ζ = 0.025 … 0.125
    assert tuple(pairs.f0.shape) == (5, 5, 1) and tuple(pairs.m0.shape) == (5, 5)  # stored whole, to be cropped
    np.testing.assert_allclose(pairs.f0[:, 0, 0].numpy(), [0.025, 0.05, 0.075, 0.1, 0.125], atol=1e-6)
    # judged on all 5 steps (the margin's first step holds ζ, not ζ + 10), the walk would never stop
    judge = _WindowModel()
    whole, _ = synthesize(_MarginLineVAE(), judge, f0, m, f1, m, [1.0], tau=0.9, delta=0.025)
    assert set(judge.lengths) == {(5, 5, 5, 5)} and len(whole) == 19


def test_interpolation_stores_pairs_up_to_the_first_below_tau_in_the_labels_direction():
    f0 = np.zeros((3, 3, 1), np.float32)
    f1 = np.ones((3, 3, 1), np.float32)
    m = np.ones((3, 3), np.float32)
    labels = np.array([1.0, 0.0, 0.5], np.float32)
    pairs, stats = synthesize(_LineVAE(), _KnownModel(), f0, m, f1, m, labels, tau=0.9, delta=0.025)
    zeta0 = pairs.f0[:, 0, 0].numpy()
    out_labels = pairs.labels.numpy()
    # y = 1: confidence P[σ1 ≻ σ0] = 0.95 for ζ = 0.025 … 0.1 (4 steps), first below τ at ζ = 0.125 → 5 pairs
    # y = 0: confidence 1 − 0.95 = 0.05 < τ already at ζ = 0.025 → 1 pair (read literally, y = 1 would stop at once)
    # y = 0.5: not interpolated
    np.testing.assert_allclose(zeta0[out_labels == 1.0], [0.025, 0.05, 0.075, 0.1, 0.125], atol=1e-6)
    np.testing.assert_allclose(zeta0[out_labels == 0.0], [0.025], atol=1e-6)
    assert set(out_labels.tolist()) == {0.0, 1.0} and len(out_labels) == 6
    np.testing.assert_allclose(pairs.f1[:, 0, 0].numpy(), 1 - zeta0, atol=1e-6)  # Eq. 7 mirrors Eq. 6
    assert zeta0.max() < 0.5
    assert stats["synthesized_pairs"] == 6 and stats["synthesized_per_query"] == 3.0
    # each stored pair's confidence in its label's direction: the stopping pair of each query is the one below τ
    _, again, confidence = synthesize(_LineVAE(), _KnownModel(), f0, m, f1, m, labels, tau=0.9, delta=0.025,
                                      return_confidence=True)  # fmt: skip
    order = np.argsort(zeta0 + 10 * (out_labels == 0.0))
    np.testing.assert_allclose(confidence[order], [0.95, 0.95, 0.95, 0.95, 0.6, 0.05], atol=1e-6)
    assert again["synthesized_below_tau"] == pytest.approx(2 / 6)
    # without the stopping pairs: y = 1 keeps its 4 confident steps, y = 0 none
    confident, stats = synthesize(_LineVAE(), _KnownModel(), f0, m, f1, m, labels, tau=0.9, delta=0.025,
                                  keep_stopping_pair=False)  # fmt: skip
    np.testing.assert_allclose(confident.f0[:, 0, 0].numpy(), [0.025, 0.05, 0.075, 0.1], atol=1e-6)
    assert (confident.labels.numpy() == 1.0).all()
    assert stats["synthesized_per_query"] == 2.0 and stats["synthesized_below_tau"] == 0.0
    assert stats["zeta_reached"] == pytest.approx((0.1 + 0.0) / 2)


def test_only_equal_preferences_synthesize_nothing_with_the_shapes_of_the_input():
    f0, f1 = np.zeros((2, 3, 4), np.float32), np.ones((2, 3, 4), np.float32)
    m = np.ones((2, 3), np.float32)
    pairs, stats, confidence = synthesize(_LineVAE(), _KnownModel(), f0, m, f1, m, [0.5, 0.5], tau=0.9, delta=0.025,
                                          return_confidence=True)  # fmt: skip
    assert len(pairs) == 0 and len(confidence) == 0
    assert [tuple(t.shape) for t in (pairs.f0, pairs.m0, pairs.f1, pairs.m1, pairs.labels)] == [
        (0, 3, 4), (0, 3), (0, 3, 4), (0, 3), (0,)
    ]  # fmt: skip
    assert stats == {"synthesized_pairs": 0.0, "synthesized_per_query": 0.0, "zeta_reached": 0.0}
    two = synthesize(_LineVAE(), _KnownModel(), f0, m, f1, m, [0.5, 0.5], tau=0.9, delta=0.025)
    assert len(two) == 2 and len(two[0]) == 0  # no confidence unless asked for


def test_the_block_and_chunk_sizes_change_only_how_the_steps_are_batched():
    f0, f1 = np.zeros((3, 3, 1), np.float32), np.ones((3, 3, 1), np.float32)
    m = np.ones((3, 3), np.float32)
    labels = np.array([1.0, 0.0, 1.0], np.float32)
    ref, _ = synthesize(_LineVAE(), _KnownModel(), f0, m, f1, m, labels, tau=0.9, delta=0.025)
    for block, chunk in ((1, 1), (3, 2), (19, 4096)):
        other, _ = synthesize(_LineVAE(), _KnownModel(), f0, m, f1, m, labels, tau=0.9, delta=0.025, block=block,
                              chunk=chunk)  # fmt: skip
        key = lambda p: sorted(zip(p.labels.tolist(), p.f0[:, 0, 0].tolist()))  # noqa: E731
        assert key(other) == key(ref), (block, chunk)


def test_interpolation_never_reaches_one_half_when_always_confident():
    conf = np.full((2, 19), 0.99)
    assert steps_to_keep(conf, 0.9).tolist() == [19, 19]
    # per query: one that drops below τ at its third step, one that never does; exactly τ is not below it
    mixed = np.array([[0.99, 0.95, 0.5, 0.2], [0.99, 0.99, 0.99, 0.99], [0.9, 0.9, 0.89, 0.9]])
    assert steps_to_keep(mixed, 0.9).tolist() == [3, 4, 3]
    assert 19 * 0.025 < 0.5


def test_synthesized_pool_is_a_bounded_fifo():
    pool = SynthesizedPool(capacity=5)
    for k in range(3):
        f = torch.full((2, 3, 1), float(k))
        pool.add(PairTensors(f, torch.ones(2, 3), f.clone(), torch.ones(2, 3), torch.ones(2)))
    assert len(pool) == 5
    assert pool.pairs.f0[:, 0, 0].tolist() == [0.0, 1.0, 1.0, 2.0, 2.0]
    # every tensor is cut the same way (f1 was built as a copy of f0)
    for name in ("f1", "m0", "m1", "labels"):
        assert getattr(pool.pairs, name).shape[0] == 5, name
    assert pool.pairs.f1[:, 0, 0].tolist() == [0.0, 1.0, 1.0, 2.0, 2.0]
    # one pair at a time: into an empty pool, then beside a single one; an empty batch changes nothing
    single = SynthesizedPool(capacity=5)
    for k in (7.0, 8.0):
        f = torch.full((1, 3, 1), k)
        single.add(PairTensors(f, torch.ones(1, 3), f + 1, torch.ones(1, 3), torch.zeros(1)))
        assert single.pairs.f0[:, 0, 0].tolist() == [7.0, 8.0][: int(k) - 6]
    single.add(PairTensors(torch.zeros(0, 3, 1), torch.ones(0, 3), torch.zeros(0, 3, 1), torch.ones(0, 3), torch.zeros(0)))
    assert single.pairs.f1[:, 0, 0].tolist() == [8.0, 9.0]
    # a pool of one pair still gives batches (of that pair)
    from sb3_sequel import RewardModel

    one = SynthesizedPool(capacity=5)
    f = torch.full((1, 3, 1), 4.0)
    one.add(PairTensors(f, torch.ones(1, 3), f + 1, torch.ones(1, 3), torch.ones(1)))
    batch = one.batch(RewardModel(1, 0, hidden_sizes=[4], seed=0), 6)
    assert tuple(batch.f0.shape) == (3, 6, 3, 1) and (batch.f0 == 4.0).all() and (batch.f1 == 5.0).all()
    assert SynthesizedPool(capacity=5).batch(RewardModel(1, 0, hidden_sizes=[4], seed=0), 6) is None


@pytest.mark.parametrize("augmentation", ["surf", "sequel"])
def test_surf_and_sequel_train_on_a_known_reward_and_report_heldout_accuracy(augmentation, monkeypatch):
    """Pendulum's true reward is a known function of (s, a); both methods must learn it from 120 labels."""
    import gymnasium as gym
    from stable_baselines3 import PPO

    import sb3_sequel.augment.pseudo_label as pseudo_label
    from sb3_sequel import PreferenceCallback, PreferenceRewardWrapper
    from sb3_sequel.selection import random_pairs

    drawn = []  # per PseudoLabeler (SURF makes one per session): P[σ1 ≻ σ0] of every unlabeled batch it labeled
    init, labels_of = pseudo_label.PseudoLabeler.__init__, pseudo_label.pseudo_labels
    monkeypatch.setattr(pseudo_label.PseudoLabeler, "__init__", lambda self, *a, **k: drawn.append([]) or init(self, *a, **k))
    monkeypatch.setattr(pseudo_label, "pseudo_labels", lambda p, tau: drawn[-1].append(p.clone()) or labels_of(p, tau))
    env = PreferenceRewardWrapper(gym.make("Pendulum-v1"))
    model = PPO("MlpPolicy", env, n_steps=512, batch_size=64, seed=0, policy_kwargs=dict(net_arch=[16]))
    cb = PreferenceCallback(
        "oracle",
        max_feedback=120,
        queries_per_session=30,
        feedback_freq=1000,
        segment_length=25,
        hidden_sizes=[32, 32],
        eval_queries=300,
        min_segments=10,
        save_path=None,
        seed=0,
        verbose=0,
        augmentation=augmentation,
        mu=2,
        max_reward_steps=40,
        background_worker="thread",  # the patched labeler records here, not in a worker process's copy
    )
    model.learn(4096, callback=cb)
    accuracies = [h["eval_accuracy"] for h in cb.history if "eval_accuracy" in h]
    assert len(accuracies) == 3  # measured at the start of sessions 2-4 on fresh, never-trained-on segments
    # Their values are not a learning test: 300 pairs of the last 1000 steps' segments, judged while the policy moves.
    # Over seeds 0-4 the last one spans 0.38-0.85 (SURF), 0.45-0.85 (SEQUEL) and 0.35-0.84 without augmentation.
    # What the final model learned, on 5000 pairs of all the run's segments judged by Pendulum's own reward (the 120
    # labeled pairs are 2% of them): seeds 0-4 give 0.81-0.91 (SURF), 0.80-0.92 (SEQUEL), 0.79-0.91 (none), mean 0.85
    # and std 0.046 over the 15 runs; chance is 0.5 and 0.7 lies 3.3 std below the mean. Neither augmentation beats
    # none by more than that noise on this budget, so no ordering is asserted.
    segments = cb.buffer.get(cb.buffer.indices()).window(cb.crop_window, cb.segment_length)
    i, j = random_pairs(len(segments), 5000, np.random.default_rng(1))
    r0, r1 = segments.rewards[i].sum(1, dtype=np.float64), segments.rewards[j].sum(1, dtype=np.float64)
    true_labels = np.where(r1 > r0, 1.0, np.where(r0 > r1, 0.0, 0.5))
    learned = cb.reward_model.accuracy(segments[i], segments[j], true_labels)
    assert learned > 0.7, learned
    last = cb.history[-1]
    if augmentation == "surf":
        # the acceptance is the share of drawn pairs the model was τ-confident about during the last session
        p = torch.cat([batch.flatten() for batch in drawn[-1]])
        assert len(drawn) == 4 and len(drawn[-1]) == last["reward_steps"] and cb.tau == 0.99
        assert last["pseudo_label_acceptance"] == pytest.approx(float((torch.maximum(p, 1 - p) >= 0.99).double().mean()))
        assert 0.0 < last["pseudo_label_acceptance"] < 0.5  # seeds 0-4: 0.03-0.26
        assert last["unlabeled_pool_size"] == 300
        assert cb.use_temporal_crop and cb.dataset.segments(0).length == 25 + 2 * 5
    else:
        assert last["D_u_size"] > 0 and 0.025 <= last["zeta_reached"] < 0.5 and last["synthesized_per_query"] >= 1


def _half_cheetah_segments(n=300, length=20, seed=0):
    import gymnasium as gym

    env = gym.make("HalfCheetah-v5")
    env.action_space.seed(seed)
    obs, _ = env.reset(seed=seed)
    rows, rewards = [], []
    for _ in range(n * length):
        action = env.action_space.sample()
        next_obs, r, terminated, truncated, _ = env.step(action)
        rows.append(np.concatenate([obs, action]))
        rewards.append(r)
        obs = env.reset()[0] if terminated or truncated else next_obs
    return np.asarray(rows, np.float32).reshape(n, length, -1), np.asarray(rewards, np.float32).reshape(n, length)


def test_a_real_vae_and_a_model_that_fitted_the_labels_walk_more_than_one_zeta_step():
    """With a real VAE on real segments: the model that has fitted a query's label is confident along the line
    between its segments, so synthesis stores several ζ steps; an untrained model (p ≈ 0.5) stops at the first."""
    from sb3_sequel.vae import SegmentVAE

    features, rewards = _half_cheetah_segments()
    mask = np.ones(features.shape[:2], np.float32)
    vae = SegmentVAE(features.shape[-1], features.shape[1], seed=0)
    vae.fit(features, mask, epochs=1000, max_steps=300)
    rng = np.random.default_rng(0)
    i, j = rng.integers(0, len(features), 200), rng.integers(0, len(features), 200)
    labels = (rewards[j].sum(1) > rewards[i].sum(1)).astype(np.float32)
    untrained = RewardModel(17, 6, hidden_sizes=[64, 64], seed=0)
    trained = RewardModel(17, 6, hidden_sizes=[64, 64], seed=0)
    pairs = PairTensors.from_numpy(features[i], mask[i], features[j], mask[j], labels)
    RewardTrainer(trained, segment_length=20, epochs=200, max_steps=400, target_accuracy=1.01).train(pairs, [])
    args = (features[i], mask[i], features[j], mask[j], labels, 0.9, 0.025)
    _, before = synthesize(vae, untrained, *args, generator=torch.Generator().manual_seed(0))
    _, after = synthesize(vae, trained, *args, generator=torch.Generator().manual_seed(0))
    assert before["synthesized_per_query"] == 1.0 and before["zeta_reached"] == pytest.approx(0.025)
    assert after["synthesized_per_query"] >= 2.0 and after["zeta_reached"] >= 0.05
    # the stored pairs are the interpolations themselves: with τ = 0 every ζ step of one query is kept, in ζ order, and
    # the decoded segments approach each other as ζ → 0.5 (Eq. 6-7); none of them is the labeled pair again
    for q in range(3):
        sl = slice(q, q + 1)
        walked, stats = synthesize(vae, trained, features[i][sl], mask[i][sl], features[j][sl], mask[j][sl],
                                   labels[sl], 0.0, 0.025, generator=torch.Generator().manual_seed(0))  # fmt: skip
        assert len(walked) == 19 and stats["zeta_reached"] == pytest.approx(0.475)
        assert (walked.labels.numpy() == labels[q]).all()
        gap = (walked.f0 - walked.f1).pow(2).mean(dim=(1, 2)).numpy()
        assert gap[-1] < 0.1 * gap[0], gap
        assert (np.diff(gap[::3]) < 0).all(), gap


def test_crops_are_drawn_from_their_own_generator_over_every_length_and_offset():
    l, w = 10, 3
    s = l + 2 * w
    shape = (2, 4000)
    torch.manual_seed(123)
    before = torch.get_rng_state()
    a = TemporalCrop(l, w, torch.Generator().manual_seed(7)).draw(shape)
    b = TemporalCrop(l, w, torch.Generator().manual_seed(7)).draw(shape)
    assert torch.equal(torch.get_rng_state(), before)  # the global torch RNG is not touched
    for x, y in zip(a, b):
        assert torch.equal(x, y)  # the same generator state, the same crops
    lengths, start0, start1 = a
    assert set(lengths.unique().tolist()) == set(range(l - w, l + w + 1))
    for start in (start0, start1):
        # every offset where the crop fits is drawn, and none where it does not
        assert (start + lengths <= s).all() and start.min() == 0
        assert ((start + lengths) == s).any()
        assert len(start[lengths == l - w].unique()) == s - (l - w) + 1


def test_a_crop_keeps_the_pair_weights_and_labels():
    l, w = 10, 3
    s = l + 2 * w
    f = torch.randn(1, 8, s, 2)
    m = torch.ones(1, 8, s)
    weights = torch.rand(1, 8)
    labels = torch.randint(0, 2, (1, 8)).float()
    out = TemporalCrop(l, w, torch.Generator().manual_seed(0))(PairBatch(f, m, f.clone(), m.clone(), labels, weights))
    assert torch.equal(out.weights, weights) and torch.equal(out.labels, labels)
    with pytest.raises(ValueError, match=r"^cropping needs segments stored with length 16, got 10$"):
        TemporalCrop(l, w, torch.Generator())(PairBatch(f[..., :10, :], m[..., :10], f[..., :10, :], m[..., :10], labels))


def test_a_crop_is_made_where_the_batch_is_with_the_draws_of_the_cpu_generator():
    # "meta" stands for an accelerator here: a tensor there cannot meet a CPU tensor in an elementwise op, as on a GPU
    l, w = 10, 3
    f, m = torch.randn(2, 4, l + 2 * w, 3), torch.ones(2, 4, l + 2 * w)
    labels = torch.ones(2, 4)
    on_cpu = TemporalCrop(l, w, torch.Generator().manual_seed(5))(PairBatch(f, m, f.clone(), m.clone(), labels))
    meta = PairBatch(*(t.to("meta") for t in (f, m, f, m, labels)))
    out = TemporalCrop(l, w, torch.Generator().manual_seed(5))(meta)
    assert {t.device.type for t in (out.f0, out.m0, out.f1, out.m1, out.v0, out.v1)} == {"meta"}
    assert out.f0.shape == on_cpu.f0.shape and out.v0.shape == on_cpu.v0.shape == (2, 4, l + w)


def test_stored_pairs_stay_on_the_cpu_and_each_drawn_batch_goes_to_the_models_device():
    pairs = PairTensors(torch.randn(6, 5, 3), torch.ones(6, 5), torch.randn(6, 5, 3), torch.ones(6, 5), torch.ones(6))
    idx = torch.tensor([[0, 2], [5, 1]])
    batch = pairs.gather(idx, "meta")
    assert {t.device.type for t in (batch.f0, batch.m0, batch.f1, batch.m1, batch.labels)} == {"meta"}
    assert batch.f0.shape == (2, 2, 5, 3) and pairs.f0.device.type == "cpu"
    same = pairs.gather(idx)  # no device: where the pairs are, the same values as before
    assert torch.equal(same.f0, pairs.f0[idx]) and torch.equal(same.labels, pairs.labels[idx])


def test_a_pseudo_label_is_kept_at_confidence_exactly_tau():
    from sb3_sequel.augment.pseudo_label import pseudo_labels

    p = torch.tensor([0.75, 0.25, 0.74, 0.5, 0.9])
    labels, weights = pseudo_labels(p, 0.75)
    assert labels.tolist() == [1.0, 0.0, 1.0, 0.0, 1.0]
    assert weights.tolist() == [1.0, 1.0, 0.0, 0.0, 1.0]


def test_a_synthesized_pool_state_round_trips_its_capacity_and_every_tensor():
    g = torch.Generator().manual_seed(0)
    pairs = PairTensors(torch.randn(5, 4, 3, generator=g), torch.rand(5, 4, generator=g), torch.randn(5, 4, 3, generator=g),
                        torch.rand(5, 4, generator=g), torch.rand(5, generator=g))  # fmt: skip
    pool = SynthesizedPool(capacity=7)
    pool.add(pairs)
    back = SynthesizedPool(capacity=100)
    back.load_state(pool.state())
    assert back.capacity == 7 and len(back) == 5
    for name in ("f0", "m0", "f1", "m1", "labels"):
        assert torch.equal(getattr(back.pairs, name), getattr(pool.pairs, name)), name
    empty = SynthesizedPool(capacity=3)
    back.load_state(empty.state())
    assert back.pairs is None and len(back) == 0 and back.capacity == 3


def test_pseudo_label_agreement_counts_only_accepted_pairs_with_a_true_label():
    """Pairs of two identical segments: every member predicts p = 0.5 exactly, so ŷ = 0 and the pair is accepted
    at τ = 0.5 and rejected at any τ above."""
    model = RewardModel(2, 1, n_members=2, hidden_sizes=(8,), seed=0)
    f = torch.randn(6, 4, 3, generator=torch.Generator().manual_seed(0))
    m = torch.ones(6, 4)
    pool = PairTensors(f, m, f.clone(), m.clone(), torch.zeros(6))

    def labeler(truth, tau=0.5):
        return PseudoLabeler(pool, tau, segment_length=4, crop_window=0, true_labels=truth)

    fresh = labeler(np.zeros(6))
    assert math.isnan(fresh.stats()["pseudo_label_agreement"]) and math.isnan(fresh.stats()["pseudo_label_acceptance"])
    agree = labeler(np.zeros(6))
    agree.batch(model, 4)
    assert agree.stats()["pseudo_label_agreement"] == 1.0 and agree.stats()["pseudo_label_acceptance"] == 1.0
    disagree = labeler(np.ones(6))
    disagree.batch(model, 4)
    assert disagree.stats()["pseudo_label_agreement"] == 0.0
    ties = labeler(np.full(6, np.nan))
    ties.batch(model, 4)
    assert math.isnan(ties.stats()["pseudo_label_agreement"])
    rejected = labeler(np.zeros(6), tau=0.9)
    batch = rejected.batch(model, 4)
    assert float(batch.weights.sum()) == 0.0 and math.isnan(rejected.stats()["pseudo_label_agreement"])
    assert rejected.stats()["pseudo_label_acceptance"] == 0.0
    one = PseudoLabeler(PairTensors(f[:1], m[:1], f[:1].clone(), m[:1], torch.zeros(1)), 0.5, 4, 0)
    assert one.batch(model, 3).labels.shape == (2, 3)  # a pool of one pair still gives every member a batch
