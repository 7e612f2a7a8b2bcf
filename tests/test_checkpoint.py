"""Continuing a run by hand: load_agent rebuilds agent, VecNormalize and replay buffer; resume_arguments the callback."""

import json
import os

import gymnasium as gym
import numpy as np
import pytest
from stable_baselines3 import SAC
from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

from sb3_sequel import PreferenceCallback, PreferenceRewardWrapper, ScriptedTeacher
from sb3_sequel.checkpoint import load_agent, read_manifest, resume_arguments


def _base_env():
    return PreferenceRewardWrapper(DummyVecEnv([lambda: gym.make("Pendulum-v1")]))


@pytest.fixture(scope="module")
def sac_run(tmp_path_factory):
    """SAC with VecNormalize, two sessions: the last checkpoint holds agent, replay buffer and VecNormalize stats."""
    run = tmp_path_factory.mktemp("sac") / "run"
    env = VecNormalize(_base_env(), norm_reward=False)
    model = SAC("MlpPolicy", env, learning_starts=100, batch_size=32, seed=0, policy_kwargs=dict(net_arch=[16]))
    cb = PreferenceCallback(max_feedback=20, queries_per_session=10, feedback_freq=200, segment_length=20,
                            hidden_sizes=[8], min_segments=5, max_reward_steps=5, save_path=run, verbose=0)  # fmt: skip
    model.learn(450, callback=cb)
    manifest = read_manifest(str(run / "checkpoint"))
    assert manifest is not None and {"agent", "replay_buffer", "vecnormalize"} <= set(manifest["files"])
    return run, model, env, manifest


def test_load_agent_rebuilds_the_agent_with_its_vecnormalize_stats_and_replay_buffer(sac_run, capsys):
    run, model, env, manifest = sac_run
    agent = load_agent(run, SAC, _base_env(), device="cpu")
    assert agent.num_timesteps == manifest["num_timesteps"] and str(agent.device) == "cpu"
    venv = agent.get_env()
    assert isinstance(venv, VecNormalize) and venv.obs_rms.count > 1
    saved = VecNormalize.load(str(run / "checkpoint" / manifest["files"]["vecnormalize"]), _base_env())
    np.testing.assert_array_equal(venv.obs_rms.mean, saved.obs_rms.mean)
    rb = agent.replay_buffer
    assert rb.pos == manifest["num_timesteps"] and rb.pos > 0  # the checkpoint's, not an empty buffer
    np.testing.assert_array_equal(rb.observations[: rb.pos], model.replay_buffer.observations[: rb.pos])
    assert "sb3-sequel:" not in capsys.readouterr().out


def test_load_agent_says_when_it_falls_back_to_the_previous_generation(sac_run, tmp_path, capsys):
    import shutil

    run, _, _, manifest = sac_run
    copy = tmp_path / "run"
    shutil.copytree(run, copy)
    with open(copy / "checkpoint" / manifest["files"]["agent"], "r+b") as f:
        f.seek(100)
        f.write(b"\0" * 16)  # the newest generation's agent is damaged
    agent = load_agent(copy, SAC, _base_env(), device="cpu")
    out = capsys.readouterr().out
    assert out.startswith("sb3-sequel: generation 1 of ") and out.rstrip().endswith("using generation 0")
    assert agent.num_timesteps < manifest["num_timesteps"]


def test_load_agent_refuses_a_checkpoint_without_an_agent(sac_run, tmp_path):
    import shutil

    run, _, _, _ = sac_run
    copy = tmp_path / "run"
    shutil.copytree(run, copy)
    path = copy / "checkpoint" / "manifest.json"
    manifest = json.loads(path.read_text())
    manifest["files"].pop("agent")
    manifest["sha256"].pop("agent", None)
    path.write_text(json.dumps(manifest))
    with pytest.raises(ValueError, match=r"^the checkpoint in .* holds no agent$"):
        load_agent(copy, SAC, _base_env())


def test_resume_arguments_continue_in_the_run_directory_with_the_overrides(sac_run):
    run, _, _, _ = sac_run
    kwargs = resume_arguments(run, max_feedback=40)
    assert kwargs["save_path"] == str(run) and kwargs["resume_from"] == str(run)
    assert kwargs["max_feedback"] == 40 and kwargs["queries_per_session"] == 10
    assert kwargs["teacher"]["type"] == "scripted"
    assert resume_arguments(run, save_path="elsewhere")["save_path"] == "elsewhere"
    teacher = ScriptedTeacher(seed=3)
    assert resume_arguments(run, teacher=teacher)["teacher"] is teacher
    assert PreferenceCallback(**resume_arguments(run)).resume_from == str(run)


def test_resume_arguments_need_a_teacher_when_the_run_s_had_no_config(sac_run, monkeypatch):
    import sb3_sequel.checkpoint as checkpoint

    run, _, _, _ = sac_run
    state = checkpoint.read_state(os.path.join(run, "checkpoint"))
    monkeypatch.setattr(checkpoint, "read_state", lambda folder: {**state, "teacher": None})
    with pytest.raises(ValueError, match=r"^the run in .* used a teacher without a config: pass teacher=\.\.\. to load it"):
        resume_arguments(run)
    assert resume_arguments(run, teacher="oracle")["teacher"] == "oracle"


def test_callback_load_takes_the_teacher_it_is_given(sac_run):
    run, _, _, _ = sac_run
    teacher = ScriptedTeacher(seed=5, eps_mistake=0.2)
    assert PreferenceCallback.load(run, teacher=teacher).teacher is teacher
    assert isinstance(PreferenceCallback.load(run).teacher, ScriptedTeacher)


def test_read_run_restores_the_checkpoint_s_vae_and_names_the_state_file_of_a_bad_reward_model(tmp_path, monkeypatch):
    import torch
    from stable_baselines3 import PPO

    import sb3_sequel.checkpoint as checkpoint
    from sb3_sequel.vae import SegmentVAE

    run = tmp_path / "run"
    env = _base_env()
    model = PPO("MlpPolicy", env, n_steps=256, batch_size=64, n_epochs=1, seed=0, policy_kwargs=dict(net_arch=[8]))
    cb = PreferenceCallback(augmentation="sequel", max_feedback=20, queries_per_session=10, feedback_freq=256,
                            segment_length=20, hidden_sizes=[8], min_segments=5, max_reward_steps=5, vae_epochs=1,
                            vae_max_steps=3, eval_queries=20, save_path=run, verbose=0)  # fmt: skip
    model.learn(512, callback=cb)
    manifest = read_manifest(str(run / "checkpoint"))
    saved = SegmentVAE.load(str(run / "checkpoint" / manifest["files"]["vae"]))
    data = checkpoint.read_run(run)
    assert data.vae is not None
    for (name, a), (_, b) in zip(data.vae.state_dict().items(), saved.state_dict().items()):
        assert torch.equal(a, b), name
    state = checkpoint.read_state(str(run / "checkpoint"), manifest)
    monkeypatch.setattr(checkpoint, "read_state", lambda folder, manifest=None: {**state, "reward_model": {"bad": 1}})
    state_file = os.path.join(run, "checkpoint", manifest["files"]["state"])
    with pytest.raises(ValueError, match=rf"^{state_file}: the reward model in it cannot be restored: "):
        checkpoint.read_run(run)
