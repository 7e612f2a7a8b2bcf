"""Does true-reward PPO learn as well per step with ``hyperparams/ppo_fast.yml`` as with RL Zoo's settings?

Runs (one per settings file, env and seed), each ``sb3-sequel train --method true`` for ``--timesteps``::

    sb3-sequel train --env Hopper-v5 --method true -n 1000000 --seed 0 --conf-file hyperparams/ppo_fast.yml \\
        -f benchmarks/runs/validate/fast
    sb3-sequel train --env Hopper-v5 --method true -n 1000000 --seed 0 -f benchmarks/runs/validate/zoo

then ``python benchmarks/validate_fast.py benchmarks/runs/validate --out benchmarks/results/validate`` draws both
learning curves (true return against timesteps, from the Monitor files) and tabulates the mean return of the
episodes that ended in windows of timesteps, with the timesteps and wall time each run reached (a run still going
or stopped early is reported as far as it got).

What the table and curves need of each run (its ``run_info.json`` and Monitor files, ~100 kB) is copied to
``OUT/archive/<settings>/`` (committed), and runs are read from there too, so a later sitting redraws them without the
run folders; rows of the existing ``validate.csv`` whose runs are in neither place are kept as they were.

``--full-tier FOLDER`` adds the full tier's true-reward runs (``benchmarks/suite.py --tier full`` runs
``sb3-sequel train --method true --conf-file hyperparams/ppo_fast.yml --eval-freq -1 --num-threads 1 --seed K``, the
validation command itself: its seed-0 runs of Hopper-v5 and HalfCheetah-v5 gave the validation runs' table to the
last digit), read from the suite's layout ``logs/<env>/true/seed<K>/`` (its run folder or its committed archive).
They are taken as runs of today's ``ppo_fast.yml``, or of RL Zoo's settings where the env's entries in the two files
are the same (Walker2d-v5); a validation run of the same settings, env and seed is preferred (the same run).

``summary.md`` compares the settings per env on the mean return over the last window (500k-1M steps): each seed's
value, the IQM over seeds with a 95% bootstrap interval and P(ppo_fast.yml > RL Zoo's) with its interval, computed
as in ``benchmarks/compare.py``.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import functools
import glob
import os
import shutil

import numpy as np
from compare import iqm, probability_of_improvement, stratified_bootstrap

from sb3_sequel.plotting import find_runs, plot

HYPERPARAMS = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "hyperparams")

#: run folders under the validation folder, and their label; "fast_generic" holds the HalfCheetah and Walker2d runs of
#: the first ppo_fast.yml (SB3's defaults with 8 envs for every env), replaced there by RL Zoo's settings, vectorized
#: "fast_walker2d_8x64" and "fast_walker2d_4x128": Walker2d's vectorized entries (8 envs x 64 steps, then 4 x 128), replaced
#: by RL Zoo's own settings (whose runs are those of "zoo")
SETTINGS = {
    "fast": "ppo_fast.yml",
    "zoo": "ppo.yml (RL Zoo)",
    "fast_generic": "ppo_fast.yml, SB3 defaults (retired)",
    "fast_walker2d_8x64": "ppo_fast.yml, 8 envs x 64 (retired)",
    "fast_walker2d_4x128": "ppo_fast.yml, 4 envs x 128 (retired)",
}


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("folder", help="holds fast/, zoo/ and fast_generic/ (RL Zoo log folders; any may be missing)")
    parser.add_argument("--out", required=True)
    parser.add_argument("--windows", nargs="+", type=float, default=[1e5, 2e5, 5e5, 1e6])
    parser.add_argument("--curves", default=None, help="folder of the learning curves (default: --out)")
    parser.add_argument("--full-tier", nargs="*", default=[], metavar="FOLDER",
                        help="the full tier's run folder or archive (benchmarks/results/full/archive): its "
                        "true-reward runs are runs of ppo_fast.yml too")  # fmt: skip
    args = parser.parse_args(argv)
    os.makedirs(args.out, exist_ok=True)
    runs, seen = [], set()
    for key, label in SETTINGS.items():
        live = os.path.join(args.folder, key)
        for run in find_runs([live]):
            archive_run(run.path, archive_target(os.path.join(args.out, "archive", key), run, os.path.relpath(run.path, live)))
        for run in find_runs([os.path.join(args.out, "archive", key)]):
            if (key, run.env, run.seed) not in seen:
                seen.add((key, run.env, run.seed))
                runs.append(dataclasses.replace(run, method=f"true, {label}"))
    for run in full_tier_runs(args.full_tier):
        key = "zoo" if same_settings(run.env) else "fast"
        if (key, run.env, run.seed) not in seen:
            seen.add((key, run.env, run.seed))
            runs.append(dataclasses.replace(run, method=f"true, {SETTINGS[key]}"))
    plot([args.out], out_dir=args.curves or args.out, runs=runs, smooth=20)
    rows = []
    edges = [0.0, *args.windows]
    for run in runs:
        t, r = run.returns()
        row = {"settings": run.method, "env": run.env, "seed": run.seed, "timesteps_reached": int(t.max()) if len(t) else 0,
               "episodes": len(t)}  # fmt: skip
        for lo, hi in zip(edges[:-1], edges[1:]):
            sel = (t > lo) & (t <= hi)
            row[f"return_{int(lo):d}_{int(hi):d}"] = round(float(r[sel].mean()), 1) if sel.any() else ""
        episodes = run.episodes()
        row["wall_seconds_reached"] = round(max(float(e["t"]) for e in episodes), 1) if episodes else ""
        rows.append(row)
    found = {(r["settings"], r["env"], str(r["seed"])) for r in rows}
    rows += [r for r in read_rows(os.path.join(args.out, "validate.csv")) if (r["settings"], r["env"], r["seed"]) not in found]
    rows.sort(key=lambda r: (r["env"], r["settings"], str(r["seed"])))
    keys = sorted({k for r in rows for k in r}, key=lambda k: (not k.startswith(("settings", "env", "seed")), k))
    with open(os.path.join(args.out, "validate.csv"), "w", newline="") as f:
        w = csv.DictWriter(f, keys)
        w.writeheader()
        w.writerows(rows)
    for r in rows:
        print(r)
    summary = summarize_settings(rows, f"return_{int(edges[-2]):d}_{int(edges[-1]):d}")
    with open(os.path.join(args.out, "summary.md"), "w") as f:
        f.write("\n".join(summary) + "\n")
    print("\n".join(summary))


def full_tier_runs(folders: list[str]) -> list:
    """The true-reward runs below ``folders`` in the suite's layout (``logs/<env>/true/seed<K>/``)."""
    runs = []
    for folder in folders:
        for env_dir in sorted(glob.glob(os.path.join(folder, "logs", "*", "true"))):
            runs += [r for r in find_runs([env_dir]) if r.method == "true"]
    return runs


#: entry keys that are not PPO's settings: the budget and the preference loop (unused by a true-reward run)
NOT_PPO = ("n_timesteps", "callback", "vec_env_wrapper")


@functools.cache
def same_settings(env: str, fast: str = "ppo_fast.yml", zoo: str = "ppo.yml") -> bool:
    """Whether ``hyperparams/<fast>`` and ``hyperparams/<zoo>`` give ``env`` the same PPO settings."""
    import yaml

    entries = []
    for name in (fast, zoo):
        with open(os.path.join(HYPERPARAMS, name)) as f:
            entry = yaml.safe_load(f).get(env)
        entries.append(None if entry is None else {k: v for k, v in entry.items() if k not in NOT_PPO})
    return entries[0] is not None and entries[0] == entries[1]


def summarize_settings(rows: list[dict], column: str, seed: int = 0) -> list[str]:
    """Markdown lines comparing ``ppo_fast.yml`` with RL Zoo's settings per env on ``column`` (``return_<lo>_<hi>``),
    over the runs that reached 99% of ``hi`` (each env's last episode ends before the budget does): a run still going
    is left out, not compared on the part of the window it has."""
    end = float(column.rsplit("_", 1)[1])
    fast, zoo = f"true, {SETTINGS['fast']}", f"true, {SETTINGS['zoo']}"
    lines = [
        f"Mean true return over {column.replace('return_', '').replace('_', '-')} steps, per seed; IQM over seeds [95% "
        "bootstrap interval]; P(ppo_fast.yml > RL Zoo's) [95% interval].",
        "",
        "| env | ppo_fast.yml: seeds | RL Zoo's: seeds | ppo_fast.yml IQM | RL Zoo's IQM | P(fast > RL Zoo's) |",
        "|---|---|---|---|---|---|",
    ]
    for env in sorted({r["env"] for r in rows}):
        values = {}
        for settings in (fast, zoo):
            got = sorted((int(r["seed"]), float(r[column])) for r in rows
                         if r["env"] == env and r["settings"] == settings and r.get(column) not in (None, "")
                         and float(r["timesteps_reached"]) >= 0.99 * end)  # fmt: skip
            values[settings] = got
        if not values[fast] or not values[zoo]:
            continue
        x, y = (np.array([v for _, v in values[k]]) for k in (fast, zoo))
        cells = []
        for k in (fast, zoo):
            cells.append(", ".join(f"{s}: {v:,.0f}" for s, v in values[k]))
        for v in (x, y):
            # a fresh generator per interval, as in compare.py: an interval depends on its own runs alone
            low, high = stratified_bootstrap({"seeds": v}, lambda d: iqm(d["seeds"]), np.random.default_rng(seed))
            cells.append(f"{iqm(v):,.0f} [{low:,.0f}, {high:,.0f}]")
        low, high = stratified_bootstrap(
            {"x": x, "y": y}, lambda d: probability_of_improvement(d["x"], d["y"]), np.random.default_rng(seed)
        )
        cells.append(f"{probability_of_improvement(x, y):.2f} [{low:.2f}, {high:.2f}]")
        lines.append(f"| {env} | " + " | ".join(cells) + " |")
    return lines


def archive_target(root: str, run, relpath: str) -> str:
    """Where the live ``run`` is archived under ``root``: the folder that already holds its env and seed, else
    ``relpath`` (RL Zoo's ``ppo/<env>_<n>``) when no other run is archived there, else ``relpath_seed<K>``. RL Zoo
    numbers a log folder's runs afresh once its earlier runs are gone, so a new seed may get an archived seed's
    folder name; it must not be copied over that seed's files."""
    for old in find_runs([root]):
        if (old.env, old.seed) == (run.env, run.seed):
            return old.path
    target = os.path.join(root, relpath)
    return f"{target}_seed{run.seed}" if os.path.exists(target) else target


def archive_run(run_dir: str, target: str) -> None:
    """Copy a run's ``run_info.json`` and Monitor files to ``target`` (over an older copy: a run still going grows)."""
    for path in [os.path.join(run_dir, "run_info.json"), *sorted(glob.glob(os.path.join(run_dir, "*.monitor.csv")))]:
        if os.path.isfile(path):
            os.makedirs(target, exist_ok=True)
            shutil.copyfile(path, os.path.join(target, os.path.basename(path)))


def read_rows(path: str) -> list[dict[str, str]]:
    """The rows of an earlier ``validate.csv`` (none when there is none)."""
    if not os.path.isfile(path):
        return []
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


if __name__ == "__main__":
    main()
