"""Does a smaller reward ensemble predict fresh preferences as well? A paired comparison inside one run.

One PPO run per (env, seed) learns from preferences (scripted oracle, plain preference PPO, the paper's schedule:
50 queries every 20,000 steps). Its reward model (the *driver*, which the env pays) is one ensemble profile; a
*shadow* model of the other profile is trained after every session on exactly the same D_l, with the same session
budget rule. At the start of every session both are judged on the same ``--eval-queries`` pairs drawn uniformly from
the segments recorded since the previous session (queries no model has seen: the loop's ``eval_accuracy``), so the
difference of the two accuracies is paired: same data, same pairs, same labels. The driver alternates with the seed
(even seeds: ``default`` drives) so that neither profile is measured only on the behaviour it produced.

Profiles: ``default`` = SURF's 3 × 3×256, batch 128, ≤ 100 steps per session; ``cpu`` = 3 × 3×64, batch 64, ≤ 50
steps. Also reported: the seconds each profile's training took, and its per-step inference cost for one row.

    python benchmarks/ensemble_size.py --envs Hopper-v5 Walker2d-v5 HalfCheetah-v5 --seeds 0 1 2 --timesteps 120000
"""

from __future__ import annotations

import argparse
import csv
import os
import statistics
import sys
import time
from typing import Any

import numpy as np
import torch
from stable_baselines3 import PPO
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.vec_env import VecNormalize

from sb3_sequel import PreferenceCallback, PreferenceRewardWrapper, RewardModel
from sb3_sequel.selection import random_pairs
from sb3_sequel.trainer import RewardTrainer

PROFILES: dict[str, dict[str, Any]] = {
    "default": {"hidden_sizes": (256, 256, 256), "reward_batch_size": 128, "max_reward_steps": 100},
    "cpu": {"hidden_sizes": (64, 64, 64), "reward_batch_size": 64, "max_reward_steps": 50},
    # the cpu width with SURF's batch and step budget, to tell a gap in accuracy of width from one of training budget
    "cpu_surf_budget": {"hidden_sizes": (64, 64, 64), "reward_batch_size": 128, "max_reward_steps": 100},
}


class ShadowCallback(PreferenceCallback):
    """The loop, plus a shadow reward model of another profile trained on the same D_l after every session."""

    def __init__(self, shadow_profile: dict[str, Any], eval_pairs: int, rows: list[dict[str, Any]], **kwargs: Any):
        super().__init__(**kwargs)
        self.shadow_profile = shadow_profile
        self.eval_pairs = eval_pairs
        self.rows = rows
        self.shadow: RewardModel | None = None
        self.shadow_seconds = 0.0
        self.rng = np.random.default_rng(12345)

    def run_session(self) -> dict[str, float]:
        learner = self.learner
        driver = learner.reward_model
        row: dict[str, Any] = {"timesteps": self.num_timesteps, "labels": learner.labels_used}
        if driver is not None and driver.n_updates > 0 and self.shadow is not None:
            segments = learner.fresh_segments().window(learner.margin, learner.segment_length)
            i, j = random_pairs(len(segments), self.eval_pairs, self.rng)
            labels = learner.oracle.label(segments[i], segments[j])
            row["driver_accuracy"] = driver.accuracy(segments[i], segments[j], labels)
            row["shadow_accuracy"] = self.shadow.accuracy(segments[i], segments[j], labels)
            row["fresh_segments"] = len(segments)
            self.rows.append(row)
        start = time.perf_counter()
        stats = super().run_session()
        row["driver_seconds"] = time.perf_counter() - start
        self._train_shadow()
        return stats

    def _train_shadow(self) -> None:
        learner = self.learner
        driver = learner.reward_model
        assert driver is not None
        profile = self.shadow_profile
        if self.shadow is None:
            self.shadow = RewardModel(driver.obs_dim, driver.act_dim, n_members=driver.n_members,
                                      hidden_sizes=profile["hidden_sizes"], batch_size=profile["reward_batch_size"],
                                      lr=self.config.reward.reward_lr, seed=self.config.run.seed + 1)  # fmt: skip
        trainer = RewardTrainer(self.shadow, learner.segment_length, learner.margin, self.config.reward.reward_epochs,
                                max_steps=profile["max_reward_steps"])  # fmt: skip
        start = time.perf_counter()
        trainer.train(learner.labeled_pairs(), [])
        self.shadow_seconds += time.perf_counter() - start


def inference_us(profile: dict[str, Any], obs_dim: int, act_dim: int, repeats: int = 2000) -> float:
    snapshot = RewardModel(obs_dim, act_dim, hidden_sizes=profile["hidden_sizes"], seed=0).publish()
    obs, act = np.zeros((1, obs_dim), np.float32), np.zeros((1, act_dim), np.float32)
    for _ in range(100):
        snapshot.predict(obs, act)
    start = time.perf_counter()
    for _ in range(repeats):
        snapshot.predict(obs, act)
    return (time.perf_counter() - start) / repeats * 1e6


def run(env_id: str, seed: int, timesteps: int, eval_pairs: int, folder: str,
        profiles: tuple[str, str] = ("default", "cpu")) -> list[dict[str, Any]]:  # fmt: skip
    first, second = profiles
    driver_name = first if seed % 2 == 0 else second
    shadow_name = second if driver_name == first else first
    rows: list[dict[str, Any]] = []
    env = VecNormalize(PreferenceRewardWrapper(make_vec_env(env_id, n_envs=8, seed=seed)))
    callback = ShadowCallback(PROFILES[shadow_name], eval_pairs, rows, teacher="oracle", seed=seed, verbose=0,
                              background_training=False, save_path=folder, **PROFILES[driver_name])  # fmt: skip
    model = PPO("MlpPolicy", env, n_steps=256, batch_size=256, seed=seed, verbose=0,
                learning_rate=lambda progress: 3e-4 * progress)  # fmt: skip
    model.learn(timesteps, callback=callback)
    for row in rows:
        row.update(env=env_id, seed=seed, driver=driver_name, shadow=shadow_name)
        # columns named by role: "default" is the first profile of --profiles, "cpu" the second
        row["default_accuracy"] = row["driver_accuracy"] if driver_name == first else row["shadow_accuracy"]
        row["cpu_accuracy"] = row["driver_accuracy"] if driver_name == second else row["shadow_accuracy"]
        row["profiles"] = f"{first} vs {second}"
    driver_train = sum(h.get("train_seconds", 0.0) for h in callback.history)
    for row in rows:
        row["default_train_seconds_total" if driver_name == first else "cpu_train_seconds_total"] = round(driver_train, 2)
        row["default_train_seconds_total" if shadow_name == first else "cpu_train_seconds_total"] = round(
            callback.shadow_seconds, 2
        )
    return rows


def run_bootstrap(rows: list[dict[str, Any]], n: int = 10_000, seed: int = 0) -> tuple[float, float]:
    """95% percentile interval of the mean paired difference (cpu - default), resampling whole runs."""
    runs: dict[tuple[str, int], list[float]] = {}
    for r in rows:
        runs.setdefault((r["env"], int(r["seed"])), []).append(float(r["cpu_accuracy"]) - float(r["default_accuracy"]))
    groups = list(runs.values())
    rng = np.random.default_rng(seed)
    means = []
    for _ in range(n):
        pick = rng.integers(0, len(groups), len(groups))
        means.append(float(np.mean(np.concatenate([groups[i] for i in pick]))))
    return float(np.percentile(means, 2.5)), float(np.percentile(means, 97.5))


def summarize_csv(path: str) -> None:
    """Print the overall paired difference of a (possibly partial) ensemble_size.csv."""
    with open(path) as f:
        rows = [{**r, "seed": int(r["seed"]), "cpu_accuracy": float(r["cpu_accuracy"]),
                 "default_accuracy": float(r["default_accuracy"])} for r in csv.DictReader(f)]  # fmt: skip
    d = [r["cpu_accuracy"] - r["default_accuracy"] for r in rows]
    low, high = run_bootstrap(rows)
    print(f"{len(d)} paired sessions, mean difference cpu - default {np.mean(d):+.4f}, 95% interval [{low:+.4f}, {high:+.4f}]")


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--envs", nargs="+", default=["Hopper-v5", "Walker2d-v5", "HalfCheetah-v5"])
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    parser.add_argument("--timesteps", type=int, default=120_000)
    parser.add_argument("--eval-queries", type=int, default=1000)
    parser.add_argument(
        "--profiles",
        nargs=2,
        default=["default", "cpu"],
        choices=list(PROFILES),
        help="the two profiles compared (columns default_* and cpu_* hold the first and the second)",
    )
    parser.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "results", "ensemble_size"))
    parser.add_argument("--from-csv", action="store_true", help="no runs: rewrite the summary from --out's CSV")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    os.makedirs(args.out, exist_ok=True)
    all_rows: list[dict[str, Any]] = []
    keys = ["profiles", "env", "seed", "driver", "shadow", "timesteps", "labels", "fresh_segments", "default_accuracy",
            "cpu_accuracy", "default_train_seconds_total", "cpu_train_seconds_total"]  # fmt: skip
    if args.from_csv:
        with open(os.path.join(args.out, "ensemble_size.csv")) as f:
            all_rows = [{**r, "seed": int(r["seed"]), "default_accuracy": float(r["default_accuracy"]),
                         "cpu_accuracy": float(r["cpu_accuracy"])} for r in csv.DictReader(f)]  # fmt: skip
    for env_id in args.envs if not args.from_csv else []:
        for seed in args.seeds:
            folder = os.path.join(args.out, "runs", f"{env_id}-{seed}")
            rows = run(env_id, seed, args.timesteps, args.eval_queries, folder, tuple(args.profiles))
            all_rows += rows
            print({k: rows[-1].get(k) for k in keys} if rows else (env_id, seed, "no evaluated session"), flush=True)
            with open(os.path.join(args.out, "ensemble_size.csv"), "w", newline="") as f:
                w = csv.DictWriter(f, keys, extrasaction="ignore")
                w.writeheader()
                w.writerows(all_rows)
    env0 = make_vec_env(args.envs[0], n_envs=1)
    obs_dim, act_dim = env0.observation_space.shape[0], env0.action_space.shape[0]
    lines = [
        "Command: `python benchmarks/ensemble_size.py "
        + " ".join(a for a in (argv if argv is not None else sys.argv[1:]) if a != "--from-csv")
        + "`"
        + (" (this summary rewritten from its CSV with `--from-csv`)" if args.from_csv else ""),
        "",
        f"Accuracy on fresh uniformly drawn pairs (ties left out), both profiles on the same pairs; difference = "
        f"{args.profiles[1]} - {args.profiles[0]}.",
        "",
        f"| env | sessions judged | {args.profiles[0]} accuracy (mean) | {args.profiles[1]} accuracy (mean) | difference: "
        "mean [min, max] over sessions |",
        "|---|---|---|---|---|",
    ]
    for env_id in args.envs:
        rows = [r for r in all_rows if r["env"] == env_id]
        if not rows:
            continue
        d = [r["cpu_accuracy"] - r["default_accuracy"] for r in rows]
        first = statistics.mean(r["default_accuracy"] for r in rows)
        second = statistics.mean(r["cpu_accuracy"] for r in rows)
        seeds = len({r["seed"] for r in rows})
        lines.append(
            f"| {env_id} | {len(rows)} ({seeds} seeds) | {first:.3f} | {second:.3f} "
            f"| {statistics.mean(d):+.3f} [{min(d):+.3f}, {max(d):+.3f}] |"
        )
    d_all = [r["cpu_accuracy"] - r["default_accuracy"] for r in all_rows]
    if d_all:
        low, high = run_bootstrap(all_rows)
        n_runs = len({(r["env"], r["seed"]) for r in all_rows})
        lines += [
            "",
            f"All sessions: mean difference {statistics.mean(d_all):+.4f} over {len(d_all)} paired sessions of {n_runs} "
            f"runs; 95% bootstrap interval over runs [{low:+.4f}, {high:+.4f}] (runs resampled, since the sessions of "
            "one run are not independent).",
        ]
    lines += ["", f"Per-step inference, one row ({args.envs[0]}, obs {obs_dim} + act {act_dim}):"]
    for name, profile in ((p, PROFILES[p]) for p in args.profiles):
        lines.append(
            f"- {name} ({'x'.join(map(str, profile['hidden_sizes']))}): {inference_us(profile, obs_dim, act_dim):.1f} us"
        )
    with open(os.path.join(args.out, "ensemble_size.md"), "w") as f:
        f.write("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
