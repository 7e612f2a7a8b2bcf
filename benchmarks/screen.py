"""The learning-quality screening (``suite.py --tier screen``), reported against today's defaults.

    python benchmarks/suite.py --tier screen --jobs 2      # resumable; archived in benchmarks/results/screen/archive
    python benchmarks/screen.py benchmarks/results/screen/archive --out benchmarks/results/screen

Per env and variant (``pref_base``: today's defaults; the others: one remedy each, ``suite.SCREEN_VARIANTS``): the
seeds that finished, the normalized final return ((return − random policy) / (true-reward PPO − random); final = the
mean of the last 20 episodes; the reference is the full tier's true-reward runs at the same number of timesteps,
``--reference``), its IQM with a 95% stratified-bootstrap interval, and, on the seeds both ran, the mean paired
difference to ``pref_base`` with its bootstrap interval (seeds resampled). A difference whose interval holds 0 is
not a difference. Judge a remedy by return, over every failing env.
"""

from __future__ import annotations

import argparse
import os
import sys

import numpy as np
from analyze import random_return, reached_its_end
from compare import N_BOOT, iqm, stratified_bootstrap
from tables import write_results

from sb3_sequel.plotting import Run, find_runs

#: the full tier's archive: its true-reward runs are the reference
FULL_ARCHIVE = os.path.join(os.path.dirname(os.path.abspath(__file__)), "results", "full", "archive")
LAST = 20


def final_return(run: Run, until: int | None = None) -> float | None:
    """Mean true return of the last ``LAST`` episodes that ended by timestep ``until`` (None: all)."""
    t, r = run.returns()
    if until is not None:
        r = r[t <= until]
    return float(np.mean(r[-LAST:])) if len(r) else None


def variant_of(run: Run) -> str:
    """The screen tier's tag of a run (``pref_<variant>``), from its folder ``logs/<env>/<tag>/seed<k>/...``."""
    parts = os.path.normpath(run.path).split(os.sep)
    return parts[parts.index("logs") + 2] if "logs" in parts else run.method


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("folders", nargs="+", help="the screen tier's run folders or archive")
    parser.add_argument("--reference", default=FULL_ARCHIVE, help="runs whose true-reward arm is the reference")
    parser.add_argument("--timesteps", type=int, default=300_000, help="the screen tier's run length")
    parser.add_argument("--out", default=None)
    args = parser.parse_args(argv)
    runs = [r for r in find_runs(args.folders) if reached_its_end(r)]
    envs = sorted({r.env for r in runs})
    reference = {}
    for env in envs:
        finals = [final_return(r, args.timesteps) for r in find_runs([args.reference]) if r.env == env and r.method == "true"]
        finals = [f for f in finals if f is not None]
        reference[env] = (float(np.mean(finals)), len(finals), random_return(env))
    scores: dict[tuple[str, str], dict[int, float]] = {}
    for run in runs:
        ref, _, rnd = reference[run.env]
        value = final_return(run)
        if value is not None and run.seed is not None:
            scores.setdefault((run.env, variant_of(run)), {})[run.seed] = (value - rnd) / (ref - rnd)
    rows, lines = [], ["| env | variant | seeds | IQM normalized return [95% CI] | paired difference to pref_base [95% CI] |",
                       "|---|---|---|---|---|"]  # fmt: skip
    for env, variant in sorted(scores, key=lambda k: (k[0], k[1] != "pref_base", k[1])):
        by_seed = scores[env, variant]
        values = np.array([by_seed[s] for s in sorted(by_seed)])
        rng = np.random.default_rng(0)
        low, high = stratified_bootstrap({env: values}, lambda d: iqm(np.concatenate(list(d.values()))), rng)
        row = {"env": env, "variant": variant, "seeds": len(values), "normalized_iqm": round(iqm(values), 3),
               "ci95_low": round(low, 3), "ci95_high": round(high, 3), "diff_to_base": "", "diff_low": "",
               "diff_high": ""}  # fmt: skip
        diff_text = ""
        base = scores.get((env, "pref_base"), {})
        shared = sorted(set(base) & set(by_seed))
        if variant != "pref_base" and shared:
            d = np.array([by_seed[s] - base[s] for s in shared])
            rng = np.random.default_rng(0)
            boots = [float(np.mean(d[rng.integers(0, len(d), len(d))])) for _ in range(N_BOOT)]
            dl, dh = np.percentile(boots, [2.5, 97.5])
            row.update(diff_to_base=round(float(d.mean()), 3), diff_low=round(float(dl), 3), diff_high=round(float(dh), 3))
            diff_text = f"{d.mean():+.2f} [{dl:+.2f}, {dh:+.2f}] ({len(shared)} seeds)"
        rows.append(row)
        lines.append(
            f"| {env} | {variant} | {len(values)} | {row['normalized_iqm']:.2f} [{low:.2f}, {high:.2f}] | {diff_text} |"
        )
    references = ", ".join(f"{env} {ref:.1f} ({n} seeds) / {rnd:.1f}" for env, (ref, n, rnd) in sorted(reference.items()))
    lines += [
        "",
        f"References (the full tier's true-reward PPO at the same timesteps, seed mean; random policy): {references}",
    ]
    write_results(args.out, "screen", rows, "\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
