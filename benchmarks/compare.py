"""The SEQUEL comparison, reported the rliable way: IQM with stratified-bootstrap intervals and P(X > Y).

    python benchmarks/suite.py --tier sequel --jobs 2           # resumable: finished runs are skipped
    python benchmarks/compare.py benchmarks/runs/sequel --out benchmarks/results/sequel
    python benchmarks/compare.py benchmarks/runs/full benchmarks/results/full/archive --out benchmarks/results/full

An env found in ``--out``'s existing table but not among the runs keeps its rows (its seeds were run in an earlier
sitting); an env found in both is replaced by the new runs.

Per env and arm (true / pref / surf / sequel / sequel_nosynth): the seeds, the interquartile mean (IQM) of the
normalized final return ((return − random policy) / (true-reward PPO − random), final = mean of the last 20
episodes) with a 95% stratified-bootstrap interval (seeds resampled within each env, 2,000 resamples), the labels
spent when the seed-mean curve first reached 80% of the reference, the last reward accuracy on fresh queries, and
the label agreement of synthesized / pseudo-labeled pairs (``true_reward="auto"``); then the probability of
improvement P(SEQUEL > X) (Agarwal et al. 2021: the chance that a run of SEQUEL beats a run of X, ties counted
half) with its bootstrap interval. Every interval's resamples are drawn afresh from seed 0, so an interval depends on
the runs it describes only: it does not change when another arm's or another env's runs come in. The statistics
follow "Deep RL at the edge of the statistical precipice"; they are computed here because rliable 1.2 does not import
with pandas 3 (its dependency ``arch`` fails).
"""

from __future__ import annotations

import argparse
import os
import sys

import numpy as np
from analyze import labels_to_reach, random_return, reached_its_end
from tables import write_results

from sb3_sequel.plotting import Run, find_runs, summarize

ARMS = ("true", "pref", "surf", "sequel", "sequel_nosynth")
N_BOOT = 2000


def iqm(values: np.ndarray) -> float:
    """Interquartile mean: the mean after cutting 25% of the runs at each end (scipy's trim_mean, as rliable)."""
    from scipy.stats import trim_mean

    x = np.asarray(values, dtype=np.float64).ravel()
    return float(trim_mean(x, 0.25)) if len(x) else float("nan")


def probability_of_improvement(x: np.ndarray, y: np.ndarray) -> float:
    """P(X > Y) over all pairs of runs, ties counted half."""
    x, y = np.asarray(x, dtype=np.float64)[:, None], np.asarray(y, dtype=np.float64)[None, :]
    return float(((x > y) + 0.5 * (x == y)).mean())


def stratified_bootstrap(samples: dict[str, np.ndarray], statistic, rng: np.random.Generator, n: int = N_BOOT):
    """95% interval of ``statistic(resampled)`` where each env's seeds are resampled with replacement."""
    values = []
    for _ in range(n):
        values.append(statistic({env: v[rng.integers(0, len(v), len(v))] for env, v in samples.items()}))
    return tuple(float(q) for q in np.percentile(values, [2.5, 97.5]))


def keep_other_envs(out: str, rows: list[dict], table: list[str], lines: list[str]) -> tuple[list[dict], list[str], list[str]]:
    """Add the rows and lines of ``<out>/sequel.{csv,md}`` whose env this suite did not run: one env's seeds may be
    run in one sitting and another's later (the run folders need not be kept); an env run again replaces its rows."""
    import csv

    envs = {r["env"] for r in rows} | {ln[2:].split(":")[0] for ln in lines}  # and those said not reported yet
    path = os.path.join(out, "sequel.csv")
    if not os.path.isfile(path):
        return rows, table, lines
    with open(path, newline="") as f:
        old = [r for r in csv.DictReader(f) if r["env"] not in envs]
    kept_envs = {r["env"] for r in old}
    with open(os.path.join(out, "sequel.md")) as f:
        md = f.read().splitlines()
    old_table = [ln for ln in md if any(ln.startswith(f"| {e} |") for e in kept_envs)]
    old_lines = [ln for ln in md if any(ln.startswith(f"- {e}:") for e in kept_envs)]
    parsed = [{k: (v if v != "" else None) for k, v in r.items()} for r in old]
    return parsed + rows, table[:2] + old_table + table[2:], old_lines + lines


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("suite", nargs="+",
                        help="the tier's output folder (benchmarks/runs/sequel), and archives of its runs "
                             "(suite.py --archive); a run found in several is read from the first")  # fmt: skip
    parser.add_argument("--out", default=None, help="folder for sequel.csv and sequel.md")
    parser.add_argument(
        "--replace",
        action="store_true",
        help="drop the envs of an existing sequel.csv that this suite did not run (default: kept)",
    )
    args = parser.parse_args(argv)
    runs: dict[tuple[str, str], dict[int, str]] = {}
    for suite in args.suite:
        logs = os.path.join(suite, "logs")
        for run in find_runs([logs]):
            env, tag = os.path.relpath(run.path, logs).split(os.sep)[:2]
            if not reached_its_end(run):
                continue
            runs.setdefault((env, tag), {}).setdefault(int(run.seed), run.path)
    rows, lines = [], []
    shown: dict[tuple[str, str], str] = {}
    for env in sorted({env for env, _ in runs}):
        reference = runs.get((env, "true"), {})
        if not reference:  # said, not dropped silently: the tier runs the reference last within a seed
            waiting = ", ".join(f"{tag} {len(runs[env, tag])}" for tag in ARMS if (env, tag) in runs)
            lines.append(f"- {env}: not reported yet, no finished true-reward run to normalize by (finished: {waiting})")
            continue
        rnd = random_return(env)
        ref = float(np.mean([summarize(p)["final_return"] for p in reference.values()]))
        normalized: dict[str, np.ndarray] = {}
        for tag in ARMS:
            paths = runs.get((env, tag), {})
            if not paths:
                continue
            summaries = [summarize(paths[s]) for s in sorted(paths)]
            seeds = [Run(paths[s], env, "", tag, s) for s in sorted(paths)]
            scores = np.array([(s["final_return"] - rnd) / (ref - rnd) for s in summaries])
            normalized[tag] = scores
            # drawn afresh for every interval: it depends on its own runs only, not on the other arms or envs
            low, high = stratified_bootstrap({"seeds": scores}, lambda d: iqm(d["seeds"]), np.random.default_rng(0))
            agreement = {}
            for key in ("synthesized_label_agreement", "pseudo_label_agreement"):
                vals = []
                for p in paths.values():
                    hist = (Run(p, env, "", tag, None).progress() or {}).get("history", [])
                    vals += [h[key] for h in hist if key in h and np.isfinite(h[key])]
                agreement[key] = round(float(np.mean(vals)), 3) if vals else None
            accuracy = [s["final_accuracy"] for s in summaries if s["final_accuracy"] is not None]
            # the table is formatted from the unrounded values (rounding to 3 decimals first moved 0.5754 to 0.57)
            shown[env, tag] = f"{iqm(scores):.2f} [{low:.2f}, {high:.2f}]"
            rows.append({
                "env": env, "arm": tag, "seeds": len(scores), "iqm_normalized": round(iqm(scores), 3),
                "ci95_low": round(low, 3), "ci95_high": round(high, 3),
                "final_return_mean": round(float(np.mean([s["final_return"] for s in summaries])), 1),
                "labels_to_80": None if tag == "true" else labels_to_reach(seeds, rnd + 0.8 * (ref - rnd)),
                "reward_accuracy": round(float(np.mean(accuracy)), 3) if accuracy else None,
                **agreement,
            })  # fmt: skip
        if "sequel" in normalized:
            for other in ("pref", "surf", "sequel_nosynth"):
                if other in normalized:
                    x, y = normalized["sequel"], normalized[other]
                    p = probability_of_improvement(x, y)
                    low, high = stratified_bootstrap(
                        {"x": x, "y": y}, lambda d: probability_of_improvement(d["x"], d["y"]), np.random.default_rng(0)
                    )
                    lines.append(f"- {env}: P(SEQUEL > {other}) = {p:.2f} [{low:.2f}, {high:.2f}] "
                                 f"({len(x)} and {len(y)} seeds)")  # fmt: skip
    if not rows:
        print("no env has a true-reward reference yet", file=sys.stderr)
        return 1
    table = [
        "| env | arm | seeds | IQM normalized return [95% CI] | final true return (mean) | labels to 80% | reward accuracy "
        "| synthesized-label agreement | pseudo-label agreement |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        cells = [r["env"], r["arm"], str(r["seeds"]), shown[r["env"], r["arm"]],
                 f"{r['final_return_mean']}", "" if r["arm"] == "true" else str(r["labels_to_80"] or "not reached"),
                 "" if r["reward_accuracy"] is None else f"{100 * r['reward_accuracy']:.1f}%",
                 "" if r["synthesized_label_agreement"] is None else f"{100 * r['synthesized_label_agreement']:.1f}%",
                 "" if r["pseudo_label_agreement"] is None else f"{100 * r['pseudo_label_agreement']:.1f}%"]  # fmt: skip
        table.append("| " + " | ".join(cells) + " |")
    if args.out and not args.replace:
        rows, table, lines = keep_other_envs(args.out, rows, table, lines)
    text = "\n".join([*table, "", *lines])
    write_results(args.out, "sequel", rows, text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
