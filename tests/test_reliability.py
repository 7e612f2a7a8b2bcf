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
from sb3_sequel.checkpoint import read_manifest, read_run
from sb3_sequel.wrapper import EnvWorkerDiedError

SCRIPT = os.path.join(os.path.dirname(__file__), "scripts", "train_pendulum.py")


def _sessions(run_dir):
    with open(os.path.join(run_dir, "progress.json")) as f:
        return json.load(f)


def test_sigkill_after_the_second_session_then_resume(tmp_path):
    run = str(tmp_path / "run")
    # unbuffered: the session line must arrive when it is printed, not when a block-buffered pipe fills at the end
    proc = subprocess.Popen(
        [sys.executable, SCRIPT, run, "4000"],
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
        text=True,
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
    )
    for line in proc.stdout:
        if line.startswith("[sb3-sequel] session 2 "):
            break
    proc.send_signal(signal.SIGKILL)
    assert " 40/120 labels" in line
    proc.wait(timeout=30)
    manifest = read_manifest(os.path.join(run, "checkpoint"))
    # session 2's checkpoint is written at the next rollout start, once PPO has trained on the rollout: the signal
    # lands before it (the checkpoint is session 1's) or after it; the resume trains on the answers it had not seen
    assert manifest["sessions"] in (1, 2)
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
    # every session that ended has its statistics (a session 3 killed in its training has none; its answers count)
    assert steps == sorted(steps) and len(steps) == 6 - (asked_before - 40) // 20
    # the schedule continued from where it stopped: sessions stay feedback_freq apart, timesteps never restart
    assert all(b - a >= 512 for a, b in zip(steps, steps[1:]))
    # killed mid-run: session 2 had asked 40 queries when it printed its line; at most session 3 (which stores its 20
    # answers before training, ≥ 256 steps and a PPO update later) began before the signal landed. The resumed
    # process asked the rest, so the budget was spent across the kill.
    assert asked_before in (40, 60)
    recovered = sum(r["recovered_sessions"] for r in progress["recoveries"])
    assert recovered == asked_before // 20 - manifest["sessions"]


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


# ------------------------------------------------------------------------------------------- corruption suite
# A real `sb3-sequel train` run, stopped before its end (its final agent removed, as a kill leaves it), with two
# checkpoint generations (sessions at 256 and 768 steps); each case damages one part of it, then resumes.
RUN_ARGS = ["--env", "Pendulum-v1", "--method", "sequel", "-n", "1024", "--no-progress", "--eval-freq", "-1",
            "--max-feedback", "40", "--pref", "hidden_sizes:[16]", "eval_queries:20", "max_reward_steps:5",
            "vae_max_steps:5", "vae_epochs:1", "feedback_freq:512", "queries_per_session:20", "min_segments:4",
            "holdout_fraction:0.25", "teacher:mistake",
            "--hyperparams", "normalize:True", "n_envs:1", "n_steps:256", "batch_size:64", "n_epochs:1",
            "policy_kwargs:dict(net_arch=[16])"]  # fmt: skip


@pytest.fixture(scope="module")
def stopped_run(tmp_path_factory):
    import contextlib
    import io

    from sb3_sequel import cli

    folder = tmp_path_factory.mktemp("stopped")
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        assert cli.main(["train", *RUN_ARGS, "-f", str(folder / "logs")]) == 0
    run = folder / "logs" / "ppo" / "Pendulum-v1_1"
    os.unlink(run / "Pendulum-v1.zip")
    manifest = read_manifest(str(run / "preference" / "checkpoint"))
    # generation 0 was written before the first question, 1 and 2 after the two sessions
    assert manifest["generation"] == 2 and manifest["previous"]["generation"] == 1
    return run


def _snapshot(folder):
    out = {}
    for root, _, files in os.walk(folder):
        for name in files:
            path = os.path.join(root, name)
            with open(path, "rb") as f:
                out[os.path.relpath(path, folder)] = f.read()
    return out


def _generation_files(run, key):
    manifest = json.loads((run / "preference" / "checkpoint" / "manifest.json").read_text())
    return [manifest["files"][key], manifest["previous"]["files"][key]]


def _truncate(path):
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])


def _flip(path, n=64):
    data = bytearray(path.read_bytes())
    for i in range(n):
        data[(i * 997 + 100) % len(data)] ^= 0xFF
    path.write_bytes(bytes(data))


def _edit_json(path, change):
    path.write_text(json.dumps(change(json.loads(path.read_text()))))


def _newest(key, damage):
    def apply(run):
        damage(run / "preference" / "checkpoint" / _generation_files(run, key)[0])

    return apply


def _both(key, damage):
    def apply(run):
        for name in _generation_files(run, key):
            damage(run / "preference" / "checkpoint" / name)

    return apply


def _nan_in_obs(run):
    base = run / "preference" / "preferences.npz"
    with np.load(base) as data:
        arrays = {k: data[k] for k in data.files}
    arrays["seg0_obs"][3, 5, 0] = np.nan
    np.savez(base, **arrays)


def _npz_edit(name, change):
    def apply(run):
        path = run / "preference" / name
        with np.load(path) as data:
            arrays = {k: data[k] for k in data.files}
        change(arrays)
        np.savez(path, **arrays)

    return apply


def _flip_session(arrays):
    arrays["sessions"][-1] ^= 1 << 40  # one bit of one answer's session index


def _deep_json(path):
    path.write_text("[" * 100_000 + "]" * 100_000)


def _manifest(change):
    return lambda run: _edit_json(run / "preference" / "checkpoint" / "manifest.json", change)


def _drop_files(m):
    m.pop("files"), m["previous"].pop("files")
    return m


CASES = {
    # the newest generation damaged: resume falls back to the previous one and says so
    "state truncated": (_newest("state", _truncate), "using generation 1"),
    "state deleted": (_newest("state", os.unlink), "using generation 1"),
    "vae bytes flipped": (_newest("vae", _flip), "using generation 1"),
    "agent truncated": (_newest("agent", _truncate), "using generation 1"),
    "vecnormalize truncated": (_newest("vecnormalize", _truncate), "using generation 1"),
    # both generations damaged, or a file outside the checkpoint: refused, naming the file
    "state truncated twice": (_both("state", _truncate), "does not match its checksum"),
    "vae flipped twice": (_both("vae", _flip), "does not match its checksum"),
    "manifest truncated": (_truncate_manifest := lambda run: _truncate(run / "preference/checkpoint/manifest.json"),
                           "manifest.json is corrupted"),
    "manifest wrong version": (_manifest(lambda m: {**m, "version": 99}), "is not an sb3-sequel checkpoint of version 1"),
    "manifest files missing": (_manifest(_drop_files), 'its "files" must map names to file names'),
    "manifest files a list": (_manifest(lambda m: {**m, "files": [1], "previous": None}), 'its "files" must map names'),
    "manifest names another folder": (
        _manifest(lambda m: {**m, "files": {**m["files"], "state": "../progress.json"}, "previous": None}),
        "which is not a file of the checkpoint folder"),
    "checkpoint deleted": (lambda run: __import__("shutil").rmtree(run / "preference" / "checkpoint"), "holds no checkpoint"),
    "preferences.npz truncated": (lambda run: _truncate(run / "preference/preferences.npz"),
                                  "preferences.npz is not a readable preference array file"),
    "preferences.json truncated": (lambda run: _truncate(run / "preference/preferences.json"),
                                   "preferences.json is not valid JSON"),
    "preferences.json wrong version": (lambda run: _edit_json(run / "preference/preferences.json",
                                                              lambda m: {**m, "version": 99}), "format version"),
    "preferences with NaN": (_nan_in_obs, "array 'seg0_obs' holds NaN or infinite values"),
    "preferences.npz deleted": (lambda run: os.unlink(run / "preference/preferences.npz"), "preferences.npz are missing"),
    "holdout.npz truncated": (lambda run: _truncate(run / "preference/holdout.npz"),
                              "holdout.npz is not a readable preference array file"),
    "progress.json truncated": (lambda run: _truncate(run / "preference/progress.json"), "progress.json is not valid JSON"),
    "progress.json wrong types": (lambda run: _edit_json(run / "preference/progress.json", lambda m: [m]),
                                  "progress.json is not an sb3-sequel progress file"),
    "preferences session index bit flipped": (_npz_edit("preferences.npz", _flip_session), "outside 0..39"),
    "holdout session index bit flipped": (_npz_edit("holdout.npz", _flip_session), "outside 0..39"),
    "preferences.npz extra member": (_npz_edit("preferences.npz", lambda a: a.update(extra=np.zeros(3))),
                                     "unknown member 'extra.npy'"),
    "progress.json nested deeply": (lambda run: _deep_json(run / "preference/progress.json"),
                                    "progress.json is not valid JSON"),
    "manifest nested deeply": (lambda run: _deep_json(run / "preference/checkpoint/manifest.json"),
                               "manifest.json is corrupted"),
    "preferences.json nested deeply": (lambda run: _deep_json(run / "preference/preferences.json"),
                                       "preferences.json is not valid JSON"),
    "config.yml truncated": (lambda run: (run / "Pendulum-v1/config.yml").write_text("!!python/object:os.system\n: ["),
                             "cannot read the settings saved in"),
}  # fmt: skip


@pytest.mark.parametrize("case", list(CASES))
def test_a_damaged_run_is_refused_or_falls_back_and_no_other_file_changes(case, stopped_run, tmp_path, capsys):
    import shutil

    from sb3_sequel import cli

    run = tmp_path / "run"
    shutil.copytree(stopped_run, run)
    damage, expected = CASES[case]
    damage(run)
    before = _snapshot(run)
    answers = len(PreferenceDataset.load(run / "preference" / "preferences")) if "preferences" not in case else None
    code = cli.main(["train", "--resume", str(run), "--no-progress"])
    captured = capsys.readouterr()
    if expected.startswith("using generation"):  # fell back: the run continued from the previous generation
        assert code == 0, captured.err[-2000:]
        assert "is damaged" in captured.err and expected in captured.err
        assert len(PreferenceDataset.load(run / "preference" / "preferences")) >= answers
        return
    assert code == 2
    last = captured.err.strip().splitlines()[-1]
    assert last.startswith("sb3-sequel: error: ") and expected in last, captured.err[-2000:]
    assert "Traceback" not in captured.err
    assert _snapshot(run) == before  # refused before anything was written: every file byte-identical


def test_a_restore_that_fails_inside_training_writes_nothing(stopped_run, tmp_path):
    import shutil

    run = tmp_path / "run"
    shutil.copytree(stopped_run, run)
    pref = run / "preference"
    before = _snapshot(run)
    env = PreferenceRewardWrapper(DummyVecEnv([lambda: gym.make("Pendulum-v1")]))
    model = PPO("MlpPolicy", env, n_steps=256, batch_size=64, policy_kwargs=dict(net_arch=[16]))
    cb = PreferenceCallback.load(pref, segment_length=30, verbose=0)  # not the checkpoint's segments
    with pytest.raises(ValueError, match="stores segments of shape"):
        model.learn(512, callback=cb)
    cb.on_training_end()  # what RL Zoo's `finally` does
    cb.save()
    assert cb.checkpoint() is None
    assert _snapshot(run) == before


class _Payload:
    """Pickles to a call of os.mkdir(marker): what a shared file could hide."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return (os.mkdir, (self.marker,))


def _load_paths(run_pref):
    from sb3_sequel import RewardModel
    from sb3_sequel.checkpoint import read_state
    from sb3_sequel.vae import SegmentVAE

    def make_env():
        return DummyVecEnv([lambda: gym.make("Pendulum-v1")])

    return {
        "RewardModel.load": ("reward_model.pt", lambda p: RewardModel.load(p)),
        "wrapper reward_model=path": ("reward_model.pt", lambda p: PreferenceRewardWrapper(make_env(), reward_model=str(p))),
        "PreferenceRewardWrapper.load": ("wrapper.pt", lambda p: PreferenceRewardWrapper.load(p, make_env())),
        "SegmentVAE.load": ("vae.pt", lambda p: SegmentVAE.load(p)),
        "read_state": ("checkpoint/state", lambda p: read_state(str(run_pref / "checkpoint"))),
        "PreferenceCallback.load": ("checkpoint/state", lambda p: PreferenceCallback.load(run_pref)),
    }


@pytest.mark.parametrize("path_name", ["RewardModel.load", "wrapper reward_model=path", "PreferenceRewardWrapper.load",
                                       "SegmentVAE.load", "read_state", "PreferenceCallback.load"])  # fmt: skip
def test_a_file_that_would_run_code_is_refused_on_every_load_path(path_name, stopped_run, tmp_path):
    import hashlib
    import shutil

    run = tmp_path / "run"
    shutil.copytree(stopped_run, run)
    pref = run / "preference"
    marker = tmp_path / "payload-ran"
    name, load = _load_paths(pref)[path_name]
    payload = {"format": "sb3_sequel.reward_model", "config": _Payload(marker)}
    if name == "checkpoint/state":  # the attacker also rewrites the manifest's checksums
        manifest_path = pref / "checkpoint" / "manifest.json"
        manifest = json.loads(manifest_path.read_text())
        target = pref / "checkpoint" / manifest["files"]["state"]
        torch.save(payload, target)
        manifest["sha256"]["state"] = hashlib.sha256(target.read_bytes()).hexdigest()
        manifest_path.write_text(json.dumps(manifest))
    else:
        target = pref / name
        torch.save(payload, target)
    with pytest.raises(ValueError, match="holds objects other than tensors and arrays .refused, nothing from it was run."):
        load(target)
    assert not marker.exists()


def test_files_written_by_this_version_load_safely(stopped_run, tmp_path):
    from sb3_sequel import RewardModel
    from sb3_sequel.vae import SegmentVAE

    pref = stopped_run / "preference"
    model = RewardModel.load(pref / "reward_model.pt")
    assert model.n_updates > 0
    env = PreferenceRewardWrapper(DummyVecEnv([lambda: gym.make("Pendulum-v1")]), reward_model=model)
    env.save(tmp_path / "wrapper.pt")
    again = PreferenceRewardWrapper.load(tmp_path / "wrapper.pt", DummyVecEnv([lambda: gym.make("Pendulum-v1")]))
    assert again.reward_model.n_updates == model.n_updates
    assert SegmentVAE.load(pref / "vae.pt").segment_length == 50  # the preference block's segments
    assert PreferenceCallback.load(pref).resume_from == str(pref)


def test_answers_saved_after_the_last_checkpoint_are_kept_and_counted_on_resume(tmp_path, monkeypatch):
    from sb3_sequel import callback as callback_module
    from sb3_sequel.checkpoint import load_agent

    run = tmp_path / "run"
    env = PreferenceRewardWrapper(DummyVecEnv([lambda: gym.make("Pendulum-v1")]))
    model = PPO("MlpPolicy", env, n_steps=256, batch_size=64, seed=0, policy_kwargs=dict(net_arch=[16]))
    cb = _fault_callback("oracle", 256, run)
    cb.max_feedback = 60
    model.learn(256, callback=cb)  # session 1, checkpointed
    assert read_manifest(str(run / "checkpoint"))["labels_used"] == 20

    def killed(*args, **kwargs):
        raise RuntimeError("killed while writing the checkpoint")

    monkeypatch.setattr(callback_module, "write_checkpoint", killed)
    with pytest.raises(RuntimeError, match="killed while writing"):
        model.learn(256, callback=cb, reset_num_timesteps=False)  # session 2: answers saved, checkpoint never written
    monkeypatch.undo()
    on_disk = PreferenceDataset.load(run / "preferences")
    assert len(on_disk) == 40 and read_manifest(str(run / "checkpoint"))["labels_used"] == 20
    checkpoint_updates = read_run(run).reward_model.n_updates
    resumed = PreferenceCallback.load(run)
    wrapper = PreferenceRewardWrapper(DummyVecEnv([lambda: gym.make("Pendulum-v1")]))
    agent = load_agent(run, PPO, wrapper)
    paid_at_restore, recover = [], resumed._train_on_recovered_answers

    def watched(recovered):
        recover(recovered)
        paid_at_restore.append((recovered, wrapper.reward_snapshot.version, resumed.reward_model.n_updates))

    resumed._train_on_recovered_answers = watched
    # the agent restarts from the checkpoint (256 steps); the schedule from the answers (next session at 768)
    agent.learn(512, callback=resumed, reset_num_timesteps=False)
    # session 2's answers are in D_l and in the budget: the budget is spent by exactly one more session
    assert resumed.labels_used == 60 and len(resumed.dataset) == 60
    # and they were trained on before the agent's first step, and paid from then on (not only from session 3 on)
    ((recovered, paid, updates),) = paid_at_restore
    assert recovered == 1 and paid == updates > checkpoint_updates
    ((recovery,),) = [resumed.recoveries]
    assert recovery["timesteps"] == recovery["published_at"] == 256 and recovery["labels_used"] == 40
    assert recovery["recovered_sessions"] == 1 and 0 < recovery["train_accuracy"] <= 1
    # session 2 ended (its statistics are in progress.json) before its checkpoint failed: they are kept
    assert [h["timesteps"] for h in resumed.history] == [256, 512, 768] and resumed.history[-1]["sessions"] == 3
    with open(run / "progress.json") as f:
        assert json.load(f)["recoveries"] == [json.loads(json.dumps(recovery))]
    after = PreferenceDataset.load(run / "preferences")
    np.testing.assert_array_equal(after.arrays()["labels"][:40], on_disk.arrays()["labels"])
    np.testing.assert_array_equal(after.arrays()["seg0_obs"][:40], on_disk.arrays()["seg0_obs"])


def test_a_resumed_callback_restores_once_and_a_second_learn_continues_from_memory(tmp_path):
    from sb3_sequel.checkpoint import load_agent

    run = tmp_path / "run"
    env = PreferenceRewardWrapper(DummyVecEnv([lambda: gym.make("Pendulum-v1")]))
    model = PPO("MlpPolicy", env, n_steps=256, batch_size=64, seed=0, policy_kwargs=dict(net_arch=[16]))
    cb = _fault_callback("oracle", 256, run)
    cb.max_feedback = 40
    model.learn(256, callback=cb)  # session 1, checkpointed at 256
    resumed = PreferenceCallback.load(run)
    agent = load_agent(run, PPO, PreferenceRewardWrapper(DummyVecEnv([lambda: gym.make("Pendulum-v1")])))
    agent.learn(768, callback=resumed, reset_num_timesteps=False)  # session 2 at 512 spends the budget; then 512 more
    assert [h["timesteps"] for h in resumed.history] == [256, 512]
    segments = len(resumed.learner.buffer)
    agent.learn(256, callback=resumed, reset_num_timesteps=False)
    # not restored again from the checkpoint of step 512: the segments recorded after it are still there
    assert len(resumed.learner.buffer) > segments and [h["timesteps"] for h in resumed.history] == [256, 512]


@pytest.mark.parametrize("updates", [1, 0])
def test_a_resumed_env_pays_the_checkpoint_s_reward_at_once_and_zero_if_it_never_trained(updates, tmp_path):
    import warnings

    from sb3_sequel import ScriptedTeacher
    from sb3_sequel.checkpoint import load_agent

    class Silent(ScriptedTeacher):  # skips every query: session 1 has nothing to train on
        def label(self, seg0, seg1):
            return np.full(len(seg0), np.nan)

    teacher = ScriptedTeacher() if updates else Silent()
    run = tmp_path / "run"
    env = PreferenceRewardWrapper(DummyVecEnv([lambda: gym.make("Pendulum-v1")]))
    model = PPO("MlpPolicy", env, n_steps=256, batch_size=64, seed=0, policy_kwargs=dict(net_arch=[16]))
    cb = _fault_callback(teacher, 256, run)
    cb.max_feedback, cb.max_reward_steps = 40, 1
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # Silent's "skipped all 20 queries"
        model.learn(256, callback=cb)
    assert cb.reward_model.n_updates == updates and read_manifest(str(run / "checkpoint"))["labels_used"] == 20
    wrapper = PreferenceRewardWrapper(DummyVecEnv([lambda: gym.make("Pendulum-v1")]))
    agent = load_agent(run, PPO, wrapper)
    agent.learn(0, callback=PreferenceCallback.load(run, teacher=teacher), reset_num_timesteps=False)  # restores only
    if updates:  # from the first step on, not from the next session
        assert wrapper.reward_snapshot is not None and wrapper.reward_snapshot.version == 1
    else:  # an untrained ensemble is not paid: the reward stays 0 until a session trains it
        assert wrapper.reward_snapshot is None
        wrapper.reset()
        assert wrapper.step(np.zeros((1, 1), np.float32))[1].tolist() == [0.0]


def test_answers_on_disk_whose_progress_was_never_written_count_against_the_budget(tmp_path, monkeypatch):
    from sb3_sequel import rundir
    from sb3_sequel.checkpoint import load_agent

    run = tmp_path / "run"
    env = PreferenceRewardWrapper(DummyVecEnv([lambda: gym.make("Pendulum-v1")]))
    model = PPO("MlpPolicy", env, n_steps=256, batch_size=64, seed=0, policy_kwargs=dict(net_arch=[16]))
    cb = _fault_callback("oracle", 256, run)  # 100 labels, 20 a session
    model.learn(256, callback=cb)

    def killed(folder, progress):
        raise RuntimeError("killed between the answers and progress.json")

    monkeypatch.setattr(rundir, "write_progress", killed)
    with pytest.raises(RuntimeError, match="killed between"):
        model.learn(256, callback=cb, reset_num_timesteps=False)
    monkeypatch.undo()
    assert len(PreferenceDataset.load(run / "preferences")) == 40 and _sessions(run)["labels_used"] == 20
    resumed = PreferenceCallback.load(run)
    agent = load_agent(run, PPO, PreferenceRewardWrapper(DummyVecEnv([lambda: gym.make("Pendulum-v1")])))
    agent.learn(2048, callback=resumed, reset_num_timesteps=False)
    after = PreferenceDataset.load(run / "preferences").arrays()
    # session 2 (index 1) is on disk once, and the run stops at its budget: three more sessions, not four
    assert resumed.labels_used == 100 and len(after["labels"]) == 100
    assert np.bincount(after["sessions"]).tolist() == [20] * 5
