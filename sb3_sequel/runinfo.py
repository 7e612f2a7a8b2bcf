"""Reading (and, for a resumed run, continuing) the files of an RL Zoo run directory.

A run directory ``<log>/<algo>/<env>_<n>`` holds RL Zoo's ``<env>/args.yml`` and ``<env>/config.yml``, the agent
``<env>.zip``, the Monitor files ``<rank>.monitor.csv``, and sb3-sequel's ``run_info.json`` (env, algorithm, seed,
method) and ``preference/`` (:mod:`sb3_sequel.rundir`). :mod:`sb3_sequel.plotting` and the resume logic of
:mod:`sb3_sequel.zoo` read runs through this module; nothing here imports RL Zoo.
"""

from __future__ import annotations

import csv
import glob
import io
import json
import os
import time
import zipfile
from collections import OrderedDict
from typing import Any

import yaml

from sb3_sequel.entries import method_of, preference_settings
from sb3_sequel.utils import atomic_write_bytes
from sb3_sequel.version import __version__

RUN_INFO_FILE = "run_info.json"


class _RunFileLoader(yaml.SafeLoader):
    """Reads RL Zoo's ``config.yml``/``args.yml`` (dumped OrderedDicts and tuples) without running arbitrary tags."""


def _construct_ordered_dict(loader: yaml.SafeLoader, node: yaml.Node) -> OrderedDict:
    args = loader.construct_sequence(node, deep=True)  # type: ignore[arg-type]
    return OrderedDict(args[0] if args else [])


_RunFileLoader.add_constructor("tag:yaml.org,2002:python/object/apply:collections.OrderedDict", _construct_ordered_dict)
_RunFileLoader.add_constructor(
    "tag:yaml.org,2002:python/tuple",
    lambda loader, node: tuple(loader.construct_sequence(node, deep=True)),  # type: ignore[arg-type]
)


def load_run_file(path: str | os.PathLike) -> Any:
    """Load an RL Zoo ``config.yml`` or ``args.yml``."""
    with open(path) as f:
        return yaml.load(f, Loader=_RunFileLoader)  # noqa: S506 - a SafeLoader with two data-only constructors


def params_dir(run_dir: str | os.PathLike) -> str | None:
    """The folder of a run directory holding RL Zoo's ``args.yml`` and ``config.yml`` (``<run>/<env>``), or None."""
    run_dir = os.fspath(run_dir)
    for sub in sorted(os.listdir(run_dir)) if os.path.isdir(run_dir) else []:
        folder = os.path.join(run_dir, sub)
        if os.path.isfile(os.path.join(folder, "config.yml")) and os.path.isfile(os.path.join(folder, "args.yml")):
            return folder
    return None


def run_info(run_dir: str | os.PathLike) -> dict[str, Any] | None:
    """What a run was: env, algo, seed, method, ... from ``run_info.json``, else from RL Zoo's saved files."""
    run_dir = os.fspath(run_dir)
    path = os.path.join(run_dir, RUN_INFO_FILE)
    if os.path.isfile(path):
        with open(path) as f:
            return json.load(f)
    folder = params_dir(run_dir)
    if folder is None:
        return None
    loaded_args = load_run_file(os.path.join(folder, "args.yml"))
    return describe(load_run_file(os.path.join(folder, "config.yml")), loaded_args["env"], loaded_args["algo"],
                     loaded_args["seed"])  # fmt: skip


def describe(hyperparams: dict[str, Any], env: str, algo: str, seed: int | None) -> dict[str, Any]:
    settings = preference_settings(hyperparams) or {}
    teacher = settings.get("teacher", "oracle" if settings else None)
    return {
        "env": env,
        "algo": algo,
        "seed": seed,
        "method": method_of(hyperparams),
        "teacher": teacher if isinstance(teacher, (str, dict)) or teacher is None else type(teacher).__name__,
        "max_feedback": settings.get("max_feedback") if settings else None,
        "sb3_sequel": __version__,
    }


def agent_timesteps(path: str) -> int | None:
    """``num_timesteps`` of an SB3 agent zip, without loading the agent."""
    try:
        with zipfile.ZipFile(path) as archive:
            return int(json.loads(archive.read("data"))["num_timesteps"])
    except (OSError, KeyError, ValueError, zipfile.BadZipFile):
        return None


def continue_monitor_files(run_dir: str | os.PathLike, until: float, now: float | None = None) -> int:
    """Make a run's Monitor CSVs ready for the resumed run's Monitors to append to; returns the episodes kept.

    Episodes that ended after ``until`` (the checkpoint's wall time) are dropped: the resumed run plays those
    timesteps again. The kept rows' times ``t`` are shifted to count from ``now``, the new ``t_start`` of the header,
    so that they are negative and the new Monitors' (counted from their own start, just after ``now``) follow them:
    the file stays one run in time order, with every episode's absolute time ``t_start + t`` unchanged. A row cut by
    the kill (the file does not end with a newline) is dropped.
    """
    now = time.time() if now is None else now
    kept = 0
    for path in sorted(glob.glob(os.path.join(os.fspath(run_dir), "*.monitor.csv"))):
        with open(path, newline="") as f:
            text = f.read()
        lines = text.splitlines(keepends=True)
        if lines and not lines[-1].endswith("\n"):
            lines.pop()
        header: dict[str, Any] = {}
        if lines and lines[0].startswith("#"):
            header = json.loads(lines.pop(0)[1:])
        t_start = float(header.get("t_start", now))
        reader = csv.DictReader(lines)
        fields = list(reader.fieldnames or ("r", "l", "t"))
        rows = []
        for row in reader:
            try:
                t = float(row["t"])
            except (KeyError, TypeError, ValueError):
                continue
            if t_start + t <= until:
                rows.append({**row, "t": round(t_start + t - now, 6)})
        out = io.StringIO(newline="")
        out.write(f"#{json.dumps({**header, 't_start': now})}\n")
        writer = csv.DictWriter(out, fieldnames=fields)
        writer.writeheader()
        writer.writerows(rows)
        atomic_write_bytes(path, out.getvalue().encode())
        kept += len(rows)
    return kept
