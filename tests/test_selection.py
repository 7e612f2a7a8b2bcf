import numpy as np
import pytest

from sb3_sequel.reward_model import RewardModel
from sb3_sequel.segments import Segments
from sb3_sequel.selection import pair_scores, random_pairs, select_queries


def _pool(n=200, length=5, seed=0):
    rng = np.random.default_rng(seed)
    obs = rng.normal(size=(n, length, 3)).astype(np.float32)
    return Segments(obs, rng.normal(size=(n, length, 1)).astype(np.float32), obs[..., 0], np.ones((n, length), bool))


def test_random_pairs_are_distinct():
    i, j = random_pairs(5, 1000, np.random.default_rng(0))
    assert (i != j).all() and i.max() < 5 and j.max() < 5


def test_disagreement_returns_the_pairs_with_the_largest_ensemble_std():
    pool = _pool()
    model = RewardModel(3, 1, n_members=4, hidden_sizes=(16,))
    model.n_updates = 1  # pretend it has been trained
    rng = np.random.default_rng(5)
    i0, i1 = select_queries(pool, 10, "disagreement", model, rng, oversample=10)
    # recompute what the candidates were with the same generator state
    c0, c1 = random_pairs(len(pool), 100, np.random.default_rng(5))
    f, m = pool.features(), pool.mask
    std = model.preference_probs(f[c0], m[c0], f[c1], m[c1]).std(0)
    top = np.argsort(-std)[:10]
    assert set(zip(i0.tolist(), i1.tolist())) == set(zip(c0[top].tolist(), c1[top].tolist()))
    chosen = model.preference_probs(f[i0], m[i0], f[i1], m[i1]).std(0)
    assert chosen.min() >= np.sort(std)[-10] - 1e-7


@pytest.mark.parametrize("method", ["disagreement", "entropy"])
def test_a_session_never_asks_one_pair_twice_while_the_pool_has_enough_distinct_ones(method):
    pool = _pool(n=40)  # 780 distinct pairs; 500 candidates drawn with replacement hold repeats (and swapped ones)
    model = RewardModel(3, 1, n_members=3, hidden_sizes=(16,), seed=1)
    model.n_updates = 1
    for seed in range(5):
        i0, i1 = select_queries(pool, 50, method, model, np.random.default_rng(seed), uniform_fraction=0.2)
        pairs = {tuple(sorted(p)) for p in zip(i0.tolist(), i1.tolist())}
        assert len(i0) == 50 and len(pairs) == 50, seed
    # the candidates the scores ranked, best first: the chosen ones are the best distinct ones
    i0, i1 = select_queries(pool, 40, method, model, np.random.default_rng(9))
    c0, c1 = random_pairs(40, 400, np.random.default_rng(9))
    f, m = pool.features(), pool.mask
    score = pair_scores(method, model.preference_probs(f[c0], m[c0], f[c1], m[c1]))
    seen, best = set(), []
    for k in np.argsort(-score, kind="stable"):
        key = (min(c0[k], c1[k]), max(c0[k], c1[k]))
        if key not in seen:
            seen.add(key)
            best.append((int(c0[k]), int(c1[k])))
    assert list(zip(i0.tolist(), i1.tolist())) == best[:40]
    # a pool of 3 segments has 3 distinct pairs: 5 queries repeat some, the distinct ones first
    i0, i1 = select_queries(_pool(n=3), 5, method, model, np.random.default_rng(0))
    assert len({tuple(sorted(p)) for p in zip(i0[:3].tolist(), i1[:3].tolist())}) == 3 and len(i0) == 5


def test_entropy_scores_peak_at_one_half():
    probs = np.array([[0.5, 0.9, 0.99], [0.5, 0.9, 0.99]])
    s = pair_scores("entropy", probs)
    assert s[0] > s[1] > s[2]


def test_uniform_fraction_mixes_in_uniform_queries():
    pool = _pool()
    model = RewardModel(3, 1, hidden_sizes=(16,))
    model.n_updates = 1
    i0, _ = select_queries(pool, 10, "disagreement", model, np.random.default_rng(0), uniform_fraction=0.3)
    u0, _ = random_pairs(len(pool), 3, np.random.default_rng(0))
    assert len(i0) == 10 and (i0[:3] == u0).all()


def test_unknown_method():
    with pytest.raises(ValueError, match="selection must be one of"):
        select_queries(_pool(), 3, "margin", None, np.random.default_rng(0))
