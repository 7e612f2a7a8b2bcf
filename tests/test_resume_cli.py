"""``sb3-sequel train --resume RUN_DIR``: a real RL Zoo run killed with SIGKILL continues in its own directory."""

import csv
import json
import os
import signal
import subprocess
import sys
import threading
import zipfile

import numpy as np
import pytest
import yaml

from sb3_sequel import PreferenceDataset, cli, plotting, zoo
from sb3_sequel.checkpoint import read_manifest

N_TIMESTEPS, N_STEPS, FEEDBACK_FREQ, QUERIES, BUDGET = 2560, 256, 512, 20, 80
# The YAML's callback settings differ from the command line's: a resume that re-read the YAML would break the schedule.
CONF = {
    "Pendulum-v1": {
        "normalize": True,
        "n_envs": 1,
        "policy": "MlpPolicy",
        "n_timesteps": 100_000,
        "n_steps": N_STEPS,
        "batch_size": 64,
        "n_epochs": 2,
        "policy_kwargs": "dict(net_arch=[16])",
        "vec_env_wrapper": "sb3_sequel.PreferenceRewardWrapper",
        "callback": [{"sb3_sequel.PreferenceCallback": {"teacher": "oracle", "max_feedback": 1000, "queries_per_session": 10,
                                                        "feedback_freq": 256, "min_segments": 5, "vae_max_steps": 5,
                                                        "vae_epochs": 1}}],
    }
}  # fmt: skip
TRAIN = ["train", "--env", "Pendulum-v1", "-f", "logs", "-n", str(N_TIMESTEPS), "--no-progress", "--verbose", "0",
         "--eval-freq", "-1", "--method", "sequel", "--teacher", "mistake", "--max-feedback", str(BUDGET),
         "--pref", "hidden_sizes:[16]", "eval_queries:50", "max_reward_steps:5", f"feedback_freq:{FEEDBACK_FREQ}",
         f"queries_per_session:{QUERIES}", "segment_length:20"]  # fmt: skip


def schedule():
    """Session timesteps the callback's schedule implies: the first rollout end, then every feedback_freq, within budget."""
    sessions, next_at = [], 0
    for t in range(N_STEPS, N_TIMESTEPS + 1, N_STEPS):  # PPO's rollout ends
        if t >= next_at and len(sessions) * QUERIES < BUDGET:
            sessions.append(t)
            next_at = t + FEEDBACK_FREQ
    return sessions


def monitor_rows(path):
    with open(path) as f:
        lines = f.read().splitlines()
    assert lines[0].startswith("#") and lines[1] == "r,l,t" and not any(line.startswith("#") for line in lines[2:])
    return [(float(r["r"]), int(r["l"]), float(r["t"])) for r in csv.DictReader(lines[1:])]


def agent_timesteps(path):
    with zipfile.ZipFile(path) as archive:
        return json.loads(archive.read("data"))["num_timesteps"]


def wait_for_checkpoint(folder, sessions, timeout=60.0):
    """Return as soon as the checkpoint in ``folder`` holds ``sessions`` sessions (polled: the run goes on meanwhile)."""
    import time

    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            if read_manifest(str(folder))["sessions"] >= sessions:
                return
        except (FileNotFoundError, ValueError):  # none yet
            pass
        time.sleep(0.02)
    raise AssertionError(f"no checkpoint of {sessions} sessions in {folder} after {timeout} s")


def test_sigkill_after_the_second_session_then_resume(tmp_path):
    conf = tmp_path / "pendulum.yml"
    conf.write_text(yaml.safe_dump(CONF))
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    proc = subprocess.Popen([sys.executable, "-m", "sb3_sequel.cli", *TRAIN, "--conf-file", str(conf)], cwd=tmp_path,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)  # fmt: skip
    watchdog = threading.Timer(120, proc.kill)
    watchdog.start()
    output = []
    for line in proc.stdout:
        output.append(line)
        if line.startswith("[sb3-sequel] session 2 "):  # its checkpoint follows at the next rollout start
            wait_for_checkpoint(tmp_path / "logs" / "ppo" / "Pendulum-v1_1" / "preference" / "checkpoint", sessions=2)
            proc.send_signal(signal.SIGKILL)
            break
    proc.wait(timeout=30)
    watchdog.cancel()
    assert proc.returncode == -signal.SIGKILL, "".join(output)[-3000:]
    run = tmp_path / "logs" / "ppo" / "Pendulum-v1_1"
    run_dir, pref = str(run), run / "preference"
    checkpoint = read_manifest(str(pref / "checkpoint"))
    assert checkpoint["sessions"] == 2 and not os.path.exists(run / "Pendulum-v1.zip")
    before = PreferenceDataset.load(pref / "preferences").arrays()
    asked_before = json.loads((pref / "progress.json").read_text())["labels_used"]
    rows_before = monitor_rows(run / "0.monitor.csv")
    saved_settings = {name: (run / "Pendulum-v1" / name).read_text() for name in ("args.yml", "config.yml")}
    conf.unlink()  # the run directory alone says what the run is
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()

    out = subprocess.run([sys.executable, "-m", "sb3_sequel.cli", "train", "--resume", run_dir, "--no-progress", "--verbose",
                          "0"], cwd=elsewhere, capture_output=True, text=True, env=env, timeout=300)  # fmt: skip
    assert out.returncode == 0, out.stdout[-2000:] + out.stderr[-3000:]
    assert f"resuming {run_dir} at {checkpoint['num_timesteps']} of {N_TIMESTEPS} timesteps" in out.stdout
    assert f"Run directory: {run_dir}\n" in out.stdout
    assert os.listdir(tmp_path / "logs" / "ppo") == ["Pendulum-v1_1"]  # no second run directory
    for name, text in saved_settings.items():
        assert (run / "Pendulum-v1" / name).read_text() == text

    # the budget is spent once, on the schedule: sessions feedback_freq apart, the counter continued from the checkpoint
    progress = json.loads((pref / "progress.json").read_text())
    steps = [int(h["timesteps"]) for h in progress["history"]]
    assert steps == schedule() and len(steps) == 4
    assert all(b - a >= FEEDBACK_FREQ for a, b in zip(steps, steps[1:]))
    assert progress["labels_used"] == len(steps) * QUERIES == BUDGET
    # every answer given before the kill is still there, unchanged, at the same index; none was asked twice
    after = PreferenceDataset.load(pref / "preferences").arrays()
    n = len(before["labels"])
    assert asked_before == 2 * QUERIES and 0 < n <= asked_before < len(after["labels"]) <= progress["labels_used"]
    for key in ("labels", "seg0_obs", "seg1_obs", "seg0_actions", "seg1_actions", "sessions"):
        np.testing.assert_array_equal(after[key][:n], before[key])
    assert np.bincount(after["sessions"].astype(int)).max() <= QUERIES and set(after["sessions"][n:]) == {2, 3}
    assert agent_timesteps(run / "Pendulum-v1.zip") >= N_TIMESTEPS

    # one Monitor file, in time order: the episodes that ended by the checkpoint, then the resumed run's
    rows = monitor_rows(run / "0.monitor.csv")
    kept = next(i for i, row in enumerate(rows) if row[2] > 0)
    assert 0 < kept <= len(rows_before) and len(rows) > kept
    assert [row[:2] for row in rows[:kept]] == [row[:2] for row in rows_before[:kept]]
    assert all(a[2] < b[2] for a, b in zip(rows, rows[1:]))
    assert kept * 200 <= checkpoint["num_timesteps"] and sum(length for _, length, _ in rows) <= N_TIMESTEPS
    (found,) = plotting.find_runs([tmp_path / "logs"])  # one run per seed for `sb3-sequel plot`
    returns_steps, _ = found.returns()
    assert len(returns_steps) == len(rows) and returns_steps[-1] > N_TIMESTEPS - 2 * 200


def test_a_true_reward_run_killed_with_sigkill_continues_from_its_run_checkpoint(tmp_path):
    import time

    conf = tmp_path / "pendulum.yml"
    conf.write_text(yaml.safe_dump(CONF))  # its PreferenceCallback is dropped by --method true
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    n, every = 8192, 1024
    cmd = [sys.executable, "-m", "sb3_sequel.cli", "train", "--env", "Pendulum-v1", "--method", "true", "-f", "logs",
           "-n", str(n), "--no-progress", "--verbose", "0", "--eval-freq", "-1", "--checkpoint-freq", str(every),
           "--conf-file", str(conf)]  # fmt: skip
    proc = subprocess.Popen(cmd, cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)
    run = tmp_path / "logs" / "ppo" / "Pendulum-v1_1"
    manifest_path = run / "checkpoint" / "manifest.json"
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and proc.poll() is None:  # the manifest is renamed into place, never half
        if manifest_path.exists() and json.loads(manifest_path.read_text())["generation"] >= 1:
            proc.send_signal(signal.SIGKILL)
            break
        time.sleep(0.01)
    output = proc.communicate(timeout=30)[0]
    assert proc.returncode == -signal.SIGKILL, output[-3000:]
    checkpoint = read_manifest(str(run / "checkpoint"))
    done = checkpoint["num_timesteps"]
    assert done % every == 0 and every <= done < n and not (run / "Pendulum-v1.zip").exists()
    callbacks = dict(zoo.load_run_file(str(run / "Pendulum-v1" / "config.yml")))["callback"]
    assert callbacks == [{"sb3_sequel.RunCheckpoint": {"checkpoint_freq": every, "save_path": "auto"}}]
    rows_before = monitor_rows(run / "0.monitor.csv")
    conf.unlink()

    out = subprocess.run([sys.executable, "-m", "sb3_sequel.cli", "train", "--resume", str(run), "--no-progress",
                          "--verbose", "0"], cwd=tmp_path, capture_output=True, text=True, env=env, timeout=300)  # fmt: skip
    assert out.returncode == 0, out.stdout[-2000:] + out.stderr[-3000:]
    assert f"resuming {run} at {done} of {n} timesteps" in out.stdout
    assert os.listdir(tmp_path / "logs" / "ppo") == ["Pendulum-v1_1"]
    assert agent_timesteps(run / "Pendulum-v1.zip") == n  # the clock went on from the checkpoint: n in all, not n + done
    after = read_manifest(str(run / "checkpoint"))  # the generations went on every `every` timesteps
    assert (after["generation"], after["num_timesteps"]) == (checkpoint["generation"] + (n - every - done) // every,
                                                             n - every)  # fmt: skip
    rows = monitor_rows(run / "0.monitor.csv")  # the episodes that ended by the checkpoint, then the resumed run's
    kept = next(i for i, row in enumerate(rows) if row[2] > 0)
    assert [row[:2] for row in rows[:kept]] == [row[:2] for row in rows_before[:kept]]
    assert all(a[2] < b[2] for a, b in zip(rows, rows[1:])) and sum(length for _, length, _ in rows) <= n
    assert plotting.summarize(str(run))["episodes"] == len(rows)


def test_method_true_with_checkpoint_freq_0_writes_no_checkpoint_and_the_period_is_given_once(tmp_path, capfd):
    conf = tmp_path / "pendulum.yml"
    conf.write_text(yaml.safe_dump(CONF))
    base = ["train", "--env", "Pendulum-v1", "-f", str(tmp_path / "logs"), "-n", "512", "--no-progress", "--verbose",
            "0", "--eval-freq", "-1", "--conf-file", str(conf)]  # fmt: skip
    assert cli.main([*base, "--method", "true", "--checkpoint-freq", "0"]) == 0
    run = tmp_path / "logs" / "ppo" / "Pendulum-v1_1"
    assert "callback" not in dict(zoo.load_run_file(str(run / "Pendulum-v1" / "config.yml")))
    assert not (run / "checkpoint").exists()
    capfd.readouterr()
    assert cli.main([*base, "--method", "true", "--checkpoint-freq", "-1"]) == 2
    assert "--checkpoint-freq must be a number of timesteps (0 or more), got -1" in capfd.readouterr().err
    assert cli.main([*base, "--checkpoint-freq", "256", "--pref", "checkpoint_freq:512"]) == 2
    assert "give the checkpoint period once: --checkpoint-freq or --pref checkpoint_freq:N" in capfd.readouterr().err


# ------------------------------------------------------------------------------------------------ mistakes
def _fake_run(tmp_path, callback=True):
    run_dir = tmp_path / "logs" / "ppo" / "Pendulum-v1_1"
    (run_dir / "Pendulum-v1").mkdir(parents=True)
    config = {"n_timesteps": 1000, "policy": "MlpPolicy"}
    if callback:
        config["vec_env_wrapper"] = [{"sb3_sequel.PreferenceRewardWrapper": {"reward_model": "x/preference/reward_model.pt"}}]
        config["callback"] = [{"sb3_sequel.PreferenceCallback": {"max_feedback": 40, "queries_per_session": 10}}]
    (run_dir / "Pendulum-v1" / "config.yml").write_text(yaml.safe_dump(config))
    (run_dir / "Pendulum-v1" / "args.yml").write_text(yaml.safe_dump({"env": "Pendulum-v1", "algo": "ppo", "seed": 0}))
    return str(run_dir)


@pytest.mark.parametrize(
    ("setup", "extra", "message"),
    [
        (lambda tmp: str(tmp / "nothing"), [], "nothing is not a folder"),
        (lambda tmp: str(tmp), [], "is not an RL Zoo run directory (no <env>/args.yml and <env>/config.yml)"),
        (_fake_run, [], "holds no checkpoint (no "),
        (lambda tmp: _fake_run(tmp, callback=False), [], "holds no checkpoint: it was trained without a PreferenceCallback "
         "or a RunCheckpoint"),
        (_fake_run, ["--env", "Hopper-v5", "--seed", "1"], "with the settings it was started with: drop --env --seed"),
    ],
)  # fmt: skip
def test_resume_mistakes_are_one_line(tmp_path, setup, extra, message, capfd):
    run_dir = setup(tmp_path)
    assert cli.main(["train", "--resume", run_dir, *extra]) == 2
    err = capfd.readouterr().err
    assert err.count("\n") == 1 and err.startswith("sb3-sequel: error: ") and message in err, err


def test_train_needs_env_or_resume(capfd):
    assert cli.main(["train"]) == 2
    assert capfd.readouterr().err == "sb3-sequel: error: train needs --env ENV (or --resume RUN_DIR)\n"


# ------------------------------------------------------------------------------------------- Monitor files
def test_monitor_files_keep_the_episodes_before_the_checkpoint_in_time_order(tmp_path):
    from stable_baselines3.common.monitor import ResultsWriter

    path = tmp_path / "0.monitor.csv"
    path.write_text('#{"t_start": 1000.0, "env_id": "Pendulum-v1"}\nr,l,t\n-1.0,200,1.5\n-2.0,200,2.5\n-3.0,200,3.5\n-4.0,2')
    assert zoo.continue_monitor_files(tmp_path, until=1002.5, now=2000.0) == 2
    lines = path.read_text().splitlines()
    assert json.loads(lines[0][1:]) == {"t_start": 2000.0, "env_id": "Pendulum-v1"}
    assert lines[1:] == ["r,l,t", "-1.0,200,-998.5", "-2.0,200,-997.5"]  # absolute times 1001.5 and 1002.5 kept
    writer = ResultsWriter(str(path), extra_keys=(), override_existing=False)  # what the resumed Monitor does
    writer.write_row({"r": -5.0, "l": 100, "t": 0.25})
    writer.close()
    steps, returns = plotting.Run(str(tmp_path), "Pendulum-v1", "ppo", "sequel", 0).returns()
    np.testing.assert_array_equal(steps, [200, 400, 500])
    np.testing.assert_array_equal(returns, [-1.0, -2.0, -5.0])


def test_a_resumed_eval_callback_goes_on_from_the_evaluations_up_to_the_checkpoint(tmp_path):
    import gymnasium as gym
    from stable_baselines3 import PPO
    from stable_baselines3.common.callbacks import EvalCallback
    from stable_baselines3.common.monitor import Monitor

    from sb3_sequel.zoo_manager import continue_evaluations

    path = tmp_path / "evaluations.npz"
    # three evaluations of the killed run; the checkpoint was at 250 steps, so the third is done again
    np.savez(path, timesteps=[100, 200, 300], results=[[5.0, 7.0], [1e6, 1e6], [9e6, 9e6]], ep_lengths=[[9, 9]] * 3)
    callback = EvalCallback(Monitor(gym.make("CartPole-v1")), eval_freq=64, n_eval_episodes=2, log_path=str(tmp_path),
                            best_model_save_path=str(tmp_path), verbose=0)  # fmt: skip
    assert continue_evaluations(callback, str(path), done=250) == 2
    assert callback.evaluations_timesteps == [100, 200] and callback.best_mean_reward == 1e6
    model = PPO("MlpPolicy", gym.make("CartPole-v1"), n_steps=64, batch_size=64, n_epochs=1, seed=0)
    model.num_timesteps = 250
    model.learn(64, callback=callback, reset_num_timesteps=False)
    with np.load(path) as data:  # the two kept, then this run's own: nothing of the run before is lost
        assert data["timesteps"].tolist() == [100, 200, 314] and data["results"][:2].tolist() == [[5, 7], [1e6, 1e6]]
    assert not (tmp_path / "best_model.zip").exists()  # a CartPole return does not beat the earlier best
    assert continue_evaluations(callback, str(tmp_path / "none.npz"), done=250) == 0  # a run never evaluated
