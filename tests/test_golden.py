"""Golden runs: what a seeded run of each method does, session by session, pinned to committed values.

A restructuring of the callback, the learner or the augmentations must leave these numbers unchanged (same seeds,
same draws, same gradient steps); a change that is meant to alter them regenerates the file and says why::

    SB3_SEQUEL_WRITE_GOLDEN=1 python -m pytest tests/test_golden.py

The runs are small (Pendulum with PPO for each method and SAC for SEQUEL, 3 sessions of 20 queries, tiny networks,
foreground training; the checkpoint's buffer and reward weights and SAC's relabelled rewards are pinned too) so that they are
exactly reproducible on one thread: background training is off because its timing decides which reward the agent
sees at each step.

The values are pinned for x86-64 CPUs under the numerics :data:`PINNED` sets, in a child process (the settings must
precede the first import of torch and numpy): torch's kernels without CPU-specific vector code, MKL's code path
that is the same on every CPU (``MKL_CBWR=COMPATIBLE``: by default MKL takes other paths on AMD than on Intel), and
one OpenBLAS and oneDNN kernel set. Without them a run's floats differ between CPUs in their last bits, and a seeded
RL run amplifies that into other segments, labels and weights: the values written on one machine failed on another.
Elsewhere (ARM) the test is skipped.
"""

import hashlib
import json
import os
import pathlib
import platform
import subprocess
import sys
import tempfile

import gymnasium as gym
import numpy as np
import pytest
import torch
from stable_baselines3 import PPO, SAC
from stable_baselines3.common.vec_env import DummyVecEnv

from sb3_sequel import PreferenceCallback, PreferenceDataset, PreferenceRewardWrapper
from sb3_sequel.checkpoint import read_state
from sb3_sequel.offline import fit_reward_model

GOLDEN = os.path.join(os.path.dirname(__file__), "data", "golden.json")
WRITE = os.environ.get("SB3_SEQUEL_WRITE_GOLDEN") == "1"
#: the numerics the golden values are pinned under (see the module docstring), one thread each
PINNED = {
    "ATEN_CPU_CAPABILITY": "default",
    "MKL_CBWR": "COMPATIBLE",
    "OPENBLAS_CORETYPE": "Haswell",
    "ONEDNN_MAX_CPU_ISA": "AVX2",
    "OMP_NUM_THREADS": "1",
    "MKL_NUM_THREADS": "1",
    "OPENBLAS_NUM_THREADS": "1",
}
CALLBACK_RUNS = [("ppo", "none"), ("ppo", "surf"), ("ppo", "sequel"), ("sac", "sequel")]
OFFLINE_RUNS = ["none", "surf", "sequel"]
#: session statistics compared exactly (counts) and to 4 decimals (losses, accuracies, ζ, errors)
COUNTS = ("labels_used", "labels_answered", "D_l_size", "D_u_size", "synthesized_pairs", "reward_steps")
VALUES = ("eval_accuracy", "loss", "train_accuracy", "synthesized_per_query", "zeta_reached",
          "pseudo_label_acceptance", "vae_reconstruction_error")  # fmt: skip


def _digest(*arrays):
    h = hashlib.sha256()
    for a in arrays:
        h.update(np.ascontiguousarray(np.asarray(a, dtype=np.float32)).tobytes())
    return h.hexdigest()[:16]


def _weights(model):
    return round(float(sum(p.detach().double().abs().sum() for p in model.ensemble.parameters())), 3)


def _callback_run(algo, method, tmp_path):
    torch.manual_seed(0)
    env = PreferenceRewardWrapper(DummyVecEnv([lambda: gym.make("Pendulum-v1")]))
    env.seed(0)
    if algo == "ppo":
        model = PPO("MlpPolicy", env, n_steps=256, batch_size=64, n_epochs=2, seed=0, policy_kwargs=dict(net_arch=[16]))
    else:  # off-policy: the replay buffer is relabelled after every session
        model = SAC("MlpPolicy", env, learning_starts=128, batch_size=64, seed=0, policy_kwargs=dict(net_arch=[16]))
    cb = PreferenceCallback(
        augmentation=method, max_feedback=60, queries_per_session=20, feedback_freq=256, segment_length=20,
        hidden_sizes=[16], eval_queries=50, min_segments=5, max_reward_steps=40, reward_lr=3e-3, reward_epochs=40,
        reward_batch_size=128,  # the golden values were written with this batch (the default before reward_profile)
        vae_max_steps=8, vae_epochs=2,
        vae_max_error=1e9, background_training=False, save_path=tmp_path / method, seed=0, verbose=0,
    )  # fmt: skip
    model.learn(768, callback=cb)
    sessions = []
    for h in cb.history:
        row = {k: int(h[k]) for k in COUNTS if k in h}
        row.update({k: round(float(h[k]), 4) for k in VALUES if k in h})
        sessions.append(row)
    data = cb.dataset.arrays()
    state = read_state(str(tmp_path / method / "checkpoint"))
    checkpoint = {
        "buffer": _digest(state["buffer"]["obs"], state["buffer"]["actions"]),
        "reward_model": _digest(*[t.numpy() for t in state["reward_model"]["ensemble"].values()]),
        "labels_used": state["progress"]["labels_used"],
    }
    if algo == "sac":
        checkpoint["replay_rewards"] = _digest(model.replay_buffer.rewards[: model.replay_buffer.pos])
    return {
        "checkpoint": checkpoint,
        "sessions": sessions,
        "labels": _digest(data["labels"]),
        "segments": _digest(data["seg0_obs"], data["seg1_obs"]),
        "reward_weights": _weights(cb.reward_model),
        "synthesized": _digest(cb.synthesized.pairs.f0) if len(cb.synthesized) else None,
    }


def _offline_run(method):
    dataset = PreferenceDataset.load(os.path.join(os.path.dirname(__file__), "data", "preferences_v1"))
    model, report = fit_reward_model(dataset, epochs=5, hidden_sizes=(16,), augmentation=method, vae_epochs=2,
                                     vae_max_error=1e9, seed=0)  # fmt: skip
    keep = {k: (round(float(v), 4) if isinstance(v, float) else v) for k, v in report.items()
            if isinstance(v, (int, float)) and not k.endswith("seconds")}  # fmt: skip
    return {"report": keep, "reward_weights": _weights(model)}


def _all_runs() -> dict:
    """Every golden run, seeded as the test suite seeds a test (the child process's work)."""
    torch.set_num_threads(1)
    results = {}
    for algo, method in CALLBACK_RUNS:
        np.random.seed(0)
        results[f"callback-{algo}-{method}"] = _callback_run(algo, method, pathlib.Path(tempfile.mkdtemp()))
    for method in OFFLINE_RUNS:
        np.random.seed(0)
        torch.manual_seed(0)
        results[f"offline-{method}"] = _offline_run(method)
    return json.loads(json.dumps(results))


@pytest.fixture(scope="module")
def results(tmp_path_factory):
    if platform.machine().lower() not in ("x86_64", "amd64"):
        pytest.skip(f"the golden values are pinned for x86-64 CPUs, this is {platform.machine()}")
    out = tmp_path_factory.mktemp("golden") / "results.json"
    env = {**os.environ, **PINNED, "PYTHONHASHSEED": "0"}
    subprocess.run([sys.executable, __file__, str(out)], env=env, check=True, timeout=1200)
    with open(out) as f:
        return json.load(f)


def _compare(key, result):
    golden = {}
    if os.path.exists(GOLDEN):
        with open(GOLDEN) as f:
            golden = json.load(f)
    if WRITE:
        golden[key] = result
        with open(GOLDEN, "w") as f:
            json.dump(golden, f, indent=1, sort_keys=True)
            f.write("\n")
        return
    assert key in golden, f"no golden values for {key}: run with SB3_SEQUEL_WRITE_GOLDEN=1"
    assert result == golden[key]


@pytest.mark.parametrize(("algo", "method"), CALLBACK_RUNS)
def test_a_seeded_callback_run_repeats_its_golden_sessions(algo, method, results):
    _compare(f"callback-{algo}-{method}", results[f"callback-{algo}-{method}"])


@pytest.mark.parametrize("method", OFFLINE_RUNS)
def test_a_seeded_offline_fit_repeats_its_golden_report(method, results):
    _compare(f"offline-{method}", results[f"offline-{method}"])


if __name__ == "__main__":  # the child process of the ``results`` fixture
    with open(sys.argv[1], "w") as f:
        json.dump(_all_runs(), f)
