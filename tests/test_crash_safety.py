"""Crash safety: a process that fails or is killed inside a write leaves files that load as the last complete state."""

import builtins
import errno
import hashlib
import json
import os
import re
import shutil
import subprocess
import sys
import warnings

import gymnasium as gym
import numpy as np
import pytest
from stable_baselines3 import PPO
from stable_baselines3.common.callbacks import BaseCallback, CallbackList
from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

import sb3_sequel
import sb3_sequel.utils as utils_module
from sb3_sequel import PreferenceCallback, PreferenceRewardWrapper
from sb3_sequel.checkpoint import load_agent, read_manifest, read_run, write_checkpoint
from sb3_sequel.learner import PreferenceLearner
from sb3_sequel.utils import atomic_write_bytes, safe_torch_load
from sb3_sequel.vae import SegmentVAE

# the folder that holds the imported sb3_sequel: child processes must import the same code
PACKAGE_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(sb3_sequel.__file__)))
KILLED, UNREACHED = 75, 3  # exit codes of the child: killed at its point, point never reached
# the files of one checkpoint generation of the tests below: key -> (file name stem, extension)
KEYS = {
    "state": ("state", ".pt"),
    "vae": ("vae", ".pt"),
    "agent": ("agent", ".zip"),
    "vecnormalize": ("vecnormalize", ".pkl"),
}


def _sha256(path):
    with open(path, "rb") as f:
        return hashlib.sha256(f.read()).hexdigest()


def _listing(folder):
    return sorted(name for name in os.listdir(folder) if not name.startswith(".tmp-"))


def _temps(folder):
    return sorted(name for name in os.listdir(folder) if name.startswith(".tmp-"))


def _file_name(key, generation):
    stem, ext = KEYS[key]
    return f"{stem}-{generation:06d}{ext}"


def _generation_files(generation):
    return set() if generation < 0 else {_file_name(key, generation) for key in KEYS}


# ------------------------------------------------------------------------------------------ atomic_write_bytes
class _HalfWriter:
    """A file whose write puts half of the bytes on disk, then fails as a full disk does."""

    def __init__(self, f):
        self._f = f

    def write(self, data):
        view = memoryview(data)
        self._f.write(view[: len(view) // 2])
        self._f.flush()
        raise OSError(errno.ENOSPC, "injected: no space left on device")

    def __getattr__(self, name):
        return getattr(self._f, name)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self._f.close()
        return False


def _fail(*args, **kwargs):
    raise OSError(errno.EIO, "injected: input/output error")


def _inject(monkeypatch, failure):
    if failure == "fsync":
        monkeypatch.setattr(os, "fsync", _fail)
    elif failure == "replace":
        monkeypatch.setattr(os, "replace", _fail)
    else:
        real_fdopen, real_open = os.fdopen, builtins.open

        def half_open(file, mode="r", *args, **kwargs):
            f = real_open(file, mode, *args, **kwargs)
            return _HalfWriter(f) if any(c in mode for c in "wax+") else f

        monkeypatch.setattr(os, "fdopen", lambda fd, *args, **kwargs: _HalfWriter(real_fdopen(fd, *args, **kwargs)))
        # the module's own name `open`, ahead of the builtin: a write straight into the target would be caught too
        monkeypatch.setattr(utils_module, "open", half_open, raising=False)


@pytest.mark.parametrize("failure", ["fsync", "replace", "half write"])
def test_atomic_write_bytes_that_fails_before_the_rename_keeps_the_old_file_and_leaves_no_temporary_file(
    failure, tmp_path, monkeypatch
):
    path = tmp_path / "data.bin"
    old = b"generation 0\n" * 4096
    new = bytes(range(256)) * 300
    atomic_write_bytes(path, old)
    assert path.read_bytes() == old and os.listdir(tmp_path) == ["data.bin"]

    _inject(monkeypatch, failure)
    with pytest.raises(OSError, match="injected"):
        atomic_write_bytes(path, new)
    with pytest.raises(OSError, match="injected"):
        atomic_write_bytes(tmp_path / "fresh.bin", new)
    monkeypatch.undo()

    assert path.read_bytes() == old  # byte for byte the previous file
    assert os.listdir(tmp_path) == ["data.bin"]  # no temporary file, and no torn file where none was
    atomic_write_bytes(path, new)
    atomic_write_bytes(tmp_path / "fresh.bin", old)
    assert path.read_bytes() == new and (tmp_path / "fresh.bin").read_bytes() == old
    assert sorted(os.listdir(tmp_path)) == ["data.bin", "fresh.bin"]


# ------------------------------------------------------------------------------------------ write_checkpoint
# A child process writes the base generations, then forks one writer per kill point: the writer copies them and
# writes the next generation with tempfile.mkstemp, os.replace and os.unlink wrapped to call os._exit there.
CHILD = r"""
import json
import os
import shutil
import sys
import tempfile
import traceback

import torch

torch.set_num_threads(1)

import gymnasium as gym
from stable_baselines3 import PPO
from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

import sb3_sequel
from sb3_sequel.checkpoint import write_checkpoint
from sb3_sequel.vae import SegmentVAE

KILLED, UNREACHED = 75, 3  # exit codes of the child: killed at its point, point never reached
out = sys.argv[1]
vae = SegmentVAE(3, 8, latent_dim=2, hidden_dim=8, seed=0)
venv = VecNormalize(DummyVecEnv([lambda: gym.make("CartPole-v1")]))
model = PPO("MlpPolicy", venv, n_steps=16, batch_size=16, seed=0, device="cpu", policy_kwargs=dict(net_arch=[4]))


def write(folder, generation):
    state = {"generation": generation, "weights": torch.full((3, 3), float(generation))}
    return write_checkpoint(folder, state, model, vae, extra={"tag": generation})


def trace(log_path, kill_at, when):
    fd = os.open(log_path, os.O_WRONLY | os.O_CREAT | os.O_APPEND)
    count = [0]

    def wrap(kind, real, name_of):
        def patched(*args, **kwargs):
            count[0] += 1
            if count[0] == kill_at and when == "before":
                os._exit(KILLED)
            result = real(*args, **kwargs)
            os.write(fd, f"{kind} {name_of(args, result)}".strip().encode() + b"\n")
            if count[0] == kill_at:
                os._exit(KILLED)
            return result

        return patched

    tempfile.mkstemp = wrap("mkstemp", tempfile.mkstemp, lambda args, result: "")
    os.replace = wrap("replace", os.replace, lambda args, result: os.path.basename(args[1]))
    os.unlink = wrap("unlink", os.unlink, lambda args, result: os.path.basename(args[0]))


def run_point(template, folder, generation, kill_at, when):
    sys.stdout.flush()
    sys.stderr.flush()
    pid = os.fork()
    if pid == 0:
        try:
            shutil.copytree(template, folder)
            trace(folder + ".log", kill_at, when)
            write(folder, generation)
            os._exit(UNREACHED)
        except BaseException:
            traceback.print_exc()
            sys.stderr.flush()
            os._exit(FAILED)
    return os.waitstatus_to_exitcode(os.waitpid(pid, 0)[1])


report = {"sb3_sequel": os.path.abspath(sb3_sequel.__file__), "bases": {}}
for base in (1, 2):
    template = os.path.join(out, f"template-{base}")
    for generation in range(base):
        write(template, generation)
    dry = os.path.join(out, f"dry-{base}")
    dry_exit = run_point(template, dry, base, 0, "after")
    with open(dry + ".log") as f:
        events = f.read().splitlines()
    points = []
    for index, event in enumerate(events, 1):
        for when in ("before", "after") if event.startswith("replace ") else ("after",):
            folder = os.path.join(out, f"kill-{base}-{index:02d}-{when}")
            points.append({"folder": folder, "index": index, "when": when,
                           "exit": run_point(template, folder, base, index, when)})
    report["bases"][str(base)] = {"template": template, "dry": dry, "dry_exit": dry_exit, "events": events,
                                  "points": points}
with open(os.path.join(out, "report.json"), "w") as f:
    json.dump(report, f)
"""


@pytest.fixture(scope="module")
def killed_writes(tmp_path_factory):
    out = tmp_path_factory.mktemp("killed")
    script = out / "write_generations.py"
    script.write_text(CHILD)
    path = [PACKAGE_ROOT] + ([os.environ["PYTHONPATH"]] if os.environ.get("PYTHONPATH") else [])
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(path)}
    proc = subprocess.run(
        [sys.executable, str(script), str(out)], cwd=out, env=env, capture_output=True, text=True, timeout=300
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    report = json.loads((out / "report.json").read_text())
    assert report["sb3_sequel"] == os.path.abspath(sb3_sequel.__file__)  # the child ran the code under test
    return report


@pytest.fixture(scope="module")
def next_writer():
    vae = SegmentVAE(3, 8, latent_dim=2, hidden_dim=8, seed=1)
    venv = VecNormalize(DummyVecEnv([lambda: gym.make("CartPole-v1")]))
    model = PPO("MlpPolicy", venv, n_steps=16, batch_size=16, seed=1, device="cpu", policy_kwargs=dict(net_arch=[4]))
    return lambda folder: write_checkpoint(folder, {"generation": "next"}, model, vae)


def _assert_complete(folder, generation, number):
    """Every file of one generation of a manifest is there, is the one of generation ``number``, and matches its
    checksum."""
    assert generation["generation"] == number
    assert generation["files"] == {key: _file_name(key, number) for key in KEYS}
    assert set(generation["sha256"]) == set(KEYS)
    for key, name in generation["files"].items():
        assert _sha256(os.path.join(folder, name)) == generation["sha256"][key], name


def _assert_every_file_is_needed(folder, manifest, away):
    """Without any one file of the usable generation, the reader falls back to the previous one or refuses."""
    number = manifest["generation"]
    for name in manifest["files"].values():
        os.rename(os.path.join(folder, name), away)
        try:
            if manifest["previous"] is None:
                with pytest.raises(ValueError, match=re.escape(f"it names {name}, which is missing")):
                    read_manifest(folder)
            else:
                got = read_manifest(folder)
                assert got["generation"] == number - 1 and got["previous"] is None
                reason = f"generation {number} of {folder} is damaged (it names {name}, which is missing)"
                assert reason in got["fallback"]
                assert got["fallback"].endswith(f"using generation {number - 1}")
                _assert_complete(folder, got, number - 1)
        finally:
            os.rename(away, os.path.join(folder, name))


@pytest.mark.parametrize("base", [1, 2])
def test_a_process_killed_anywhere_inside_write_checkpoint_leaves_a_complete_generation(
    base, killed_writes, next_writer, tmp_path
):
    report = killed_writes["bases"][str(base)]
    new = base  # the generation being written when the process is killed
    events = report["events"]
    writes = []
    for key in (*KEYS, "manifest"):
        writes += ["mkstemp", "replace " + ("manifest.json" if key == "manifest" else _file_name(key, new))]
    assert events[:10] == writes  # each file renamed into place in turn, the manifest last
    assert sorted(events[10:]) == sorted(f"unlink {name}" for name in _generation_files(new - 2))  # then G-2 goes

    # without a kill: the two newest generations, and no temporary file
    assert report["dry_exit"] == UNREACHED
    assert _listing(report["dry"]) == sorted({"manifest.json"} | _generation_files(new) | _generation_files(new - 1))
    assert _temps(report["dry"]) == []
    _assert_complete(report["dry"], read_manifest(report["dry"]), new)

    template = set(_listing(report["template"]))
    assert template == {"manifest.json"} | _generation_files(new - 1) | _generation_files(new - 2)
    points = report["points"]
    assert len(points) == 15 + len(_generation_files(new - 2))  # mkstemp, before and after each rename, each unlink
    committed_points = 0
    for point in points:
        folder, index, when = point["folder"], point["index"], point["when"]
        where = f"killed {when} event {index} ({events[index - 1]})"
        assert point["exit"] == KILLED, where
        done = events[: index if when == "after" else index - 1]
        expected, temps = set(template), 0
        for event in done:
            kind, _, name = event.partition(" ")
            if kind == "mkstemp":
                temps += 1
            elif kind == "replace":
                expected.add(name)
                temps -= 1
            else:
                expected.discard(name)
        assert _listing(folder) == sorted(expected), where  # nothing of the old generations went before its time
        assert len(_temps(folder)) == temps, where

        number = new if "replace manifest.json" in done else new - 1
        committed_points += number == new
        manifest = read_manifest(folder)
        assert "fallback" not in manifest and manifest["tag"] == number, where
        _assert_complete(folder, manifest, number)
        assert safe_torch_load(os.path.join(folder, manifest["files"]["state"]), "state")["generation"] == number
        if number == 0:
            assert manifest["previous"] is None
        else:
            assert "previous" not in manifest["previous"]
            _assert_complete(folder, manifest["previous"], number - 1)
        _assert_every_file_is_needed(folder, manifest, str(tmp_path / "away"))

        # the next write starts from there: the killed write's generation files are overwritten or removed
        assert next_writer(folder) == number + 1, where
        assert _listing(folder) == sorted({"manifest.json"} | _generation_files(number + 1) | _generation_files(number))
        assert _temps(folder) == [], where  # the killed write's temporary file is removed by the next write
        after = read_manifest(folder)
        assert after["generation"] == number + 1 and after["previous"]["generation"] == number
        _assert_complete(folder, after["previous"], number)
        assert safe_torch_load(os.path.join(folder, after["files"]["state"]), "state") == {"generation": "next"}
    # the manifest's rename is the commit point: killed after it, the new generation; before it, the old one
    assert committed_points == 1 + len(_generation_files(new - 2))


def test_a_newest_generation_that_names_a_missing_file_falls_back_and_both_missing_is_refused_naming_it(tmp_path):
    folder = str(tmp_path / "checkpoint")
    vae = SegmentVAE(3, 8, latent_dim=2, hidden_dim=8, seed=0)
    for number in (0, 1):
        assert write_checkpoint(folder, {"generation": number}, vae=vae, extra={"tag": number}) == number
    names = {number: {"state": f"state-{number:06d}.pt", "vae": f"vae-{number:06d}.pt"} for number in (0, 1)}
    gen0 = {name: (tmp_path / "checkpoint" / name).read_bytes() for name in names[0].values()}
    os.unlink(os.path.join(folder, "vae-000001.pt"))

    manifest = read_manifest(folder)
    assert manifest["generation"] == 0 and manifest["tag"] == 0 and manifest["files"] == names[0]
    assert manifest["previous"] is None
    assert manifest["fallback"] == (
        f"generation 1 of {folder} is damaged (it names vae-000001.pt, which is missing); using generation 0"
    )
    for key, name in names[0].items():
        assert _sha256(os.path.join(folder, name)) == manifest["sha256"][key]
    assert safe_torch_load(os.path.join(folder, manifest["files"]["state"]), "state") == {"generation": 0}
    # write_checkpoint reads the manifest without checksums: the missing file alone must stop it building on gen 1
    assert write_checkpoint(folder, {"generation": "1 again"}, vae=vae) == 1
    again = read_manifest(folder)
    assert "fallback" not in again and again["previous"]["generation"] == 0 and again["previous"]["files"] == names[0]
    assert _listing(folder) == sorted(["manifest.json", *names[0].values(), *names[1].values()])
    assert {name: (tmp_path / "checkpoint" / name).read_bytes() for name in names[0].values()} == gen0

    os.unlink(os.path.join(folder, "vae-000001.pt"))
    os.unlink(os.path.join(folder, "vae-000000.pt"))
    message = f"checkpoint {os.path.join(folder, 'manifest.json')}: it names vae-000001.pt, which is missing"
    with pytest.raises(ValueError, match=re.escape(message)):
        read_manifest(folder)
    with pytest.raises(ValueError, match=re.escape(message)):
        read_manifest(folder, verify=False)
    # a checkpoint with no usable generation is not built on: the next write starts afresh and keeps nothing of it
    assert write_checkpoint(folder, {"generation": "fresh"}, vae=vae) == 0
    assert _listing(folder) == sorted(["manifest.json", *names[0].values()])
    fresh = read_manifest(folder)
    assert fresh["generation"] == 0 and fresh["previous"] is None and "tag" not in fresh


# ------------------------------------------------------------------------------------------ the run's data files
DATA = ("preferences", "holdout")
DATA_FILES = ["preferences.npz", "preferences.json", "holdout.npz", "holdout.json", "progress.json"]


def _pendulum_agent():
    env = PreferenceRewardWrapper(DummyVecEnv([lambda: gym.make("Pendulum-v1")]))
    return PPO(
        "MlpPolicy", env, n_steps=128, batch_size=64, n_epochs=1, seed=0, device="cpu", policy_kwargs=dict(net_arch=[8])
    )


def _small_callback(save_path, **settings):
    # two sessions of 8 queries (at 128 and 256 steps), a quarter of the answers held out: 6 + 2, then 12 + 4
    defaults = dict(max_feedback=16, queries_per_session=8, feedback_freq=128, segment_length=10, hidden_sizes=[8],
                    eval_queries=0, min_segments=4, holdout_fraction=0.25, buffer_capacity=64, save_path=save_path,
                    seed=0, max_reward_steps=3, background_training=False, verbose=0)  # fmt: skip
    return PreferenceCallback("mistake", **{**defaults, **settings})


def _arrays(path):
    with np.load(path, allow_pickle=False) as data:
        return {key: data[key] for key in data.files}


def _json_count(path):
    with open(path) as f:
        return json.load(f)["n_queries"]


def _digests(folder):
    out = {}
    for root, _, files in os.walk(folder):
        for name in files:
            path = os.path.join(root, name)
            out[os.path.relpath(path, folder)] = _sha256(path)
    return out


def _assert_holds(dataset, arrays):
    assert len(dataset) == len(arrays["labels"])
    for key, value in arrays.items():
        np.testing.assert_array_equal(dataset.arrays()[key], value, err_msg=key)


def _restore(folder):
    """Continue the run in ``folder`` as a resume does (the callback reads and checks every file), without training."""
    callback = PreferenceCallback.load(folder, save_path=str(folder))
    callback.init_callback(_pendulum_agent())
    return callback


def test_a_kill_at_any_rename_of_a_run_never_loses_or_silently_drops_a_completely_written_answer(tmp_path, monkeypatch):
    # what a kill leaves is what is on disk at that instant: a copy of the run is taken right before and right
    # after each rename of a data file, and after every other rename into the run
    run, copies = tmp_path / "run", tmp_path / "copies"
    real_replace = os.replace
    committed, taken = {}, []

    def spy(src, dst):
        name = os.path.relpath(dst, run)
        if name in DATA_FILES:
            shutil.copytree(run, copies / f"{len(taken):03d}")
            taken.append((f"before {name}", dict(committed)))
        real_replace(src, dst)
        stem, ext = os.path.splitext(name)
        if stem in DATA and ext == ".json":  # both halves renamed: these answers are completely written
            committed[stem] = _arrays(run / f"{stem}.npz")
            assert len(committed[stem]["labels"]) == _json_count(run / name)
        shutil.copytree(run, copies / f"{len(taken):03d}")
        taken.append((f"after {name}", dict(committed)))

    monkeypatch.setattr(os, "replace", spy)
    model, callback = _pendulum_agent(), _small_callback(str(run))
    model.learn(256, callback=callback)
    monkeypatch.undo()
    assert (len(callback.dataset), len(callback.holdout), callback.labels_used) == (12, 4, 16)

    data_write = [f"{when} {name}" for name in DATA_FILES for when in ("before", "after")]
    # a session writes its answers (D_l, then the held-out ones, then progress) before training the reward model and
    # saves everything again after it; its checkpoint follows at the next rollout start (the last session's at the
    # end of training, which saves once more first)
    session = [*data_write, "after reward_model.pt", *data_write]
    checkpoint = [[f"after checkpoint/{n}" for n in (f"state-{k:06d}.pt", f"agent-{k:06d}.zip", "manifest.json")]
                  for k in (0, 1, 2)]  # fmt: skip
    # before the first question: the empty D_l and a checkpoint (generation 0) that a resume starts from
    first = list(data_write)
    expected = [*first, *checkpoint[0], *session, *checkpoint[1], *session, "after reward_model.pt", *data_write,
                *checkpoint[2]]  # fmt: skip
    assert [label for label, _ in taken] == expected

    outcomes = []
    for i, (label, done) in enumerate(taken):
        folder = copies / f"{i:03d}"
        where = f"killed {label} (copy {i})"
        for stem, arrays in done.items():  # every completely written answer is on disk, unchanged, in its place
            on_disk = _arrays(folder / f"{stem}.npz")
            assert set(on_disk) == set(arrays), where
            for key, value in arrays.items():
                np.testing.assert_array_equal(on_disk[key][: len(value)], value, err_msg=where)
        if not (folder / "checkpoint" / "manifest.json").exists():
            with pytest.raises(FileNotFoundError, match="missing manifest.json"):
                PreferenceCallback.load(folder)
            outcomes.append("no checkpoint")
            continue
        before = _digests(folder)
        torn = [
            stem
            for stem in DATA
            if (folder / f"{stem}.json").exists()
            and len(_arrays(folder / f"{stem}.npz")["labels"]) != _json_count(folder / f"{stem}.json")
        ]
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            data = read_run(folder)
            restored = _restore(folder)
        said = [str(w.message).split(" says ")[0] for w in caught if "save was interrupted between" in str(w.message)]
        # the two halves disagree (killed between the npz and the json): the newer npz is loaded, and that is said
        assert sorted(set(said)) == [f"{folder / stem}.json" for stem in torn], where
        assert _digests(folder) == before, where
        pairs = (("preferences", data.dataset, restored.dataset), ("holdout", data.holdout, restored.holdout))
        for stem, loaded, kept in pairs:
            if not (folder / f"{stem}.json").exists():
                assert stem not in done and loaded is None and len(kept) == 0, where
                continue
            on_disk = _arrays(folder / f"{stem}.npz")  # all of it: nothing on disk is dropped
            _assert_holds(loaded, on_disk)
            _assert_holds(kept, on_disk)
            assert len(kept) >= len(done[stem]["labels"]), where
        outcomes.append(f"loaded {len(restored.dataset)}+{len(restored.holdout)}" + "".join(f" ({t} torn)" for t in torn))

    # until the checkpoint written before the first question nothing can be resumed; from then on a copy holds every
    # answer of the last completed saves, and those of a save killed between a dataset's npz and its json (the npz
    # is written first): in the first session too, since the empty files written with that checkpoint name the
    # teacher (a newer npz is loaded, not refused)
    def session(before, labeled, held):
        return ([f"loaded {labeled}+{before} (preferences torn)"] * 2 + [f"loaded {labeled}+{before}"] * 2
                + [f"loaded {labeled}+{held} (holdout torn)"] * 2)  # fmt: skip

    first = ["no checkpoint"] * 12 + ["loaded 0+0"] * 2 + session(0, 6, 2)
    middle = ["loaded 6+2"] * 18  # session 1's saves after its training, its checkpoint, session 2's first writes
    later = ["loaded 12+4"] * (len(taken) - len(first) - len(middle) - 6)
    assert outcomes == first + middle + session(2, 12, 4) + later


def test_a_session_that_fails_in_its_augmentation_has_already_written_its_answers(tmp_path, monkeypatch):
    # SEQUEL's synthesis with the paper's judge runs between the answers and the training; a kill or an error there
    # must find the answers on disk (before, they were written after the augmentation)
    run, calls = tmp_path / "run", []
    real_augment = PreferenceLearner.augment

    def augment(self, session):
        calls.append(len(self.dataset))
        if len(calls) == 2:
            raise RuntimeError("injected: the augmentation of session 2 failed")
        return real_augment(self, session)

    monkeypatch.setattr(PreferenceLearner, "augment", augment)
    with pytest.raises(RuntimeError, match="injected: the augmentation of session 2"):
        _pendulum_agent().learn(256, callback=_small_callback(str(run)))
    assert calls == [6, 12]  # session 2's answers were in D_l when its augmentation started
    on_disk = {stem: _arrays(run / f"{stem}.npz") for stem in DATA}
    assert (len(on_disk["preferences"]["labels"]), len(on_disk["holdout"]["labels"])) == (12, 4)
    assert (_json_count(run / "preferences.json"), _json_count(run / "holdout.json")) == (12, 4)
    with open(run / "progress.json") as f:
        progress = json.load(f)
    assert (progress["labels_used"], progress["next_session_at"]) == (16, 384)  # counted and the schedule advanced


class _KillAt(BaseCallback):
    """Stops training at ``timestep`` with an exception: SB3 then calls no training end, as after a SIGKILL."""

    def __init__(self, timestep):
        super().__init__()
        self.timestep = timestep

    def _on_step(self):
        if self.num_timesteps >= self.timestep:
            raise KeyboardInterrupt
        return True


def test_a_run_killed_before_its_first_session_resumes_from_its_pretraining_checkpoint(tmp_path):
    # PEBBLE's pre-training (512 steps) outlasts checkpoint_freq (128): the checkpoints before any answer must resume
    # (before, they lacked the answers' files and the resume failed on preferences.json)
    run = tmp_path / "run"
    settings = dict(pretrain_steps=512, checkpoint_freq=128)
    with pytest.raises(KeyboardInterrupt):
        _pendulum_agent().learn(1000, callback=CallbackList([_small_callback(str(run), **settings), _KillAt(300)]))
    assert read_manifest(str(run / "checkpoint"))["num_timesteps"] == 256
    assert _json_count(run / "preferences.json") == 0
    venv = PreferenceRewardWrapper(DummyVecEnv([lambda: gym.make("Pendulum-v1")]))
    model, callback = load_agent(run, PPO, venv, device="cpu"), PreferenceCallback.load(run)
    model.learn(768 - model.num_timesteps, callback=callback, reset_num_timesteps=False)
    # pre-training went on to 512 steps, then both sessions ran (at 512 and 640): the whole budget, one history each
    assert (model.num_timesteps, callback.labels_used, len(callback.history)) == (768, 16, 2)
    assert [h["timesteps"] for h in callback.history] == [512, 640]


def test_a_run_resumed_after_its_pretraining_does_not_explore_or_reset_its_critic_again(tmp_path):
    # pre-training ends at 256 steps with too few segments for a session (min_segments 40): a checkpoint at 384
    # holds no answer, yet the resumed run is past its pre-training (before, the callback's clock, still 0 when it
    # was set up, paid the state-entropy reward for another rollout and ended the pre-training a second time: an
    # off-policy critic was reset again)
    run = tmp_path / "run"
    settings = dict(pretrain_steps=256, checkpoint_freq=128, min_segments=40)
    first = _small_callback(str(run), **settings)
    with pytest.raises(KeyboardInterrupt):
        _pendulum_agent().learn(1000, callback=CallbackList([first, _KillAt(400)]))
    assert first.pretraining is not None and first.pretraining["pretrain_steps"] == 256 and first.labels_used == 0
    assert read_manifest(str(run / "checkpoint"))["num_timesteps"] == 384
    venv = PreferenceRewardWrapper(DummyVecEnv([lambda: gym.make("Pendulum-v1")]))
    model, callback = load_agent(run, PPO, venv, device="cpu"), PreferenceCallback.load(run)
    model.learn(640 - model.num_timesteps, callback=callback, reset_num_timesteps=False)
    assert venv.exploration is None and callback.pretraining is None  # no second end of pre-training
    assert callback.labels_used > 0  # the sessions came once there were segments enough


def test_a_kill_in_the_first_save_of_held_out_answers_leaves_a_run_that_resumes_and_keeps_them(tmp_path, monkeypatch):
    # the pre-training's checkpoint (at 128) comes before the first session, whose save is killed between the
    # holdout's .npz and its .json: the resumed run used to refuse its next save of held-out answers for good
    run, real_replace = tmp_path / "run", os.replace

    def killed_at_holdout_json(src, dst):  # the first save that holds held-out answers, not the empty one before
        if os.path.basename(dst) == "holdout.json" and len(_arrays(run / "holdout.npz")["labels"]):
            raise KeyboardInterrupt
        return real_replace(src, dst)

    monkeypatch.setattr(os, "replace", killed_at_holdout_json)
    with pytest.raises(KeyboardInterrupt):
        _pendulum_agent().learn(512, callback=_small_callback(str(run), pretrain_steps=256, checkpoint_freq=128))
    monkeypatch.undo()
    assert read_manifest(str(run / "checkpoint"))["num_timesteps"] == 128 and _json_count(run / "holdout.json") == 0
    lone = _arrays(run / "holdout.npz")
    venv = PreferenceRewardWrapper(DummyVecEnv([lambda: gym.make("Pendulum-v1")]))
    model, callback = load_agent(run, PPO, venv, device="cpu"), PreferenceCallback.load(run)
    # the empty holdout.json written with the checkpoint before the first question vouches for the newer .npz: it is
    # loaded, its answers kept, and the next save rewrites both halves
    assert len(lone["labels"]) > 0
    model.learn(512 - model.num_timesteps, callback=callback, reset_num_timesteps=False)
    assert not list(run.glob("holdout.interrupted-*.npz"))
    np.testing.assert_array_equal(callback.holdout.arrays()["labels"][: len(lone["labels"])], lone["labels"])
    assert callback.labels_used == 16 and len(callback.holdout) > 0
    assert _json_count(run / "holdout.json") == len(_arrays(run / "holdout.npz")["labels"]) == len(callback.holdout)


# what is on disk after the write of session 2's answers failed at the rename of each data file:
# (queries in preferences.npz, in preferences.json, in holdout.npz, in holdout.json), and the dataset whose .npz is
# newer than its .json (loaded with a warning that names it)
FAILED_WRITES = {
    "preferences.npz": ((6, 6, 2, 2), None),
    "preferences.json": ((12, 6, 2, 2), "preferences"),
    "holdout.npz": ((12, 12, 2, 2), None),
    "holdout.json": ((12, 12, 4, 2), "holdout"),
    "progress.json": ((12, 12, 4, 4), None),
}


def _sessions_checkpointed(run):
    """The sessions the run's last checkpoint holds (-1: none yet; 0: the one written before the first question)."""
    try:
        return int(json.loads((run / "checkpoint" / "manifest.json").read_text())["sessions"])
    except FileNotFoundError:
        return -1


@pytest.mark.parametrize("failing", list(FAILED_WRITES))
def test_a_data_write_that_fails_in_a_session_keeps_every_answer_on_disk_and_the_run_loads_all_of_them(
    failing, tmp_path, monkeypatch
):
    run = tmp_path / "run"
    real_replace = os.replace
    before, earlier = {}, {}

    def replace(src, dst):
        name = os.path.relpath(dst, run)
        if name in DATA_FILES and _sessions_checkpointed(run) >= 1:  # session 2's answers
            if not before:
                before.update({n: (run / n).read_bytes() for n in DATA_FILES})
                earlier.update({stem: _arrays(run / f"{stem}.npz") for stem in DATA})
            if name == failing:
                raise OSError(errno.ENOSPC, f"injected: no space left for {name}")
        return real_replace(src, dst)

    monkeypatch.setattr(os, "replace", replace)
    with pytest.raises(OSError, match=re.escape(f"injected: no space left for {failing}")):
        _pendulum_agent().learn(256, callback=_small_callback(str(run)))
    monkeypatch.undo()

    assert _temps(run) == []
    for name in DATA_FILES[DATA_FILES.index(failing) :]:  # the failed file and those after it: the previous bytes
        assert (run / name).read_bytes() == before[name], name
    counts, newer = FAILED_WRITES[failing]
    on_disk = {stem: _arrays(run / f"{stem}.npz") for stem in DATA}
    assert (
        len(on_disk["preferences"]["labels"]),
        _json_count(run / "preferences.json"),
        len(on_disk["holdout"]["labels"]),
        _json_count(run / "holdout.json"),
    ) == counts
    with open(run / "progress.json") as f:
        assert json.load(f)["labels_used"] == 8
    for stem in DATA:  # session 1's answers are all still there, unchanged, in their place
        assert len(earlier[stem]["labels"]) == {"preferences": 6, "holdout": 2}[stem]
        for key, value in earlier[stem].items():
            np.testing.assert_array_equal(on_disk[stem][key][: len(value)], value, err_msg=key)

    files = _digests(run)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        restored = _restore(run)
    said = [str(w.message) for w in caught if "a save was interrupted between the two files" in str(w.message)]
    if newer is None:
        assert said == []
    else:  # the .npz written before the failure holds the session's answers: they are loaded, and it is said
        n_json, n_npz = (counts[1], counts[0]) if newer == "preferences" else (counts[3], counts[2])
        assert said and said[0].startswith(f"{run / newer}.json says {n_json} queries but {run / newer}.npz holds {n_npz}")
    _assert_holds(restored.dataset, on_disk["preferences"])
    _assert_holds(restored.holdout, on_disk["holdout"])
    _assert_holds(read_run(run).holdout, on_disk["holdout"])
    assert _digests(run) == files  # loading wrote nothing
