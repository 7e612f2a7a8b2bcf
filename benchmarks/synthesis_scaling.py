"""Time of one session's SEQUEL synthesis step against the number of new labeled queries.

Real Hopper-v5 segments (random policy, 50 steps, absorbing padding), a SegmentVAE fitted on them for a few
epochs, and the reward ensemble of ``--hidden`` (default SURF's 3 × 3×256); for Q queries, `synthesize` encodes
all 2Q segments once, decodes every (query, ζ) pair in chunks and scores them in one reward-model pass.
Writes ``benchmarks/results/synthesis/synthesis_scaling.csv`` and ``.md``.

    python benchmarks/synthesis_scaling.py --queries 10 100 1000
"""

from __future__ import annotations

import argparse
import csv
import os
import time

import gymnasium as gym
import numpy as np
import torch

from sb3_sequel.augment.latent_interpolation import synthesize
from sb3_sequel.reward_model import RewardModel
from sb3_sequel.segments import SegmentBuffer, SegmentRecorder
from sb3_sequel.vae import SegmentVAE


def hopper_segments(n_segments: int, seed: int = 0) -> SegmentBuffer:
    env = gym.make("Hopper-v5")
    obs_dim, act_dim = env.observation_space.shape[0], env.action_space.shape[0]
    buf = SegmentBuffer(n_segments, 50, obs_dim, act_dim)
    rec = SegmentRecorder(1, buf)
    obs, _ = env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    while buf.total_added < n_segments:
        act = rng.uniform(-1, 1, act_dim).astype(np.float32)
        nxt, r, term, trunc, _ = env.step(act)
        rec.add(obs[None].astype(np.float32), act[None], np.array([r], np.float32), np.array([term]), np.array([trunc]))
        obs = env.reset()[0] if term or trunc else nxt
    return buf


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--queries", type=int, nargs="+", default=[10, 100, 1000])
    parser.add_argument("--hidden", type=int, nargs="+", default=[256, 256, 256])
    parser.add_argument("--tau", type=float, default=0.9)
    parser.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "results", "synthesis"))
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    buf = hopper_segments(2 * max(args.queries))
    segs = buf.all()
    feats, mask = segs.features(), segs.mask.astype(np.float32)
    vae = SegmentVAE(feats.shape[-1], 50, seed=0)
    vae.fit(feats, mask, epochs=3)
    model = RewardModel(buf.obs_dim, buf.act_dim, hidden_sizes=args.hidden, seed=0)
    rows = []
    for q in args.queries:
        i0, i1 = np.arange(q), np.arange(q, 2 * q)
        labels = (segs.returns()[i1] > segs.returns()[i0]).astype(np.float32)
        # tau = 0: no confidence is ever below it, so every query runs through all 19 ζ steps (the worst case)
        for name, tau in (("paper tau", args.tau), ("all 19 steps", 0.0)):
            start = time.perf_counter()
            pairs, stats = synthesize(
                vae,
                model,
                feats[i0],
                mask[i0],
                feats[i1],
                mask[i1],
                labels,
                tau=tau,
                delta=0.025,
                generator=torch.Generator().manual_seed(0),
            )
            seconds = time.perf_counter() - start
            rows.append(
                {
                    "queries": q,
                    "case": name,
                    "seconds": round(seconds, 3),
                    "pairs": len(pairs),
                    "per_query_ms": round(1000 * seconds / q, 2),
                }
            )
            print(rows[-1], flush=True)
    os.makedirs(args.out, exist_ok=True)
    with open(os.path.join(args.out, "synthesis_scaling.csv"), "w", newline="") as f:
        w = csv.DictWriter(f, list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    with open(os.path.join(args.out, "synthesis_scaling.md"), "w") as f:
        f.write(
            f"Command: `python benchmarks/synthesis_scaling.py --queries {' '.join(map(str, args.queries))} "
            f"--hidden {' '.join(map(str, args.hidden))}`; one torch "
            f"thread, reward ensemble 3 × {args.hidden}, VAE defaults, Hopper-v5 segments of 50 steps\n\n"
        )
        f.write("| queries | case | seconds | synthesized pairs | ms per query |\n|---|---|---|---|---|\n")
        for r in rows:
            f.write(f"| {r['queries']} | {r['case']} | {r['seconds']} | {r['pairs']} | {r['per_query_ms']} |\n")


if __name__ == "__main__":
    main()
