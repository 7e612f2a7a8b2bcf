"""Learning curves and reward-accuracy curves from run directories (the paper's Fig. 2 and Fig. 3 layout).

Everything is read from what runs write: the true return from the Monitor CSVs (Monitor sits below the wrapper, so
it reports the environment's reward), the reward accuracy from the callback's ``preference/progress.json``, and
env / method / seed from ``run_info.json`` or, for runs made without it, RL Zoo's ``config.yml`` and ``args.yml``
(see :func:`sb3_sequel.zoo.run_info`). Each figure has one panel per env and one line per method: the mean over
seeds and a band of one standard error.
"""

from __future__ import annotations

import csv
import glob
import json
import math
import os
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from sb3_sequel.runinfo import run_info

#: Line order, names and colours of the methods; other methods follow in matplotlib's colour cycle.
METHOD_STYLE: dict[str, tuple[str, str]] = {
    "sequel": ("SEQUEL", "tab:blue"),
    "surf": ("SURF", "tab:orange"),
    "pref": ("Pref (no augmentation)", "tab:green"),
    "reuse": ("Saved reward model", "tab:purple"),
    "true": ("True reward", "dimgray"),
}


def line_colors(keys: Sequence[str], several_algos: bool, palette: Sequence[str]) -> dict[str, str]:
    """One colour per line key, the same in every panel: a method's own (:data:`METHOD_STYLE`), and for any other key
    (a variant such as ``surf_tau0.9``) the next palette colour that no method of :data:`METHOD_STYLE` has; with
    several algorithms one palette colour per (method, algorithm)."""
    from matplotlib.colors import to_hex

    if several_algos:
        return {k: palette[i % len(palette)] for i, k in enumerate(keys)}
    reserved = {to_hex(color) for _, color in METHOD_STYLE.values()}
    free = [c for c in palette if to_hex(c) not in reserved] or list(palette)
    others = iter(range(len(keys)))
    return {k: METHOD_STYLE[k][1] if k in METHOD_STYLE else free[next(others) % len(free)] for k in keys}


@dataclass
class Run:
    """One training run: where it is, what it was, and its curves."""

    path: str
    env: str
    algo: str
    method: str
    seed: int | None
    info: dict[str, Any] = field(default_factory=dict)

    def episodes(self) -> list[dict[str, str]]:
        """The Monitor rows of every ``*.monitor.csv`` of the run, in the order they ended; each row's
        ``"monitor_file"`` is the index of its file (one per env of the VecEnv) in name order, and
        ``"monitor_files"`` the number of files (envs), those without a finished episode yet included.

        The order is the wall time each episode ended, ``t_start + t`` (every file counts ``t`` from its own
        ``t_start``, tens of milliseconds apart: relative ``t`` alone put a later file's episodes before an earlier
        file's that ended with them or before), then the file. A resumed run's files keep every episode's wall time
        (:func:`~sb3_sequel.runinfo.continue_monitor_files`). A row a kill cut short (no length or time) is left out.
        """
        rows: list[dict[str, str]] = []
        keys: list[tuple[float, int]] = []
        paths = sorted(glob.glob(os.path.join(self.path, "*.monitor.csv")))
        for k, path in enumerate(paths):
            with open(path) as f:
                first = f.readline()
                t_start = _header_start(first) if first.startswith("#") else 0.0
                if not first.startswith("#"):  # Monitor's JSON header line; without it, the CSV header is first
                    f.seek(0)
                for row in csv.DictReader(f):
                    try:
                        float(row["r"]), float(row["l"])
                        ended = t_start + float(row["t"])
                    except (KeyError, TypeError, ValueError):
                        continue
                    keys.append((ended, k))
                    rows.append({**row, "monitor_file": str(k), "monitor_files": str(len(paths))})
        order = sorted(range(len(rows)), key=keys.__getitem__)
        return [rows[i] for i in order]

    def returns(self, smooth: int = 1) -> tuple[np.ndarray, np.ndarray]:
        """(timesteps at each episode end (:func:`episode_ends`), true episode return averaged over the last
        ``smooth`` episodes)."""
        rows = self.episodes()
        if not rows:
            return np.zeros(0), np.zeros(0)
        return episode_ends(rows), moving_average(np.array([float(r["r"]) for r in rows]), smooth)

    def successes(self) -> tuple[np.ndarray, np.ndarray] | None:
        """(timesteps at each episode end, 1.0 where the episode's last step succeeded), or None when the Monitor
        did not record ``success`` (Meta-World) or ``is_success`` (Gymnasium-Robotics, SocialNav)."""
        rows = self.episodes()
        flags = success_flags(rows)
        return None if flags is None else (episode_ends(rows), flags)

    def progress(self) -> dict[str, Any] | None:
        path = os.path.join(self.path, "preference", "progress.json")
        if not os.path.isfile(path):
            return None
        with open(path) as f:
            return json.load(f)

    def accuracy(self, key: str = "eval_accuracy") -> tuple[np.ndarray, np.ndarray]:
        """(timesteps of each feedback session, reward accuracy measured at its start on fresh oracle queries);
        ``key="holdout_accuracy"``: the accuracy on the held-out answers after the session's training."""
        progress = self.progress() or {}
        points = [(h["timesteps"], h[key]) for h in progress.get("history", []) if key in h]
        if not points:
            return np.zeros(0), np.zeros(0)
        table = np.asarray(points, dtype=np.float64)
        return table[:, 0], table[:, 1]

    def labels_used(self) -> int | None:
        progress = self.progress()
        return None if progress is None else int(progress.get("labels_used", 0))


def episode_ends(rows: Sequence[dict[str, str]]) -> np.ndarray:
    """The run's timestep at the end of each episode of :meth:`Run.episodes` (in their order).

    With one Monitor file, the sum of the episode lengths so far. With a VecEnv's n envs (one file each, stepped
    together), n × the steps the episode's own env had taken by then: every env has taken as many, so this is the
    agent's step count at that moment, where the sum of the finished episodes' lengths would lag it by the steps of
    the episodes still running in the other envs (2.6-4.3k steps on Hopper with 8 envs). n is the rows'
    ``"monitor_files"`` (envs that have not finished an episode yet count too), else the files seen in the rows;
    rows without ``"monitor_file"`` count as one env's.
    """
    lengths = np.array([float(r["l"]) for r in rows])
    files = np.array([int(r.get("monitor_file", 0)) for r in rows])
    n = max([len(set(files.tolist()))] + [int(r["monitor_files"]) for r in rows[:1] if "monitor_files" in r])
    if n <= 1:
        return np.cumsum(lengths)
    out = np.empty(len(rows))
    for k in set(files.tolist()):
        own = files == k
        out[own] = n * np.cumsum(lengths[own])
    # a resumed run's Monitor files lack the episodes the kill cut short, each env's its own: the clock never goes back
    return np.maximum.accumulate(out)


def success_flags(rows: Sequence[dict[str, str]]) -> np.ndarray | None:
    """1.0 where the episode of each of :meth:`Run.episodes`' rows succeeded at its last step, or None when the
    Monitor did not record ``success`` (Meta-World) or ``is_success`` (Gymnasium-Robotics, SocialNav)."""
    key = next((k for k in ("success", "is_success") if rows and k in rows[0]), None)
    if key is None:
        return None
    return np.array([r[key].strip().lower() in ("1", "1.0", "true") for r in rows], dtype=np.float64)


def _header_start(line: str) -> float:
    """``t_start`` of a Monitor file's ``#{...}`` header line (0 when it has none)."""
    try:
        return float(json.loads(line[1:]).get("t_start", 0.0))
    except (ValueError, TypeError, AttributeError):
        return 0.0


def last_episodes(steps: np.ndarray, last: int) -> slice:
    """The last ``last`` episodes of a run whose episodes ended at ``steps`` (non-decreasing, :func:`episode_ends`),
    and every earlier one that ended on the same step as the first of them: episodes of several envs that end
    together have no order among them, so none of them is cut off by a tie-break (HalfCheetah's 8 envs end every
    1,000 steps together; its last 20 episodes are its last 24)."""
    if len(steps) == 0:
        return slice(0, 0)
    first = steps[-min(last, len(steps))]
    return slice(int(np.searchsorted(steps, first, side="left")), len(steps))


def summarize(run_dir: str | os.PathLike, last: int = 20) -> dict[str, Any]:
    """What a person wants to know about a finished run, from its files.

    :param last: episodes averaged for the final return, and the window of the best running mean
    :return: ``episodes``, ``final_return`` (mean true return of the last ``last`` episodes, with those that ended on
        the step of the first of them: :func:`last_episodes`; ``final_episodes`` says how many), ``best_return`` (the
        highest mean over ``last`` consecutive episodes), ``final_success`` (where the Monitor records success),
        ``labels_used``, ``max_feedback``, ``final_accuracy`` (the accuracy on fresh oracle queries of the last session
        that had pairs of different returns), ``accuracy_session`` (that session, from 1) and ``sessions``; None where
        the run has no such record
    """
    info = run_info(run_dir) or {}
    run = Run(os.fspath(run_dir), str(info.get("env")), str(info.get("algo")), str(info.get("method")), info.get("seed"), info)
    rows = run.episodes()
    returns = np.array([float(r["r"]) for r in rows])
    final = last_episodes(episode_ends(rows) if rows else np.zeros(0), last)
    out: dict[str, Any] = {"episodes": len(rows), "final_episodes": len(returns[final]), "final_return": None,
                           "best_return": None, "final_success": None}  # fmt: skip
    if len(returns):
        window = min(last, len(returns))
        out["final_return"] = float(returns[final].mean())
        out["best_return"] = float(np.convolve(returns, np.ones(window) / window, mode="valid").max())
    successes = success_flags(rows)  # the rows read above: each Monitor file read once
    if successes is not None and len(successes):
        out["final_success"] = float(successes[final].mean())
    progress = run.progress() or {}
    # NaN or absent: no model yet (session 1), or every fresh pair was a tie (e.g. a solved task)
    measured = [(k, float(h["eval_accuracy"])) for k, h in numbered_sessions(progress.get("history", []))
                if isinstance(h.get("eval_accuracy"), (int, float)) and math.isfinite(h["eval_accuracy"])]  # fmt: skip
    out["labels_used"] = progress.get("labels_used")
    out["max_feedback"] = progress.get("max_feedback")
    out["sessions"] = progress.get("sessions")
    out["final_accuracy"] = measured[-1][1] if measured else None
    out["accuracy_session"] = measured[-1][0] if measured else None
    return out


def numbered_sessions(history: list[dict[str, Any]]) -> list[tuple[int, dict[str, Any]]]:
    """(session number, statistics) of each session in a ``progress.json`` history: the number it logged
    (``sessions``; a resumed run's history lacks a session killed before its statistics were written), else its
    place (histories written before sessions logged their number)."""
    return [(int(h.get("sessions", k)), h) for k, h in enumerate(history, start=1)]


def moving_average(values: np.ndarray, window: int) -> np.ndarray:
    """Mean of the last ``window`` values at each index (fewer at the start)."""
    if window <= 1 or len(values) == 0:
        return np.asarray(values, dtype=np.float64)
    sums = np.cumsum(np.concatenate([[0.0], values]))
    idx = np.arange(1, len(values) + 1)
    start = np.maximum(idx - window, 0)
    return (sums[idx] - sums[start]) / (idx - start)


def find_runs(folders: Iterable[str | os.PathLike]) -> list[Run]:
    """All run directories below ``folders`` (a run: ``run_info.json``, or RL Zoo's ``<env>/config.yml`` + ``args.yml``)."""
    runs = []
    for folder in folders:
        for root, dirs, _ in os.walk(os.fspath(folder)):
            info = run_info(root)
            if info is None:
                continue
            dirs[:] = []  # nothing below a run is another run
            runs.append(Run(root, str(info["env"]), str(info["algo"]), str(info["method"]), info.get("seed"), info))
    return sorted(runs, key=lambda r: (r.env, r.method, r.algo, str(r.seed), r.path))


def aggregate(curves: Sequence[tuple[np.ndarray, np.ndarray]], grid: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mean, standard error and count over curves at each grid point, each curve interpolated inside its own range."""
    if not curves:
        nan = np.full(len(grid), np.nan)
        return nan, nan, np.zeros(len(grid), dtype=int)
    values = np.full((len(curves), len(grid)), np.nan)
    for i, (x, y) in enumerate(curves):
        if len(x):
            values[i] = np.interp(grid, x, y, left=np.nan, right=np.nan)
    count = np.sum(~np.isnan(values), axis=0)
    with np.errstate(invalid="ignore", divide="ignore"):
        safe = np.where(np.isnan(values), 0.0, values)
        mean = np.where(count > 0, safe.sum(axis=0) / np.maximum(count, 1), np.nan)
        dev = np.where(np.isnan(values), 0.0, values - mean) ** 2
        std = np.sqrt(dev.sum(axis=0) / np.maximum(count - 1, 1))
    se = np.where(count > 1, std / np.sqrt(np.maximum(count, 1)), 0.0)
    return mean, np.where(count > 0, se, np.nan), count


def seed_mean(curves: Sequence[tuple[np.ndarray, np.ndarray]], grid: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(timesteps, mean, standard error) of ``curves`` at the points of ``grid`` that every curve covers. The seeds of
    a group end at different steps (their last episodes end where they end); a mean over the seeds that are left
    would jump to the longest run's value at the end, so the line stops where its shortest run does."""
    mean, se, count = aggregate(curves, grid)
    every = count == len(curves)
    return grid[every], mean[every], se[every]


def _line_key(run: Run, several_algos: bool) -> str:
    return f"{run.method}:{run.algo}" if several_algos else run.method


def _line_label(key: str) -> str:
    method, _, algo = key.partition(":")
    base, _, variant = method.partition("_")  # a variant of a method: "surf_tau0.9" -> "SURF (tau0.9)"
    if method not in METHOD_STYLE and base in METHOD_STYLE and variant:
        label = f"{METHOD_STYLE[base][0]} ({variant})"
    else:
        label = METHOD_STYLE.get(method, (method, ""))[0]
    return f"{label} ({algo.upper()})" if algo else label


def _order(keys: Iterable[str]) -> list[str]:
    known = list(METHOD_STYLE)
    return sorted(set(keys), key=lambda k: (known.index(k.split(":")[0]) if k.split(":")[0] in known else len(known), k))


def _figure(n_panels: int, panel_size: tuple[float, float], max_cols: int, dpi: int) -> tuple[Any, list[Any]]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cols = max(1, min(n_panels, max_cols))
    rows = max(1, math.ceil(n_panels / cols))
    fig, axes = plt.subplots(
        rows, cols, figsize=(cols * panel_size[0], rows * panel_size[1]), dpi=dpi, layout="constrained", squeeze=False
    )
    flat = list(axes.ravel())
    for ax in flat[n_panels:]:
        ax.set_visible(False)
    return fig, flat[:n_panels]


def _plot_panels(
    runs: list[Run],
    out_path: str,
    curve: str,
    ylabel: str,
    smooth: int,
    points: int,
    panel_size: tuple[float, float],
    max_cols: int,
    dpi: int,
) -> str | None:
    several_algos = len({r.algo for r in runs}) > 1
    data: dict[str, dict[str, list[tuple[np.ndarray, np.ndarray]]]] = {}
    queries: dict[str, int] = {}
    for run in runs:
        xy = run.returns(smooth) if curve == "returns" else run.accuracy(curve)
        if len(xy[0]) == 0:
            continue
        data.setdefault(run.env, {}).setdefault(_line_key(run, several_algos), []).append(xy)
        used = run.labels_used()
        if used is not None:
            queries[run.env] = max(queries.get(run.env, 0), used)
    if not data:
        return None
    import matplotlib.pyplot as plt
    from matplotlib.ticker import EngFormatter

    envs = sorted(data)
    fig, axes = _figure(len(envs), panel_size, max_cols, dpi)
    palette = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    all_keys = _order(k for lines in data.values() for k in lines)
    colors = line_colors(all_keys, several_algos, palette)
    handles: dict[str, Any] = {}
    for ax, env in zip(axes, envs, strict=True):
        end = max(float(x[-1]) for lines in data[env].values() for x, _ in lines)
        grid = np.linspace(0.0, end, points)
        for key in _order(data[env]):
            color = colors[key]
            x, mean, se = seed_mean(data[env][key], grid)
            marker = "o" if curve != "returns" and len(x) < 2 else None
            (line,) = ax.plot(
                x,
                mean,
                color=color,
                marker=marker,
                label=_line_label(key),
                linestyle="--" if key.startswith("true") else "-",
            )
            ax.fill_between(x, mean - se, mean + se, color=color, alpha=0.2, linewidth=0)
            handles.setdefault(key, line)
        title = f"{env} ({queries[env]} queries)" if env in queries else env
        ax.set_title(title, fontsize=10)
        ax.set_xlabel("timesteps")
        ax.set_ylabel(ylabel)
        ax.xaxis.set_major_formatter(EngFormatter(sep=""))  # 500, 20k, 1M
        ax.grid(alpha=0.3)
    keys = _order(handles)
    fig.legend(
        [handles[k] for k in keys],
        [_line_label(k) for k in keys],
        loc="outside lower center",
        ncol=min(len(keys), 2 * min(len(envs), max_cols), 5),  # labels must fit the figure's width
        frameon=False,
        fontsize=9,
    )
    os.makedirs(os.path.dirname(os.path.abspath(out_path)), exist_ok=True)
    fig.savefig(out_path, dpi=dpi)
    plt.close(fig)
    return out_path


def plot(
    folders: Sequence[str | os.PathLike],
    out_dir: str | os.PathLike | None = None,
    smooth: int = 10,
    points: int = 200,
    panel_size: tuple[float, float] = (4.0, 3.0),
    max_cols: int = 5,
    dpi: int = 100,
    envs: Sequence[str] | None = None,
    methods: Sequence[str] | None = None,
    runs: Sequence[Run] | None = None,
) -> dict[str, str]:
    """Write ``learning_curves.png`` (true return), ``reward_accuracy.png`` and, for runs that held answers out,
    ``holdout_accuracy.png`` for the runs below ``folders``.

    Each image is ``min(n_envs, max_cols) * panel_size[0]`` by ``rows * panel_size[1]`` inches at ``dpi``.

    :param folders: log folders to search for runs
    :param out_dir: where the images go (default: the first folder)
    :param smooth: the return curve is averaged over this many episodes
    :param points: timesteps at which curves of different seeds are interpolated and averaged
    :param panel_size: (width, height) of one panel in inches
    :param max_cols: panels per row
    :param dpi: pixels per inch
    :param envs: only these envs (default: all)
    :param methods: only these methods (default: all)
    :param runs: plot these runs instead of searching ``folders`` (e.g. runs whose ``method`` was renamed to an
        ablation variant: every distinct ``method`` gets its own line)
    :return: ``{"learning_curves": path, "reward_accuracy": path, "holdout_accuracy": path}`` for the images
        written (no accuracy image when no run measured that accuracy)
    :raises ValueError: when no run is found
    """
    runs = list(runs) if runs is not None else find_runs(folders)
    runs = [r for r in runs if (envs is None or r.env in envs) and (methods is None or r.method in methods)]
    if not runs:
        raise ValueError(
            f"no runs found below {', '.join(str(f) for f in folders)} (a run holds run_info.json or RL Zoo's config.yml)"
        )
    out = os.fspath(out_dir if out_dir is not None else folders[0])
    written = {}
    common = dict(smooth=smooth, points=points, panel_size=panel_size, max_cols=max_cols, dpi=dpi)
    path = _plot_panels(runs, os.path.join(out, "learning_curves.png"), "returns", "true return", **common)  # type: ignore[arg-type]
    if path:
        written["learning_curves"] = path
    path = _plot_panels(runs, os.path.join(out, "reward_accuracy.png"), "eval_accuracy", "reward accuracy", **common)  # type: ignore[arg-type]
    if path:
        written["reward_accuracy"] = path
    path = _plot_panels(
        runs,
        os.path.join(out, "holdout_accuracy.png"),
        "holdout_accuracy",
        "held-out accuracy",
        **common,  # type: ignore[arg-type]
    )
    if path:
        written["holdout_accuracy"] = path
    return written
