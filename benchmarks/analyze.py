"""Turn a suite's runs into the published results: CSV, figures (mean ± s.e. over seeds) and a markdown table.

For every env × method: the final true return (mean of the last 20 episodes, then mean ± standard error over
seeds), the normalized return (method − random policy) / (PPO on the true reward − random), the labels needed to
reach 80% of the reference's final return (where the seed-mean curve gets there), the success rate where the
Monitor records one (Meta-World, SocialNav), the final reward accuracy on fresh oracle-judged queries, the final
accuracy on the held-out answers of the teacher (runs with ``holdout_fraction``), and the wall-clock and CPU time
against PPO on the true reward in the same suite (CPU time only where every run recorded it). Lines and rows are
the run's tag (the method, or an ablation / teacher variant); the SocialNav pre-training run that the others start
from is left out. Several suites can be read together, e.g. an ablation with the quick tier's runs of the same env
as its baselines:

    python benchmarks/analyze.py benchmarks/runs/quick --out benchmarks/results/quick
    python benchmarks/analyze.py benchmarks/runs/quick benchmarks/runs/ablation --envs Hopper-v5 \\
        --out benchmarks/results/ablation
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
from sb3_sequel.plotting import find_runs, last_episodes, plot, seed_mean

ORDER = ["true", "pref", "surf", "sequel"]


def tag_order(tag: str) -> tuple[int, str]:
    """Reference first, then the methods in ORDER, variants after their method (``surf_tau0.9`` after ``surf``)."""
    method = tag.split("_")[0]
    return (ORDER.index(method) if method in ORDER else len(ORDER), tag)


def reached_its_end(run) -> bool:
    """Whether ``run`` (a :class:`sb3_sequel.plotting.Run`) got to its end: RL Zoo saved its final agent
    (``<env>.zip``, written last), or the archive kept its record (``finished.json``). A run killed before its end,
    or set aside by the suite (``seed<k>.unfinished-*``, which carries the seed of the run started again after it),
    has neither."""
    return any(os.path.isfile(os.path.join(run.path, name)) for name in (f"{run.env}.zip", "finished.json"))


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


def walls(suite: str) -> dict[tuple[str, str, int], tuple[float, float | str]]:
    """(wall seconds, CPU seconds or "" for runs recorded before CPU time was) of every finished run."""
    out = {}
    for path in glob.glob(os.path.join(suite, "status", "*.json")):
        with open(path) as f:
            rec = json.load(f)
        out[(rec["env"], rec["tag"], rec["seed"])] = (rec["wall_seconds"], rec.get("cpu_seconds", ""))
    return out


def labels_at(run, timesteps: float) -> float | None:
    """Labels spent by the time the agent had taken ``timesteps`` steps (sessions before that point)."""
    progress = run.progress()
    if progress is None:
        return None
    used = [h["labels_used"] for h in progress["history"] if h["timesteps"] <= timesteps]
    return float(used[-1]) if used else 0.0


def labels_to_reach(runs: list, target: float, smooth: int = 20, points: int = 200) -> int | None:
    """Labels spent when the seed-mean true-return curve of ``runs`` (:class:`sb3_sequel.plotting.Run`) first reached
    ``target``, or None if it never did: the curves are ``smooth``-episode moving averages, averaged on ``points``
    timesteps up to the longest run's end, where every run has its curve (``plotting.seed_mean``); the labels are
    the mean over the runs of those spent in the sessions before that timestep. A curve that gets there only after
    the last session counts every label spent: the question is what the answers bought, not when sessions ended."""
    curves = [run.returns(smooth=smooth) for run in runs]
    curves = [c for c in curves if len(c[0])]
    if not curves:
        return None
    x, mean, _ = seed_mean(curves, np.linspace(0, max(float(c[0][-1]) for c in curves), points))
    hit = np.flatnonzero(mean >= target)
    if not len(hit):
        return None
    return int(np.mean([labels_at(run, x[hit[0]]) or 0 for run in runs]))


def across_envs(rows: list[dict], refs: dict[str, tuple[float, float]], n_boot: int = 2000, seed: int = 0) -> list[dict]:
    """Mean normalized return of each method over the envs where it and the reference ran (each env weighted
    equally), with a 95% bootstrap interval that resamples the seeds within every env, and the seeds it has in each
    env (they may differ: a tier run in chunks); methods that ran in fewer than two such envs are left out. Each
    method's resamples are drawn afresh from ``seed``: its interval does not depend on the other methods' runs."""
    tags = sorted({r["method"] for r in rows if r["method"] != "true"}, key=tag_order)
    out = []
    for tag in tags:
        per_env, seeds = [], []
        for env in sorted(refs):
            rnd, ref = refs[env]
            finals = np.array([r["final_return"] for r in rows if r["env"] == env and r["method"] == tag])
            if len(finals):
                per_env.append((finals - rnd) / (ref - rnd))
                seeds.append(f"{env} {len(finals)}")
        if len(per_env) < 2:
            continue
        rng = np.random.default_rng(seed)
        mean = float(np.mean([v.mean() for v in per_env]))
        boot = np.mean([[rng.choice(v, len(v)).mean() for v in per_env] for _ in range(n_boot)], axis=1)
        low, high = np.percentile(boot, [2.5, 97.5])
        out.append({"method": tag, "envs": len(per_env), "seeds": ", ".join(seeds), "normalized": f"{mean:.2f}",
                    "ci95": f"[{low:.2f}, {high:.2f}]"})  # fmt: skip
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("suites", nargs="+", help="suite output folders, e.g. benchmarks/runs/quick")
    parser.add_argument("--out", required=True)
    parser.add_argument("--envs", nargs="+", default=None, help="only these envs")
    parser.add_argument(
        "--last",
        type=int,
        default=20,
        help="episodes averaged for the final return (and those ending on the step of the first of them)",
    )
    args = parser.parse_args(argv)
    os.makedirs(args.out, exist_ok=True)
    runs, wall = [], {}
    for suite in args.suites:
        times = walls(suite)
        twice = sorted(set(times) & set(wall))
        if twice:
            raise SystemExit(f"analyze: {suite} holds runs that an earlier suite holds too, e.g. {twice[0]}")
        wall.update(times)
        for run in find_runs([os.path.join(suite, "logs")]):
            # the run's tag (method or variant) is the folder name below the env: logs/<env>/<tag>/seed<k>/...
            run.method = os.path.relpath(run.path, os.path.join(suite, "logs")).split(os.sep)[1]
            if (args.envs is None or run.env in args.envs) and run.method != "pretrain":
                runs.append(run)

    rows = []
    groups: dict[tuple[str, str], list] = defaultdict(list)
    for run in runs:
        steps, ret = run.returns()
        if len(ret) == 0:
            continue
        tag = run.method  # the folder's tag, set above
        if (run.env, tag, run.seed) not in wall or not reached_its_end(run):
            continue  # still running, failed, or set aside: only finished runs count
        final_window = last_episodes(steps, args.last)  # as summarize(): ties at its first step included
        final = float(np.mean(ret[final_window]))
        succ = run.successes()
        hist = (run.progress() or {}).get("history", [])
        accs = [h["eval_accuracy"] for h in hist if "eval_accuracy" in h and h["eval_accuracy"] == h["eval_accuracy"]]
        held = [h["holdout_accuracy"] for h in hist if h.get("holdout_accuracy", float("nan")) == h.get("holdout_accuracy")]
        rows.append(
            {
                "env": run.env,
                "method": tag,
                "seed": run.seed,
                "final_return": round(final, 2),
                "final_success": round(float(np.mean(succ[1][final_window])), 4) if succ is not None else "",
                "episodes": len(ret),
                "timesteps": int(steps[-1]),
                "labels": run.labels_used() or 0,
                "final_accuracy": round(accs[-1], 4) if accs else "",
                "holdout_accuracy": round(held[-1], 4) if held else "",
                "wall_seconds": wall[(run.env, tag, run.seed)][0],
                "cpu_seconds": wall[(run.env, tag, run.seed)][1],
            }
        )
        groups[(run.env, tag)].append(run)
    if not rows:
        only = f" for {args.envs}" if args.envs else ""
        raise SystemExit(f"analyze: no finished run below {', '.join(args.suites)}{only}")
    with open(os.path.join(args.out, "runs.csv"), "w", newline="") as f:
        w = csv.DictWriter(f, list(rows[0]))
        w.writeheader()
        w.writerows(rows)

    table = []
    refs: dict[str, tuple[float, float]] = {}
    envs = sorted({r["env"] for r in rows})
    for env in envs:
        rnd = random_return(env)
        env_rows = [r for r in rows if r["env"] == env]
        ref_rows = [r for r in env_rows if r["method"] == "true"]
        ref = float(np.mean([r["final_return"] for r in ref_rows])) if ref_rows else float("nan")
        if ref == ref and ref != rnd:
            refs[env] = (rnd, ref)
        ref_wall = float(np.mean([r["wall_seconds"] for r in ref_rows])) if ref_rows else float("nan")
        ref_cpu_s = [r["cpu_seconds"] for r in ref_rows if r["cpu_seconds"] != ""]
        ref_cpu = float(np.mean(ref_cpu_s)) if ref_cpu_s and len(ref_cpu_s) == len(ref_rows) else float("nan")
        tags = sorted({r["method"] for r in env_rows}, key=tag_order)
        for tag in tags:
            sel = [r for r in env_rows if r["method"] == tag]
            finals = np.array([r["final_return"] for r in sel])
            se = finals.std(ddof=1) / np.sqrt(len(finals)) if len(finals) > 1 else 0.0
            accs = [r["final_accuracy"] for r in sel if r["final_accuracy"] != ""]
            held = [r["holdout_accuracy"] for r in sel if r["holdout_accuracy"] != ""]
            succ = np.array([r["final_success"] for r in sel if r["final_success"] != ""])
            succ_se = succ.std(ddof=1) / np.sqrt(len(succ)) if len(succ) > 1 else 0.0
            wall_s = [r["wall_seconds"] for r in sel]
            cpu_s = [r["cpu_seconds"] for r in sel if r["cpu_seconds"] != ""]
            to80: int | str = ""  # labels to 80% of the reference
            if tag != "true" and ref == ref:
                reached = labels_to_reach(groups[(env, tag)], rnd + 0.8 * (ref - rnd))
                to80 = "not reached" if reached is None else reached
            table.append(
                {
                    "env": env,
                    "method": tag,
                    "seeds": len(sel),
                    "final_return": f"{finals.mean():.1f} ± {se:.1f}",
                    "success": f"{100 * succ.mean():.0f}% ± {100 * succ_se:.0f}" if len(succ) else "",
                    "normalized": f"{(finals.mean() - rnd) / (ref - rnd):.2f}" if ref == ref and ref != rnd else "",
                    "labels_to_80%": to80 if tag != "true" else "",
                    "final_accuracy": f"{100 * np.mean(accs):.1f}%" if accs else "",
                    "holdout_accuracy": f"{100 * np.mean(held):.1f}%" if held else "",
                    "wall_vs_true": f"{np.mean(wall_s) / ref_wall:.2f}×" if wall_s and ref_wall == ref_wall else "",
                    "cpu_vs_true": f"{np.mean(cpu_s) / ref_cpu:.2f}×" if len(cpu_s) == len(sel) and ref_cpu == ref_cpu else "",
                    "random_return": f"{rnd:.1f}",
                }
            )
    with open(os.path.join(args.out, "summary.csv"), "w", newline="") as f:
        w = csv.DictWriter(f, list(table[0]))
        w.writeheader()
        w.writerows(table)
    with_holdout = any(t["holdout_accuracy"] for t in table)
    cols = ["env", "method", "seeds", "final_return", "normalized", "labels_to_80%", "final_accuracy"]
    names = ["env", "method", "seeds", "final true return (mean ± s.e.)", "normalized", "labels to 80% of reference"]
    if any(t["success"] for t in table):
        cols.insert(4, "success")
        names.insert(4, f"success rate (last {args.last} episodes)")
    names.append("final reward accuracy (oracle, fresh queries)")
    if with_holdout:
        cols.append("holdout_accuracy")
        names.append("held-out accuracy (teacher's labels)")
    cols.append("wall_vs_true")
    names.append("wall-clock vs true")
    if any(t["cpu_vs_true"] for t in table):
        cols.append("cpu_vs_true")
        names.append("CPU time vs true")
    with open(os.path.join(args.out, "summary.md"), "w") as f:
        f.write("| " + " | ".join(names) + " |\n|" + "---|" * len(names) + "\n")
        for t in table:
            f.write("| " + " | ".join(str(t[c]) for c in cols) + " |\n")
        f.write("\nRandom-policy returns: " + ", ".join(sorted({f"{t['env']} {t['random_return']}" for t in table})) + "\n")
        overall = across_envs(rows, refs)
        if overall:
            f.write(
                "\nAcross environments (normalized return, each env weighted equally; 95% bootstrap interval over "
                "seeds):\n\n| method | envs | seeds per env | mean normalized return | 95% interval |\n|---|---|---|---|---|\n"
            )
            for o in overall:
                f.write(f"| {o['method']} | {o['envs']} | {o['seeds']} | {o['normalized']} | {o['ci95']} |\n")
    done = [run for run in runs if (run.env, run.method, run.seed) in wall]
    # a single panel (an ablation) gets more room for its many lines
    plot([args.out], out_dir=args.out, runs=done, panel_size=(8.0, 4.5) if len(envs) == 1 else (4.0, 3.0))
    with open(os.path.join(args.out, "summary.md")) as f:
        print(f.read())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
