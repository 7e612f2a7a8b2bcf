"""Does a cheaper SEQUEL session predict fresh preferences as well? A paired comparison inside one run.

One PPO run per (env, seed) learns with SEQUEL (scripted oracle, the paper's schedule: 50 queries every 20,000
steps; the PPO settings of hyperparams/ppo_fast.yml). Its learner (the *driver*, whose reward the env pays) has one
of the budgets below; *shadow* learners with the others get exactly the same answers every session (the same D_l
and D_σ, shared) and run the session's whole SEQUEL work themselves: their own VAE fine-tune, their own synthesis
judged by their own reward model into their own D_u, their own reward training. At the start of every session all
are judged on the same ``--eval-queries`` pairs drawn uniformly from the segments recorded since the previous
session (queries no model has seen: the loop's ``eval_accuracy``), so differences are paired: same data, same
pairs, same labels. The driver rotates with the seed so that no budget is measured only on the behaviour it
produced. Each learner's seconds of reward training and of VAE fit + synthesis per session are recorded too (one
thread, the foreground: the run does nothing else meanwhile).

Budgets (the rest is the library's defaults):

- ``before``: every fit the whole budget (``vae_stop_error=None``) and ≤ 50 reward steps (the cpu profile);
- ``vae_stop``: the VAE's fine-tune stops at a held-out error of 0.1 (``vae_stop_error=0.1``);
- ``vae_stop_reward25``: that, and ≤ 25 reward steps per session (``max_reward_steps=25``);
- ``vae_stop05``: the VAE's fine-tune stops at a held-out error of 0.05 (``--budgets before vae_stop05``).

    python benchmarks/session_budget.py --envs Hopper-v5 Walker2d-v5 HalfCheetah-v5 --seeds 0 1 --timesteps 120000
"""

from __future__ import annotations

import argparse
import csv
import os
import sys
import time
from typing import Any

import numpy as np
import torch
from stable_baselines3 import PPO
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.vec_env import VecNormalize

from sb3_sequel import PreferenceCallback, PreferenceRewardWrapper
from sb3_sequel.config import PreferenceConfig
from sb3_sequel.learner import PreferenceLearner
from sb3_sequel.selection import random_pairs
from sb3_sequel.session import Session

BUDGETS: dict[str, dict[str, Any]] = {
    "before": {"vae_stop_error": None},
    "vae_stop": {"vae_stop_error": 0.1},
    "vae_stop_reward25": {"vae_stop_error": 0.1, "max_reward_steps": 25},
    "vae_stop05": {"vae_stop_error": 0.05},
    "vae100": {"vae_max_steps": 100},
    "mu2": {"mu": 2},
    "mu2_vae100": {"mu": 2, "vae_max_steps": 100},
}
#: the budgets a run compares unless told (``--budgets``)
DEFAULT_BUDGETS = ("before", "vae_stop", "vae_stop_reward25")
#: what each learner's session logs, per session
LOGGED = ("train_seconds", "deferred_seconds", "vae_steps", "vae_heldout_error", "reward_steps", "synthesized_pairs",
          "synthesized_label_agreement")  # fmt: skip


class ShadowCallback(PreferenceCallback):
    """The SEQUEL loop, plus shadow learners of other budgets that get the same answers every session.

    :param settings: the flat settings of every learner (the callback's keyword arguments but the budgets)
    :param driver: the name of the budget whose learner drives the agent (a key of ``budgets``)
    :param budgets: the settings of each budget, by name; every other one gets a shadow learner
    :param eval_pairs: fresh pairs every learner is judged on at the start of each session
    :param rows: where each session's row goes
    """

    def __init__(self, settings: dict[str, Any], driver: str, budgets: dict[str, dict[str, Any]], eval_pairs: int,
                 rows: list[dict[str, Any]], **kwargs: Any) -> None:  # fmt: skip
        super().__init__(**settings, **budgets[driver], **kwargs)
        flat = {k: v for k, v in settings.items() if k != "teacher"}
        self.shadow_configs = {name: PreferenceConfig.from_flat(**flat, **budget)
                               for name, budget in budgets.items() if name != driver}  # fmt: skip
        self.driver_name = driver
        self.eval_pairs = eval_pairs
        self.rows = rows
        self.shadows: dict[str, PreferenceLearner] = {}
        self.rng = np.random.default_rng(12345)
        self._session: Session | None = None
        query = self.learner.query

        def capture(session: Session) -> Any:  # the driver's session: its answers go to the shadows
            self._session = session
            return query(session)

        self.learner.query = capture  # type: ignore[method-assign]

    def _learners(self) -> dict[str, PreferenceLearner]:
        return {self.driver_name: self.learner, **self.shadows}

    def run_session(self) -> dict[str, float]:
        driver = self.learner
        row: dict[str, Any] = {"timesteps": self.num_timesteps, "session": driver.n_sessions + 1}
        if driver.reward_model is not None and driver.reward_model.n_updates > 0:
            segments = driver.fresh_segments().window(driver.margin, driver.segment_length)
            i, j = random_pairs(len(segments), self.eval_pairs, self.rng)
            labels = driver.oracle.label(segments[i], segments[j])
            for name, learner in self._learners().items():
                assert learner.reward_model is not None
                row[f"{name}_accuracy"] = learner.reward_model.accuracy(segments[i], segments[j], labels)
            row["fresh_segments"] = len(segments)
        stats = super().run_session()
        for key in LOGGED:
            row[f"{self.driver_name}_{key}"] = stats.get(key, float("nan"))
        self._shadow_sessions(row)
        self.rows.append(row)
        return stats

    def _shadow_sessions(self, row: dict[str, Any]) -> None:
        driver, session = self.learner, self._session
        assert session is not None and session.answers is not None
        if not self.shadows:
            for name, config in self.shadow_configs.items():
                shadow = PreferenceLearner(config, obs_dim=driver.obs_dim, act_dim=driver.act_dim)
                shadow.buffer, shadow.dataset = driver.buffer, driver.dataset  # shared: the same D_σ and D_l
                shadow.true_reward = driver.true_reward
                self.shadows[name] = shadow
        for name, shadow in self.shadows.items():
            shadow.last_session_serial = driver.last_session_serial
            mirror = Session(session.index, session.timestep, time.perf_counter(), session.pool, session.n_queries)
            mirror.answers = session.answers
            for part in shadow.parts:
                part.before_queries(shadow, mirror)
            for part in shadow.parts:
                part.after_answers(shadow, mirror)
            mirror.labeled = shadow.labeled_pairs()
            out = {**shadow.train_session(mirror), **shadow.synthesized.last_stats}
            for key in LOGGED:
                row[f"{name}_{key}"] = out.get(key, float("nan"))


def run(env_id: str, seed: int, timesteps: int, eval_pairs: int, folder: str,
        names: tuple[str, ...] = DEFAULT_BUDGETS) -> list[dict[str, Any]]:  # fmt: skip
    driver = names[seed % len(names)]
    rows: list[dict[str, Any]] = []
    env = VecNormalize(PreferenceRewardWrapper(make_vec_env(env_id, n_envs=8, seed=seed)))
    settings = dict(teacher="oracle", augmentation="sequel", seed=seed, background_training=False, true_reward="auto")
    budgets = {n: BUDGETS[n] for n in names}
    callback = ShadowCallback(settings, driver, budgets, eval_pairs, rows, verbose=0, save_path=folder)
    model = PPO("MlpPolicy", env, n_steps=256, batch_size=256, seed=seed, verbose=0,
                learning_rate=lambda progress: 3e-4 * progress)  # fmt: skip
    model.learn(timesteps, callback=callback)
    for row in rows:
        row.update(env=env_id, seed=seed, driver=driver)
    return rows


def bootstrap(rows: list[dict[str, Any]], a: str, b: str, n: int = 10_000, seed: int = 0) -> tuple[float, float, float]:
    """Mean paired difference b - a of the fresh accuracies and its 95% percentile interval, resampling whole runs."""
    runs: dict[tuple[str, int], list[float]] = {}
    for r in rows:
        if r.get(f"{a}_accuracy") not in (None, "") and np.isfinite(float(r[f"{a}_accuracy"])):
            runs.setdefault((r["env"], int(r["seed"])), []).append(float(r[f"{b}_accuracy"]) - float(r[f"{a}_accuracy"]))
    groups = list(runs.values())
    if not groups:
        return float("nan"), float("nan"), float("nan")
    rng = np.random.default_rng(seed)
    means = [float(np.mean(np.concatenate([groups[i] for i in rng.integers(0, len(groups), len(groups))])))
             for _ in range(n)]  # fmt: skip
    return float(np.mean(np.concatenate(groups))), float(np.percentile(means, 2.5)), float(np.percentile(means, 97.5))


def summary(rows: list[dict[str, Any]], command: str, names: tuple[str, ...] = DEFAULT_BUDGETS) -> str:
    lines = [f"Command: `{command}`", "", "Accuracy on fresh uniformly drawn pairs (ties left out), every budget on the "
             "same pairs; seconds per session (one thread) of the reward training and of the VAE fit + synthesis.",
             "", "| env | sessions judged | " + " | ".join(f"{n} accuracy" for n in names) + " | "
             + " | ".join(f"{n} train s / VAE+synth s / VAE steps" for n in names) + " |",
             "|---|---|" + "---|" * (2 * len(names))]  # fmt: skip

    def mean(values: list[Any]) -> float:
        v = [float(x) for x in values if x not in (None, "") and np.isfinite(float(x))]
        return float(np.mean(v)) if v else float("nan")

    for env_id in sorted({r["env"] for r in rows}):
        part = [r for r in rows if r["env"] == env_id]
        judged = [r for r in part if r.get(f"{names[0]}_accuracy") not in (None, "")]
        cells = [f"{mean([r[f'{n}_accuracy'] for r in judged]):.3f}" for n in names]
        for n in names:
            train, vae = (mean([r[f"{n}_{k}"] for r in part]) for k in ("train_seconds", "deferred_seconds"))
            cells.append(f"{train:.2f} / {vae:.2f} / {mean([r[f'{n}_vae_steps'] for r in part]):.0f}")
        seeds = len({r["seed"] for r in part})
        lines.append(f"| {env_id} | {len(judged)} ({seeds} seeds) | " + " | ".join(cells) + " |")
    lines += ["", "From the third session on (the VAE fine-tuned at least twice): the VAE's held-out error, its steps, and "
              "how often the synthesized pairs' labels agree with the true return (`true_reward`), per session.", "",
              "| env | sessions | " + " | ".join(f"{n}: held-out error / VAE steps / label agreement" for n in names)
              + " |", "|---|---|" + "---|" * len(names)]  # fmt: skip
    for env_id in sorted({r["env"] for r in rows}):
        later = [r for r in rows if r["env"] == env_id and int(r["session"]) >= 3]
        cells = [f"{mean([r[f'{n}_vae_heldout_error'] for r in later]):.3f} / {mean([r[f'{n}_vae_steps'] for r in later]):.0f}"
                 f" / {mean([r[f'{n}_synthesized_label_agreement'] for r in later]):.3f}" for n in names]  # fmt: skip
        lines.append(f"| {env_id} | {len(later)} | " + " | ".join(cells) + " |")
    lines.append("")
    for b in names[1:]:
        d, low, high = bootstrap(rows, names[0], b)
        lines.append(f"- {b} − {names[0]}: mean paired difference {d:+.4f}, 95% bootstrap interval over runs "
                     f"[{low:+.4f}, {high:+.4f}]")  # fmt: skip
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--envs", nargs="+", default=["Hopper-v5", "Walker2d-v5", "HalfCheetah-v5"])
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1])
    parser.add_argument("--timesteps", type=int, default=120_000)
    parser.add_argument("--eval-queries", type=int, default=1000)
    parser.add_argument(
        "--budgets",
        nargs="+",
        default=list(DEFAULT_BUDGETS),
        choices=list(BUDGETS),
        help="the budgets compared, the first the reference of the paired differences",
    )
    parser.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "results", "session_budget"))
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    os.makedirs(args.out, exist_ok=True)
    command = "python benchmarks/session_budget.py " + " ".join(argv if argv is not None else sys.argv[1:])
    all_rows: list[dict[str, Any]] = []
    keys = ["env", "seed", "driver", "session", "timesteps", "fresh_segments"]
    names = tuple(args.budgets)
    keys += [f"{n}_accuracy" for n in names] + [f"{n}_{k}" for n in names for k in LOGGED]
    for seed in args.seeds:  # seeds outer: a partial result covers every env
        for env_id in args.envs:
            folder = os.path.join(args.out, "runs", f"{env_id}-{seed}")
            rows = run(env_id, seed, args.timesteps, args.eval_queries, folder, names)
            all_rows += rows
            print({k: rows[-1].get(k) for k in keys}, flush=True)
            with open(os.path.join(args.out, "session_budget.csv"), "w", newline="") as f:
                w = csv.DictWriter(f, keys, extrasaction="ignore")
                w.writeheader()
                w.writerows(all_rows)
            with open(os.path.join(args.out, "session_budget.md"), "w") as f:
                f.write(summary(all_rows, command.strip(), names))


if __name__ == "__main__":
    main()
