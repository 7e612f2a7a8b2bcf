"""Per session: what SEQUEL's synthesis added under each ``synthesis_judge``, and how often its labels were right.

    python benchmarks/judge_table.py benchmarks/runs/judge --out benchmarks/results/judge

Reads the runs below the folder (one per judge, see benchmarks/README.md) and prints, per judge and session, the
pairs synthesized per labeled query, the mean ζ reached, the label agreement of the synthesized pairs with the true
return of their decoded segments (``true_reward="auto"``), the VAE's held-out error and the reward accuracy.
"""

from __future__ import annotations

import argparse
import os
import sys

from tables import write_results

from sb3_sequel.plotting import find_runs, numbered_sessions

KEYS = ("synthesized_per_query", "zeta_reached", "synthesized_label_agreement", "vae_heldout_error", "eval_accuracy")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("folder", help="the runs (one per synthesis_judge)")
    parser.add_argument("--out", default=None, help="folder for judge.csv and judge.md")
    args = parser.parse_args(argv)
    rows = []
    for run in find_runs([args.folder]):
        judge = os.path.relpath(run.path, args.folder).split(os.sep)[0]
        for k, h in numbered_sessions((run.progress() or {}).get("history", [])):
            rows.append({"judge": judge, "session": k, "timesteps": int(h["timesteps"]),
                         **{key: round(float(h[key]), 3) if key in h else None for key in KEYS}})  # fmt: skip
    if not rows:
        print("no runs found", file=sys.stderr)
        return 1
    lines = ["| judge | session | timesteps | pairs per query | ζ reached | label agreement | VAE held-out error "
             "| reward accuracy |", "|---|---|---|---|---|---|---|---|"]  # fmt: skip
    for r in rows:
        cells = " | ".join("–" if r[k] is None else str(r[k]) for k in KEYS)
        lines.append(f"| {r['judge']} | {r['session']} | {r['timesteps']} | {cells} |")
    text = "\n".join(lines)
    write_results(args.out, "judge", rows, text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
