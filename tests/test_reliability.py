import json
import os
import signal
import subprocess
import sys

import gymnasium as gym
import numpy as np
import pytest
import torch
from stable_baselines3 import PPO
from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv

from sb3_sequel import PreferenceCallback, PreferenceDataset, PreferenceRewardWrapper, Teacher
from sb3_sequel.checkpoint import read_manifest
from sb3_sequel.wrapper import EnvWorkerDiedError

SCRIPT = os.path.join(os.path.dirname(__file__), "scripts", "train_pendulum.py")


def _sessions(run_dir):
    with open(os.path.join(run_dir, "progress.json")) as f:
        return json.load(f)


def test_sigkill_after_the_second_session_then_resume(tmp_path):
    run = str(tmp_path / "run")
    proc = subprocess.Popen(
        [sys.executable, SCRIPT, run, "4000"], stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True
    )
    for line in proc.stdout:
        if line.startswith("[sb3-sequel] session 2 "):
            break
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=30)
    manifest = read_manifest(os.path.join(run, "checkpoint"))
    assert manifest["sessions"] >= 2
    before = PreferenceDataset.load(os.path.join(run, "preferences"))
    asked_before = _sessions(run)["labels_used"]
    answered = before.arrays()
    held_before = PreferenceDataset.load(os.path.join(run, "holdout")).arrays()
    out = subprocess.run([sys.executable, SCRIPT, run, "4000", "--resume"], capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-3000:]
    progress = _sessions(run)
    after = PreferenceDataset.load(os.path.join(run, "preferences"))
    # the budget is spent exactly once: 6 sessions of 20 queries, none asked twice
    assert progress["labels_used"] == 120 and progress["sessions"] == 6
    held = PreferenceDataset.load(os.path.join(run, "holdout"))
    # the mistake teacher answers every query: a quarter of the 120 answers is held out, the rest trained on
    assert (len(after), len(held)) == (90, 30)
    # every answer given before the kill is still there, unchanged, at the same place (held-out ones too)
    for key in ("labels", "seg0_obs", "seg1_obs"):
        np.testing.assert_array_equal(after.arrays()[key][: len(before)], answered[key])
        np.testing.assert_array_equal(held.arrays()[key][: len(held_before[key])], held_before[key])
    steps = [h["timesteps"] for h in progress["history"]]
    assert steps == sorted(steps) and len(steps) == 6
    # the schedule continued from where it stopped: sessions stay feedback_freq apart, timesteps never restart
    assert all(b - a >= 512 for a, b in zip(steps, steps[1:]))
    assert asked_before <= 120


def _run(seed, tmp_path, name):
    env = PreferenceRewardWrapper(DummyVecEnv([lambda: gym.make("Pendulum-v1")]))
    model = PPO("MlpPolicy", env, n_steps=256, batch_size=64, seed=seed, policy_kwargs=dict(net_arch=[16]))
    cb = PreferenceCallback(
        "noisy",
        max_feedback=60,
        queries_per_session=20,
        feedback_freq=500,
        segment_length=20,
        hidden_sizes=[16],
        eval_queries=50,
        min_segments=5,
        save_path=tmp_path / name,
        seed=seed,
        augmentation="sequel",
        vae_max_steps=10,
        max_reward_steps=10,
        verbose=0,
    )
    model.learn(1536, callback=cb)
    return cb


def test_same_seed_same_labels_synthesized_queries_and_weights(tmp_path):
    a, b = _run(3, tmp_path, "a"), _run(3, tmp_path, "b")
    np.testing.assert_array_equal(a.dataset.labels, b.dataset.labels)
    np.testing.assert_array_equal(a.dataset.segments(0).obs, b.dataset.segments(0).obs)
    assert len(a.synthesized) > 0
    torch.testing.assert_close(a.synthesized.pairs.f0, b.synthesized.pairs.f0, rtol=0, atol=0)
    for pa, pb in zip(a.reward_model.ensemble.parameters(), b.reward_model.ensemble.parameters()):
        torch.testing.assert_close(pa, pb, rtol=0, atol=0)
    c = _run(4, tmp_path, "c")
    assert not np.array_equal(a.dataset.segments(0).obs, c.dataset.segments(0).obs)


class _FailingTeacher(Teacher):
    name = "failing"

    def __init__(self):
        self.calls = 0

    def label(self, seg0, seg1):
        self.calls += 1
        if self.calls == 2:
            raise RuntimeError("the labeling service is down")
        return (seg1.returns() > seg0.returns()).astype(float)


def _fault_callback(teacher, feedback_freq, tmp_path):
    """A small callback for the fault tests: 20 queries a session, saving into tmp_path."""
    return PreferenceCallback(
        teacher,
        max_feedback=100,
        queries_per_session=20,
        feedback_freq=feedback_freq,
        segment_length=20,
        hidden_sizes=[16],
        eval_queries=0,
        min_segments=5,
        save_path=tmp_path,
        verbose=0,
    )


def test_teacher_exception_stops_training_with_consistent_data(tmp_path):
    env = PreferenceRewardWrapper(gym.make("Pendulum-v1"))
    model = PPO("MlpPolicy", env, n_steps=256, batch_size=64, seed=0, policy_kwargs=dict(net_arch=[16]))
    cb = _fault_callback(_FailingTeacher(), 256, tmp_path)
    with pytest.raises(RuntimeError, match="labeling service"):
        model.learn(2048, callback=cb)
    ds = PreferenceDataset.load(tmp_path / "preferences")
    assert len(ds) == 20 and _sessions(tmp_path)["labels_used"] == 20
    assert read_manifest(os.path.join(tmp_path, "checkpoint"))["labels_used"] == 20


class _Crash(gym.Wrapper):
    def step(self, action):
        if getattr(self, "t", 0) == 300:
            os._exit(1)  # the worker process dies
        self.t = getattr(self, "t", 0) + 1
        return self.env.step(action)


def test_dead_subprocess_worker_stops_training_with_consistent_data(tmp_path):
    venv = PreferenceRewardWrapper(SubprocVecEnv([lambda: _Crash(gym.make("Pendulum-v1")) for _ in range(2)]))
    model = PPO("MlpPolicy", venv, n_steps=128, batch_size=64, seed=0, policy_kwargs=dict(net_arch=[16]))
    cb = _fault_callback("oracle", 128, tmp_path)
    with pytest.raises(EnvWorkerDiedError, match="worker process died"):
        model.learn(2048, callback=cb)
    ds = PreferenceDataset.load(tmp_path / "preferences")
    assert len(ds) == _sessions(tmp_path)["labels_used"] > 0
