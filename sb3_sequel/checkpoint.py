"""Crash-safe checkpoints of a preference run: everything needed to continue after the process was killed.

(A run without preferences writes the same format with the agent's files only: :class:`sb3_sequel.RunCheckpoint`.)

Layout of ``RUN/checkpoint/`` (``RUN`` is the callback's ``save_path``)::

    manifest.json            {"format": "sb3_sequel.checkpoint", "version": 2, "generation": G, "files": {...}, ...}
    state-G.pt               run state: settings, progress, and each learner component's state() (RNGs, teacher
                             config, reward model + optimizer, D_σ, D_u); see PreferenceLearner.state
    vae-G.pt                 segment VAE (+ optimizer), when SEQUEL is on
    agent-G.zip              the SB3 agent
    replay_buffer-G.pkl      off-policy replay buffer
    vecnormalize-G.pkl       VecNormalize statistics, when present

Every file of generation G is written (temporary file, fsync, rename) before ``manifest.json`` names G with the
SHA-256 of each file and the previous generation G-1 under ``"previous"``; only then are older generations (G-2
and before) deleted. A process killed at any moment leaves a manifest that names a complete generation, and a
generation damaged later (a truncated or changed file) is detected by its checksums: :func:`read_manifest` then
falls back to G-1 and says so.
In ``state-G.pt`` every numpy array of 64 KiB or more (D_σ's segments) is stored as a tensor, ``{"__ndarray__":
tensor}``, which ``torch.save`` writes as raw bytes (an array it pickles, ~15× slower: ~0.3 s for a 33 MB buffer on
the agent's thread every session); :func:`read_state` gives arrays back. Version 1 (arrays pickled) is still read.
D_l itself lives in ``RUN/preferences.npz/json`` (and the held-out answers of ``holdout_fraction`` in
``RUN/holdout.npz/json``) and is written as soon as answers arrive (before training), so it can be newer than the
checkpoint; on resume the newer answers are kept and counted against the budget.
"""

from __future__ import annotations

import glob
import hashlib
import io
import json
import os
import re
import tempfile
import zipfile
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from sb3_sequel.utils import atomic_write_bytes, atomic_write_json, safe_torch_load

FORMAT_NAME = "sb3_sequel.checkpoint"
FORMAT_VERSION = 2
#: the versions :func:`read_manifest` reads (1: the state's arrays pickled as numpy arrays)
READABLE_VERSIONS = (1, 2)
#: the key of an array stored as a tensor in a state file, and the smallest array stored so
ARRAY_KEY = "__ndarray__"
PACK_BYTES = 1 << 16
#: the numpy dtypes a tensor holds exactly
_PACKABLE = {np.dtype(t) for t in (np.bool_, np.uint8, np.int8, np.int16, np.int32, np.int64, np.float16, np.float32,
                                   np.float64)}  # fmt: skip


def pack_arrays(value: Any) -> Any:
    """``value`` with every large numpy array of a plain dict, list or tuple replaced by ``{ARRAY_KEY: tensor}`` (the
    same memory, not a copy where the array is contiguous): what a state file stores (see the module docstring)."""
    if type(value) is dict:
        return {k: pack_arrays(v) for k, v in value.items()}
    if type(value) in (list, tuple):
        return type(value)(pack_arrays(v) for v in value)
    if isinstance(value, np.ndarray) and value.nbytes >= PACK_BYTES and value.dtype in _PACKABLE:
        return {ARRAY_KEY: torch.from_numpy(np.ascontiguousarray(value))}
    return value


def unpack_arrays(value: Any) -> Any:
    """The inverse of :func:`pack_arrays`: each ``{ARRAY_KEY: tensor}`` back to its numpy array."""
    if type(value) is dict:
        if len(value) == 1 and ARRAY_KEY in value and isinstance(value[ARRAY_KEY], torch.Tensor):
            return value[ARRAY_KEY].numpy()
        return {k: unpack_arrays(v) for k, v in value.items()}
    if type(value) in (list, tuple):
        return type(value)(unpack_arrays(v) for v in value)
    return value


def _atomic_via_tmp(path: str, writer: Any) -> None:
    """Let ``writer(tmp_path)`` write a file, fsync it, and rename it to ``path``."""
    directory = os.path.dirname(path)
    fd, tmp = tempfile.mkstemp(prefix=".tmp-", suffix=os.path.splitext(path)[1], dir=directory)
    os.close(fd)
    try:
        writer(tmp)
        with open(tmp, "rb+") as f:
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def check_resumable(resume_from: str | os.PathLike | None) -> str | None:
    """``resume_from`` as a path, refused with a ValueError unless it is None or a run directory with a checkpoint."""
    if resume_from is None:
        return None
    path = os.fspath(resume_from)
    if not os.path.exists(os.path.join(path, "checkpoint", "manifest.json")):
        raise ValueError(f"resume_from={path!r} holds no checkpoint (missing checkpoint/manifest.json)")
    return path


#: the name of a file of a generation (``<key>-<generation>.<ext>``): the only files a write ever deletes
GENERATION_FILE = re.compile(r"[a-z_]+-\d{6}\.(pt|zip|pkl)")


def sha256_file(path: str) -> str:
    """Hex SHA-256 of a file, read in chunks (replay buffers can be large)."""
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            digest.update(chunk)
    return digest.hexdigest()


def write_checkpoint(
    folder: str, state: dict[str, Any], model: Any = None, vae: Any = None, extra: dict[str, Any] | None = None
) -> int:
    """Write a new generation and return its number.

    The manifest names the new generation with the SHA-256 of each of its files, and the previous complete one
    under ``"previous"``; files of older generations are deleted only after the manifest was renamed into place.
    Only files named like a generation's (``state-000003.pt``, ``agent-000003.zip``, ...) are ever deleted: anything
    else in ``folder`` is left alone.
    """
    os.makedirs(folder, exist_ok=True)
    try:  # not re-hashed here (a replay buffer can be large): reading it back (resume) checks the checksums
        previous = read_manifest(folder, missing_ok=True, verify=False)
    except ValueError:  # a damaged checkpoint: start a new generation next to it, keep nothing of it
        previous = None
    generation = 0 if previous is None else int(previous["generation"]) + 1
    for stale in glob.glob(os.path.join(folder, ".tmp-*")):  # left by a process killed inside an earlier write
        os.unlink(stale)
    files: dict[str, str] = {}
    buf = io.BytesIO()
    torch.save(pack_arrays(state), buf)
    files["state"] = f"state-{generation:06d}.pt"
    atomic_write_bytes(os.path.join(folder, files["state"]), buf.getvalue())
    if vae is not None:
        files["vae"] = f"vae-{generation:06d}.pt"
        vae.save(os.path.join(folder, files["vae"]))
    if model is not None:
        files["agent"] = f"agent-{generation:06d}.zip"
        _atomic_via_tmp(os.path.join(folder, files["agent"]), model.save)
        if hasattr(model, "replay_buffer") and getattr(model, "replay_buffer", None) is not None:
            files["replay_buffer"] = f"replay_buffer-{generation:06d}.pkl"
            _atomic_via_tmp(os.path.join(folder, files["replay_buffer"]), model.save_replay_buffer)
        vec_normalize = model.get_vec_normalize_env()
        if vec_normalize is not None:
            files["vecnormalize"] = f"vecnormalize-{generation:06d}.pkl"
            _atomic_via_tmp(os.path.join(folder, files["vecnormalize"]), vec_normalize.save)
    sha256 = {key: sha256_file(os.path.join(folder, name)) for key, name in files.items()}
    current = {"generation": generation, "files": files, "sha256": sha256, **(extra or {})}
    kept_previous = None
    if previous is not None:
        kept_previous = {k: v for k, v in previous.items() if k not in ("format", "version", "previous", "fallback")}
    manifest = {"format": FORMAT_NAME, "version": FORMAT_VERSION, **current, "previous": kept_previous}
    atomic_write_json(os.path.join(folder, "manifest.json"), manifest)
    keep = set(files.values()) | set((kept_previous or {}).get("files", {}).values())
    for path in glob.glob(os.path.join(folder, "*")):
        name = os.path.basename(path)
        if GENERATION_FILE.fullmatch(name) and name not in keep:
            os.unlink(path)
    return generation


def _generation_problem(folder: str, generation: dict[str, Any], verify: bool) -> str | None:
    """Why one generation of a manifest cannot be used (None when it can)."""
    files = generation.get("files")
    if not isinstance(files, dict) or not all(isinstance(k, str) and isinstance(v, str) for k, v in files.items()):
        return f'its "files" must map names to file names, got {files!r}'
    if "state" not in files:
        return "it names no state file"
    if not isinstance(generation.get("generation"), int):
        return f'its "generation" must be an integer, got {generation.get("generation")!r}'
    sha256 = generation.get("sha256") or {}
    for key, name in files.items():
        if os.path.basename(name) != name:
            return f"it names {name!r}, which is not a file of the checkpoint folder"
        path = os.path.join(folder, name)
        if not os.path.isfile(path):
            return f"it names {name}, which is missing"
        if verify and key in sha256 and sha256_file(path) != sha256[key]:
            return f"{name} does not match its checksum (the file was changed or damaged)"
    return None


def read_manifest(folder: str, missing_ok: bool = False, verify: bool = True) -> dict[str, Any] | None:
    """The newest complete generation of the checkpoint in ``folder``: the manifest's own, or the previous one.

    With ``verify``, each file is checked against the SHA-256 the manifest recorded. When the newest generation is
    damaged and the previous one is intact, the previous one is returned with ``"fallback"`` saying why (one line);
    a ValueError names the file and the problem when neither can be used.
    """
    path = os.path.join(folder, "manifest.json")
    if not os.path.exists(path):
        if missing_ok:
            return None
        raise FileNotFoundError(f"no checkpoint in {folder} (missing manifest.json)")
    try:
        with open(path) as f:
            manifest = json.load(f)
    except (json.JSONDecodeError, UnicodeDecodeError, RecursionError) as exc:  # RecursionError: nested too deeply
        raise ValueError(f"{path} is corrupted: {exc}") from exc
    readable = isinstance(manifest, dict) and manifest.get("format") == FORMAT_NAME
    if not readable or manifest.get("version") not in READABLE_VERSIONS:
        versions = " or ".join(map(str, READABLE_VERSIONS))
        raise ValueError(f"{path} is not an sb3-sequel checkpoint of version {versions}")
    problem = _generation_problem(folder, manifest, verify)
    if problem is None:
        return manifest
    previous = manifest.get("previous")
    if isinstance(previous, dict) and _generation_problem(folder, previous, verify) is None:
        reason = f"generation {manifest.get('generation')} of {folder} is damaged ({problem}); using generation " \
                 f"{previous['generation']}"  # fmt: skip
        return {"format": FORMAT_NAME, "version": manifest["version"], **previous, "previous": None, "fallback": reason}
    raise ValueError(f"checkpoint {path}: {problem}")


def checkpoint_file(folder: str, key: str, manifest: dict[str, Any] | None = None) -> str | None:
    """Path of the usable generation's file ``key`` (``agent``, ``replay_buffer``, ``vecnormalize``, …) or None.

    :param manifest: what :func:`read_manifest` returned (read again, with checksums, when not given)
    """
    if manifest is None:
        manifest = read_manifest(folder)
    assert manifest is not None
    name = manifest["files"].get(key)
    return None if name is None else os.path.join(folder, name)


def read_state(folder: str, manifest: dict[str, Any] | None = None) -> dict[str, Any]:
    """The callback state of the usable generation, loaded without running code (see :func:`safe_torch_load`)."""
    path = checkpoint_file(folder, "state", manifest)
    assert path is not None
    state = unpack_arrays(safe_torch_load(path, "checkpoint state"))
    missing = [
        k for k in ("config", "progress", "rng", "reward_model", "buffer") if not isinstance(state, dict) or k not in state
    ]
    if missing:
        raise ValueError(f"{path} is not an sb3-sequel checkpoint state (missing {', '.join(missing)})")
    return state


def resume_arguments(run_dir: str | os.PathLike, teacher: Any = None, **overrides: Any) -> dict[str, Any]:
    """The :class:`~sb3_sequel.PreferenceCallback` keyword arguments that continue the run in ``run_dir``: the
    checkpoint's settings (``save_path`` ``"auto"`` or None: ``run_dir``) with ``overrides``, ``resume_from`` and
    the teacher (``teacher``, else the one the checkpoint's teacher config rebuilds)."""
    run_dir = os.fspath(run_dir)
    state = read_state(os.path.join(run_dir, "checkpoint"))
    kwargs = dict(state["config"])
    if kwargs.get("save_path") == "auto" or kwargs.get("save_path") is None:
        kwargs["save_path"] = run_dir
    kwargs.update(overrides)
    if teacher is None:
        teacher = state.get("teacher")
        if teacher is None:
            raise ValueError(f"the run in {run_dir} used a teacher without a config: pass teacher=... to load it")
    return {**kwargs, "teacher": teacher, "resume_from": run_dir}


def load_agent(run_dir: str | os.PathLike, algo_class: type, venv: Any, device: str = "auto") -> Any:
    """Rebuild the agent of the last checkpoint of ``run_dir`` around ``venv`` (VecNormalize stats and replay buffer
    included), ready for ``learn(remaining, callback=PreferenceCallback.load(run_dir), reset_num_timesteps=False)``.

    :param run_dir: the callback's ``save_path`` of the run
    :param algo_class: the SB3 algorithm class (``PPO``, ``SAC``, …)
    :param venv: the training env stack *below* VecNormalize (a preference run's must contain the
        PreferenceRewardWrapper; a :class:`~sb3_sequel.RunCheckpoint`'s run continues with
        ``learn(total, callback=RunCheckpoint(run_dir, resume_from=run_dir))``)
    """
    from stable_baselines3.common.vec_env import VecNormalize

    folder = os.path.join(os.fspath(run_dir), "checkpoint")
    manifest = read_manifest(folder)
    assert manifest is not None
    if manifest.get("fallback"):
        print(f"sb3-sequel: {manifest['fallback']}")
    vecnorm = checkpoint_file(folder, "vecnormalize", manifest)
    if vecnorm is not None:
        venv = VecNormalize.load(vecnorm, venv)
    agent_path = checkpoint_file(folder, "agent", manifest)
    if agent_path is None:
        raise ValueError(f"the checkpoint in {run_dir} holds no agent")
    model = algo_class.load(agent_path, env=venv, device=device)  # type: ignore[attr-defined]
    buffer_path = checkpoint_file(folder, "replay_buffer", manifest)
    if buffer_path is not None and hasattr(model, "load_replay_buffer"):
        model.load_replay_buffer(buffer_path)
    return model


@dataclass
class RunData:
    """Everything a run directory holds for its callback to continue, read and checked before anything is changed.

    :param manifest: the usable checkpoint generation (``"fallback"`` says why it is not the newest)
    :param state: the callback state of that generation
    :param reward_model: the reward model of the checkpoint
    :param vae: the segment VAE of the checkpoint (None without SEQUEL)
    :param dataset: D_l, ``preferences.npz/json`` (can be newer than the checkpoint)
    :param holdout: the held-out answers (None when the run holds none out)
    :param progress: ``progress.json`` (None when missing)
    """

    manifest: dict[str, Any]
    state: dict[str, Any]
    reward_model: Any
    vae: Any
    dataset: Any
    holdout: Any
    progress: dict[str, Any] | None


def read_run(run_dir: str | os.PathLike, device: Any = "cpu") -> RunData:
    """Read and check every file a resumed run needs; a ValueError names the file and what is wrong.

    Nothing is written: a run that cannot be restored is refused here, with every file left as it was.
    """
    from sb3_sequel.dataset import PreferenceDataset
    from sb3_sequel.reward_model import RewardModel

    run_dir = os.fspath(run_dir)
    folder = os.path.join(run_dir, "checkpoint")
    manifest = read_manifest(folder)
    assert manifest is not None
    state = read_state(folder, manifest)
    state_path = checkpoint_file(folder, "state", manifest)
    try:
        reward_model = RewardModel.from_state(state["reward_model"], device=device)
    except (KeyError, TypeError, ValueError, RuntimeError) as exc:
        raise ValueError(f"{state_path}: the reward model in it cannot be restored: {exc}") from None
    vae = None
    vae_path = checkpoint_file(folder, "vae", manifest)
    if vae_path is not None:
        from sb3_sequel.vae import SegmentVAE

        try:
            vae = SegmentVAE.load(vae_path, device=device)
        except (KeyError, TypeError, RuntimeError) as exc:
            raise ValueError(f"{vae_path} is not a readable sb3-sequel VAE: {exc}") from None
    agent_path = checkpoint_file(folder, "agent", manifest)
    if agent_path is not None and not zipfile.is_zipfile(agent_path):
        raise ValueError(f"{agent_path} is not a readable SB3 agent (not a zip archive: truncated or corrupted)")
    dataset = PreferenceDataset.load(os.path.join(run_dir, "preferences"))
    holdout_base = os.path.join(run_dir, "holdout")
    # the JSON half is written last: without it no held-out answer was ever completely saved
    holdout = PreferenceDataset.load(holdout_base) if os.path.exists(holdout_base + ".json") else None
    progress = None
    progress_path = os.path.join(run_dir, "progress.json")
    if os.path.exists(progress_path):
        try:
            with open(progress_path) as f:
                progress = json.load(f)
        except (json.JSONDecodeError, UnicodeDecodeError, RecursionError) as exc:  # RecursionError: nested too deeply
            raise ValueError(f"{progress_path} is not valid JSON (truncated or corrupted): {exc}") from None
        if not isinstance(progress, dict) or not isinstance(progress.get("labels_used", 0), int):
            raise ValueError(f"{progress_path} is not an sb3-sequel progress file")
    return RunData(manifest, state, reward_model, vae, dataset, holdout, progress)
