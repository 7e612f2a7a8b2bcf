"""What a user sees around the loop: TensorBoard gets every session at its own step, enjoy reports the true
return, runs saved where a user looks."""

import os
import re
import subprocess
import sys

import gymnasium as gym
import pytest
from stable_baselines3 import PPO
from stable_baselines3.common.vec_env import DummyVecEnv

from sb3_sequel import PreferenceCallback, PreferenceRewardWrapper

SMALL = dict(hidden_sizes=(16,), eval_queries=20, segment_length=10, min_segments=4, max_reward_steps=5, verbose=0)


def _scalars(folder, tag):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    (run,) = [os.path.join(folder, d) for d in os.listdir(folder)]
    events = EventAccumulator(run)
    events.Reload()
    return [(e.step, e.value) for e in events.Scalars(tag)]


@pytest.mark.parametrize("background", [True, False])
def test_tensorboard_gets_every_session_at_its_own_timestep_the_last_one_too(background, tmp_path):
    env = PreferenceRewardWrapper(DummyVecEnv([lambda: gym.make("CartPole-v1")]))
    model = PPO("MlpPolicy", env, n_steps=512, batch_size=64, seed=0, tensorboard_log=str(tmp_path / "tb"),
                policy_kwargs=dict(net_arch=[16]))  # fmt: skip
    cb = PreferenceCallback(augmentation="none", max_feedback=100, queries_per_session=20, feedback_freq=1024,
                            background_training=background, save_path=tmp_path / "run", **SMALL)  # fmt: skip
    model.learn(5120, callback=cb)
    assert len(cb.history) == 5
    labels = _scalars(tmp_path / "tb", "preference/labels_used")
    assert labels == [(int(h["timesteps"]), float(h["labels_used"])) for h in cb.history]
    assert [v for _, v in labels] == [20.0, 40.0, 60.0, 80.0, 100.0]


def test_the_printed_replay_command_runs_headless_and_reports_the_true_return(tmp_path):
    env = {**os.environ, "MUJOCO_GL": "osmesa"}
    env.pop("DISPLAY", None)
    env.pop("WAYLAND_DISPLAY", None)
    train = subprocess.run(
        [sys.executable, "-m", "sb3_sequel.cli", "train", "--env", "InvertedPendulum-v5", "--method", "pref", "-n",
         "8192", "--no-progress", "--conf-file", os.path.join(os.path.dirname(__file__), "..", "hyperparams",
         "ppo_fast.yml"), "-f", str(tmp_path), "--pref", "feedback_freq:2048", "eval_queries:50"],
        capture_output=True, text=True, timeout=600, env=env, cwd=tmp_path,
    )  # fmt: skip
    assert train.returncode == 0, train.stderr[-3000:]
    replay = re.search(r"replay it: (python -m rl_zoo3\.enjoy .*)", train.stdout).group(1)
    assert replay.endswith("--no-render")  # no display here
    argv = [sys.executable, *replay.split()[1:], "-n", "600"]
    out = subprocess.run(argv, capture_output=True, text=True, timeout=600, env=env, cwd=tmp_path)
    assert out.returncode == 0, out.stderr[-3000:]
    assert "the episode rewards below are the environment's true reward" in out.stderr
    # InvertedPendulum-v5 pays 1 per step but 0 for the step that ends it: the true return is the length minus one
    pairs = re.findall(r"Episode Reward: ([-\d.]+)\s+Episode Length (\d+)", out.stdout)
    assert pairs and all(float(r) == float(n) - 1 for r, n in pairs), out.stdout[-2000:]
    learned = subprocess.run(argv, capture_output=True, text=True, timeout=600, cwd=tmp_path,
                             env={**env, "SB3_SEQUEL_ENJOY_REWARD": "learned"})  # fmt: skip
    pairs = re.findall(r"Episode Reward: ([-\d.]+)\s+Episode Length (\d+)", learned.stdout)
    assert pairs and any(float(r) != float(n) - 1 for r, n in pairs)


def test_a_wrapper_that_pays_the_true_reward_passes_it_through_and_refuses_training(tmp_path):
    import numpy as np

    env = PreferenceRewardWrapper(DummyVecEnv([lambda: gym.make("Pendulum-v1")]), pay="true")
    env.reset()
    _, reward, _, info = env.step(np.zeros((1, 1), dtype=np.float32))
    assert reward[0] == pytest.approx(info[0]["true_reward"]) and reward[0] != 0.0
    with pytest.raises(ValueError, match="pay must be one of"):
        PreferenceRewardWrapper(DummyVecEnv([lambda: gym.make("Pendulum-v1")]), pay="both")
    model = PPO("MlpPolicy", env, n_steps=64, batch_size=64)
    with pytest.raises(ValueError, match="pays pay='true'"):
        model.learn(64, callback=PreferenceCallback(save_path=tmp_path, **SMALL))


FAKE_TRITON = "import sys; assert 'mujoco' not in sys.modules, 'triton imported after MuJoCo'; sys.triton_first = True\n"


@pytest.mark.parametrize("gl", ["osmesa", "egl", "glfw"])
def test_import_sb3_sequel_imports_triton_before_mujoco_loads_mesa(gl, tmp_path):
    # a stand-in for the CUDA build's triton that fails if MuJoCo came first (the real one segfaults then)
    (tmp_path / "triton").mkdir()
    (tmp_path / "triton" / "__init__.py").write_text(FAKE_TRITON)
    code = "import sys, sb3_sequel, mujoco; print('triton' in sys.modules)"
    env = {**os.environ, "MUJOCO_GL": gl, "PYTHONPATH": f"{tmp_path}{os.pathsep}{os.environ.get('PYTHONPATH', '')}"}
    env.pop("PYOPENGL_PLATFORM", None)  # MuJoCo refuses a PyOpenGL platform other than its own backend
    if gl != "glfw":
        env["PYOPENGL_PLATFORM"] = gl
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, env=env)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.strip() == ("True" if gl in ("osmesa", "egl") else "False")


def test_mujoco_imported_before_sb3_sequel_is_warned_about(tmp_path):
    (tmp_path / "triton").mkdir()
    (tmp_path / "triton" / "__init__.py").write_text(FAKE_TRITON)
    code = "import mujoco, sb3_sequel"
    env = {**os.environ, "MUJOCO_GL": "osmesa", "PYTHONPATH": f"{tmp_path}{os.pathsep}{os.environ.get('PYTHONPATH', '')}"}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, env=env)
    assert out.returncode == 0 and "MuJoCo was imported with MUJOCO_GL=osmesa before triton" in out.stderr


def test_a_python_run_without_save_path_goes_to_runs_and_says_where(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    monkeypatch.delenv("SB3_LOGDIR", raising=False)
    env = PreferenceRewardWrapper(DummyVecEnv([lambda: gym.make("Pendulum-v1")]))
    model = PPO("MlpPolicy", env, n_steps=256, batch_size=64, seed=0, policy_kwargs=dict(net_arch=[16]))
    cb = PreferenceCallback(max_feedback=20, queries_per_session=20, feedback_freq=256, **{**SMALL, "verbose": 1})
    model.learn(512, callback=cb)
    assert os.path.dirname(cb.save_path) == "runs"
    assert re.fullmatch(r"ppo-Pendulum-v1-\d{8}-\d{6}", os.path.basename(cb.save_path))
    assert (tmp_path / cb.save_path / "preferences.npz").is_file() and (tmp_path / cb.save_path / "reward_model.pt").is_file()
    out = capsys.readouterr().out
    where = str(tmp_path / cb.save_path)
    assert f"run files (reward model, answers, checkpoint): {where}" in out and f"run saved in {where}" in out


def test_a_run_too_short_for_its_schedule_is_warned_with_the_setting_that_fits():
    from sb3_sequel.cli import schedule_note

    settings = dict(feedback_freq=20_000, queries_per_session=50, max_feedback=1000)
    note = schedule_note(settings, 10_000)
    assert note is not None and "1 feedback session(s)" in note and "50 of the 1000 labels" in note
    fit = int(re.search(r"--pref feedback_freq:(\d+)", note).group(1))
    assert schedule_note({**settings, "feedback_freq": fit}, 10_000) is None  # the suggestion spends the budget
    assert schedule_note(settings, 1_000_000) is None  # the paper's schedule at the paper's budget fits
    assert schedule_note(settings, "not a number") is None


def test_rough_edges_a_typo_an_undefined_accuracy_an_unknown_algorithm_one_session(capsys):
    from sb3_sequel import cli

    with pytest.raises(TypeError, match=r"PreferenceCallback has no setting 'tua' \(did you mean 'tau'\?\)"):
        PreferenceCallback(tua=0.9)
    with pytest.raises(
        TypeError, match=r"PreferenceRewardWrapper has no setting 'reward_modle' \(did you mean 'reward_model'\?\)"
    ):
        PreferenceRewardWrapper("Pendulum-v1", reward_modle=None)
    # a session line with no held-out pairs yet says n/a, not nan
    from sb3_sequel.config import PreferenceConfig
    from sb3_sequel.learner import PreferenceLearner

    line = PreferenceLearner(PreferenceConfig.from_flat()).summary({"timesteps": 2048.0, "loss": 0.5})
    assert "eval acc n/a" in line and "train acc n/a" in line and "loss 0.500" in line
    assert cli.main(["train", "--env", "Pendulum-v1", "--algo", "dqnn"]) == 2
    err = capsys.readouterr().err
    assert "unknown algorithm --algo 'dqnn' (did you mean 'dqn'?)" in err and "Traceback" not in err


def test_a_failed_validation_leaves_no_stray_entry_and_names_the_env_not_a_file_never_written(tmp_path, capsys):
    from sb3_sequel import cli

    code = cli.main(["train", "--env", "Pendulum-v1", "--method", "pref", "-f", str(tmp_path / "logs"),
                     "--pref", "feedback_frq:1000"])  # fmt: skip
    err = capsys.readouterr().err
    assert code == 2 and "did you mean 'feedback_freq'" in err
    assert "ppo-Pendulum-v1.yml" not in err.strip().splitlines()[-1]
    assert not (tmp_path / "logs" / "hyperparams").exists()


def test_train_without_rl_zoo_names_the_missing_extra(monkeypatch, capsys):
    import importlib.util

    from sb3_sequel import cli

    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "rl_zoo3" else real(name, *a))
    assert cli.main(["train", "--env", "Pendulum-v1"]) == 2
    assert "rl_zoo3 is not installed: pip install 'sb3-sequel[zoo]'" in capsys.readouterr().err


def test_the_command_line_help_does_not_wait_for_torch():
    # --help runs with the package's import alone: torch, SB3 and RL Zoo are imported by the commands that use them
    code = (
        "import sys, sb3_sequel.cli; print(sorted(m for m in ('torch', 'stable_baselines3', 'rl_zoo3') if m in sys.modules))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0 and out.stdout.strip() == "[]", out.stderr[-2000:]
    import sb3_sequel

    assert sb3_sequel.PreferenceCallback.__module__ == "sb3_sequel.callback"  # the public names still resolve
    with pytest.raises(AttributeError, match="has no attribute 'PreferenceCallbak'"):
        sb3_sequel.PreferenceCallbak  # noqa: B018


def test_verbosity_0_prints_one_hyperparameter_line_not_rl_zoo_s_dump(tmp_path):
    out = subprocess.run(
        [sys.executable, "-m", "sb3_sequel.cli", "train", "--env", "Pendulum-v1", "--method", "pref", "-n", "2048",
         "--no-progress", "-f", str(tmp_path), "--pref", "feedback_freq:1024", "eval_queries:20"],
        capture_output=True, text=True, timeout=600, env={**os.environ, "MUJOCO_GL": "osmesa"},
    )  # fmt: skip
    assert out.returncode == 0, out.stderr[-3000:]
    assert "Default hyperparameters for environment" not in out.stdout
    (line,) = [x for x in out.stdout.splitlines() if x.startswith("sb3-sequel: hyperparameters: n_timesteps=")]
    assert "config.yml (--verbose 1 prints them)" in line and "n_envs=" in line
    # one rollout of 4 envs x 1,024 steps: one session, said so ("1 session", not "1 sessions")
    assert ", in 1 session\n" in out.stdout and "1 sessions" not in out.stdout


def test_an_algorithm_setting_rl_zoo_would_crash_on_is_one_line(tmp_path, capsys):
    from sb3_sequel import cli

    code = cli.main(["train", "--env", "Pendulum-v1", "-f", str(tmp_path), "--hyperparams", "n_step:512"])
    err = capsys.readouterr().err
    assert code == 2 and "--hyperparams n_step: PPO has no such setting (did you mean 'n_steps'?)" in err
    assert "Traceback" not in err
