"""Steps per second of plain SB3 PPO (true reward, VecNormalize, one torch thread) under different PPO settings.

The settings are RL Zoo's Hopper entry (what ``hyperparams/ppo.yml`` uses), SB3's defaults, and two vectorized ones,
the first of which is ``hyperparams/ppo_fast.yml``. Each runs ``--timesteps`` steps on ``--env``, ``--repeats``
times interleaved; the table reports the median. Also SAC (SB3 defaults with RL Zoo's MuJoCo ``learning_starts``,
and the Meta-World entry of ``hyperparams/sac.yml``) with ``--sac``.

    python benchmarks/throughput.py --timesteps 40960 --repeats 2 --out benchmarks/results/throughput

HalfCheetah's and Walker2d's settings in ``hyperparams/ppo_fast.yml`` (RL Zoo's tuned ones, vectorized) against RL
Zoo's own::

    python benchmarks/throughput.py --env HalfCheetah-v5 --settings rl_zoo_halfcheetah fast_halfcheetah \
        --timesteps 20480 --repeats 2 --out benchmarks/results/throughput/halfcheetah
    python benchmarks/throughput.py --env Walker2d-v5 --settings rl_zoo_walker2d fast_walker2d \
        --timesteps 20480 --repeats 2 --out benchmarks/results/throughput/walker2d
"""

from __future__ import annotations

import argparse
import csv
import os
import platform
import statistics
import sys
import time
from typing import Any

import torch
from stable_baselines3 import PPO, SAC
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.vec_env import VecNormalize
from torch import nn

_HALFCHEETAH = dict(batch_size=64, gamma=0.98, learning_rate=2.0633e-05, ent_coef=0.000401762, clip_range=0.1,
                    n_epochs=20, gae_lambda=0.92, max_grad_norm=0.8, vf_coef=0.58096,
                    policy_kwargs=dict(log_std_init=-2, ortho_init=False, activation_fn=nn.ReLU,
                                       net_arch=dict(pi=[256, 256], vf=[256, 256])))  # fmt: skip
_WALKER2D = dict(batch_size=32, gamma=0.99, learning_rate=5.05041e-05, ent_coef=0.000585045, clip_range=0.1,
                 n_epochs=20, gae_lambda=0.95, max_grad_norm=1, vf_coef=0.871923)  # fmt: skip
#: name → (n_envs, PPO keyword arguments, where the numbers come from)
PPO_SETTINGS: dict[str, tuple[int, dict[str, Any], str]] = {
    "rl_zoo_hopper": (1, dict(n_steps=512, batch_size=32, n_epochs=5, gamma=0.999, learning_rate=9.80828e-05,
                              ent_coef=0.00229519, clip_range=0.2, gae_lambda=0.99, max_grad_norm=0.7,
                              vf_coef=0.835671), "RL Zoo's Hopper (hyperparams/ppo.yml)"),
    "sb3_defaults": (1, dict(), "SB3's defaults: 1 env, n_steps 2048, batch 64, 10 epochs"),
    "fast": (8, dict(n_steps=256, batch_size=256, n_epochs=10), "hyperparams/ppo_fast.yml: 8 envs x 256, batch 256"),
    "fast_b512_e5": (8, dict(n_steps=256, batch_size=512, n_epochs=5), "8 envs x 256, batch 512, 5 epochs"),
    # HalfCheetah and Walker2d (--env HalfCheetah-v5 / Walker2d-v5): RL Zoo's tuned entries, and ppo_fast.yml's
    # versions of them (the same 512-step rollout split over 8 envs x 64 steps)
    "rl_zoo_halfcheetah": (1, dict(n_steps=512, **_HALFCHEETAH), "RL Zoo's HalfCheetah (hyperparams/ppo.yml)"),
    "fast_halfcheetah": (8, dict(n_steps=64, **_HALFCHEETAH), "hyperparams/ppo_fast.yml HalfCheetah: 8 envs x 64"),
    "rl_zoo_walker2d": (1, dict(n_steps=512, **_WALKER2D), "RL Zoo's Walker2d (hyperparams/ppo.yml)"),
    "fast_walker2d": (4, dict(n_steps=128, **_WALKER2D), "hyperparams/ppo_fast.yml Walker2d: 4 envs x 128"),
    "fast_walker2d_8x64": (8, dict(n_steps=64, **_WALKER2D), "Walker2d, 8 envs x 64 (learned less per step)"),
}  # fmt: skip
#: name → (env, n_envs, SAC keyword arguments, where the numbers come from)
SAC_SETTINGS: dict[str, tuple[str, dict[str, Any], str]] = {
    "sac_mujoco": ("Hopper-v5", dict(learning_starts=1000), "RL Zoo's MuJoCo SAC (SB3 defaults)"),
    "sac_metaworld": ("MetaWorld-reach-v3", dict(learning_starts=1000, batch_size=512, ent_coef="auto_0.1",
                                                 policy_kwargs=dict(net_arch=[256, 256, 256])),
                      "hyperparams/sac.yml Meta-World (PEBBLE/SURF: 3x256, batch 512)"),
}  # fmt: skip


def run_ppo(name: str, env_id: str, timesteps: int) -> float:
    n_envs, kwargs, _ = PPO_SETTINGS[name]
    env = VecNormalize(make_vec_env(env_id, n_envs=n_envs, seed=0))
    model = PPO("MlpPolicy", env, seed=0, verbose=0, **kwargs)
    start = time.perf_counter()
    model.learn(timesteps)
    return time.perf_counter() - start


def run_sac(name: str, timesteps: int) -> float:
    import sb3_sequel  # noqa: F401  (registers the MetaWorld-<task> ids)

    env_id, kwargs, _ = SAC_SETTINGS[name]
    model = SAC("MlpPolicy", make_vec_env(env_id, n_envs=1, seed=0), seed=0, verbose=0, **kwargs)
    start = time.perf_counter()
    model.learn(timesteps)
    return time.perf_counter() - start


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--timesteps", type=int, default=40_960)
    parser.add_argument("--env", default="Hopper-v5")
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument(
        "--settings",
        nargs="+",
        default=list(PPO_SETTINGS)[:4],
        choices=list(PPO_SETTINGS),
        help="default: the four Hopper settings",
    )
    parser.add_argument("--sac", nargs="*", default=[], choices=list(SAC_SETTINGS), help="SAC settings to time too")
    parser.add_argument("--sac-timesteps", type=int, default=4000)
    parser.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "results", "throughput"))
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    seconds: dict[str, list[float]] = {}
    for _ in range(args.repeats):
        for name in args.settings:
            seconds.setdefault(name, []).append(run_ppo(name, args.env, args.timesteps))
            print(name, round(seconds[name][-1], 2), flush=True)
        for name in args.sac:
            seconds.setdefault(name, []).append(run_sac(name, args.sac_timesteps))
            print(name, round(seconds[name][-1], 2), flush=True)
    rows = []
    for name, values in seconds.items():
        steps = args.sac_timesteps if name in SAC_SETTINGS else args.timesteps
        env = SAC_SETTINGS[name][0] if name in SAC_SETTINGS else args.env
        what = SAC_SETTINGS[name][2] if name in SAC_SETTINGS else PPO_SETTINGS[name][2]
        median = statistics.median(values)
        runs = " / ".join(f"{v:.1f}" for v in values)
        rows.append({"settings": name, "env": env, "what": what, "timesteps": steps, "seconds": round(median, 2),
                     "steps_per_second": round(steps / median, 1), "runs": runs})  # fmt: skip
    os.makedirs(args.out, exist_ok=True)
    with open(os.path.join(args.out, "throughput.csv"), "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    cmd = "python benchmarks/throughput.py " + " ".join(argv if argv is not None else sys.argv[1:])
    with open(os.path.join(args.out, "throughput.md"), "w") as f:
        machine = f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, torch {torch.__version__}"
        f.write(f"Command: `{cmd.strip()}`  \nMachine: {machine}, one torch thread; median of {args.repeats} "
                "interleaved runs\n\n")  # fmt: skip
        f.write("| settings | env | what | timesteps | steps/s | runs (s) |\n|---|---|---|---|---|---|\n")
        for r in rows:
            f.write(f"| {r['settings']} | {r['env']} | {r['what']} | {r['timesteps']} | {r['steps_per_second']} | "
                    f"{r['runs']} |\n")  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
