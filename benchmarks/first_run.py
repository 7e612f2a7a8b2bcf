"""Check the README's first command against true-reward PPO with the same settings (the ``first`` tier).

    python benchmarks/suite.py --tier first --jobs 2
    python benchmarks/first_run.py benchmarks/runs/first --out benchmarks/results/first

For each seed: the final true return (mean of the last 20 episodes) of SEQUEL and of PPO on the true reward, their
ratio (target ≥ 0.7), and each run's final return against its own best 20-episode mean (target ≥ 0.7: no collapse);
also wall time (each run had one of the two cores) and labels used. Writes ``first_run.csv`` and ``first_run.md``.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import sys

from sb3_sequel.plotting import find_runs, summarize

TARGET = 0.7


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("suite", help="the first tier's output folder (benchmarks/runs/first)")
    parser.add_argument("--out", default=None, help="folder for first_run.csv and first_run.md")
    args = parser.parse_args(argv)
    status = {}
    for name in os.listdir(os.path.join(args.suite, "status")) if os.path.isdir(os.path.join(args.suite, "status")) else []:
        with open(os.path.join(args.suite, "status", name)) as f:
            record = json.load(f)
        status[(record["method"], record["seed"])] = record
    runs = {(r.method, r.seed): r for r in find_runs([os.path.join(args.suite, "logs")])}
    rows = []
    for seed in sorted({seed for _, seed in runs}):
        if ("true", seed) not in runs or ("sequel", seed) not in runs:
            continue
        true, sequel = summarize(runs[("true", seed)].path), summarize(runs[("sequel", seed)].path)
        rows.append(
            {
                "seed": seed,
                "sequel_final": round(sequel["final_return"], 1),
                "sequel_best": round(sequel["best_return"], 1),
                "true_final": round(true["final_return"], 1),
                "true_best": round(true["best_return"], 1),
                "sequel_vs_true": round(sequel["final_return"] / true["final_return"], 3),
                "sequel_final_vs_best": round(sequel["final_return"] / sequel["best_return"], 3),
                "true_final_vs_best": round(true["final_return"] / true["best_return"], 3),
                "labels": sequel["labels_used"],
                "reward_accuracy": sequel["final_accuracy"],
                "sequel_wall_s": status.get(("sequel", seed), {}).get("wall_seconds"),
                "true_wall_s": status.get(("true", seed), {}).get("wall_seconds"),
            }
        )
    if not rows:
        print("no seed has both runs yet", file=sys.stderr)
        return 1
    ok = all(
        r["sequel_vs_true"] >= TARGET and r["sequel_final_vs_best"] >= TARGET and r["true_final_vs_best"] >= TARGET
        for r in rows
    )
    lines = [
        "| seed | SEQUEL final (best) | true-reward PPO final (best) | SEQUEL / true | SEQUEL final / best "
        "| true final / best | labels | reward accuracy | wall s (SEQUEL / true) |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        acc = "" if r["reward_accuracy"] is None else f"{100 * r['reward_accuracy']:.1f}%"
        lines.append(
            f"| {r['seed']} | {r['sequel_final']} ({r['sequel_best']}) | {r['true_final']} ({r['true_best']}) "
            f"| {r['sequel_vs_true']:.2f} | {r['sequel_final_vs_best']:.2f} | {r['true_final_vs_best']:.2f} "
            f"| {r['labels']} | {acc} | {r['sequel_wall_s']} / {r['true_wall_s']} |"
        )
    lines.append("")
    lines.append(
        f"All targets (≥ {TARGET:.0%} of true-reward PPO, ≥ {TARGET:.0%} of its own best) met: {'yes' if ok else 'no'}"
    )
    text = "\n".join(lines)
    print(text)
    if args.out:
        os.makedirs(args.out, exist_ok=True)
        with open(os.path.join(args.out, "first_run.csv"), "w", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=list(rows[0]))
            writer.writeheader()
            writer.writerows(rows)
        with open(os.path.join(args.out, "first_run.md"), "w") as f:
            f.write(text + "\n")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
