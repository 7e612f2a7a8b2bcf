import gymnasium as gym
import numpy as np
import pytest
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv, VecNormalize

from sb3_sequel import PreferenceRewardWrapper, RewardModel
from sb3_sequel.segments import SegmentBuffer, SegmentRecorder
from sb3_sequel.spaces import SpaceFlattener


def _model_for(wrapper, seed=0):
    fl = wrapper.flattener
    return RewardModel(fl.obs_dim, fl.act_dim, hidden_sizes=(16, 16), seed=seed, space_description=fl.describe())


def _rollout(env, steps, seed=0):
    env.seed(seed)
    env.action_space.seed(seed)
    obs = env.reset()
    out = []
    for _ in range(steps):
        actions = np.stack([env.action_space.sample() for _ in range(env.num_envs)])
        prev = obs
        obs, rewards, dones, infos = env.step(actions)
        out.append((prev, actions, rewards, dones, infos))
    return out


def test_rewards_equal_the_model_output_and_true_reward_is_in_info():
    base = make_vec_env("Pendulum-v1", n_envs=2, seed=0)
    wrapper = PreferenceRewardWrapper(base)
    model = _model_for(wrapper)
    wrapper.set_reward_model(model)
    for prev, actions, rewards, _, infos in _rollout(wrapper, 20):
        np.testing.assert_allclose(
            rewards, model.predict_reward(prev.astype(np.float32), actions.astype(np.float32)), rtol=1e-6
        )
        assert all("true_reward" in info for info in infos)
        assert all(info["true_reward"] <= 0 for info in infos)  # Pendulum's reward is a cost


def test_reward_is_zero_before_a_model_exists():
    wrapper = PreferenceRewardWrapper(gym.make("Pendulum-v1"))
    for _, _, rewards, _, _ in _rollout(wrapper, 5):
        np.testing.assert_array_equal(rewards, 0.0)


def test_monitor_below_reports_the_true_return():
    base = DummyVecEnv([lambda: Monitor(gym.make("CartPole-v1"))])
    wrapper = PreferenceRewardWrapper(base)
    wrapper.set_reward_model(_model_for(wrapper))
    true_sum, episodes = 0.0, []
    for _, _, _, dones, infos in _rollout(wrapper, 200):
        true_sum += infos[0]["true_reward"]
        if dones[0]:
            episodes.append((infos[0]["episode"]["r"], true_sum))
            true_sum = 0.0
    assert len(episodes) > 3
    for monitor_return, summed in episodes:
        assert monitor_return == pytest.approx(summed)
    assert list(wrapper.true_episode_returns) == pytest.approx([e[0] for e in episodes])


def test_a_plain_env_gets_a_monitor_once_and_a_vecnormalize_below_is_refused():
    from stable_baselines3 import PPO

    # a gym.Env or id: Monitor-wrapped as SB3 would (it no longer wraps what it gets as a VecEnv), not twice
    for given in ("CartPole-v1", gym.make("CartPole-v1"), Monitor(gym.make("CartPole-v1"))):
        wrapper = PreferenceRewardWrapper(given)
        env, monitors = wrapper.venv.envs[0], 0
        while isinstance(env, gym.Wrapper):
            monitors += isinstance(env, Monitor)
            env = env.env
        assert monitors == 1, given
    model = PPO("MlpPolicy", PreferenceRewardWrapper("CartPole-v1"), n_steps=256, batch_size=64, n_epochs=1, seed=0)
    model.learn(256)
    assert len(model.ep_info_buffer) > 0  # rollout/ep_rew_mean is logged
    assert [e["r"] for e in model.ep_info_buffer] == list(model.get_env().true_episode_returns)
    # VecNormalize below: normalized observations for the reward, and SAC would store the env's own reward
    with pytest.raises(ValueError, match=r"venv holds a VecNormalize: put the PreferenceRewardWrapper below it"):
        PreferenceRewardWrapper(VecNormalize(DummyVecEnv([lambda: gym.make("Pendulum-v1")])))


def test_discrete_actions_are_one_hot_and_recorded():
    wrapper = PreferenceRewardWrapper(gym.make("CartPole-v1"))
    assert wrapper.flattener.act_dim == 2
    buf = SegmentBuffer(100, 10, wrapper.flattener.obs_dim, wrapper.flattener.act_dim)
    wrapper.recorder = SegmentRecorder(1, buf)
    _rollout(wrapper, 100)
    segs = buf.all()
    assert len(segs) > 0
    real = segs.actions[segs.mask]
    np.testing.assert_array_equal(real.sum(-1), 1.0)


def test_dict_observations_are_flattened():
    pytest.importorskip("gymnasium_robotics")
    import gymnasium_robotics

    gym.register_envs(gymnasium_robotics)
    env = gym.make("FetchReach-v4")
    wrapper = PreferenceRewardWrapper(env)
    space = env.observation_space
    assert wrapper.flattener.obs_dim == sum(int(np.prod(s.shape)) for s in space.spaces.values())
    model = _model_for(wrapper)
    wrapper.set_reward_model(model)
    for prev, actions, rewards, _, _ in _rollout(wrapper, 5):
        flat = np.concatenate([prev[k].reshape(1, -1) for k in space.spaces], axis=1)  # sorted key order
        np.testing.assert_allclose(
            rewards, model.predict_reward(flat.astype(np.float32), actions.astype(np.float32)), rtol=1e-6
        )


def test_subproc_vec_env_and_vec_normalize_above():
    base = make_vec_env("Pendulum-v1", n_envs=2, seed=0, vec_env_cls=SubprocVecEnv)
    wrapper = PreferenceRewardWrapper(base)
    wrapper.set_reward_model(_model_for(wrapper))
    norm = VecNormalize(wrapper, norm_obs=True, norm_reward=True)
    buf = SegmentBuffer(100, 20, 3, 1)
    wrapper.recorder = SegmentRecorder(2, buf)
    obs = norm.reset()
    raw = []
    for _ in range(60):
        obs, rewards, dones, infos = norm.step(np.zeros((2, 1), np.float32))
        raw.append(norm.get_original_obs())
    norm.close()
    assert len(buf) == 6
    # the wrapper recorded raw (un-normalized) observations: cos/sin lie in [-1, 1], angular velocity in [-8, 8]
    segs = buf.all()
    assert np.abs(segs.obs[..., :2]).max() <= 1.0 + 1e-6
    assert not np.allclose(obs, raw[-1])


def test_save_load_round_trip(tmp_path):
    wrapper = PreferenceRewardWrapper(gym.make("Pendulum-v1"))
    wrapper.set_reward_model(_model_for(wrapper, seed=4))
    wrapper.save(tmp_path / "wrapper.pt")
    loaded = PreferenceRewardWrapper.load(tmp_path / "wrapper.pt", gym.make("Pendulum-v1"))
    obs, act = np.random.randn(3, 3).astype(np.float32), np.random.randn(3, 1).astype(np.float32)
    np.testing.assert_array_equal(wrapper.reward_model.predict_reward(obs, act), loaded.reward_model.predict_reward(obs, act))
    assert loaded.training is True
    with pytest.raises(ValueError, match="trained for observation/action spaces"):
        PreferenceRewardWrapper.load(tmp_path / "wrapper.pt", gym.make("CartPole-v1"))


def test_loading_a_reward_model_by_path(tmp_path):
    wrapper = PreferenceRewardWrapper(gym.make("Pendulum-v1"))
    model = _model_for(wrapper)
    model.save(tmp_path / "rm.pt")
    again = PreferenceRewardWrapper(gym.make("Pendulum-v1"), reward_model=str(tmp_path / "rm.pt"))
    assert again.reward_model is not None and again.reward_model.obs_dim == 3


class _NaNEnv(gym.Env):
    observation_space = gym.spaces.Box(-1, 1, (2,))
    action_space = gym.spaces.Box(-1, 1, (1,))

    def reset(self, seed=None, options=None):
        self.t = 0
        return np.zeros(2, np.float32), {}

    def step(self, action):
        self.t += 1
        obs = np.array([np.nan if self.t == 3 else 0.0, 0.0], np.float32)
        return obs, 0.0, False, False, {}


def test_non_finite_observation_names_env_and_step():
    wrapper = PreferenceRewardWrapper(DummyVecEnv([lambda: _NaNEnv(), lambda: _NaNEnv()]))
    wrapper.reset()
    wrapper.step(np.zeros((2, 1)))
    wrapper.step(np.zeros((2, 1)))
    with pytest.raises(ValueError, match=r"env 0 returned a non-finite observation at step 2"):
        wrapper.step(np.zeros((2, 1)))


def test_multibinary_spaces_are_flattened_as_their_bits():
    """SB3 takes MultiBinary observations (BitFlippingEnv) and actions; the wrapper refused them."""
    flattener = SpaceFlattener(gym.spaces.MultiBinary([2, 2]), gym.spaces.MultiBinary(3))
    assert (flattener.obs_dim, flattener.act_dim) == (4, 3)
    np.testing.assert_array_equal(flattener.flatten_obs(np.array([[[1, 0], [0, 1]]], np.int8), 1), [[1, 0, 0, 1]])
    np.testing.assert_array_equal(flattener.flatten_actions(np.array([[0, 1, 1], [1, 0, 0]]), 2), [[0, 1, 1], [1, 0, 0]])
    with pytest.raises(ValueError, match=r"^a value outside MultiBinary\(3\) was given \(0 and 1 only\): \[0, 2, 1\]"):
        flattener.flatten_actions(np.array([[0, 2, 1]]), 1)
    from stable_baselines3.common.envs import BitFlippingEnv

    wrapper = PreferenceRewardWrapper(DummyVecEnv([lambda: BitFlippingEnv(n_bits=4, max_steps=8)]))
    assert wrapper.flattener.obs_dim == 12  # achieved_goal, desired_goal, observation: 4 bits each
    obs = wrapper.reset()
    wrapper.step(np.array([1]))
    assert wrapper._last_obs.shape == (1, 12) and set(np.unique(wrapper._last_obs)) <= {0.0, 1.0}
    assert obs["observation"].shape == (1, 4)


def test_unsupported_spaces_are_refused_clearly():
    with pytest.raises(ValueError, match="image"):
        SpaceFlattener(gym.spaces.Box(0, 255, (32, 32, 3), np.uint8), gym.spaces.Discrete(2))
    with pytest.raises(ValueError, match="venv must be"):
        PreferenceRewardWrapper(42)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match=r"has no dimensions \(shape \(0,\)\)"):
        SpaceFlattener(gym.spaces.Box(0, 1, (0,)), gym.spaces.Discrete(2))
    with pytest.raises(ValueError, match=r"^observation space Dict\(\) holds no space: there is nothing to learn from$"):
        SpaceFlattener(gym.spaces.Dict({}), gym.spaces.Discrete(2))  # before: numpy's "need at least one array"


class _SpaceEnv(gym.Env):
    def __init__(self, observation_space):
        self.observation_space, self.action_space = observation_space, gym.spaces.Discrete(3)

    def reset(self, seed=None, options=None):
        return self.observation_space.sample(), {}

    def step(self, action):
        return self.observation_space.sample(), 0.0, False, False, {}


@pytest.mark.parametrize(
    "space",
    [gym.spaces.Text(5), gym.spaces.Graph(gym.spaces.Box(0, 1, (2,)), None), gym.spaces.Sequence(gym.spaces.Box(0, 1, (2,)))],
    ids=["Text", "Graph", "Sequence"],
)
def test_spaces_sb3_cannot_stack_get_our_error_not_sb3s(space):
    with pytest.raises(ValueError, match=rf"observation space .* \({type(space).__name__}\) is not supported; supported"):
        PreferenceRewardWrapper(_SpaceEnv(space))


def test_out_of_range_discrete_actions_are_named():
    flattener = SpaceFlattener(gym.spaces.Box(0, 1, (2,)), gym.spaces.Discrete(3, start=1))
    np.testing.assert_array_equal(flattener.flatten_actions(np.array([1, 3]), 2), [[1, 0, 0], [0, 0, 1]])
    with pytest.raises(ValueError, match=r"value 4 is outside Discrete\(3, start=1\) \(allowed: 1 to 3\)"):
        flattener.flatten_actions(np.array([1, 4]), 2)
    with pytest.raises(ValueError, match=r"value 0 is outside"):
        flattener.flatten_actions(np.array([0, 2]), 2)
    np.testing.assert_array_equal(flattener.flatten_actions(np.array([3.0, 1.0]), 2), [[0, 0, 1], [1, 0, 0]])
    with pytest.raises(ValueError, match=r"^value 1.9 is not an element of Discrete\(3, start=1\) \(integers only\)$"):
        flattener.flatten_actions(np.array([1.0, 1.9]), 2)  # before: read as class 1


class _NaNResetEnv(_NaNEnv):
    def reset(self, seed=None, options=None):
        obs, info = super().reset(seed=seed, options=options)
        return np.full_like(obs, np.nan), info


def test_a_non_finite_first_observation_is_caught_at_reset():
    wrapper = PreferenceRewardWrapper(DummyVecEnv([lambda: _NaNResetEnv()]))
    with pytest.raises(ValueError, match=r"env 0 returned a non-finite observation at reset"):
        wrapper.reset()


def test_render_states_are_recorded_into_segments_only_when_asked():
    wrapper = PreferenceRewardWrapper("Hopper-v5", record_render_states=True)
    buf = SegmentBuffer(100, 10, wrapper.flattener.obs_dim, wrapper.flattener.act_dim)
    wrapper.recorder = SegmentRecorder(1, buf)
    _rollout(wrapper, 30)
    segs = buf.all()
    assert segs.states is not None and segs.states.shape[-1] == 12  # Hopper: qpos (6) + qvel (6)
    real = segs.states[segs.mask]
    assert np.abs(np.diff(real, axis=0)).sum() > 0
    plain = PreferenceRewardWrapper("Hopper-v5")
    plain.recorder = SegmentRecorder(1, SegmentBuffer(100, 10, plain.flattener.obs_dim, plain.flattener.act_dim))
    _rollout(plain, 30)
    assert plain.recorder.buffer.states is None
    with pytest.raises(ValueError, match="record_render_states"):
        PreferenceRewardWrapper(DummyVecEnv([lambda: gym.make("Hopper-v5")]), record_render_states=True)


def test_a_time_limit_is_recorded_as_truncation_and_a_fall_as_termination():
    # Pendulum never terminates: every episode ends at its 30-step limit, so with 20-step segments the last 10 steps
    # of each episode are a partial window that must be dropped, never padded as if the pendulum had stopped
    limit = DummyVecEnv([lambda: gym.make("Pendulum-v1", max_episode_steps=30) for _ in range(2)])
    wrapper = PreferenceRewardWrapper(limit)
    buf = SegmentBuffer(100, 20, wrapper.flattener.obs_dim, wrapper.flattener.act_dim)
    wrapper.recorder = SegmentRecorder(2, buf)
    _rollout(wrapper, 90)  # 3 episodes per env: one full window each, the 10-step rests dropped
    segs = buf.all()
    assert len(segs) == 6 and segs.mask.all()
    # CartPole under random actions falls within ~20 steps: those windows end in absorbing padding
    fall = PreferenceRewardWrapper(DummyVecEnv([lambda: gym.make("CartPole-v1")]))
    fall_buf = SegmentBuffer(100, 50, fall.flattener.obs_dim, fall.flattener.act_dim)
    fall.recorder = SegmentRecorder(1, fall_buf)
    _rollout(fall, 200)
    fallen = fall_buf.all()
    padded = fallen.mask[(~fallen.mask).any(axis=1)]
    assert len(padded) >= 5
    # a terminated window: its real steps, then absorbing steps to the end (never a real step after padding)
    ends = padded.sum(axis=1)
    np.testing.assert_array_equal(padded, np.arange(50)[None, :] < ends[:, None])


def test_save_and_load_keep_the_settings_and_the_reward_and_refuse_other_files(tmp_path):
    import io

    import torch

    model = RewardModel(3, 1, n_members=2, hidden_sizes=(8,), seed=0)
    wrapper = PreferenceRewardWrapper("Pendulum-v1", reward_model=model, training=False, check_finite=False)
    wrapper.save(tmp_path / "w.pt")
    back = PreferenceRewardWrapper.load(tmp_path / "w.pt", "Pendulum-v1")
    assert (back.training, back.check_finite) == (False, False)
    obs, act = np.ones((4, 3), np.float32), np.zeros((4, 1), np.float32)
    np.testing.assert_array_equal(back.reward_model.predict_reward(obs, act), model.predict_reward(obs, act))
    PreferenceRewardWrapper("Pendulum-v1").save(tmp_path / "none.pt")
    assert PreferenceRewardWrapper.load(tmp_path / "none.pt", "Pendulum-v1").reward_model is None
    for name, state in [("list", [1, 2]), ("other", {"format": "something else"}),
                        ("v2", {**torch.load(tmp_path / "w.pt", weights_only=False), "version": 2})]:  # fmt: skip
        buf = io.BytesIO()
        torch.save(state, buf)
        (tmp_path / f"{name}.pt").write_bytes(buf.getvalue())
    for name in ("list", "other"):
        with pytest.raises(ValueError, match=rf"{name}\.pt is not an sb3-sequel wrapper file$"):
            PreferenceRewardWrapper.load(tmp_path / f"{name}.pt", "Pendulum-v1")
    with pytest.raises(ValueError, match=r"v2\.pt is a wrapper file of version 2; this sb3-sequel reads version 1"):
        PreferenceRewardWrapper.load(tmp_path / "v2.pt", "Pendulum-v1")
    (tmp_path / "junk.pt").write_bytes(b"not a torch file")
    with pytest.raises(ValueError, match=r"junk\.pt is not a readable sb3-sequel wrapper file"):
        PreferenceRewardWrapper.load(tmp_path / "junk.pt", "Pendulum-v1")
