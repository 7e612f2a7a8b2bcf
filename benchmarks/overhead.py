"""Wall-clock overhead of preference learning against plain SB3 PPO, measured in one run on one machine.

Configurations, all PPO (SB3 defaults, MlpPolicy, seed 0, one torch thread) on Hopper-v5 for the same timesteps:

- ``plain``: PPO on the true reward;
- ``wrapper``: PPO through PreferenceRewardWrapper with a fixed, trained reward model (no sessions);
- ``loop_none``: the whole loop with sessions (scripted teacher, no augmentation);
- ``loop_surf``: the whole loop with SURF (pseudo-labels + temporal cropping);
- ``loop_sequel``: the whole loop with SEQUEL (VAE + latent interpolation).

The callback keeps the paper's schedule (50 queries every 20,000 steps, 1,000 evaluation queries) with the reward
ensemble of ``--profile``: ``cpu`` (3 × 3×64, batch 64, ≤ 50 steps per session: hyperparams/*.yml and the
benchmark suites) or ``surf`` (the library defaults, SURF's 3 × 3×256, batch 128, ≤ 100 steps per session).
Writes ``benchmarks/results/overhead/overhead.csv`` and ``overhead.md``.

    python benchmarks/overhead.py --timesteps 100000 --profile cpu
"""

from __future__ import annotations

import argparse
import csv
import os
import platform
import sys
import tempfile
import time

import gymnasium as gym
import torch
from stable_baselines3 import PPO

from sb3_sequel import PreferenceCallback, PreferenceRewardWrapper, ScriptedTeacher

CONFIGS = ("plain", "wrapper", "loop_none", "loop_surf", "loop_sequel")
PROFILES = {
    "cpu": {"hidden_sizes": (64, 64, 64), "reward_batch_size": 64, "max_reward_steps": 50},
    "surf": {},
}


def run(config: str, timesteps: int, env_id: str, reward_model_path: str, run_dir: str, profile: dict) -> tuple[float, dict]:
    env: gym.Env | PreferenceRewardWrapper = gym.make(env_id)
    callback = None
    if config == "wrapper":
        env = PreferenceRewardWrapper(env, reward_model=reward_model_path)
    elif config.startswith("loop_"):
        env = PreferenceRewardWrapper(env)
        callback = PreferenceCallback(
            ScriptedTeacher(), max_feedback=1000, augmentation=config[5:], save_path=run_dir, seed=0, verbose=0, **profile
        )
    model = PPO("MlpPolicy", env, seed=0, verbose=0)
    start = time.perf_counter()
    model.learn(timesteps, callback=callback)
    seconds = time.perf_counter() - start
    extra = {}
    if callback is not None:
        extra = {
            "sessions": callback.n_sessions,
            "labels": callback.labels_used,
            "session_seconds": sum(h["session_seconds"] for h in callback.history),
        }
        if config == "loop_none":
            callback.reward_model.save(reward_model_path)
    return seconds, extra


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--timesteps", type=int, default=100_000)
    parser.add_argument("--env", default="Hopper-v5")
    parser.add_argument("--configs", nargs="+", default=list(CONFIGS), choices=CONFIGS)
    parser.add_argument("--profile", default="cpu", choices=list(PROFILES))
    parser.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "results", "overhead"))
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    os.makedirs(args.out, exist_ok=True)
    tmp = tempfile.mkdtemp(prefix="overhead-")
    rm_path = os.path.join(tmp, "reward_model.pt")
    order = sorted(args.configs, key=lambda c: (c != "loop_none", CONFIGS.index(c)))  # loop_none trains the fixed model
    rows = []
    for config in order:
        seconds, extra = run(config, args.timesteps, args.env, rm_path, os.path.join(tmp, config), PROFILES[args.profile])
        rows.append(
            {"config": config, "seconds": round(seconds, 2), "steps_per_second": round(args.timesteps / seconds, 1), **extra}
        )
        print(rows[-1], flush=True)
    base = next((r["seconds"] for r in rows if r["config"] == "plain"), None)
    for r in rows:
        r["ratio_vs_plain"] = round(r["seconds"] / base, 3) if base else ""
    rows.sort(key=lambda r: CONFIGS.index(r["config"]))
    keys = ["config", "seconds", "steps_per_second", "ratio_vs_plain", "sessions", "labels", "session_seconds"]
    with open(os.path.join(args.out, "overhead.csv"), "w", newline="") as f:
        w = csv.DictWriter(f, keys, extrasaction="ignore")
        w.writeheader()
        w.writerows(rows)
    cmd = "python benchmarks/overhead.py " + " ".join(argv if argv is not None else sys.argv[1:])
    with open(os.path.join(args.out, "overhead.md"), "w") as f:
        f.write(
            f"Command: `{cmd.strip()}`  \nMachine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
            f"torch {torch.__version__}, one torch thread, {args.env}, {args.timesteps} timesteps, "
            f"reward profile {args.profile}\n\n"
        )
        f.write("| config | seconds | steps/s | × plain PPO | sessions | session seconds |\n|---|---|---|---|---|---|\n")
        for r in rows:
            f.write(
                f"| {r['config']} | {r['seconds']} | {r['steps_per_second']} | {r['ratio_vs_plain']} | "
                f"{r.get('sessions', '')} | {round(r['session_seconds'], 1) if 'session_seconds' in r else ''} |\n"
            )


if __name__ == "__main__":
    main()
