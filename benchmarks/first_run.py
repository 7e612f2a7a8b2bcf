"""Check the README's first command against true-reward PPO with the same settings (the ``first`` tier).

    python benchmarks/suite.py --tier first --jobs 2
    python benchmarks/first_run.py benchmarks/runs/first --out benchmarks/results/first

For each env and seed: the final true return (mean of the last 20 episodes) of SEQUEL and of PPO on the true reward, their
ratio (target ≥ 0.7), and each run's final return against its own best 20-episode mean (target ≥ 0.7: no collapse);
also wall time (each run had one of the two cores) and labels used. Writes ``first_run.csv`` and ``first_run.md``.
"""

from __future__ import annotations

import argparse
import json
import os
import sys

from tables import write_results

from sb3_sequel.plotting import find_runs, summarize

TARGET = 0.7


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("suite", help="the first tier's output folder (benchmarks/runs/first)")
    parser.add_argument("--out", default=None, help="folder for first_run.csv and first_run.md")
    parser.add_argument("--env", default=None, help="the exit status says whether this env met the targets (default: all)")
    args = parser.parse_args(argv)
    status = {}
    folder = os.path.join(args.suite, "status")
    for name in sorted(os.listdir(folder)) if os.path.isdir(folder) else []:
        with open(os.path.join(folder, name)) as f:
            record = json.load(f)
        status[(record["env"], record["method"], record["seed"])] = record
    runs = {(r.env, r.method, r.seed): r for r in find_runs([os.path.join(args.suite, "logs")])}
    rows = []
    for env, _, seed in sorted({(e, "", s) for e, _, s in runs}):
        if (env, "true", seed) not in runs or (env, "sequel", seed) not in runs:
            continue
        true, sequel = summarize(runs[(env, "true", seed)].path), summarize(runs[(env, "sequel", seed)].path)
        rows.append(
            {
                "env": env,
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
                "sequel_wall_s": status.get((env, "sequel", seed), {}).get("wall_seconds"),
                "true_wall_s": status.get((env, "true", seed), {}).get("wall_seconds"),
            }
        )
    if not rows:
        print("no seed has both runs yet", file=sys.stderr)
        return 1

    def met(r: dict) -> bool:
        return r["sequel_vs_true"] >= TARGET and r["sequel_final_vs_best"] >= TARGET and r["true_final_vs_best"] >= TARGET

    lines = [
        "| env | seed | SEQUEL final (best) | true-reward PPO final (best) | SEQUEL / true | SEQUEL final / best "
        "| true final / best | labels | reward accuracy | wall s (SEQUEL / true) |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        acc = "" if r["reward_accuracy"] is None else f"{100 * r['reward_accuracy']:.1f}%"
        lines.append(
            f"| {r['env']} | {r['seed']} | {r['sequel_final']} ({r['sequel_best']}) | {r['true_final']} ({r['true_best']}) "
            f"| {r['sequel_vs_true']:.2f} | {r['sequel_final_vs_best']:.2f} | {r['true_final_vs_best']:.2f} "
            f"| {r['labels']} | {acc} | {r['sequel_wall_s']} / {r['true_wall_s']} |"
        )
    lines.append("")
    envs = sorted({r["env"] for r in rows})
    verdicts = {env: all(met(r) for r in rows if r["env"] == env) for env in envs}
    for env in envs:
        lines.append(
            f"- {env}: every seed ≥ {TARGET:.0%} of true-reward PPO and ≥ {TARGET:.0%} of its own best: "
            f"{'yes' if verdicts[env] else 'no'}"
        )
    ok = all(verdicts.values()) if args.env is None else verdicts.get(args.env, False)
    text = "\n".join(lines)
    write_results(args.out, "first_run", rows, text)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
