"""How well the segment VAE reconstructs real segments it was never trained on, session by session.

    python benchmarks/suite.py --tier vae --jobs 2
    python benchmarks/vae_quality.py benchmarks/runs/vae --out benchmarks/results/vae

The ``vae`` tier runs SEQUEL at the paper's schedule (a session every 20k steps, 50 queries) for 10 sessions on each
env. Every session the callback fine-tunes the VAE on D_σ except one segment in 20 (by serial), which it never
trains on; it logs the normalized reconstruction MSE (1.0: predicting the mean segment) on that held-out part
(``vae_heldout_error``), on the trained part (``vae_reconstruction_error``) and the seconds the fit took. This
script prints them for sessions 1, 3 and 10 (target: held-out ≤ 0.2 by session 3) and writes ``vae_quality.csv`` /
``vae_quality.md``. Fit seconds are wall time with two runs sharing the two cores.
"""

from __future__ import annotations

import argparse
import os
import sys

from tables import write_results

from sb3_sequel.plotting import find_runs

SESSIONS = (1, 3, 10)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("suite", help="the vae tier's output folder (benchmarks/runs/vae)")
    parser.add_argument("--out", default=None, help="folder for vae_quality.csv and vae_quality.md")
    args = parser.parse_args(argv)
    rows = []
    for run in find_runs([os.path.join(args.suite, "logs")]):
        history = (run.progress() or {}).get("history", [])
        row: dict = {"env": run.env, "sessions": len(history)}
        for k in SESSIONS:
            h = history[k - 1] if len(history) >= k else {}
            row[f"heldout_s{k}"] = _round(h.get("vae_heldout_error"))
            row[f"train_s{k}"] = _round(h.get("vae_reconstruction_error"))
            row[f"fit_seconds_s{k}"] = _round(h.get("vae_seconds"), 1)
        rows.append(row)
    if not rows:
        print("no runs found", file=sys.stderr)
        return 1
    header = "| env | sessions | " + " | ".join(f"held-out / train, session {k}" for k in SESSIONS)
    header += " | " + " | ".join(f"fit s, session {k}" for k in SESSIONS) + " |"
    lines = [header, "|" + "---|" * (2 + 2 * len(SESSIONS))]
    for r in rows:
        errors = " | ".join(f"{_fmt(r[f'heldout_s{k}'])} / {_fmt(r[f'train_s{k}'])}" for k in SESSIONS)
        seconds = " | ".join(_fmt(r[f"fit_seconds_s{k}"]) for k in SESSIONS)
        lines.append(f"| {r['env']} | {r['sessions']} | {errors} | {seconds} |")
    text = "\n".join(lines)
    write_results(args.out, "vae_quality", rows, text)
    return 0


def _round(value: float | None, digits: int = 3) -> float | None:
    return None if value is None else round(float(value), digits)


def _fmt(value: float | None) -> str:
    return "–" if value is None else f"{value}"


if __name__ == "__main__":
    sys.exit(main())
