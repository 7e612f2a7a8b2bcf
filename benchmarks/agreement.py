"""Per env and method: what augmentation added each session, and how often its labels agreed with the true reward.

    python benchmarks/suite.py --tier agreement --jobs 2      # HalfCheetah-v5, Hopper-v5: SEQUEL and SURF, 3 seeds
    python benchmarks/suite.py --tier sequel --envs Walker2d-v5 --jobs 2
    python benchmarks/agreement.py benchmarks/runs/agreement benchmarks/runs/sequel --out benchmarks/results/agreement

Every run logs, per session (``true_reward="auto"``), the pairs SEQUEL synthesized *in that session* (0 when its
gate was closed), the ζ they reached and the share whose synthesized label agrees with the true return of the
decoded segments; SURF logs the share of unlabeled pairs its threshold accepted and their agreement. The table
groups the sessions into 1-2 (the VAE's and the reward model's first fits), 3 (where the VAE's held-out error
should be ≤ 0.2) and 3 onwards (the SEQUEL issue's target: ≥ 2 synthesized pairs per labeled query at ≥ 90%
agreement), averaged over seeds and sessions; agreement is
weighted by the pairs each session added, so a session that synthesized 2 pairs weighs less than one with 200.
Where the runs logged it, the synthesized agreement is also split into the pairs the judge was confident about
(confidence ≥ τ) and the stopping pair of each query (the first below τ, stored too by Algorithm 1's repeat-until).
"""

from __future__ import annotations

import argparse
import os
import sys
from typing import Any

import numpy as np
from tables import write_results

from sb3_sequel.plotting import find_runs, numbered_sessions

#: session groups of the table: (name, first session, last session or None)
GROUPS = (("1-2", 1, 2), ("3", 3, 3), ("3+", 3, None))


def _finite(history: list[dict[str, float]], key: str) -> list[tuple[int, float]]:
    return [(k, float(h[key])) for k, h in numbered_sessions(history) if key in h and np.isfinite(h[key])]


def group_stats(histories: list[list[dict[str, float]]], first: int, last: int | None) -> dict[str, Any]:
    """Statistics of sessions ``first``..``last`` (1-based, inclusive) over every run's history."""

    def within(k: int) -> bool:
        return k >= first and (last is None or k <= last)

    sessions = 0
    per_query, zeta, skipped, accepted = [], [], [], []
    synth_agree, synth_weight, pseudo_agree, pseudo_weight = [], [], [], []
    split: dict[str, tuple[list[float], list[float]]] = {"confident": ([], []), "below_tau": ([], [])}
    for history in histories:
        for k, h in numbered_sessions(history):
            if not within(k):
                continue
            sessions += 1
            if "synthesized_per_query" in h:
                per_query.append(h["synthesized_per_query"])
                zeta.append(h.get("zeta_reached", 0.0))
                skipped.append(h.get("synthesis_skipped", 0.0))
                n = h.get("synthesized_pairs", 0.0)
                a = h.get("synthesized_label_agreement", float("nan"))
                if n > 0 and np.isfinite(a):
                    synth_agree.append(a)
                    synth_weight.append(n)
                below = h.get("synthesized_below_tau")
                for key, share, out in (("confident", 1 - (below or 0.0), split["confident"]),
                                        ("below_tau", below or 0.0, split["below_tau"])):  # fmt: skip
                    a = h.get(f"synthesized_label_agreement_{key}", float("nan"))
                    if below is not None and n * share > 0 and np.isfinite(a):
                        out[0].append(a)
                        out[1].append(n * share)
            if "pseudo_label_acceptance" in h:
                accepted.append(h["pseudo_label_acceptance"])
                a = h.get("pseudo_label_agreement", float("nan"))
                if np.isfinite(a):
                    pseudo_agree.append(a)
                    pseudo_weight.append(max(h["pseudo_label_acceptance"], 1e-9))

    def mean(x: list[float]) -> float | None:
        return round(float(np.mean(x)), 3) if x else None

    def weighted(x: list[float], w: list[float]) -> float | None:
        return round(float(np.average(x, weights=w)), 3) if x else None

    vae = [h["vae_heldout_error"] for history in histories for k, h in numbered_sessions(history)
           if within(k) and np.isfinite(h.get("vae_heldout_error", float("nan")))]  # fmt: skip
    return {
        "sessions": sessions,
        "vae_heldout_error": mean(vae),
        "synthesized_per_query": mean(per_query),
        "zeta_reached": mean(zeta),
        "synthesis_skipped": mean(skipped),
        "synthesized_label_agreement": weighted(synth_agree, synth_weight),
        "agreement_confident": weighted(*split["confident"]),
        "agreement_below_tau": weighted(*split["below_tau"]),
        "pseudo_label_acceptance": mean(accepted),
        "pseudo_label_agreement": weighted(pseudo_agree, pseudo_weight),
    }


def collect(folders: list[str]) -> dict[tuple[str, str], dict[int, list[dict[str, float]]]]:
    """(env, method) → seed → per-session history, from every finished or running run below ``folders``.

    The method is the run's ``augmentation`` (pref / surf / sequel); the ``sequel_nosynth`` ablation, whose gate
    never opens, is left out by its folder name. The same (env, method, seed) found twice keeps the longer history.
    """
    out: dict[tuple[str, str], dict[int, list[dict[str, float]]]] = {}
    for run in find_runs(folders):
        if "sequel_nosynth" in run.path.split(os.sep):
            continue
        progress = run.progress() or {}
        history = progress.get("history", [])
        method = run.method
        if method not in ("surf", "sequel") or not history:
            continue
        seeds = out.setdefault((run.env, method), {})
        if len(history) > len(seeds.get(int(run.seed), [])):
            seeds[int(run.seed)] = history
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("folders", nargs="+", help="suite output folders (their logs/ are searched)")
    parser.add_argument("--out", default=None, help="folder for agreement.csv and agreement.md")
    args = parser.parse_args(argv)
    runs = collect([os.path.join(f, "logs") if os.path.isdir(os.path.join(f, "logs")) else f for f in args.folders])
    rows = []
    for (env, method), seeds in sorted(runs.items()):
        for name, first, last in GROUPS:
            stats = group_stats(list(seeds.values()), first, last)
            if stats["sessions"]:
                rows.append({"env": env, "method": method, "seeds": len(seeds), "session_group": name, **stats})
    if not rows:
        print("no SEQUEL or SURF run with a session history found", file=sys.stderr)
        return 1

    def cell(v: float | None, pct: bool = False) -> str:
        return "–" if v is None else (f"{100 * v:.1f}%" if pct else f"{v:g}")

    def split_cell(r: dict[str, Any]) -> str:
        if r["agreement_confident"] is None and r["agreement_below_tau"] is None:
            return ""
        return f" ({cell(r['agreement_confident'], True)} / {cell(r['agreement_below_tau'], True)})"

    lines = [
        "| env | method | seeds | sessions | VAE held-out error | synthesized pairs per labeled query | ζ reached "
        "| sessions skipped "
        "| synthesized-label agreement (confident / stopping pair) | pseudo-labels accepted | pseudo-label agreement |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['env']} | {r['method']} | {r['seeds']} | {r['session_group']} ({r['sessions']}) "
            f"| {cell(r['vae_heldout_error'])} | {cell(r['synthesized_per_query'])} | {cell(r['zeta_reached'])} "
            f"| {cell(r['synthesis_skipped'], True)} "
            f"| {cell(r['synthesized_label_agreement'], True)}{split_cell(r)} | {cell(r['pseudo_label_acceptance'], True)} "
            f"| {cell(r['pseudo_label_agreement'], True)} |"
        )
    write_results(args.out, "agreement", rows, "\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
