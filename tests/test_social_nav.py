import warnings

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env as gym_check_env
from stable_baselines3 import PPO
from stable_baselines3.common.env_checker import check_env as sb3_check_env
from stable_baselines3.common.env_util import make_vec_env

from sb3_sequel.envs import SocialNavEnv, register_envs

COMPONENTS = {"stars", "progress", "collision", "discomfort"}


def isolated_env(**kwargs) -> tuple[SocialNavEnv, np.ndarray]:
    """An env reset with seed 0 whose pedestrians stand in the far right corners, away from the robot."""
    env = SocialNavEnv(**kwargs)
    env.reset(seed=0)
    state = env.get_render_state()
    n = env.n_pedestrians
    corners = np.tile([[9.7, 0.3], [9.7, 2.7]], (n, 1))[:n]
    state[2 : 2 + 2 * n] = corners.ravel()
    return env, state


@pytest.mark.parametrize("kwargs", [{}, {"n_pedestrians": 0, "n_stars": 0}, {"n_pedestrians": 5, "n_stars": 2}])
def test_env_checkers_pass_without_warnings(kwargs):
    register_envs()
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        gym_check_env(gym.make("SocialNav-v0", render_mode="rgb_array", **kwargs).unwrapped)
        sb3_check_env(SocialNavEnv(**kwargs))


def test_register_envs_is_idempotent_and_truncates_at_250_steps():
    register_envs()
    register_envs()
    env = gym.make("SocialNav-v0")
    assert env.spec.max_episode_steps == 250
    env.reset(seed=0)
    for step in range(1, 251):
        _, _, terminated, truncated, _ = env.step(np.zeros(2, dtype=np.float32))
        assert not terminated
        assert truncated == (step == 250)


def test_observation_layout():
    env = SocialNavEnv(n_pedestrians=3, n_stars=5, n_observed_stars=3)
    assert env.observation_space.shape == (4 + 3 * 3 + 4 * 3,)
    obs, _ = env.reset(seed=1)
    rng = np.random.default_rng(1)
    for _ in range(30):
        action = rng.uniform(-1, 1, 2).astype(np.float32)
        obs, *_ = env.step(action)
        assert env.observation_space.contains(obs)
        np.testing.assert_allclose(obs[:2], env.get_render_state()[:2], atol=1e-6)
        # The commanded velocity: the action rescaled to norm <= 1, times max_speed.
        np.testing.assert_allclose(obs[2:4], action / max(1.0, np.linalg.norm(action)) * env.max_speed, atol=1e-6)
    np.testing.assert_array_equal(obs[4:13].reshape(3, 3)[:, 2], 1.0)


def test_missing_stars_are_padded_with_zeros():
    env = SocialNavEnv(n_pedestrians=1, n_stars=2, n_observed_stars=4)
    obs, _ = env.reset(seed=0)
    stars = obs[4:16].reshape(4, 3)
    np.testing.assert_array_equal(stars[:, 2], [1.0, 1.0, 0.0, 0.0])
    np.testing.assert_array_equal(stars[2:], 0.0)


def test_same_seed_same_trajectory_and_different_seed_differs():
    actions = np.random.default_rng(0).uniform(-1, 1, (100, 2)).astype(np.float32)

    def rollout(seed: int) -> tuple[np.ndarray, np.ndarray]:
        env = SocialNavEnv()
        obs, _ = env.reset(seed=seed)
        observations, rewards = [obs], []
        for action in actions:
            obs, reward, *_ = env.step(action)
            observations.append(obs)
            rewards.append(reward)
        return np.array(observations), np.array(rewards)

    obs_a, rewards_a = rollout(7)
    obs_b, rewards_b = rollout(7)
    np.testing.assert_array_equal(obs_a, obs_b)
    np.testing.assert_array_equal(rewards_a, rewards_b)
    assert not np.array_equal(obs_a[0], rollout(8)[0][0])


def test_collecting_a_star_gives_the_star_reward_once():
    env, state = isolated_env(star_reward=2.0)
    n = env.n_pedestrians
    star = state[2 + 2 * n : 4 + 2 * n]
    # Robot and star touch at 0.4 m between centres; one full-speed step (0.1 m) to the right closes 0.45 m to 0.35 m.
    state[0:2] = star - [0.45, 0.0]
    env.set_render_state(state)
    obs, reward, terminated, _, info = env.step(np.array([1.0, 0.0], dtype=np.float32))
    assert info["reward_components"] == pytest.approx({"stars": 2.0, "progress": 0.1, "collision": 0.0, "discomfort": 0.0})
    assert reward == pytest.approx(2.1)
    assert info["stars_collected"] == 1 and not terminated
    assert env.get_render_state()[2 + 2 * n + 2 * env.n_stars] == 1.0  # its collected flag
    observed = obs[4:13].reshape(3, 3)
    observed_positions = observed[observed[:, 2] == 1.0, :2] + obs[:2]
    assert np.linalg.norm(observed_positions - star, axis=1).min() > 0.1  # no longer observed
    _, _, _, _, info = env.step(np.zeros(2, dtype=np.float32))
    assert info["reward_components"]["stars"] == 0.0


def test_colliding_with_a_pedestrian_is_penalised():
    env, state = isolated_env(collision_penalty=0.5, discomfort_weight=0.1)
    # Robot 0.1 m from the first pedestrian's centre; it walks at most 0.08 m a step, contact is at 0.5 m.
    state[2:4] = [5.0, 1.5]
    state[0:2] = [5.1, 1.5]
    env.set_render_state(state)
    _, reward, _, _, info = env.step(np.zeros(2, dtype=np.float32))
    assert info["pedestrian_collisions"] == 1
    assert info["reward_components"]["collision"] == pytest.approx(-0.5)
    assert info["reward_components"]["discomfort"] == pytest.approx(-0.1)  # full intrusion of one personal space
    assert reward == pytest.approx(-0.6)


def test_discomfort_scales_with_intrusion():
    env, state = isolated_env(personal_space=0.5, discomfort_weight=2.0)
    # Edges 0.25 m apart, half of the 0.5 m personal space, before the pedestrian's step of at most 0.08 m.
    state[2:4] = [5.0, 1.5]
    state[0:2] = [5.0, 2.25]
    env.set_render_state(state)
    _, _, _, _, info = env.step(np.zeros(2, dtype=np.float32))
    after = env.get_render_state()
    gap = np.linalg.norm(after[0:2] - after[2:4]) - env.robot_radius - env.pedestrian_radius
    assert 0.15 < gap < 0.35 and info["pedestrian_collisions"] == 0
    assert info["reward_components"]["discomfort"] == pytest.approx(-2.0 * (1.0 - gap / 0.5))


def test_pushing_against_a_wall_is_penalised():
    env, state = isolated_env(collision_penalty=0.5)
    state[0:2] = [3.0, env.robot_radius]
    env.set_render_state(state)
    obs, reward, _, _, info = env.step(np.array([0.0, -1.0], dtype=np.float32))
    assert info["wall_collision"]
    assert obs[1] == pytest.approx(env.robot_radius)
    assert reward == pytest.approx(-0.5)


def test_reaching_the_end_terminates_with_success():
    env, state = isolated_env()
    state[0:2] = [env.goal_x - 0.05, 1.5]
    env.set_render_state(state)
    _, _, terminated, truncated, info = env.step(np.array([1.0, 0.0], dtype=np.float32))
    assert terminated and not truncated and info["is_success"]


def test_reward_components_sum_to_the_reward():
    env = SocialNavEnv()
    env.reset(seed=1)
    rng = np.random.default_rng(1)
    totals = dict.fromkeys(COMPONENTS, 0.0)
    for _ in range(250):
        # Zig-zag towards the goal, so that the rollout meets stars and pedestrians.
        _, reward, terminated, _, info = env.step(np.array([0.7, rng.uniform(-1, 1)], dtype=np.float32))
        assert set(info["reward_components"]) == COMPONENTS
        assert reward == pytest.approx(sum(info["reward_components"].values()))
        for key, value in info["reward_components"].items():
            totals[key] += value
        if terminated:
            break
    assert terminated
    assert totals["stars"] > 0.0 and totals["progress"] > 8.0 and totals["collision"] < 0.0 and totals["discomfort"] < 0.0


def test_render_draws_the_scene():
    env = SocialNavEnv(render_mode="rgb_array")
    env.reset(seed=0)
    image = env.render()
    assert image.dtype == np.uint8 and image.shape == (96, 320, 3)
    x, y = env.get_render_state()[:2]
    s = env.pixels_per_metre
    np.testing.assert_array_equal(image[int(96 - y * s), int(x * s)], [30, 90, 220])  # the robot's colour
    assert len(np.unique(image.reshape(-1, 3), axis=0)) >= 5  # floor, wall, goal, robot, star, ...


def test_render_without_render_mode_returns_none():
    env = SocialNavEnv()
    env.reset(seed=0)
    with pytest.warns(UserWarning, match="render_mode"):
        assert env.render() is None


def test_render_state_round_trip():
    env = SocialNavEnv(render_mode="rgb_array")
    env.reset(seed=5)
    env.action_space.seed(5)
    states, frames = [], []
    for _ in range(20):
        env.step(env.action_space.sample())
        states.append(env.get_render_state())
        frames.append(env.render())
    assert states[0].dtype == np.float64 and states[0].shape == (env.render_state_size,)
    assert all(not np.array_equal(a, b) for a, b in zip(frames[:-1], frames[1:], strict=True))

    replay = SocialNavEnv(render_mode="rgb_array")
    replay.reset(seed=123)
    for state, frame in zip(states, frames, strict=True):
        replay.set_render_state(state)
        np.testing.assert_array_equal(replay.render(), frame)
        np.testing.assert_array_equal(replay.get_render_state(), state)
    with pytest.raises(ValueError, match="state must have shape"):
        replay.set_render_state(states[0][:-1])


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"n_pedestrians": -1}, "n_pedestrians"),
        ({"n_pedestrians": 2.5}, "n_pedestrians"),
        ({"n_stars": 21}, "n_stars"),
        ({"n_observed_stars": 0}, "n_observed_stars"),
        ({"personal_space": 0.0}, "personal_space"),
        ({"max_speed": -1.0}, "max_speed"),
        ({"collision_penalty": -0.1}, "collision_penalty"),
        ({"star_reward": float("nan")}, "star_reward"),
        ({"render_mode": "human"}, "render_mode"),
    ],
)
def test_invalid_arguments_raise(kwargs, match):
    with pytest.raises(ValueError, match=match):
        SocialNavEnv(**kwargs)


def mean_return(env: gym.Env, policy, n_episodes: int = 5) -> float:
    returns = []
    for episode in range(n_episodes):
        obs, _ = env.reset(seed=1000 + episode)
        done, total = False, 0.0
        while not done:
            obs, reward, terminated, truncated, _ = env.step(policy(obs))
            total += float(reward)
            done = terminated or truncated
        returns.append(total)
    return float(np.mean(returns))


@pytest.mark.slow
def test_ppo_learns_the_default_reward():
    torch.set_num_threads(1)
    register_envs()
    venv = make_vec_env("SocialNav-v0", n_envs=4, seed=0)
    model = PPO(
        "MlpPolicy",
        venv,
        n_steps=256,
        batch_size=256,
        n_epochs=5,
        learning_rate=1e-3,
        gamma=0.98,
        policy_kwargs={"net_arch": [64, 64]},
        seed=0,
        device="cpu",
    )
    model.learn(24_576)

    env = gym.make("SocialNav-v0")
    env.action_space.seed(0)
    trained = mean_return(env, lambda obs: model.predict(obs, deterministic=True)[0])
    random = mean_return(env, lambda obs: env.action_space.sample())
    # A random policy stays near the start and bumps into walls and pedestrians (about -20); crossing the
    # corridor alone is worth about +9. Seeds 0-4 give a margin of 12 to 25.
    assert trained > random + 8.0, (trained, random)
