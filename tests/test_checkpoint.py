"""Continuing a run by hand: load_agent rebuilds agent, VecNormalize and replay buffer; resume_arguments the callback."""

import json
import os
import re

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
    # (generation 0 was written before the first question)
    assert out.startswith("sb3-sequel: generation 2 of ") and out.rstrip().endswith("using generation 1")
    assert agent.num_timesteps < manifest["num_timesteps"]


def _copy_without(run, tmp_path, key):
    """A copy of ``run`` whose checkpoint manifest no longer names its file ``key``; returns (copy, manifest)."""
    import shutil

    copy = tmp_path / "run"
    shutil.copytree(run, copy)
    path = copy / "checkpoint" / "manifest.json"
    manifest = json.loads(path.read_text())
    manifest["files"].pop(key)
    manifest["sha256"].pop(key, None)
    path.write_text(json.dumps(manifest))
    return copy, manifest


def test_load_agent_refuses_a_checkpoint_without_an_agent(sac_run, tmp_path):
    copy, _ = _copy_without(sac_run[0], tmp_path, "agent")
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


def test_a_checkpoint_without_a_replay_buffer_gives_an_agent_with_an_empty_one(sac_run, tmp_path):
    copy, manifest = _copy_without(sac_run[0], tmp_path, "replay_buffer")
    agent = load_agent(copy, SAC, _base_env(), device="cpu")
    assert agent.replay_buffer.size() == 0 and agent.num_timesteps == manifest["num_timesteps"]


@pytest.mark.parametrize("stored", ["auto", None, "elsewhere"])
def test_resume_arguments_put_an_automatic_save_path_at_the_run_directory(sac_run, monkeypatch, stored):
    import sb3_sequel.checkpoint as checkpoint

    run, _, _, _ = sac_run
    state = checkpoint.read_state(os.path.join(run, "checkpoint"))
    patched = {**state, "config": {**state["config"], "save_path": stored}}
    monkeypatch.setattr(checkpoint, "read_state", lambda folder: patched)
    # "auto" and None mean the run's own directory; a folder given explicitly stays what it was
    assert resume_arguments(run)["save_path"] == (str(run) if stored in ("auto", None) else "elsewhere")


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


@pytest.fixture(scope="module")
def sequel_run(tmp_path_factory):
    """PPO with SEQUEL, two sessions: the checkpoint holds a VAE and an agent."""
    from stable_baselines3 import PPO

    run = tmp_path_factory.mktemp("sequel") / "run"
    env = _base_env()
    model = PPO("MlpPolicy", env, n_steps=256, batch_size=64, n_epochs=1, seed=0, policy_kwargs=dict(net_arch=[8]))
    cb = PreferenceCallback(augmentation="sequel", max_feedback=20, queries_per_session=10, feedback_freq=256,
                            segment_length=20, hidden_sizes=[8], min_segments=5, max_reward_steps=5, vae_epochs=1,
                            vae_max_steps=3, eval_queries=20, save_path=run, verbose=0)  # fmt: skip
    model.learn(512, callback=cb)
    return run


def _replace_file(run, key, payload: bytes):
    """Overwrite the newest generation's file ``key`` with ``payload`` and record its checksum (so that the
    manifest does not catch it); returns the file's path."""
    from sb3_sequel.checkpoint import sha256_file

    folder = run / "checkpoint"
    manifest = json.loads((folder / "manifest.json").read_text())
    path = folder / manifest["files"][key]
    path.write_bytes(payload)
    manifest["sha256"][key] = sha256_file(str(path))
    (folder / "manifest.json").write_text(json.dumps(manifest))
    return str(path)


def test_read_run_names_a_state_a_vae_or_an_agent_file_it_cannot_read(sequel_run, tmp_path):
    import io
    import shutil

    import torch

    import sb3_sequel.checkpoint as checkpoint
    from sb3_sequel.vae import FORMAT_VERSION

    vae_copy, agent_copy, state_copy = tmp_path / "vae", tmp_path / "agent", tmp_path / "state"
    for copy in (vae_copy, agent_copy, state_copy):
        shutil.copytree(sequel_run, copy)
    manifest = read_manifest(str(state_copy / "checkpoint"))
    whole = (state_copy / "checkpoint" / manifest["files"]["state"]).read_bytes()
    state_path = _replace_file(state_copy, "state", whole[: len(whole) // 2])  # truncated
    with pytest.raises(ValueError, match=rf"^{state_path} is not a readable sb3-sequel checkpoint state \(truncated"):
        checkpoint.read_run(state_copy)
    buf = io.BytesIO()
    torch.save({"format_version": FORMAT_VERSION}, buf)  # the right format, but no weights in it
    vae_path = _replace_file(vae_copy, "vae", buf.getvalue())
    with pytest.raises(ValueError, match=rf"^{vae_path} is not a readable sb3-sequel VAE: 'init_kwargs'$"):
        checkpoint.read_run(vae_copy)
    agent_path = _replace_file(agent_copy, "agent", b"not a zip archive")
    message = rf"^{agent_path} is not a readable SB3 agent \(not a zip archive: truncated or corrupted\)$"
    with pytest.raises(ValueError, match=message):
        checkpoint.read_run(agent_copy)


def test_read_run_reads_the_progress_file_when_there_is_one(sequel_run, tmp_path):
    import shutil

    import sb3_sequel.checkpoint as checkpoint

    copy = tmp_path / "run"
    shutil.copytree(sequel_run, copy)
    progress = json.loads((copy / "progress.json").read_text())
    assert checkpoint.read_run(copy).progress == progress and progress["labels_used"] == 20
    (copy / "progress.json").unlink()
    assert checkpoint.read_run(copy).progress is None


def test_read_run_restores_the_checkpoint_s_vae_and_names_the_state_file_of_a_bad_reward_model(sequel_run, monkeypatch):
    import torch

    import sb3_sequel.checkpoint as checkpoint
    from sb3_sequel.vae import SegmentVAE

    run = sequel_run
    manifest = read_manifest(str(run / "checkpoint"))
    saved = SegmentVAE.load(str(run / "checkpoint" / manifest["files"]["vae"]))
    data = checkpoint.read_run(run)
    assert data.vae is not None
    state = checkpoint.read_state(str(run / "checkpoint"), manifest)
    assert data.reward_model.n_updates == state["reward_model"]["n_updates"] > 0  # the checkpoint's reward model
    for (name, a), (_, b) in zip(data.vae.state_dict().items(), saved.state_dict().items()):
        assert torch.equal(a, b), name
    state = checkpoint.read_state(str(run / "checkpoint"), manifest)
    monkeypatch.setattr(checkpoint, "read_state", lambda folder, manifest=None: {**state, "reward_model": {"bad": 1}})
    state_file = os.path.join(run, "checkpoint", manifest["files"]["state"])
    with pytest.raises(ValueError, match=rf"^{state_file}: the reward model in it cannot be restored: "):
        checkpoint.read_run(run)


# ---------------------------------------------------------------------------------------- generations, file by file
def _state(k=0):
    return {"config": {"k": k}, "progress": {"labels_used": k}, "rng": {}, "reward_model": {}, "buffer": {}}


def test_generations_keep_the_newest_and_the_previous_and_delete_the_rest(tmp_path):
    from sb3_sequel.checkpoint import read_state, sha256_file, write_checkpoint

    folder = str(tmp_path / "ck")
    assert [write_checkpoint(folder, _state(k), extra={"num_timesteps": 10 * k}) for k in range(3)] == [0, 1, 2]
    assert sorted(os.listdir(folder)) == ["manifest.json", "state-000001.pt", "state-000002.pt"]
    manifest = read_manifest(folder)
    assert (manifest["generation"], manifest["num_timesteps"], manifest["files"]) == (2, 20, {"state": "state-000002.pt"})
    assert manifest["sha256"] == {"state": sha256_file(os.path.join(folder, "state-000002.pt"))}
    previous = manifest["previous"]
    assert (previous["generation"], previous["files"], previous["num_timesteps"]) == (1, {"state": "state-000001.pt"}, 10)
    assert "previous" not in previous and "format" not in previous  # one generation back, not a chain
    assert read_state(folder)["progress"] == {"labels_used": 2}
    # a temporary file left by a process killed inside a write is cleared by the next write; a file that is not a
    # generation's (a note, a file of another program) is never deleted
    for name in (".tmp-state-000003.pt", "notes.txt", "state-1.pt", "agent-000001.zip.bak"):
        with open(os.path.join(folder, name), "w") as f:
            f.write("x")
    write_checkpoint(folder, _state(3))
    assert sorted(os.listdir(folder)) == [
        "agent-000001.zip.bak", "manifest.json", "notes.txt", "state-000002.pt", "state-000003.pt", "state-1.pt",
    ]  # fmt: skip
    with open(os.path.join(folder, "vae-000001.pt"), "w") as f:  # an old generation's file the manifest forgot
        f.write("x")
    write_checkpoint(folder, _state(4))
    assert "vae-000001.pt" not in os.listdir(folder) and "state-000002.pt" not in os.listdir(folder)


def test_large_arrays_are_stored_as_tensors_and_read_back_as_the_same_arrays(tmp_path):
    """write_checkpoint stores the numpy arrays of 64 KiB or more of the state as tensors (torch.save writes their
    bytes as they are) and read_state gives back arrays equal in values, dtype and shape; small arrays, arrays of
    other dtypes and containers other than dicts, lists and tuples are pickled as before."""
    import torch

    from sb3_sequel.checkpoint import ARRAY_KEY, PACK_BYTES, read_state, write_checkpoint
    from sb3_sequel.utils import safe_torch_load

    rng = np.random.default_rng(0)
    big = rng.normal(size=(64, 50, 11)).astype(np.float32)
    mask = rng.random((PACK_BYTES,)) < 0.5
    strided = rng.integers(0, 9, size=(PACK_BYTES // 4, 2)).astype(np.int64)[:, 1]  # not contiguous
    small = np.arange(10, dtype=np.float64)
    state = {**_state(), "buffer": {"obs": big, "mask": mask, "serial": strided, "nested": [small, (big, 3)]}}
    folder = str(tmp_path / "ck")
    write_checkpoint(folder, state)
    raw = safe_torch_load(os.path.join(folder, "state-000000.pt"), "state")["buffer"]
    assert isinstance(raw["obs"][ARRAY_KEY], torch.Tensor) and isinstance(raw["mask"][ARRAY_KEY], torch.Tensor)
    assert isinstance(raw["serial"][ARRAY_KEY], torch.Tensor) and isinstance(raw["nested"][0], np.ndarray)
    assert isinstance(raw["nested"][1], tuple) and isinstance(raw["nested"][1][0][ARRAY_KEY], torch.Tensor)
    back = read_state(folder)["buffer"]
    for got, want in [(back["obs"], big), (back["mask"], mask), (back["serial"], strided), (back["nested"][0], small),
                      (back["nested"][1][0], big)]:  # fmt: skip
        assert type(got) is np.ndarray and got.dtype == want.dtype and got.shape == want.shape
        np.testing.assert_array_equal(got, want)
    assert back["nested"][1][1] == 3 and type(back["nested"][1]) is tuple
    back["obs"][0, 0, 0] = 7.0  # writable, as an unpickled array is
    assert big[0, 0, 0] != 7.0


def test_a_version_1_checkpoint_with_pickled_arrays_is_still_read_and_an_unknown_version_is_refused(tmp_path, monkeypatch):
    import json

    from sb3_sequel import checkpoint

    folder = str(tmp_path / "ck")
    big = np.arange(20_000, dtype=np.float64)
    with monkeypatch.context() as m:  # what version 1 wrote: the arrays pickled
        m.setattr(checkpoint, "pack_arrays", lambda value: value)
        m.setattr(checkpoint, "FORMAT_VERSION", 1)
        checkpoint.write_checkpoint(folder, {**_state(), "buffer": {"obs": big}})
    assert read_manifest(folder)["version"] == 1
    np.testing.assert_array_equal(checkpoint.read_state(folder)["buffer"]["obs"], np.arange(20_000))
    checkpoint.write_checkpoint(folder, {**_state(1), "buffer": {"obs": big}})  # the next generation: version 2
    manifest = read_manifest(folder)
    assert (manifest["version"], manifest["previous"]["generation"]) == (2, 0)
    np.testing.assert_array_equal(checkpoint.read_state(folder)["buffer"]["obs"], big)
    path = os.path.join(folder, "manifest.json")
    with open(path) as f:
        newer = {**json.load(f), "version": 3}
    with open(path, "w") as f:
        json.dump(newer, f)
    with pytest.raises(ValueError, match="is not an sb3-sequel checkpoint of version 1 or 2"):
        read_manifest(folder)


def test_a_damaged_newest_generation_falls_back_and_names_the_file_and_the_problem(tmp_path):
    from sb3_sequel.checkpoint import read_state, write_checkpoint

    folder = str(tmp_path / "ck")
    for k in range(2):
        write_checkpoint(folder, _state(k))
    with open(os.path.join(folder, "state-000001.pt"), "ab") as f:
        f.write(b"!")
    manifest = read_manifest(folder)
    assert manifest["generation"] == 0 and manifest["previous"] is None
    assert manifest["fallback"] == (
        f"generation 1 of {folder} is damaged (state-000001.pt does not match its checksum (the file was changed or "
        "damaged)); using generation 0"
    )
    assert read_state(folder, manifest)["progress"] == {"labels_used": 0}
    assert read_manifest(folder, verify=False)["generation"] == 1  # without checksums the newest one is taken
    os.unlink(os.path.join(folder, "state-000000.pt"))  # neither usable: the newest one's problem is named
    with pytest.raises(ValueError, match=r"manifest\.json: state-000001\.pt does not match its checksum"):
        read_manifest(folder)
    os.unlink(os.path.join(folder, "state-000001.pt"))
    with pytest.raises(ValueError, match=r"manifest\.json: it names state-000001\.pt, which is missing"):
        read_manifest(folder)
    # the next write starts again from generation 0 and keeps nothing of the unusable checkpoint
    assert write_checkpoint(folder, _state(5)) == 0 and read_manifest(folder)["previous"] is None
    assert sorted(os.listdir(folder)) == ["manifest.json", "state-000000.pt"]


@pytest.mark.parametrize(
    "change, message",
    [
        (
            lambda m: m.update(files=["state-000000.pt"]),
            r'its "files" must map names to file names, got \[\'state-000000.pt\'\]',
        ),
        (lambda m: m.update(files={"state": 3}), r'its "files" must map names to file names, got \{\'state\': 3\}'),
        (lambda m: m["files"].pop("state"), "it names no state file"),
        (lambda m: m.update(generation="0"), r"its \"generation\" must be an integer, got '0'"),
        (
            lambda m: m["files"].update(state="../state-000000.pt"),
            r"it names '\.\./state-000000\.pt', which is not a file of the checkpoint folder",
        ),
    ],
)
def test_a_manifest_that_is_wrong_is_refused_naming_what(tmp_path, change, message):
    from sb3_sequel.checkpoint import write_checkpoint

    folder = str(tmp_path / "ck")
    write_checkpoint(folder, _state())
    path = os.path.join(folder, "manifest.json")
    with open(path) as f:
        manifest = json.load(f)
    change(manifest)
    with open(path, "w") as f:
        json.dump(manifest, f)
    with pytest.raises(ValueError, match=rf"^checkpoint {re.escape(path)}: {message}$"):  # the whole message
        read_manifest(folder)


def test_a_missing_or_foreign_manifest_and_a_state_without_its_parts(tmp_path):
    from sb3_sequel.checkpoint import check_resumable, read_state, write_checkpoint

    folder = str(tmp_path / "ck")
    assert read_manifest(folder, missing_ok=True) is None
    with pytest.raises(FileNotFoundError, match=r"no checkpoint in .*ck \(missing manifest\.json\)"):
        read_manifest(folder)
    os.makedirs(folder)
    with open(os.path.join(folder, "manifest.json"), "w") as f:
        f.write('{"format": "something else", "version": 1}')
    with pytest.raises(ValueError, match="is not an sb3-sequel checkpoint of version"):
        read_manifest(folder)
    with open(os.path.join(folder, "manifest.json"), "w") as f:
        f.write("{not json")
    with pytest.raises(ValueError, match=r"manifest\.json is corrupted"):
        read_manifest(folder)
    # a damaged manifest does not stop the next write: it starts again at generation 0
    assert write_checkpoint(folder, {"config": {}, "progress": {}}) == 0
    with pytest.raises(ValueError, match=r"is not an sb3-sequel checkpoint state \(missing rng, reward_model, buffer\)"):
        read_state(folder)
    assert check_resumable(None) is None


# ------------------------------------------------------------------------------- a reader racing a checkpoint write
def _previous_generation_manifest(run, tmp_path, key):
    """What read_manifest returns for ``run`` once its newest generation is unusable: the previous generation."""
    import shutil

    copy = tmp_path / "damaged"
    shutil.copytree(run, copy)
    newest = read_manifest(str(copy / "checkpoint"))
    path = copy / "checkpoint" / newest["files"][key]
    data = bytearray(path.read_bytes())
    data[10:26] = bytes(b ^ 0xFF for b in data[10:26])
    path.write_bytes(bytes(data))
    previous = read_manifest(str(copy / "checkpoint"))
    assert previous["generation"] == newest["generation"] - 1 and previous.get("fallback")
    return previous


def _manifest_moves_on_after_the_first_read(monkeypatch, first):
    """read_manifest as a writer racing the reader makes it: ``first`` once, then the newest generation again."""
    import sb3_sequel.checkpoint as checkpoint

    real, calls = checkpoint.read_manifest, []

    def moving(folder, *args, **kwargs):
        calls.append(folder)
        return dict(first) if len(calls) == 1 else real(folder, *args, **kwargs)

    monkeypatch.setattr(checkpoint, "read_manifest", moving)
    return calls


def test_read_run_reads_every_file_of_the_generation_it_read_even_when_the_manifest_moves_on(
    sequel_run, tmp_path, monkeypatch
):
    import torch

    import sb3_sequel.checkpoint as checkpoint
    from sb3_sequel.vae import SegmentVAE

    folder = sequel_run / "checkpoint"
    newest = read_manifest(str(folder))
    previous = _previous_generation_manifest(sequel_run, tmp_path, "state")
    old_vae = SegmentVAE.load(str(folder / previous["files"]["vae"]))
    new_vae = SegmentVAE.load(str(folder / newest["files"]["vae"]))
    assert any(not torch.equal(a, b) for a, b in zip(old_vae.state_dict().values(), new_vae.state_dict().values()))
    calls = _manifest_moves_on_after_the_first_read(monkeypatch, previous)
    data = checkpoint.read_run(sequel_run)
    assert len(calls) == 1  # read once, and that generation used for every file
    assert data.manifest["generation"] == previous["generation"]
    assert data.state["progress"]["sessions"] == previous["sessions"] == newest["sessions"] - 1
    for (name, a), (_, b) in zip(data.vae.state_dict().items(), old_vae.state_dict().items()):
        assert torch.equal(a, b), name
    state = checkpoint.read_state(str(folder), previous)
    assert data.reward_model.n_updates == state["reward_model"]["n_updates"]
    assert checkpoint.read_state(str(folder), previous)["progress"]["sessions"] == previous["sessions"]


def test_load_agent_rebuilds_the_generation_it_read_even_when_the_manifest_moves_on(sac_run, tmp_path, monkeypatch):
    run, _, _, newest = sac_run
    previous = _previous_generation_manifest(run, tmp_path, "agent")
    assert previous["num_timesteps"] < newest["num_timesteps"]
    calls = _manifest_moves_on_after_the_first_read(monkeypatch, previous)
    agent = load_agent(run, SAC, _base_env(), device="cpu")
    assert len(calls) == 1
    assert agent.num_timesteps == previous["num_timesteps"]
    assert agent.replay_buffer.pos == previous["num_timesteps"]  # that generation's replay buffer, too
    saved = VecNormalize.load(str(run / "checkpoint" / previous["files"]["vecnormalize"]), _base_env())
    newer = VecNormalize.load(str(run / "checkpoint" / newest["files"]["vecnormalize"]), _base_env())
    assert not np.array_equal(saved.obs_rms.mean, newer.obs_rms.mean)
    np.testing.assert_array_equal(agent.get_env().obs_rms.mean, saved.obs_rms.mean)


@pytest.mark.parametrize("freq, last_at", [(None, 1280), (256, 1280), (0, 256)])
def test_checkpoints_go_on_after_the_budget_is_spent_every_checkpoint_freq_steps(tmp_path, freq, last_at):
    """One session at 256 spends the budget; then a checkpoint at the first rollout start ``checkpoint_freq`` (default
    ``feedback_freq``, 384) steps after the last one: a run killed late resumes near where it stopped."""
    from stable_baselines3 import PPO

    run = tmp_path / "run"
    env = _base_env()
    model = PPO("MlpPolicy", env, n_steps=256, batch_size=64, n_epochs=1, seed=0, policy_kwargs=dict(net_arch=[8]))
    cb = PreferenceCallback(max_feedback=20, queries_per_session=20, feedback_freq=384, segment_length=20,
                            hidden_sizes=[8], min_segments=5, max_reward_steps=5, eval_queries=20, save_path=run,
                            checkpoint_freq=freq, verbose=0)  # fmt: skip
    written = []
    checkpoint = cb.checkpoint
    cb.checkpoint = lambda: written.append(cb.num_timesteps) or checkpoint()
    model.learn(1280, callback=cb)
    assert [h["timesteps"] for h in cb.history] == [256]
    expected = {None: [256, 768, 1280], 256: [256, 512, 768, 1024, 1280], 0: [256]}[freq]
    assert written == [256, *expected]  # the first: before the session's first question (no answer is ever stranded)
    manifest = read_manifest(str(run / "checkpoint"))
    assert manifest["num_timesteps"] == last_at and manifest["sessions"] == 1
    resumed = load_agent(run, PPO, _base_env())
    assert resumed.num_timesteps == last_at
    # written at the next rollout start (the last at the training's end): the agent has trained on every rollout it
    # counts, so a resumed run does all of the uninterrupted run's updates (one epoch per 256-step rollout)
    assert resumed._n_updates == last_at // 256 == model._n_updates * last_at // 1280


def test_a_resumed_history_keeps_the_sessions_that_ended_after_the_checkpoint():
    from sb3_sequel.rundir import resumed_history

    checkpoint = {"history": [{"timesteps": 256, "loss": 0.5}]}
    later = {"history": [{"timesteps": 256, "loss": 0.5}, {"timesteps": 768, "loss": 0.4}]}
    assert resumed_history(checkpoint, later) == later["history"]
    assert resumed_history(checkpoint, None) == checkpoint["history"]  # no progress.json
    assert resumed_history(later, checkpoint) == later["history"]  # progress.json older: the checkpoint's
    foreign = {"history": [{"timesteps": 512}, {"timesteps": 768}]}  # not the same first session: not this run's
    assert resumed_history(checkpoint, foreign) == checkpoint["history"]
