"""Relabelling an off-policy replay buffer: every stored row, from the observation and env action it was taken with."""

from types import SimpleNamespace

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from stable_baselines3 import PPO, SAC
from stable_baselines3.common.buffers import DictReplayBuffer
from stable_baselines3.common.vec_env import DummyVecEnv

from sb3_sequel import PreferenceRewardWrapper, RewardModel
from sb3_sequel.relabel import relabel_replay_buffer


def _model(wrapper):
    fl = wrapper.flattener
    return RewardModel(fl.obs_dim, fl.act_dim, n_members=2, hidden_sizes=(8,), seed=0, space_description=fl.describe())


def test_a_full_buffer_of_two_envs_is_relabelled_row_by_row_with_unscaled_actions():
    wrapper = PreferenceRewardWrapper(DummyVecEnv([lambda: gym.make("Pendulum-v1")] * 2))
    agent = SAC("MlpPolicy", wrapper, buffer_size=40, learning_starts=10, batch_size=8, seed=0,
                policy_kwargs=dict(net_arch=[8]))  # fmt: skip
    agent.learn(60)  # 2 envs x 30 steps: the 20 slots of each env (SB3 splits buffer_size) were filled and wrapped
    rb = agent.replay_buffer
    assert rb.full and (rb.buffer_size, rb.n_envs) == (20, 2) and rb.pos != 0
    model = _model(wrapper)
    assert relabel_replay_buffer(agent, wrapper, model) == 40
    obs = rb.observations.reshape(40, 3)
    actions = agent.policy.unscale_action(rb.actions.reshape(40, 1))  # Pendulum's torque is in [-2, 2]
    expected = model.predict_reward(obs, actions).reshape(20, 2)
    np.testing.assert_allclose(rb.rewards, expected, rtol=1e-5, atol=1e-6)
    assert not np.allclose(expected, model.predict_reward(obs, rb.actions.reshape(40, 1)).reshape(20, 2))


class _DictEnv(gym.Env):
    observation_space = spaces.Dict({"a": spaces.Box(-1, 1, (2,)), "b": spaces.Box(-1, 1, (3,))})
    action_space = spaces.Box(-1, 1, (1,))

    def reset(self, seed=None, options=None):
        return self.observation_space.sample(), {}

    def step(self, action):
        return self.observation_space.sample(), 0.0, False, False, {}


def test_dict_observations_are_flattened_as_the_wrapper_flattens_them():
    wrapper = PreferenceRewardWrapper(DummyVecEnv([_DictEnv]))
    rb = DictReplayBuffer(10, wrapper.observation_space, wrapper.action_space, n_envs=1)
    rng = np.random.default_rng(0)
    for _ in range(6):
        obs = {"a": rng.uniform(-1, 1, (1, 2)).astype(np.float32), "b": rng.uniform(-1, 1, (1, 3)).astype(np.float32)}
        rb.add(obs, obs, rng.uniform(-1, 1, (1, 1)).astype(np.float32), np.zeros(1), np.zeros(1), [{}])
    algorithm = SimpleNamespace(replay_buffer=rb, policy=SimpleNamespace(unscale_action=lambda a: a))
    model = _model(wrapper)
    assert relabel_replay_buffer(algorithm, wrapper, model) == 6
    flat = wrapper.flattener.flatten_obs({k: v[:6, 0] for k, v in rb.observations.items()}, 6)
    np.testing.assert_allclose(rb.rewards[:6, 0], model.predict_reward(flat, rb.actions[:6, 0]), rtol=1e-5, atol=1e-6)
    assert np.all(rb.rewards[6:] == 0)  # the empty slots stay as they were


def test_an_agent_without_a_replay_buffer_or_with_an_empty_one_is_left_alone():
    wrapper = PreferenceRewardWrapper(DummyVecEnv([lambda: gym.make("Pendulum-v1")]))
    model = _model(wrapper)
    assert relabel_replay_buffer(PPO("MlpPolicy", wrapper, n_steps=64, batch_size=64), wrapper, model) == 0
    sac = SAC("MlpPolicy", wrapper, buffer_size=20, policy_kwargs=dict(net_arch=[8]))
    assert relabel_replay_buffer(sac, wrapper, model) == 0 and np.all(sac.replay_buffer.rewards == 0)
