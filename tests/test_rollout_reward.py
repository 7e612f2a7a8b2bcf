"""An on-policy rollout's learned rewards computed in one batch at its end (sb3_sequel.rollout_reward) are the rewards
the env would have paid step by step: in the rollout buffer (rewards, advantages, returns) and in VecNormalize's
statistics."""

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium import spaces
from stable_baselines3 import A2C, PPO
from stable_baselines3.common.buffers import RolloutBuffer
from stable_baselines3.common.callbacks import BaseCallback, CallbackList
from stable_baselines3.common.vec_env import DummyVecEnv, VecMonitor, VecNormalize

from sb3_sequel import PreferenceCallback, PreferenceRewardWrapper, RewardModel
from sb3_sequel.rollout_reward import VecNormalizeState, add_rewards

SMALL = dict(hidden_sizes=(32, 32), eval_queries=100, segment_length=20, min_segments=10, verbose=0, save_path=None,
             max_feedback=40, queries_per_session=20, feedback_freq=512, background_training=False)  # fmt: skip


def _filled_buffer(rewards, values, starts, last_values, last_dones, gamma=0.97, lam=0.9):
    T, n = rewards.shape
    buffer = RolloutBuffer(T, spaces.Box(-1, 1, (1,)), spaces.Box(-1, 1, (1,)), n_envs=n, gamma=gamma, gae_lambda=lam)
    for t in range(T):
        buffer.add(np.zeros((n, 1)), np.zeros((n, 1)), rewards[t], starts[t], torch.as_tensor(values[t]), torch.zeros(n))
    buffer.compute_returns_and_advantage(torch.as_tensor(last_values), last_dones)
    return buffer


def test_adding_rewards_to_a_full_buffer_equals_recomputing_its_returns_and_advantages():
    rng = np.random.default_rng(0)
    T, n = 40, 3
    rewards, delta, values = (rng.normal(size=(T, n)).astype(np.float32) for _ in range(3))
    starts = (rng.random((T, n)) < 0.15).astype(np.float32)
    starts[0] = 1.0
    last_values, last_dones = rng.normal(size=n).astype(np.float32), np.array([True, False, False])
    before = _filled_buffer(rewards, values, starts, last_values, last_dones)
    after = _filled_buffer(rewards + delta, values, starts, last_values, last_dones)
    assert not np.allclose(before.advantages, after.advantages)
    add_rewards(before, delta)
    for name in ("rewards", "advantages", "returns"):
        np.testing.assert_allclose(getattr(before, name), getattr(after, name), rtol=1e-5, atol=1e-5, err_msg=name)


class _Paying(gym.Env):
    """Pays the rewards it is given, one per step, and ends an episode every ``length`` steps."""

    observation_space = spaces.Box(-1, 1, (1,))
    action_space = spaces.Box(-1, 1, (1,))

    def __init__(self, rewards, length=7):
        self.rewards, self.length, self.t = rewards, length, 0

    def reset(self, seed=None, options=None):
        return np.zeros(1, np.float32), {}

    def step(self, action):
        r = float(self.rewards[self.t])
        self.t += 1
        return np.zeros(1, np.float32), r, self.t % self.length == 0, False, {}


def test_replaying_vecnormalize_over_the_rollouts_rewards_gives_what_it_returned_step_by_step():
    rng = np.random.default_rng(1)
    T = 60
    rewards = rng.normal(2.0, 3.0, size=(T, 2))
    paid = VecNormalize(DummyVecEnv([lambda i=i: _Paying(rewards[:, i]) for i in range(2)]), norm_obs=False, gamma=0.9)
    placeholder = VecNormalize(DummyVecEnv([lambda: _Paying(np.zeros(T))] * 2), norm_obs=False, gamma=0.9)
    for vn in (paid, placeholder):
        vn.reset()
        for _ in range(5):  # a rollout before: the statistics the replay starts from are not the initial ones
            vn.step(np.zeros((2, 1)))
    placeholder.ret_rms, placeholder.returns = paid.ret_rms.copy(), paid.returns.copy()
    state = VecNormalizeState.of(placeholder)
    expected, dones = np.empty((T - 5, 2)), np.empty((T - 5, 2), bool)
    for t in range(T - 5):
        _, expected[t], dones[t], _ = paid.step(np.zeros((2, 1)))
        placeholder.step(np.zeros((2, 1)))
    assert dones.any()
    replayed = state.replay(placeholder, rewards[5:].astype(np.float32), dones)
    np.testing.assert_allclose(replayed, expected, rtol=1e-5)
    np.testing.assert_allclose(placeholder.ret_rms.var, paid.ret_rms.var, rtol=1e-6)
    assert placeholder.ret_rms.count == paid.ret_rms.count
    np.testing.assert_allclose(placeholder.returns, paid.returns, rtol=1e-6)


class _Spy(BaseCallback):
    """Copies the rollout buffer and VecNormalize's return statistics at every rollout's end, and the rewards the
    algorithm was handed during the rollout."""

    def __init__(self):
        super().__init__()
        self.rollouts, self.handed = [], []

    def _on_step(self):
        self.handed.append(np.array(self.locals["rewards"], copy=True))
        return True

    def _on_rollout_end(self):
        buffer, vn = self.model.rollout_buffer, self.model.get_vec_normalize_env()
        stats = [] if vn is None else [float(vn.ret_rms.var), float(vn.ret_rms.count)]
        self.rollouts.append([buffer.rewards.copy(), buffer.advantages.copy(), buffer.returns.copy(), *stats])


def _masked_env():
    from sb3_contrib.common.envs import InvalidActionEnvDiscrete

    env = InvalidActionEnvDiscrete(dim=8, ep_length=60, n_invalid_actions=3)  # a time limit every 60 steps
    env.action_space.seed(0)  # its states are drawn from its action space, which env.seed does not seed
    return env


def _ppo_run(per_rollout, algo=PPO, policy="MlpPolicy", make_env=None, **kwargs):
    torch.manual_seed(0)
    make_env = make_env or (lambda: gym.make("Pendulum-v1"))
    env = PreferenceRewardWrapper(DummyVecEnv([make_env] * 2))
    env = VecNormalize(env, gamma=0.98, norm_obs=isinstance(env.observation_space, spaces.Box))
    env.seed(0)
    model = algo(policy, env, n_steps=128, seed=0, gamma=0.98, policy_kwargs=dict(net_arch=[16]), **kwargs)
    cb, spy = PreferenceCallback(seed=0, reward_per_rollout=per_rollout, **SMALL), _Spy()
    model.learn(1280, callback=CallbackList([cb, spy]))
    return cb, spy


@pytest.mark.parametrize(
    "algo, kwargs",
    [
        (PPO, dict(batch_size=64, n_epochs=2)),
        (A2C, {}),
        ("TRPO", dict(batch_size=64)),
        ("RecurrentPPO", dict(policy="MlpLstmPolicy", batch_size=64, n_epochs=2)),
        ("MaskablePPO", dict(batch_size=64, n_epochs=2, make_env=_masked_env)),
    ],
)
def test_rollout_end_rewards_are_the_step_by_step_ones_in_buffer_and_vecnormalize(algo, kwargs):
    """Also for sb3-contrib's TRPO, RecurrentPPO and MaskablePPO (the last two's collect_rollouts do not update the
    callback's locals before the rollout's end: the rewards are added to the buffer without its last values;
    MaskablePPO on discrete observations and actions with a time limit, whose bootstrap is in the buffer)."""
    if isinstance(algo, str):
        algo = getattr(pytest.importorskip("sb3_contrib"), algo)
    batched, spy = _ppo_run(True, algo, **kwargs)
    stepwise, reference = _ppo_run(False, algo, **kwargs)
    # the first session ends the 1st rollout (2 envs × 128 steps: 12 segments of 20); the 2nd rollout on pay the
    # learned reward, the 1st paid 0 (no reward model yet)
    assert [h["timesteps"] for h in batched.history] == [256, 768]
    assert (batched.rollout_reward.rollouts, stepwise.rollout_reward.rollouts) == (4, 0)
    assert batched.rollout_reward.reason is None and stepwise.rollout_reward.reason == "reward_per_rollout=False"
    assert np.all(np.concatenate(spy.handed[128:]) == 0)  # placeholders while the rollout runs
    assert np.all(np.concatenate(reference.handed[128:]) != 0)
    assert len(spy.rollouts) == len(reference.rollouts) == 5
    # the 1st rollout is the same; the 2nd is the first where the reward model is paid: its rewards are computed in
    # one batch instead of one row at a time (float32 rounding apart, the same numbers); later rollouts drift by what
    # that rounding changed in the agent's updates
    for k, (got, want) in enumerate(zip(spy.rollouts[:2], reference.rollouts[:2])):
        for name, a, b in zip(("rewards", "advantages", "returns", "ret_var", "ret_count"), got, want):
            np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-5, err_msg=f"rollout {k} {name}")
    assert not np.allclose(spy.rollouts[1][0], spy.rollouts[0][0])  # a learned reward, not the 0 before it


def test_a_rollout_kept_for_its_end_computes_its_steps_before_a_publish_with_the_reward_paid_until_then():
    wrapper = PreferenceRewardWrapper(DummyVecEnv([lambda: gym.make("Pendulum-v1")] * 2))
    fl = wrapper.flattener
    old, new = (RewardModel(fl.obs_dim, fl.act_dim, n_members=2, hidden_sizes=(8,), seed=s) for s in (0, 1))
    wrapper.publish(old)
    obs = wrapper.reset()
    wrapper.begin_rollout(4)
    rows, rng = [], np.random.default_rng(0)
    for t in range(4):
        if t == 2:
            wrapper.publish(new)
        actions = rng.uniform(-2, 2, (2, 1)).astype(np.float32)
        rows.append((fl.flatten_obs(obs, 2), actions))
        obs, paid, _, _ = wrapper.step(actions)
        assert np.all(paid == 0)
    rewards, dones = wrapper.end_rollout()
    expected = [(old if t < 2 else new).predict_reward(*rows[t]) for t in range(4)]
    np.testing.assert_allclose(rewards, np.stack(expected), rtol=1e-5, atol=1e-6)
    assert dones.shape == (4, 2) and not dones.any()
    _, paid, _, _ = wrapper.step(np.zeros((2, 1), np.float32))  # step by step again
    assert np.all(paid != 0)
    with pytest.raises(RuntimeError, match="end_rollout without begin_rollout"):
        wrapper.end_rollout()
    # a rollout nobody ends (its learn() raised): given up when full, paid step by step, its rewards kept
    wrapper.begin_rollout(1)
    wrapper.step(np.zeros((2, 1), np.float32))
    with pytest.warns(UserWarning, match="left before its end; paying the learned reward step by step"):
        _, paid, _, _ = wrapper.step(np.zeros((2, 1), np.float32))
    assert np.all(paid != 0) and not wrapper.rollout_pending
    kept, _ = wrapper.take_abandoned_rollout()
    assert kept.shape == (1, 2) and np.all(kept != 0) and wrapper.take_abandoned_rollout() is None


def test_a_vecmonitor_above_the_wrapper_keeps_the_rewards_step_by_step():
    """A VecMonitor over the wrapper records the returns of the reward paid: they must be the learned ones."""
    env = VecMonitor(PreferenceRewardWrapper(DummyVecEnv([lambda: gym.make("Pendulum-v1")])))
    model = PPO("MlpPolicy", env, n_steps=256, batch_size=64, seed=0, policy_kwargs=dict(net_arch=[16]))
    cb, spy = PreferenceCallback(seed=0, **SMALL), _Spy()
    model.learn(1024, callback=CallbackList([cb, spy]))
    assert cb.rollout_reward.rollouts == 0 and cb.rollout_reward.reason == "VecMonitor above the wrapper"
    assert np.all(np.concatenate(spy.handed[512:]) != 0)


class _StopAt(BaseCallback):
    def __init__(self, step):
        super().__init__()
        self.step = step

    def _on_step(self):
        return self.num_timesteps < self.step


def _pendulum_ppo(per_rollout):
    """PPO on one Pendulum under VecNormalize with the callback (1st session after the 1st rollout of 256 steps)."""
    torch.manual_seed(0)
    env = VecNormalize(PreferenceRewardWrapper(DummyVecEnv([lambda: gym.make("Pendulum-v1")])))
    env.seed(0)
    model = PPO("MlpPolicy", env, n_steps=256, batch_size=64, seed=0, policy_kwargs=dict(net_arch=[16]))
    return env, model, PreferenceCallback(seed=0, reward_per_rollout=per_rollout, **SMALL)


def test_a_training_stopped_mid_rollout_leaves_vecnormalize_as_if_its_steps_were_paid():
    def run(per_rollout):
        env, model, cb = _pendulum_ppo(per_rollout)
        model.learn(2048, callback=CallbackList([cb, _StopAt(900)]))
        assert model.num_timesteps == 900 and cb.wrapper._rollout is None
        return cb, env.ret_rms

    (batched, got), (_, want) = run(True), run(False)
    assert batched.rollout_reward.rollouts == 2  # the 2nd and 3rd rollouts; the 4th stopped at its 132nd step
    np.testing.assert_allclose(got.var, want.var, rtol=1e-4)
    assert got.count == want.count


class _RaiseAt(_StopAt):
    def _on_step(self):
        if self.num_timesteps == self.step:
            raise KeyboardInterrupt
        return True


def test_a_learn_interrupted_mid_rollout_leaves_an_env_that_pays_and_a_next_learn_that_replays_vecnormalize():
    """Ctrl-C in the middle of a rollout: SB3 calls no training end. The env given to an evaluation pays the learned
    reward step by step; the next learn() gives the kept steps to VecNormalize's statistics as if paid (the env's
    reset at its start gave the rollout up)."""

    def run(per_rollout):
        env, model, cb = _pendulum_ppo(per_rollout)
        with pytest.raises(KeyboardInterrupt):
            model.learn(2048, callback=CallbackList([cb, _RaiseAt(900)]))
        wrapper = cb.wrapper
        assert wrapper.rollout_pending == per_rollout
        env.training = False  # an evaluation: what the wrapper pays
        paid = [float(env.get_original_reward()[0]) for _ in range(300) if env.step(np.zeros((1, 1))) is not None]
        env.training = True
        model.learn(256, callback=cb, reset_num_timesteps=False)  # resets the env, then one rollout
        return cb, env.ret_rms, paid

    (batched, got, paid), (_, want, paid_stepwise) = run(True), run(False)
    # the first step after the interrupt is still kept (nothing tells it from the rollout's next), paid 0; from the
    # next on, step by step
    assert not batched.wrapper.rollout_pending and paid[0] == 0 and all(p != 0 for p in paid[1:])
    np.testing.assert_allclose(paid[1:], paid_stepwise[1:], rtol=1e-4, atol=1e-6)
    # ... and that step counts in VecNormalize's statistics as the rollout's (it was paid with training off)
    assert got.count == want.count + 1
    np.testing.assert_allclose(got.var, want.var, rtol=1e-2)
