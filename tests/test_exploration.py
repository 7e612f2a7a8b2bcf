"""PEBBLE's unsupervised pre-training: the k-NN state-entropy estimate, its reward, and the callback's phase."""

import math

import gymnasium as gym
import numpy as np
import pytest
import torch
from stable_baselines3 import PPO, SAC
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from stable_baselines3.common.vec_env import DummyVecEnv

from sb3_sequel import PreferenceCallback, PreferenceRewardWrapper
from sb3_sequel.exploration import StateEntropyReward, end_pretraining, knn_distances, knn_entropy, reset_critic


def test_knn_distances_are_the_brute_force_ones_in_every_chunk():
    rng = np.random.default_rng(0)
    q, ref = rng.normal(size=(37, 3)), rng.normal(size=(50, 3))
    brute = np.sort(np.linalg.norm(q[:, None] - ref[None], axis=2), axis=1)
    for k in (1, 4):
        np.testing.assert_allclose(knn_distances(q, ref, k, chunk=8), brute[:, k - 1], rtol=1e-9, atol=1e-9)
    self_brute = np.sort(np.linalg.norm(ref[:, None] - ref[None], axis=2), axis=1)[:, 3]  # [:, 0] is the row itself
    np.testing.assert_allclose(knn_distances(ref, ref, 3, exclude_self=True), self_brute, rtol=1e-9, atol=1e-6)
    with pytest.raises(ValueError, match=r"^k=5 needs at least 6 reference states, got 5$"):
        knn_distances(q, ref[:5], 5, exclude_self=True)
    with pytest.raises(ValueError, match=r"^k must be"):
        knn_distances(q, ref, 0)


@pytest.mark.parametrize(
    ("draw", "entropy", "tolerance"),
    [
        (lambda rng: rng.normal(0.0, 0.5, size=(4000, 2)), 2 / 2 * math.log(2 * math.pi * math.e * 0.25), 0.05),
        (lambda rng: rng.normal(0.0, 2.0, size=(4000, 4)), 4 / 2 * math.log(2 * math.pi * math.e * 4.0), 0.12),
        # a bounded support biases the estimate upwards near its faces (+0.11 to +0.13 over seeds 0-2 here)
        (lambda rng: rng.uniform(0.0, 2.0, size=(4000, 3)), 3 * math.log(2.0), 0.2),
    ],
    ids=["gaussian-2d", "gaussian-4d", "uniform-3d"],
)
def test_the_knn_entropy_estimate_matches_known_distributions(draw, entropy, tolerance):
    x = draw(np.random.default_rng(0))
    estimate = knn_entropy(x, k=5)
    assert estimate == pytest.approx(entropy, abs=tolerance)
    # scaling by 2 adds d log 2, exactly as it does to the true entropy
    assert knn_entropy(2.0 * x, k=5) == pytest.approx(estimate + x.shape[1] * math.log(2.0), abs=1e-9)


def test_the_state_entropy_reward_pays_rare_states_more_and_is_normalized():
    rng = np.random.default_rng(1)
    reward = StateEntropyReward(2, k=3, capacity=500)
    assert reward(np.zeros((2, 2))).tolist() == [0.0, 0.0]  # fewer than k states remembered
    for _ in range(100):
        reward(rng.normal(0.0, 0.1, size=(4, 2)))
    inside, outside = reward(np.array([[0.0, 0.0], [3.0, 3.0]]))
    assert outside > 10 * inside
    assert reward.paid == 2 + 400 + 2 and reward.size == 404
    for _ in range(100):
        reward(rng.normal(0.0, 0.1, size=(4, 2)))
    assert reward.size == 500 and reward.pos == 804 % 500  # the memory keeps only the last 500 states
    # PEBBLE's Eq. 3 reward, log(1 + d_k), over the running std of what was paid: recomputed here by hand
    plain, history = StateEntropyReward(2, k=3, capacity=500), []
    memory = rng.normal(0.0, 1.0, size=(3, 2))
    plain(memory)
    for _ in range(20):
        x = rng.normal(0.0, 1.0, size=(4, 2))
        values = np.log1p(np.sort(np.linalg.norm(x[:, None] - memory[None], axis=2), axis=1)[:, 2])
        history.extend(values.tolist())
        np.testing.assert_allclose(plain(x), values / np.std(history), rtol=1e-4)
        memory = np.concatenate([memory, x])
    assert plain.std == pytest.approx(np.std(history), rel=1e-6)


def test_the_last_step_of_an_episode_is_paid_for_the_state_it_reached_not_the_reset_one():
    class Spy(StateEntropyReward):
        def __call__(self, states):
            self.seen.append(np.array(states))
            return super().__call__(states)

    env = PreferenceRewardWrapper(DummyVecEnv([lambda: gym.make("CartPole-v1") for _ in range(2)]))
    env.seed(0)
    env.exploration = spy = Spy(4, k=3, capacity=500)
    spy.seen = []
    obs, ends = env.reset(), 0
    while ends < 3:
        obs, _, dones, infos = env.step(np.array([1, 1]))  # always right: episodes end within a few dozen steps
        for i in np.flatnonzero(dones):
            ends += 1
            terminal = infos[i]["terminal_observation"]
            np.testing.assert_array_equal(spy.seen[-1][i], terminal)  # the pole fell there
            assert not np.array_equal(spy.seen[-1][i], obs[i])  # not the next episode's first state
        for i in np.flatnonzero(~dones):
            np.testing.assert_array_equal(spy.seen[-1][i], obs[i])


def test_reset_critic_reinitializes_the_critic_and_its_target_but_not_the_actor():
    env = DummyVecEnv([lambda: gym.make("Pendulum-v1")])
    model = SAC("MlpPolicy", env, learning_starts=50, batch_size=32, seed=0, policy_kwargs=dict(net_arch=[16]))
    model.learn(120)
    before = {k: v.clone() for k, v in model.policy.critic.state_dict().items()}
    actor = {k: v.clone() for k, v in model.policy.actor.state_dict().items()}
    assert len(model.policy.critic.optimizer.state) > 0
    assert reset_critic(model)
    after = model.policy.critic.state_dict()
    assert all(not torch.equal(before[k], after[k]) for k in before if k.endswith("weight"))
    assert all(torch.equal(v, model.policy.critic_target.state_dict()[k]) for k, v in after.items())
    assert all(torch.equal(v, model.policy.actor.state_dict()[k]) for k, v in actor.items())
    assert len(model.policy.critic.optimizer.state) == 0
    assert not reset_critic(PPO("MlpPolicy", env, n_steps=64, batch_size=64))


class _Extractor(BaseFeaturesExtractor):
    """A features extractor with weights of its own (SB3's flat one has none)."""

    def __init__(self, space):
        super().__init__(space, 8)
        self.net = torch.nn.Sequential(torch.nn.Linear(space.shape[0], 8), torch.nn.ReLU())

    def forward(self, x):
        return self.net(x)


def test_reset_critic_keeps_a_features_extractor_it_shares_with_the_actor():
    env = DummyVecEnv([lambda: gym.make("Pendulum-v1")])
    kwargs = dict(net_arch=[16], features_extractor_class=_Extractor, share_features_extractor=True)
    model = SAC("MlpPolicy", env, learning_starts=0, batch_size=8, seed=0, policy_kwargs=kwargs)
    model.learn(30)
    assert model.policy.critic.features_extractor is model.policy.actor.features_extractor
    actor = {k: v.clone() for k, v in model.policy.actor.state_dict().items()}
    q_net = {k: v.clone() for k, v in model.policy.critic.q_networks[0].state_dict().items()}
    assert reset_critic(model)
    assert all(torch.equal(v, model.policy.actor.state_dict()[k]) for k, v in actor.items())  # before: the extractor
    after = model.policy.critic.q_networks[0].state_dict()
    assert all(not torch.equal(q_net[k], after[k]) for k in q_net if k.endswith("weight"))


def test_reset_critic_restores_every_initialized_gpus_random_stream(monkeypatch):
    forked = []
    real = torch.random.fork_rng

    def recording(devices=None, **kwargs):
        forked.append(list(devices))
        return real(devices=[], **kwargs)  # no GPU here: record what would be kept, fork the CPU's

    monkeypatch.setattr(torch.cuda, "is_initialized", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 2)
    monkeypatch.setattr(torch.random, "fork_rng", recording)
    model = SAC("MlpPolicy", DummyVecEnv([lambda: gym.make("Pendulum-v1")]), seed=0, policy_kwargs=dict(net_arch=[8]))
    assert reset_critic(model)
    assert forked == [[0, 1]]  # before: [] for a critic on the CPU (manual_seed reseeds both GPUs all the same)


def _coverage(obs, bins=20):
    lo, hi = np.array([-1.2, -0.07]), np.array([0.6, 0.07])
    return len({tuple(c) for c in np.floor((obs - lo) / (hi - lo) * bins).clip(0, bins - 1).astype(int)})


def test_pretraining_explores_more_states_than_a_random_policy_before_the_first_session():
    """MountainCarContinuous: a random policy stays near the valley; the state-entropy phase swings the car up."""
    env = gym.make("MountainCarContinuous-v0")
    env.reset(seed=0)
    rng, seen = np.random.default_rng(0), []
    for _ in range(12_000):
        obs, _, terminated, truncated, _ = env.step(rng.uniform(-1, 1, 1).astype(np.float32))
        seen.append(obs)
        if terminated or truncated:
            env.reset()
    random_coverage = _coverage(np.array(seen[-4000:]))
    venv = PreferenceRewardWrapper(make_vec_env("MountainCarContinuous-v0", n_envs=4, seed=0))
    model = PPO("MlpPolicy", venv, n_steps=256, batch_size=256, learning_rate=1e-3, seed=0)
    cb = PreferenceCallback(pretrain_steps=12_288, max_feedback=20, queries_per_session=10, feedback_freq=4096,
                            segment_length=25, hidden_sizes=[16], eval_queries=50, max_reward_steps=5,
                            buffer_capacity=1000, save_path=None, verbose=0)  # fmt: skip
    model.learn(13_312, callback=cb)
    assert cb.pretraining == {"pretrain_steps": 12_288.0, "pretrain_critic_reset": 0.0,
                              "pretrain_entropy_std": pytest.approx(cb.pretraining["pretrain_entropy_std"])}  # fmt: skip
    assert cb.pretraining["pretrain_entropy_std"] > 0 and venv.exploration is None
    assert [h["timesteps"] for h in cb.history] == [12_288.0]  # no session before the phase ended
    recent = cb.buffer.get(cb.buffer.indices(most_recent=160))  # the last 4,000 steps of the phase
    explored = _coverage(recent.obs[recent.mask])
    assert explored > 1.3 * random_coverage, (explored, random_coverage)


def test_an_off_policy_agent_s_critic_is_reset_and_its_buffer_relabelled_after_the_phase():
    venv = PreferenceRewardWrapper(DummyVecEnv([lambda: gym.make("Pendulum-v1")]))
    model = SAC("MlpPolicy", venv, learning_starts=100, batch_size=32, seed=0, policy_kwargs=dict(net_arch=[16]))
    cb = PreferenceCallback(pretrain_steps=400, max_feedback=10, queries_per_session=10, segment_length=20,
                            hidden_sizes=[8], min_segments=5, eval_queries=20, max_reward_steps=5, save_path=None,
                            verbose=0)  # fmt: skip
    model.learn(401, callback=cb)
    assert cb.pretraining is not None and cb.pretraining["pretrain_critic_reset"] == 1.0
    (session,) = cb.history
    assert session["timesteps"] == 400.0 and session["relabelled_transitions"] == 400.0
    rb = model.replay_buffer
    obs, actions = rb.observations[:400, 0], model.policy.unscale_action(rb.actions[:400, 0])
    np.testing.assert_allclose(rb.rewards[:400, 0], cb.reward_model.predict_reward(obs, actions), rtol=1e-5, atol=1e-6)


def test_pretraining_settings_are_checked():
    with pytest.raises(ValueError, match=r"^pretrain_steps must be"):
        PreferenceCallback(pretrain_steps=-1)
    with pytest.raises(ValueError, match=r"^pretrain_k must be"):
        PreferenceCallback(pretrain_k=0)
    with pytest.raises(ValueError, match=r"^pretrain_k must be in \[1, 9999\], got 10000$"):
        PreferenceCallback(pretrain_k=10_000)  # before: an error about a "capacity" no setting reaches, at setup
    with pytest.raises(ValueError, match=r"^end_pretraining needs a wrapper whose exploration reward is set$"):
        end_pretraining(PreferenceRewardWrapper("Pendulum-v1"), None)
