"""Does the segment VAE's fit reach a plateau within a session's budget? Replays a finished SEQUEL run's segments.

    python benchmarks/vae_budget.py benchmarks/runs/full/logs/Hopper-v5/sequel/seed0/ppo/Hopper-v5_1/preference \\
        --sessions 6 --out benchmarks/results/vae_budget

The run's checkpoint holds every segment the callback recorded, with its serial number. Session k's D_σ is taken
as the segments recorded by the session's timestep (timesteps / segment length, in serial order), without every
20th by serial (held out, as the callback does). A fresh VAE with the library's defaults is fitted session after
session in chunks of ``--every`` gradient steps up to the session's budget as the library sets it (``vae_epochs``
passes, at most ``vae_max_steps`` steps, 3× both for the first fit; rounded to whole chunks),
and the held-out reconstruction error (normalized MSE, 1 = predicting the mean segment) is printed after each
chunk. A fit whose held-out error still falls at the end of the budget has no plateau to stop at early.
"""

from __future__ import annotations

import argparse
import csv
import os
import time

import numpy as np
import torch

from sb3_sequel.checkpoint import read_run
from sb3_sequel.config import VAEConfig
from sb3_sequel.learner import VAE_HELDOUT
from sb3_sequel.vae import SegmentVAE


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("run", help="a SEQUEL run's preference folder (holds checkpoint/ and progress.json)")
    parser.add_argument("--sessions", type=int, default=6)
    parser.add_argument("--every", type=int, default=25, help="gradient steps between two measurements")
    parser.add_argument("--out", default=None)
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    run = read_run(args.run)
    buffer = run.state["buffer"]
    history = (run.progress or run.state["progress"])["history"]
    n = int(buffer["total_added"])
    order = np.argsort(buffer["serial"][:n])
    features = np.concatenate([buffer["obs"], buffer["actions"]], axis=-1)[:n][order]
    mask, serial = buffer["mask"][:n][order], buffer["serial"][:n][order]
    length = features.shape[1]
    vae = SegmentVAE(features.shape[-1], length, seed=0)
    config = VAEConfig()
    rows = []
    for k, session in enumerate(history[: args.sessions]):
        m = min(n, int(session["timesteps"]) // length + 1)
        held = serial[:m] % VAE_HELDOUT == 0
        train, test = np.flatnonzero(~held), np.flatnonzero(held)
        factor = 3 if k == 0 else 1  # the library's budget: vae_epochs passes, up to vae_max_steps (3x both first)
        batches = -(-len(train) // vae.batch_size)
        steps = min(config.vae_epochs * batches, config.vae_max_steps) * factor
        steps = max(args.every, steps // args.every * args.every)
        start = time.perf_counter()
        for done in range(args.every, steps + 1, args.every):
            fit = vae.fit(features[train], mask[train], epochs=10**6, max_steps=args.every)
            heldout = vae.reconstruction_error(features[test], mask[test]) if len(test) >= 2 else float("nan")
            rows.append({"session": k + 1, "segments": m, "steps": done, "train_mse": round(fit["mse"], 4),
                         "heldout_error": round(heldout, 4)})  # fmt: skip
        curve = [r["heldout_error"] for r in rows if r["session"] == k + 1]
        print(f"session {k + 1}: {m} segments, {steps} steps in {time.perf_counter() - start:.1f} s, held-out error "
              f"{curve[0]} after {args.every} steps, min {min(curve)}, {curve[-1]} at the end")  # fmt: skip
    if args.out:
        os.makedirs(args.out, exist_ok=True)
        with open(os.path.join(args.out, "vae_budget.csv"), "w", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=list(rows[0]))
            writer.writeheader()
            writer.writerows(rows)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
