"""The examples, each run for a few hundred steps with a tiny reward model."""

import importlib.util
from pathlib import Path

import numpy as np
import pytest

from sb3_sequel import RewardModel

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"
# a session as soon as 4 segments exist, on a reward model that trains in a blink
TINY = dict(hidden_sizes=(32, 32), max_reward_steps=5, vae_max_steps=5, vae_epochs=1, eval_queries=20, min_segments=4,
            queries_per_session=10)  # fmt: skip


def load(name):
    spec = importlib.util.spec_from_file_location(name, EXAMPLES / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def ppo_run(tmp_path_factory):
    save_path = tmp_path_factory.mktemp("ppo_one_line")
    model, callback = load("ppo_one_line").main(timesteps=300, save_path=str(save_path), **TINY)
    return save_path, model, callback


def test_ppo_one_line(ppo_run):
    save_path, model, callback = ppo_run
    assert model.num_timesteps == 512  # one PPO rollout of n_steps
    assert callback.n_sessions == 1 and callback.labels_used == 10
    for name in ("agent.zip", "reward_model.pt", "preferences.npz", "preferences.json", "vae.pt", "progress.json"):
        assert (save_path / name).is_file(), name


def test_sac_existing_script_relabels_its_replay_buffer(tmp_path):
    model, callback = load("sac_existing_script").main(timesteps=300, save_path=str(tmp_path), **TINY)
    assert callback.teacher.name == "scripted:mistake" and callback.labels_used == 10
    assert callback.history[0]["relabelled_transitions"] > 0
    rb, wrapper = model.replay_buffer, callback.wrapper
    n = rb.pos
    assert n == 300
    # every stored reward is the current reward model's (HalfCheetah's actions are already in [-1, 1])
    obs, actions = rb.observations[:n, 0], model.policy.unscale_action(rb.actions[:n, 0])
    expected = callback.reward_model.predict_reward(wrapper.flattener.flatten_obs(obs, n), actions)
    np.testing.assert_allclose(rb.rewards[:n, 0], expected, rtol=1e-5, atol=1e-6)
    assert (tmp_path / "agent.zip").is_file()


def test_contrib_tqc(tmp_path):
    model, callback = load("contrib_tqc").main(timesteps=300, save_path=str(tmp_path), **TINY)
    assert type(model).__name__ == "TQC" and callback.augmentation == "surf" and callback.labels_used == 10
    assert (tmp_path / "vecnormalize.pkl").is_file() and (tmp_path / "reward_model.pt").is_file()


def test_reuse_reward_model_asks_no_labels(ppo_run, tmp_path, monkeypatch):
    save_path, _, callback = ppo_run
    path = save_path / "reward_model.pt"
    monkeypatch.chdir(tmp_path)  # a run without a callback writes nothing
    model, env = load("reuse_reward_model").main(str(path), timesteps=300)
    saved = RewardModel.load(path)
    assert env.reward_model.n_updates == saved.n_updates == callback.reward_model.n_updates > 0
    assert env.recorder is None and list(tmp_path.iterdir()) == []
    obs = env.flattener.flatten_obs(env.reset(), env.num_envs)
    actions = np.zeros((env.num_envs, env.flattener.act_dim), dtype=np.float32)
    env.step_async(actions)
    _, rewards, _, infos = env.step_wait()
    np.testing.assert_allclose(rewards, saved.predict_reward(obs, actions), rtol=1e-5, atol=1e-6)
    assert all("true_reward" in info for info in infos)


def test_sac_pendulum_runs_both_arms_and_writes_its_table(tmp_path):
    module = load("sac_pendulum")
    assert module.main(["--seeds", "0", "--timesteps", "600", "--out", str(tmp_path)]) == 0
    rows = (tmp_path / "sac_pendulum.csv").read_text().splitlines()
    assert rows[0] == "seed,arm,timesteps,final_true_return" and [r.split(",")[1] for r in rows[1:]] == ["true", "pref"]
    # Pendulum's true return of 200 steps is negative; a learned reward's return would not be below -2 * 200
    assert all(float(r.split(",")[3]) < -200 for r in rows[1:])
    assert (tmp_path / "runs" / "pref_seed0" / "preferences.npz").is_file()  # the pref arm asked its 600-step share
