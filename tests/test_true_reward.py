"""The diagnostic true rewards of segment features, and the label agreement the callback logs with them."""

import gymnasium as gym
import numpy as np
import pytest
import torch
from stable_baselines3 import PPO
from stable_baselines3.common.vec_env import DummyVecEnv

from sb3_sequel import PreferenceCallback, PreferenceRewardWrapper, RewardModel
from sb3_sequel.augment.pseudo_label import PseudoLabeler
from sb3_sequel.trainer import PairTensors
from sb3_sequel.true_reward import TRUE_REWARDS, for_env, label_agreement, segment_returns

# measured on 3,000 random-policy steps (seed 0): 0.943, 0.937, 0.947, 0.969, 0.981
ORDER_AGREEMENT = {"HalfCheetah-v5": 0.92, "Hopper-v5": 0.92, "Walker2d-v5": 0.92, "Swimmer-v5": 0.95, "Reacher-v5": 0.96}


@pytest.mark.parametrize("env_id", list(TRUE_REWARDS))
def test_feature_reward_orders_real_segments_as_the_env_paid(env_id):
    reward, obs_dim = TRUE_REWARDS[env_id]
    env = gym.make(env_id)
    env.action_space.seed(0)
    obs, _ = env.reset(seed=0)
    features, paid = [], []
    for _ in range(3000):
        action = env.action_space.sample()
        next_obs, r, terminated, truncated, _ = env.step(action)
        features.append(np.concatenate([obs, action]))
        paid.append(r)
        obs = env.reset()[0] if terminated or truncated else next_obs
    features, paid = np.asarray(features), np.asarray(paid)
    assert obs_dim == env.observation_space.shape[0]
    n = len(paid) // 10
    true = paid[: n * 10].reshape(n, 10).sum(1)
    est = segment_returns(reward, features[: n * 10].reshape(n, 10, -1), np.ones((n, 10)), obs_dim)
    rng = np.random.default_rng(0)
    i, j = rng.integers(0, n, 2000), rng.integers(0, n, 2000)
    keep = true[i] != true[j]
    agreement = np.mean((true[i] > true[j])[keep] == (est[i] > est[j])[keep])
    assert agreement >= ORDER_AGREEMENT[env_id]


def test_for_env_needs_the_default_observation():
    assert for_env("HalfCheetah-v5", 17) is TRUE_REWARDS["HalfCheetah-v5"][0]
    assert for_env("HalfCheetah-v5", 18) is None  # e.g. with the x position included
    assert for_env("Pendulum-v1", 3) is None and for_env(None, 3) is None


def test_segment_returns_weight_steps_by_their_mask():
    features = np.zeros((1, 3, 17 + 6))
    features[0, :, 8] = [1.0, 2.0, 4.0]
    got = segment_returns(TRUE_REWARDS["HalfCheetah-v5"][0], features, np.array([[1.0, 0.5, 0.0]]), 17)
    np.testing.assert_allclose(got, [2.0])


def test_label_agreement_counts_decided_untied_pairs_only():
    labels = np.array([1.0, 0.0, 1.0, 0.5, 1.0])
    r0 = np.array([0.0, 0.0, 5.0, 0.0, 2.0])
    r1 = np.array([1.0, 1.0, 1.0, 9.0, 2.0])
    # pair 0 agrees, 1 and 2 disagree, 3 is "equal", 4 is a tie
    assert label_agreement(labels, r0, r1) == (pytest.approx(1 / 3), 3)
    assert np.isnan(label_agreement(labels[3:], r0[3:], r1[3:])[0])


def test_pseudo_label_agreement_compares_accepted_labels_with_the_truth():
    torch.manual_seed(0)
    model = RewardModel(2, 1, n_members=1, hidden_sizes=[8], seed=0)
    n = 64
    f0, f1 = torch.randn(n, 5, 3), torch.randn(n, 5, 3)
    ones = torch.ones(n, 5)
    pool = PairTensors(f0, ones, f1, ones, torch.zeros(n))
    with torch.no_grad():
        predicted = (torch.sigmoid(pool.gather(torch.arange(n).view(1, n)).logits(model.ensemble))[0] > 0.5).float()
    truth = predicted.numpy().copy()
    truth[:16] = 1 - truth[:16]  # a quarter of the model's labels are wrong
    truth[16:24] = np.nan  # ties: not judged
    labeler = PseudoLabeler(pool, tau=0.5, segment_length=5, crop_window=0, true_labels=truth)  # τ 0.5 accepts all
    for _ in range(20):
        labeler.batch(model, 256)
    stats = labeler.stats()
    assert stats["pseudo_label_acceptance"] == 1.0
    assert stats["pseudo_label_agreement"] == pytest.approx(40 / 56, abs=0.03)  # 16 of the 56 judged pairs wrong
    assert "pseudo_label_agreement" not in PseudoLabeler(pool, 0.5, 5, 0).stats()


def _half_cheetah_run(augmentation, true_reward="auto", **kwargs):
    env = PreferenceRewardWrapper(DummyVecEnv([lambda: gym.make("HalfCheetah-v5")]))
    model = PPO("MlpPolicy", env, n_steps=512, batch_size=64, seed=0, policy_kwargs=dict(net_arch=[16]))
    cb = PreferenceCallback(
        augmentation=augmentation, true_reward=true_reward, max_feedback=40, queries_per_session=20, feedback_freq=512,
        segment_length=20, hidden_sizes=(32,), eval_queries=0, min_segments=10, vae_max_steps=30, vae_epochs=3,
        vae_max_error=1e9, save_path=None, verbose=0, **kwargs,
    )  # fmt: skip
    model.learn(1024, callback=cb)
    return cb


def test_the_callback_logs_the_agreement_of_the_pairs_it_synthesized_this_session():
    cb = _half_cheetah_run("sequel", tau=0.55)
    first = cb.history[0]
    # after the first session D_u holds exactly that session's pairs: recompute their agreement
    pairs = cb.synthesized.pairs
    assert first["synthesized_pairs"] == first["D_u_size"] > 0
    n = int(first["synthesized_pairs"])
    r0 = cb.learner.window_returns(pairs.f0[:n], pairs.m0[:n])
    r1 = cb.learner.window_returns(pairs.f1[:n], pairs.m1[:n])
    assert first["synthesized_label_agreement"] == label_agreement(pairs.labels[:n].numpy(), r0, r1)[0]
    assert "synthesized_label_agreement" in cb.history[1]
    # split at τ: the confident pairs and the stopping pairs together are the whole (weighted by their counts)
    below = first["synthesized_below_tau"]
    assert 0 < below <= 1
    whole = (1 - below) * first.get("synthesized_label_agreement_confident", 0.0) + below * first[
        "synthesized_label_agreement_below_tau"
    ]
    assert whole == pytest.approx(first["synthesized_label_agreement"], abs=0.03)  # pairs with equal returns aside


def test_surf_logs_the_agreement_of_its_accepted_pseudo_labels():
    cb = _half_cheetah_run("surf")
    assert all("pseudo_label_agreement" in h and "pseudo_label_acceptance" in h for h in cb.history)
    with pytest.raises(ValueError, match=r"true_reward must be one of \['auto', 'HalfCheetah-v5'"):
        PreferenceCallback(true_reward="CartPole-v1")


@pytest.mark.parametrize("augmentation", ["surf", "sequel"])
def test_the_diagnostic_changes_nothing_the_learner_does(augmentation):
    """The full tier logs label agreement (true_reward="auto"): the runs must be those it would make without."""
    seen, blind = _half_cheetah_run(augmentation), _half_cheetah_run(augmentation, true_reward=None)
    key = "synthesized_label_agreement" if augmentation == "sequel" else "pseudo_label_agreement"
    assert key in seen.history[-1] and key not in blind.history[-1]
    a, b = seen.reward_model.state()["ensemble"], blind.reward_model.state()["ensemble"]
    assert seen.reward_model.n_updates == blind.reward_model.n_updates > 0
    assert all(torch.equal(a[k], b[k]) for k in a)
    same = "D_u_size" if augmentation == "sequel" else "pseudo_label_acceptance"
    assert [h[same] for h in seen.history] == [h[same] for h in blind.history]
