"""Wall-clock overhead of preference learning against plain SB3 PPO, measured in one run on one machine.

Configurations, all PPO (seed 0, one torch thread) on Hopper-v5 for the same timesteps:

- ``plain``: PPO on the true reward;
- ``wrapper``: PPO through PreferenceRewardWrapper with a fixed, trained reward model (no sessions): the cost of
  per-step reward inference;
- ``loop_none``: the whole loop with sessions (scripted teacher, no augmentation: plain preference PPO);
- ``loop_surf``: the whole loop with SURF (pseudo-labels + temporal cropping);
- ``loop_sequel``: the whole loop with SEQUEL (VAE + latent interpolation);
- ``loop_none_per_step``, ``loop_sequel_per_step``: the same loops with ``reward_per_rollout=False``, the env paying
  the learned reward step by step (one ensemble forward per step) instead of one batch per rollout
  (:mod:`sb3_sequel.rollout_reward`): what computing the rewards at the rollout's end saves, in the same run.

``--ppo sb3`` is SB3's PPO defaults (one env, n_steps 2048, batch 64, 10 epochs), ``--ppo fast`` the settings of
``hyperparams/ppo_fast.yml`` (8 envs × 256 steps, batch 256, lin_3e-4, VecNormalize). The callback keeps the paper's
schedule (50 queries every 20,000 steps, 1,000 evaluation queries) with the reward ensemble of ``--profile``:
``default`` (the library's defaults: ``reward_profile="auto"``, i.e. ``cpu`` on a CPU), ``cpu`` (3 × 3×64, batch 64,
≤ 50 steps: hyperparams/*.yml and the benchmark suites) or ``surf`` (SURF's 3 × 3×256, batch 128, ≤ 100 steps per
session); ``vae_stop`` is ``default`` with ``vae_stop_error=0.1``, ``vae100`` ``default`` with ``vae_max_steps=100``,
``lean`` that and ``mu=2``, ``vae100_lag`` that and ``background_lag=15000``. Every configuration runs ``--repeats``
times, interleaved (plain, loop_none, ..., plain, loop_none, ...), and the table reports the median wall time and its
ratio to plain PPO's median, the CPU seconds of the agent's thread (the work the loop adds where PPO runs; the reward
training's thread is not in it) and of the whole process, and the ratio of the former to plain PPO's, with the loop's
own accounting summed over its sessions: time the agent waited for a session (``session``), evaluation on fresh
queries (``eval``: where the reward training runs, before it), reward training (``train``: in the background from the
second session on) and the VAE fit and synthesis after it (``deferred``), and the callback's time in its training-end
hook (the last session's join and the saves). The files are ``overhead_<ppo>.{md,csv}``
(``overhead_<ppo>_<timesteps>`` for other timesteps than 40,960).

``--worker`` runs the loops once per background worker (``background_worker``: ``process``, the default on Linux,
or ``thread``). The process's CPU seconds count the worker processes' too (reaped at each join).

    python benchmarks/overhead.py --timesteps 40960 --ppo sb3 --profile default cpu --repeats 2
    python benchmarks/overhead.py --timesteps 40960 --ppo sb3 --profile default --worker process thread --repeats 2
"""

from __future__ import annotations

import argparse
import csv
import os
import platform
import statistics
import sys
import tempfile
import time
from collections.abc import Callable
from typing import Any

import torch
from stable_baselines3 import PPO

from sb3_sequel import PreferenceCallback, PreferenceRewardWrapper, ScriptedTeacher

CONFIGS = ("plain", "wrapper", "loop_none", "loop_surf", "loop_sequel", "loop_none_per_step", "loop_sequel_per_step")
PER_STEP = "_per_step"
PROFILES = {
    "cpu": {"hidden_sizes": (64, 64, 64), "reward_batch_size": 64, "max_reward_steps": 50},
    "surf": {"reward_profile": "surf"},
    "default": {},
    # the defaults, with SEQUEL's VAE fine-tune stopped at a held-out error of 0.1 (an option, off by default)
    "vae_stop": {"vae_stop_error": 0.1},
    # the defaults with 100 VAE steps a session (not 300); that and half the synthesized pairs per reward step (mu 2);
    # that and the switch to a session's reward 15,000 steps after it (not 10,000)
    "vae100": {"vae_max_steps": 100},
    "lean": {"mu": 2, "vae_max_steps": 100},
    "vae100_lag": {"vae_max_steps": 100, "background_lag": 15_000},
}
#: PPO settings: SB3's defaults, or hyperparams/ppo_fast.yml's
PPO_SETTINGS = {
    "sb3": {"n_envs": 1, "normalize": False, "kwargs": {}},
    "fast": {"n_envs": 8, "normalize": True,
             "kwargs": {"n_steps": 256, "batch_size": 256, "n_epochs": 10, "learning_rate": "lin_3e-4"}},
}  # fmt: skip
#: the loop's own accounting, summed over its sessions
PARTS = ("session_seconds", "eval_seconds", "train_seconds", "deferred_seconds")
#: CPU time of every run, beside its wall time
CPU = ("main_cpu_seconds", "cpu_seconds")
#: the agent's time in the loop's own code (see _time_the_loop)
OWN = ("loop_own_seconds", "wrapper_own_seconds", "callback_own_seconds", "training_end_seconds", "loop_own_ratio")


def _linear(start: float):
    return lambda progress: progress * start


def run(config: str, timesteps: int, env_id: str, reward_model_path: str, run_dir: str, profile: dict,
        ppo: str = "sb3", worker: str = "auto") -> tuple[float, dict]:  # fmt: skip
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.vec_env import VecNormalize

    settings = PPO_SETTINGS[ppo]
    env: Any = make_vec_env(env_id, n_envs=settings["n_envs"], seed=0)
    callback = None
    if config == "wrapper":
        env = PreferenceRewardWrapper(env, reward_model=reward_model_path)
    elif config.startswith("loop_"):
        env = PreferenceRewardWrapper(env)
        callback = PreferenceCallback(
            ScriptedTeacher(),
            max_feedback=1000,
            augmentation=config[5:].removesuffix(PER_STEP),
            reward_per_rollout=not config.endswith(PER_STEP),
            save_path=run_dir,
            seed=0,
            verbose=0,
            background_worker=worker,
            **profile,
        )
    read_own = _time_the_loop(env, callback) if config != "plain" else dict
    if settings["normalize"]:
        env = VecNormalize(env)
    kwargs = dict(settings["kwargs"])
    if isinstance(kwargs.get("learning_rate"), str):
        kwargs["learning_rate"] = _linear(float(kwargs["learning_rate"].split("_")[1]))
    model = PPO("MlpPolicy", env, seed=0, verbose=0, **kwargs)
    start, cpu_start, main_start = time.perf_counter(), _cpu(), time.thread_time()
    model.learn(timesteps, callback=callback)
    seconds = time.perf_counter() - start
    # CPU seconds of the agent's (main) thread and of the whole process (the reward-training thread or process included)
    extra: dict[str, Any] = {"main_cpu_seconds": time.thread_time() - main_start,
                             "cpu_seconds": _cpu() - cpu_start}  # fmt: skip
    own = read_own()
    extra["loop_own_seconds"] = own.get("wrapper_own", 0.0) + own.get("callback_own", 0.0)
    extra["loop_own_ratio"] = seconds / (seconds - extra["loop_own_seconds"])
    extra.update({f"{k}_seconds": v for k, v in own.items()})
    if callback is not None:
        extra.update(sessions=callback.n_sessions, labels=callback.labels_used,
                     rollouts_rewarded_at_end=callback.rollout_reward.rollouts)  # fmt: skip
        for part in PARTS:
            extra[part] = sum(h.get(part, 0.0) for h in callback.history)
        if config == "loop_none":
            callback.reward_model.save(reward_model_path)
    return seconds, extra


def _time_the_loop(wrapper: Any, callback: Any) -> Callable[[], dict[str, float]]:
    """Accumulate the agent's time spent in the loop's own code: the wrapper's step (without the env's own step
    below it) and the callback's hooks (sessions, their waits, rollout-end rewards), by timing those methods of these
    objects. The rest of a run's wall time is PPO's and the env's, whatever the reward made the agent do: ``wall /
    (wall − own)`` is then what the loop costs that very run, apart from how the learned reward changed the agent's
    behaviour (e.g. its episode lengths, and so the env's resets and contacts)."""
    own = {"wrapper": 0.0, "callback": 0.0}
    inner = {"env": 0.0, "end": 0.0}

    def timed(obj: Any, name: str, into: dict[str, float], key: str) -> None:
        method = getattr(obj, name)

        def call(*args: Any, **kwargs: Any) -> Any:
            start = time.perf_counter()
            try:
                return method(*args, **kwargs)
            finally:
                into[key] += time.perf_counter() - start

        setattr(obj, name, call)

    timed(wrapper.venv, "step_wait", inner, "env")
    timed(wrapper.venv, "step_async", inner, "env")
    timed(wrapper, "step_wait", own, "wrapper")
    timed(wrapper, "step_async", own, "wrapper")
    if callback is not None:
        timed(callback, "_on_training_end", inner, "end")  # inside the callback's own time, also apart
        for hook in ("_on_step", "_on_rollout_start", "_on_rollout_end", "_on_training_end"):
            timed(callback, hook, own, "callback")

    return lambda: {"wrapper_own": own["wrapper"] - inner["env"], "callback_own": own["callback"],
                    "training_end": inner["end"]}  # fmt: skip


def _cpu() -> float:
    """CPU seconds of this process and of its children that ended (the background workers)."""
    t = os.times()
    return t.user + t.system + t.children_user + t.children_system


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--timesteps", type=int, default=40_960)
    parser.add_argument("--env", default="Hopper-v5")
    parser.add_argument("--configs", nargs="+", default=list(CONFIGS), choices=CONFIGS)
    parser.add_argument("--profile", nargs="+", default=["default", "cpu"], choices=list(PROFILES))
    parser.add_argument("--ppo", default="sb3", choices=list(PPO_SETTINGS))
    parser.add_argument(
        "--worker",
        nargs="+",
        default=["auto"],
        choices=["auto", "process", "thread"],
        help="background_worker of the loops (each loop runs once per worker)",
    )
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "results", "overhead"))
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    os.makedirs(args.out, exist_ok=True)
    tmp = tempfile.mkdtemp(prefix="overhead-")
    rm_path = os.path.join(tmp, "reward_model.pt")
    # loop_none first: its reward model is the wrapper's fixed one
    order = sorted(args.configs, key=lambda c: (c != "loop_none", CONFIGS.index(c)))
    jobs = [("", "-", "plain")] if "plain" in args.configs else []
    for p in args.profile:
        for c in order:
            if c == "wrapper":
                jobs.append((p, "-", c))
            elif c != "plain":
                jobs += [(p, w, c) for w in args.worker]
    runs: dict[tuple[str, str, str], list[tuple[float, dict]]] = {}
    for repeat in range(args.repeats):
        for profile, worker, config in jobs:
            folder = os.path.join(tmp, f"{profile}-{worker}-{config}-{repeat}")
            seconds, extra = run(config, args.timesteps, args.env, rm_path, folder, PROFILES.get(profile, {}), args.ppo,
                                 worker if worker != "-" else "auto")  # fmt: skip
            runs.setdefault((profile, worker, config), []).append((seconds, extra))
            print({"repeat": repeat, "profile": profile, "worker": worker, "config": config, "seconds": round(seconds, 2),
                   **extra}, flush=True)  # fmt: skip
    rows = []
    for (profile, worker, config), results in runs.items():
        seconds = sorted(r[0] for r in results)
        row: dict[str, Any] = {"profile": profile or "-", "worker": worker, "config": config,
                               "seconds": round(statistics.median(seconds), 2),
                               "runs": " / ".join(f"{x:.1f}" for x in seconds)}  # fmt: skip
        row["steps_per_second"] = round(args.timesteps / row["seconds"], 1)
        for key in ("sessions", "labels", "rollouts_rewarded_at_end", *CPU, *PARTS, *OWN):
            if key in results[0][1]:
                row[key] = round(statistics.median(r[1][key] for r in results), 2)
        rows.append(row)
    plain = next((r for r in rows if r["config"] == "plain"), None)
    for r in rows:
        r["ratio_vs_plain"] = round(r["seconds"] / plain["seconds"], 3) if plain else ""
        r["main_cpu_ratio_vs_plain"] = round(r["main_cpu_seconds"] / plain["main_cpu_seconds"], 3) if plain else ""
    keys = ["profile", "worker", "config", "seconds", "runs", "steps_per_second", "ratio_vs_plain", *CPU,
            "main_cpu_ratio_vs_plain", "sessions", "labels", "rollouts_rewarded_at_end", *PARTS, *OWN]  # fmt: skip
    name = f"overhead_{args.ppo}" + (f"_{args.timesteps}" if args.timesteps != 40_960 else "")
    with open(os.path.join(args.out, name + ".csv"), "w", newline="") as f:
        w = csv.DictWriter(f, keys, extrasaction="ignore")
        w.writeheader()
        w.writerows(rows)
    cmd = "python benchmarks/overhead.py " + " ".join(argv if argv is not None else sys.argv[1:])
    with open(os.path.join(args.out, name + ".md"), "w") as f:
        f.write(
            f"Command: `{cmd.strip()}`  \nMachine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
            f"torch {torch.__version__}, one torch thread, {args.env}, {args.timesteps} timesteps, PPO settings "
            f"{args.ppo}, median of {args.repeats} interleaved runs\n\n"
        )
        f.write("| reward profile | background worker | config | seconds (median) | runs | steps/s | × plain PPO | "
                "agent thread CPU (s) | process CPU (s) | agent thread CPU × plain | sessions | "
                "rollouts rewarded at their end | agent waited for sessions (s) | eval (s) | reward training (s) | "
                "VAE + synthesis (s) | loop's own time (s) | wrapper's own (s) | callback's own (s) | "
                "of which at the training's end (s) | wall / (wall − loop's own) |\n"
                "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|\n")  # fmt: skip
        for r in rows:
            columns = ("profile", "worker", "config", "seconds", "runs", "steps_per_second", "ratio_vs_plain", *CPU,
                       "main_cpu_ratio_vs_plain", "sessions", "rollouts_rewarded_at_end", *PARTS, *OWN)  # fmt: skip
            cells = [r.get(k, "") for k in columns]
            f.write("| " + " | ".join(str(c) for c in cells) + " |\n")


if __name__ == "__main__":
    main()
