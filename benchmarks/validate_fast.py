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
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import glob
import os
import shutil

from sb3_sequel.plotting import find_runs, plot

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
    args = parser.parse_args(argv)
    os.makedirs(args.out, exist_ok=True)
    runs, seen = [], set()
    for key, label in SETTINGS.items():
        live = os.path.join(args.folder, key)
        for run in find_runs([live]):
            archive_run(run.path, os.path.join(args.out, "archive", key, os.path.relpath(run.path, live)))
        for run in find_runs([os.path.join(args.out, "archive", key)]):
            if (key, run.env, run.seed) not in seen:
                seen.add((key, run.env, run.seed))
                runs.append(dataclasses.replace(run, method=f"true, {label}"))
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
        episodes = run._episodes()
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
