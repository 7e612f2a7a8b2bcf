"""What each preference run's agent did once the label budget was spent and its reward stopped changing.

    python benchmarks/after_budget.py benchmarks/results/full/archive --env Walker2d-v5 \\
        --out benchmarks/results/full/after_budget/Walker2d-v5

After the last feedback session (the one that spent the budget) the reward a run pays is frozen: from there on the
agent trains on one fixed reward, as PPO on a frozen reward does (``benchmarks/frozen_reward.py``). This table says
whether it still improves: for every preference run of ``--env``, the step its budget ran out, and its mean episode
length and true return over the episodes that ended in the ``--window`` steps before that step and before the run's
end; the true-reward run of the same seed at the same two steps (and at its own end) is beside it. An agent whose episodes stop
getting longer once its reward is fixed, while a fresh agent trained on that same reward walks, was left by the
sessions in a place the final reward does not get it out of. Reads the Monitor files and the session history only
(the suite's archive has both).
"""

from __future__ import annotations

import argparse
import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from tables import write_results  # noqa: E402

from sb3_sequel.plotting import episode_ends, find_runs  # noqa: E402


def budget_spent_at(history: list[dict]) -> int | None:
    """Timesteps of the first session after which no label was left (None: the budget was not spent)."""
    for stats in history:
        if stats.get("labels_left", 1) <= 0:
            return int(stats["timesteps"])
    return None


def window_means(steps: np.ndarray, values: dict[str, np.ndarray], at: float, window: float) -> dict[str, float]:
    """Mean of each of ``values`` over the episodes that ended in (``at`` − ``window``, ``at``]."""
    keep = (steps > at - window) & (steps <= at)
    return {key: float(v[keep].mean()) if keep.any() else float("nan") for key, v in values.items()}


def episodes(run) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """(timesteps at each episode end, {"length", "return"} per episode) of a :class:`~sb3_sequel.plotting.Run`."""
    rows = run.episodes()
    lengths = np.array([float(r["l"]) for r in rows])
    return episode_ends(rows), {"length": lengths, "return": np.array([float(r["r"]) for r in rows])}


def table(folders: list[str], env: str, window: float) -> list[dict]:
    runs = [r for r in find_runs(folders) if r.env == env]
    true = {r.seed: r for r in runs if r.method == "true"}
    rows = []
    for run in sorted((r for r in runs if r.method != "true"), key=lambda r: (str(r.seed), r.method)):
        progress = run.progress()
        spent = budget_spent_at(progress.get("history", [])) if progress else None
        if spent is None:
            continue
        steps, values = episodes(run)
        end = float(steps[-1])
        row = {"method": run.method, "seed": run.seed, "budget_spent_at": spent, "end": int(end)}
        for name, run_ in (("", run), ("true_", true.get(run.seed))):
            if run_ is None:
                continue
            s, v = (steps, values) if run_ is run else episodes(run_)
            for point, at in (("at_budget", spent), ("at_end", float(s[-1]))):  # each run's own end
                for key, value in window_means(s, v, at, window).items():
                    row[f"{name}{key}_{point}"] = round(value, 1)
        rows.append(row)
    return rows


def markdown(rows: list[dict], env: str, window: float) -> str:
    lines = [
        f"{env}: mean episode length / true return over the episodes that ended in the {int(window):,} steps before "
        "the budget was spent and before the run's end; the true-reward run of the same seed at the same step and at its end",
        "",
        "| method | seed | budget spent at | length / return then | at the end | true reward then | at the end |",
        "|---|---|---|---|---|---|---|",
    ]

    def cell(row: dict, prefix: str, point: str) -> str:
        length, ret = row.get(f"{prefix}length_{point}"), row.get(f"{prefix}return_{point}")
        return "–" if length is None else f"{length:,.0f} / {ret:,.0f}"

    for row in rows:
        lines.append(
            f"| {row['method']} | {row['seed']} | {row['budget_spent_at']:,} | {cell(row, '', 'at_budget')} | "
            f"{cell(row, '', 'at_end')} | {cell(row, 'true_', 'at_budget')} | {cell(row, 'true_', 'at_end')} |"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("folders", nargs="+", help="suite output or archive folders")
    parser.add_argument("--env", required=True)
    parser.add_argument("--window", type=float, default=20_000, help="steps averaged before each point")
    parser.add_argument("--out", default=None)
    args = parser.parse_args(argv)
    if args.window <= 0:
        parser.error(f"--window must be a positive number of steps, got {args.window}")
    rows = table(args.folders, args.env, args.window)
    if not rows:
        parser.error(f"no preference run of {args.env} under {args.folders} spent its label budget")
    write_results(args.out, "after_budget", rows, markdown(rows, args.env, args.window))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
