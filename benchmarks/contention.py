"""Does a busy second core slow the agent? Plain PPO with ``hyperparams/ppo_fast.yml``'s settings on Hopper-v5 (one
torch thread), alone and beside a process that keeps the other core busy:

- ``reward``: SEQUEL's reward training step (3 × 3×64 ensemble, 64 labeled and 256 synthesized pairs of 50 steps per
  member: ~24 MB of activations per layer, more than a core's share of the cache);
- ``small``: 64×64 matrix products (in the core's own cache);
- ``python``: the interpreter only.

Each load runs ``--repeats`` times, interleaved; the file is ``contention.txt`` in ``--out``::

    python benchmarks/contention.py --timesteps 40960 --repeats 2
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import time
from typing import Any

import torch

LOADS = ("none", "reward", "small", "python")


def busy(kind: str, stop: Any) -> None:
    """Keep this process's core busy with ``kind`` until ``stop`` is set."""
    torch.set_num_threads(1)
    if kind == "reward":
        from sb3_sequel.reward_model import PairBatch, RewardModel

        model = RewardModel(11, 3, 3, (64, 64, 64), batch_size=64)

        def pairs(n: int) -> PairBatch:
            return PairBatch(torch.randn(3, n, 50, 14), torch.ones(3, n, 50), torch.randn(3, n, 50, 14),
                             torch.ones(3, n, 50), torch.randint(0, 2, (3, n)).float())  # fmt: skip

        labeled, synthesized = pairs(64), pairs(256)
        while not stop.is_set():
            model.train_step(labeled, synthesized)
    elif kind == "small":
        a = torch.randn(64, 64) / 8
        while not stop.is_set():
            for _ in range(1000):
                a = torch.tanh(a @ a)
    else:
        x = 0
        while not stop.is_set():
            for i in range(100_000):
                x += i


def ppo_seconds(timesteps: int) -> tuple[float, float]:
    """Wall and thread CPU seconds of plain fast PPO on Hopper-v5 for ``timesteps``."""
    from stable_baselines3 import PPO
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.vec_env import VecNormalize

    torch.set_num_threads(1)
    env = VecNormalize(make_vec_env("Hopper-v5", n_envs=8, seed=0))
    model = PPO("MlpPolicy", env, n_steps=256, batch_size=256, seed=0, verbose=0)
    start, cpu = time.perf_counter(), time.thread_time()
    model.learn(timesteps)
    return time.perf_counter() - start, time.thread_time() - cpu


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--timesteps", type=int, default=40_960)
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--loads", nargs="+", default=list(LOADS), choices=LOADS)
    parser.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "results", "overhead"))
    args = parser.parse_args(argv)
    os.makedirs(args.out, exist_ok=True)
    ctx = mp.get_context("spawn")
    lines = [f"plain fast PPO, Hopper-v5, {args.timesteps} timesteps, one torch thread, beside a busy second core"]
    for repeat in range(args.repeats):
        for kind in args.loads:
            stop, worker = ctx.Event(), None
            if kind != "none":
                worker = ctx.Process(target=busy, args=(kind, stop))
                worker.start()
                time.sleep(3)  # the load is running before PPO starts
            wall, cpu = ppo_seconds(args.timesteps)
            if worker is not None:
                stop.set()
                worker.join()
            lines.append(f"repeat {repeat}, other core: {kind:6s}  PPO wall {wall:6.1f} s, thread CPU {cpu:6.1f} s")
            print(lines[-1], flush=True)
    with open(os.path.join(args.out, "contention.txt"), "w") as f:
        f.write("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
