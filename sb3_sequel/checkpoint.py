"""Crash-safe checkpoints of a preference run: everything needed to continue after the process was killed.

Layout of ``RUN/checkpoint/`` (``RUN`` is the callback's ``save_path``)::

    manifest.json            {"format": "sb3_sequel.checkpoint", "version": 1, "generation": G, "files": {...}, ...}
    state-G.pt               callback state: schedule position, RNG states, reward model (+ optimizer), D_σ, D_u
    vae-G.pt                 segment VAE (+ optimizer), when SEQUEL is on
    agent-G.zip              the SB3 agent
    replay_buffer-G.pkl      off-policy replay buffer
    vecnormalize-G.pkl       VecNormalize statistics, when present

Every file of generation G is written (temporary file, fsync, rename) before ``manifest.json`` names G; only then
are older generations deleted. A process killed at any moment leaves a manifest that names a complete generation.
D_l itself lives in ``RUN/preferences.npz/json`` (and the held-out answers of ``holdout_fraction`` in
``RUN/holdout.npz/json``) and is written as soon as answers arrive (before training), so it can be newer than the
checkpoint; on resume the newer answers are kept and counted against the budget.
"""

from __future__ import annotations

import glob
import io
import json
import os
import tempfile
from typing import Any

import torch

from sb3_sequel.utils import atomic_write_bytes, atomic_write_json

FORMAT_NAME = "sb3_sequel.checkpoint"
FORMAT_VERSION = 1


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


def write_checkpoint(
    folder: str, state: dict[str, Any], model: Any = None, vae: Any = None, extra: dict[str, Any] | None = None
) -> int:
    """Write a new generation and return its number."""
    os.makedirs(folder, exist_ok=True)
    previous = read_manifest(folder, missing_ok=True)
    generation = 0 if previous is None else int(previous["generation"]) + 1
    files: dict[str, str] = {}
    buf = io.BytesIO()
    torch.save(state, buf)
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
    manifest = {"format": FORMAT_NAME, "version": FORMAT_VERSION, "generation": generation, "files": files, **(extra or {})}
    atomic_write_json(os.path.join(folder, "manifest.json"), manifest)
    keep = set(files.values()) | {"manifest.json"}
    for path in glob.glob(os.path.join(folder, "*")):
        if os.path.basename(path) not in keep and not os.path.basename(path).startswith(".tmp-"):
            os.unlink(path)
    return generation


def read_manifest(folder: str, missing_ok: bool = False) -> dict[str, Any] | None:
    path = os.path.join(folder, "manifest.json")
    if not os.path.exists(path):
        if missing_ok:
            return None
        raise FileNotFoundError(f"no checkpoint in {folder} (missing manifest.json)")
    try:
        with open(path) as f:
            manifest = json.load(f)
    except json.JSONDecodeError as exc:
        raise ValueError(f"{path} is corrupted: {exc}") from exc
    if manifest.get("format") != FORMAT_NAME or manifest.get("version") != FORMAT_VERSION:
        raise ValueError(f"{path} is not an sb3-sequel checkpoint of version {FORMAT_VERSION}")
    for name in manifest["files"].values():
        if not os.path.exists(os.path.join(folder, name)):
            raise ValueError(f"checkpoint {folder} names {name}, which is missing")
    return manifest


def checkpoint_file(folder: str, key: str) -> str | None:
    """Path of the current generation's file ``key`` (``agent``, ``replay_buffer``, ``vecnormalize``, …) or None."""
    manifest = read_manifest(folder)
    assert manifest is not None
    name = manifest["files"].get(key)
    return None if name is None else os.path.join(folder, name)


def read_state(folder: str) -> dict[str, Any]:
    path = checkpoint_file(folder, "state")
    assert path is not None
    try:
        return torch.load(path, map_location="cpu", weights_only=False)
    except Exception as exc:
        raise ValueError(f"{path} is not a readable checkpoint state (truncated or corrupted): {exc}") from exc


def load_agent(run_dir: str | os.PathLike, algo_class: type, venv: Any, device: str = "auto") -> Any:
    """Rebuild the agent of the last checkpoint of ``run_dir`` around ``venv`` (VecNormalize stats and replay buffer
    included), ready for ``learn(remaining, callback=PreferenceCallback.load(run_dir), reset_num_timesteps=False)``.

    :param run_dir: the callback's ``save_path`` of the run
    :param algo_class: the SB3 algorithm class (``PPO``, ``SAC``, …)
    :param venv: the training env stack *below* VecNormalize (it must contain the PreferenceRewardWrapper)
    """
    from stable_baselines3.common.vec_env import VecNormalize

    folder = os.path.join(os.fspath(run_dir), "checkpoint")
    vecnorm = checkpoint_file(folder, "vecnormalize")
    if vecnorm is not None:
        venv = VecNormalize.load(vecnorm, venv)
    agent_path = checkpoint_file(folder, "agent")
    if agent_path is None:
        raise ValueError(f"the checkpoint in {run_dir} holds no agent")
    model = algo_class.load(agent_path, env=venv, device=device)  # type: ignore[attr-defined]
    buffer_path = checkpoint_file(folder, "replay_buffer")
    if buffer_path is not None and hasattr(model, "load_replay_buffer"):
        model.load_replay_buffer(buffer_path)
    return model
