"""Turn a suite's runs into the published results: CSV, figures (mean ± s.e. over seeds) and a markdown table.

For every env × method: the final true return (mean of the last 20 episodes, then mean ± standard error over
seeds), the normalized return (method − random policy) / (PPO on the true reward − random), the labels needed to
reach 80% of the reference's final return (where the mean curve gets there), the final reward accuracy on fresh
oracle-judged queries, and the wall-clock time against PPO on the true reward in the same suite.

    python benchmarks/analyze.py benchmarks/runs/quick --out benchmarks/results/quick
"""

from __future__ import annotations

import argparse
import csv
import glob
import json
import os
from collections import defaultdict

import gymnasium as gym
import numpy as np

import sb3_sequel  # noqa: F401  (registers SocialNav and the Meta-World aliases)
from sb3_sequel.plotting import aggregate, find_runs, plot

ORDER = ["true", "pref", "surf", "sequel"]


def random_return(env_id: str, episodes: int = 20, seed: int = 0) -> float:
    """Mean true return of a uniformly random policy."""
    env = gym.make(env_id)
    env.action_space.seed(seed)
    total = []
    for k in range(episodes):
        env.reset(seed=seed + k)
        done, ret = False, 0.0
        while not done:
            _, r, term, trunc, _ = env.step(env.action_space.sample())
            ret += float(r)
            done = term or trunc
        total.append(ret)
    return float(np.mean(total))


def walls(suite: str) -> dict[tuple[str, str, int], float]:
    out = {}
    for path in glob.glob(os.path.join(suite, "status", "*.json")):
        with open(path) as f:
            rec = json.load(f)
        out[(rec["env"], rec["tag"], rec["seed"])] = rec["wall_seconds"]
    return out


def labels_at(run, timesteps: float) -> float | None:
    """Labels spent by the time the agent had taken ``timesteps`` steps (sessions before that point)."""
    progress = run.progress()
    if progress is None:
        return None
    used = [h["labels_used"] for h in progress["history"] if h["timesteps"] <= timesteps]
    return float(used[-1]) if used else 0.0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("suite", help="a suite's output folder, e.g. benchmarks/runs/quick")
    parser.add_argument("--out", required=True)
    parser.add_argument("--last", type=int, default=20, help="episodes averaged for the final return")
    args = parser.parse_args(argv)
    os.makedirs(args.out, exist_ok=True)
    runs = find_runs([os.path.join(args.suite, "logs")])
    wall = walls(args.suite)

    # the run's tag (method or ablation variant) is the folder name below the env: logs/<env>/<tag>/seed<k>/...
    def tag_of(run) -> str:
        rel = os.path.relpath(run.path, os.path.join(args.suite, "logs")).split(os.sep)
        return rel[1]

    rows = []
    groups: dict[tuple[str, str], list] = defaultdict(list)
    for run in runs:
        steps, ret = run.returns()
        if len(ret) == 0:
            continue
        tag = tag_of(run)
        if (run.env, tag, run.seed) not in wall:
            continue  # still running, or failed: only finished runs count
        final = float(np.mean(ret[-args.last :]))
        hist = (run.progress() or {}).get("history", [])
        accs = [h["eval_accuracy"] for h in hist if "eval_accuracy" in h and h["eval_accuracy"] == h["eval_accuracy"]]
        rows.append(
            {
                "env": run.env,
                "method": tag,
                "seed": run.seed,
                "final_return": round(final, 2),
                "episodes": len(ret),
                "timesteps": int(steps[-1]),
                "labels": run.labels_used() or 0,
                "final_accuracy": round(accs[-1], 4) if accs else "",
                "wall_seconds": wall.get((run.env, tag, run.seed), ""),
            }
        )
        groups[(run.env, tag)].append(run)
    with open(os.path.join(args.out, "runs.csv"), "w", newline="") as f:
        w = csv.DictWriter(f, list(rows[0]))
        w.writeheader()
        w.writerows(rows)

    table = []
    envs = sorted({r["env"] for r in rows})
    for env in envs:
        rnd = random_return(env)
        env_rows = [r for r in rows if r["env"] == env]
        ref_rows = [r for r in env_rows if r["method"] == "true"]
        ref = float(np.mean([r["final_return"] for r in ref_rows])) if ref_rows else float("nan")
        ref_wall = (
            float(np.mean([r["wall_seconds"] for r in ref_rows if r["wall_seconds"] != ""])) if ref_rows else float("nan")
        )
        tags = sorted({r["method"] for r in env_rows}, key=lambda t: (ORDER.index(t) if t in ORDER else 99, t))
        for tag in tags:
            sel = [r for r in env_rows if r["method"] == tag]
            finals = np.array([r["final_return"] for r in sel])
            se = finals.std(ddof=1) / np.sqrt(len(finals)) if len(finals) > 1 else 0.0
            accs = [r["final_accuracy"] for r in sel if r["final_accuracy"] != ""]
            wall_s = [r["wall_seconds"] for r in sel if r["wall_seconds"] != ""]
            # labels to 80% of the reference: first point where the seed-mean curve reaches it
            to80 = ""
            if tag != "true" and ref == ref:
                curves = [run.returns(smooth=10) for run in groups[(env, tag)]]
                grid = np.linspace(0, max(c[0][-1] for c in curves), 200)
                mean, _, _ = aggregate(curves, grid)
                target = rnd + 0.8 * (ref - rnd)
                hit = np.flatnonzero(mean >= target)
                if len(hit):
                    t = grid[hit[0]]
                    to80 = int(np.mean([labels_at(run, t) or 0 for run in groups[(env, tag)]]))
                else:
                    to80 = "not reached"
            table.append(
                {
                    "env": env,
                    "method": tag,
                    "seeds": len(sel),
                    "final_return": f"{finals.mean():.1f} ± {se:.1f}",
                    "normalized": f"{(finals.mean() - rnd) / (ref - rnd):.2f}" if ref == ref and ref != rnd else "",
                    "labels_to_80%": to80 if tag != "true" else "",
                    "final_accuracy": f"{100 * np.mean(accs):.1f}%" if accs else "",
                    "wall_vs_true": f"{np.mean(wall_s) / ref_wall:.2f}×" if wall_s and ref_wall == ref_wall else "",
                    "random_return": f"{rnd:.1f}",
                }
            )
    with open(os.path.join(args.out, "summary.csv"), "w", newline="") as f:
        w = csv.DictWriter(f, list(table[0]))
        w.writeheader()
        w.writerows(table)
    with open(os.path.join(args.out, "summary.md"), "w") as f:
        f.write(
            "| env | method | seeds | final true return (mean ± s.e.) | normalized | labels to 80% of reference | "
            "final reward accuracy | wall-clock vs true |\n|---|---|---|---|---|---|---|---|\n"
        )
        for t in table:
            f.write(
                f"| {t['env']} | {t['method']} | {t['seeds']} | {t['final_return']} | {t['normalized']} | "
                f"{t['labels_to_80%']} | {t['final_accuracy']} | {t['wall_vs_true']} |\n"
            )
        f.write("\nRandom-policy returns: " + ", ".join(sorted({f"{t['env']} {t['random_return']}" for t in table})) + "\n")
    plot([os.path.join(args.suite, "logs")], out_dir=args.out)
    with open(os.path.join(args.out, "summary.md")) as f:
        print(f.read())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
