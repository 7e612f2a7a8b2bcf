"""The benchmark suites behind every published number: the exact `sb3-sequel train` commands, run in parallel.

Tiers (the same script, sized for the machine):

- ``vae``: SEQUEL on seven envs at the paper's schedule for 10 sessions (2e5 steps, one seed), for
  ``benchmarks/vae_quality.py``.
- ``sequel``: the SEQUEL comparison: HalfCheetah-v5 and Walker2d-v5 × true / pref / SURF / SEQUEL / SEQUEL without
  synthesis (VAE fitted, gate closed) × 5 seeds, 3e5 steps, the paper's schedule, ``hyperparams/ppo_fast.yml``;
  runs in seed order, so an interrupted suite has whole seeds; ``benchmarks/compare.py`` reports it.
- ``agreement``: SEQUEL and SURF on HalfCheetah-v5 and Hopper-v5 with the ``sequel`` tier's commands, seeds 0-2,
  for the per-session synthesis / pseudo-label table of ``benchmarks/agreement.py`` (Walker2d-v5 comes from the
  ``sequel`` tier itself).
- ``first``: the README's first command (Hopper-v5, SEQUEL, ``hyperparams/ppo_fast.yml``, 3e5 steps) and true-reward
  PPO with the same settings, seeds 0-2; ``benchmarks/first_run.py`` checks the README's claims on them.

- ``quick``: Hopper-v5, Walker2d-v5, HalfCheetah-v5; methods true / pref / surf / sequel; 3 seeds; 1e5 steps;
  a feedback session every 10k steps with 40 queries (400 labels); reward ensemble 3 × 3×64 (see ``CPU_PROFILE``).
  Sized to finish on a 2-core machine within a working session.
- ``full``: the paper's budget on its locomotion tasks: Hopper, Walker2d, HalfCheetah, Swimmer, Reacher (v5) × true /
  pref / SURF / SEQUEL × 5 seeds, 1e6 steps, a session every 20k steps with 50 queries (1,000 labels; Reacher 500),
  ``hyperparams/ppo_fast.yml``; whole seeds first. Too long for one sitting: run it in chunks (a killed run resumes)
  or on a cluster (``--executor slurm``).
- ``screen``: the learning-quality screening: the full tier's pref command at 3e5 steps on the cells below 0.8 of the
  true reward (Walker2d, Swimmer, Reacher), once per variant of ``SCREEN_VARIANTS`` (``base``: today's defaults), seeds
  0-2; whole variants first; archived in ``benchmarks/results/screen/archive``.
- ``metaworld``: the paper's four Meta-World tasks with PPO (``hyperparams/ppo_fast.yml``'s entries) × true / pref /
  SURF / SEQUEL × 5 seeds, 1e6 steps; whole seeds first; archived in ``benchmarks/results/metaworld/archive``.
- ``ablation``: Hopper-v5, 3 seeds, quick-tier budget: SEQUEL with temporal cropping, SEQUEL with τ = 0.8 and
  0.95, δ = 0.05, and SURF with τ = 0.9 (against the quick tier's τ = 0.99 runs).
- ``socialnav``: the paper's Table I protocol on SocialNav-v0: PPO pre-trained on the default reward for 5e5 steps
  (one run), then 3 seeds × 1e5 steps of fine-tuning from it per method, with teachers that err like people
  (B-Pref ``mistake``, ``skip`` and ``noisy``), 25 queries every 10k steps (250 labels), 30% of them drawn
  uniformly, 20% of the answers held out for accuracy; the reference continues the pre-trained agent on the
  true reward.

Every preference method of one environment gets the same PPO settings (the YAML entry), query selection
(disagreement), feedback schedule and label budget. A run that finished is skipped when the suite is started
again, and one that was killed is continued from its last checkpoint (``train --resume``), so a suite can be
run in chunks; each run records its command, seed, package versions and wall time in
``<out>/status/<run>.json`` (with its CPU time, user + system, which parallel jobs do not inflate).

``--archive DIR`` (the full tier's default: ``benchmarks/results/full/archive``, committed) keeps what the reports
need of every finished run (``ARCHIVED``: its run info, Monitor files and session history, about 100 kB) under the
same paths as in ``<out>``, with its status record: a run found there is done, so the tier goes on from sitting to
sitting on any machine, and ``compare.py benchmarks/runs/full benchmarks/results/full/archive`` reports all of it.

    python benchmarks/suite.py --tier quick --jobs 2
    python benchmarks/analyze.py benchmarks/runs/quick --out benchmarks/results/quick
"""

from __future__ import annotations

import argparse
import concurrent.futures
import glob
import importlib.metadata
import json
import os
import platform
import shutil
import subprocess
import sys
import time
from collections.abc import Callable
from typing import Any

METHODS = ("true", "pref", "surf", "sequel")
TIERS = ("first", "quick", "vae", "sequel", "agreement", "full", "ablation", "socialnav", "screen", "metaworld")
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
MUJOCO = ("Hopper-v5", "Walker2d-v5", "HalfCheetah-v5")
#: envs of the ``vae`` tier (the SEQUEL issue's targets, then the others reported)
VAE_ENVS = ("HalfCheetah-v5", "Hopper-v5", "Walker2d-v5", "SocialNav-v0", "Swimmer-v5", "Reacher-v5", "MetaWorld-reach-v3")
#: envs of the ``full`` tier: the paper's locomotion tasks
FULL_ENVS = (*MUJOCO, "Swimmer-v5", "Reacher-v5")
#: envs of the ``screen`` tier: the full tier's cells below 0.8 of the true reward
SCREEN_ENVS = ("Walker2d-v5", "Swimmer-v5", "Reacher-v5")
#: the ``screen`` tier's variants: ``--pref`` settings added to the full tier's pref command (``base``: today's
#: defaults), in the order they run; each one is one remedy of the learning-quality screening
SCREEN_VARIANTS: dict[str, list[str]] = {
    "base": [],
    "scaling": ["reward_input_scaling:True"],
    "lag0": ["background_lag:0"],
    "norm": ["reward_normalization:True"],
    "budget": ["reward_target_accuracy:1.0", "max_reward_steps:400"],
}
#: envs of the ``metaworld`` tier: the paper's four Meta-World tasks (``sb3_sequel.zoo.METAWORLD_TASKS``)
METAWORLD_ENVS = ("MetaWorld-door-close-v3", "MetaWorld-drawer-close-v3", "MetaWorld-window-close-v3", "MetaWorld-reach-v3")
#: envs of the ``first`` tier: the README's first command, and the two locomotion tasks it was chosen against
FIRST_ENVS = ("InvertedPendulum-v5", "Hopper-v5", "HalfCheetah-v5")

#: Reward-model settings for a 2-core CPU, the same for every preference method: SURF's 3-layer ensemble at width 64
#: (3×256 costs ~0.5 s per step on one core, ~5× that with μ = 4), batch 64, at most 50 steps per session.
CPU_PROFILE = ["hidden_sizes:[64,64,64]", "reward_batch_size:64", "max_reward_steps:50", "vae_max_steps:100"]
QUICK_SCHEDULE = ["feedback_freq:10000", "queries_per_session:40"]
#: B-Pref teachers of the SocialNav table, the one closest to a careful person first (runs start in this order)
SOCIALNAV_TEACHERS = ("mistake", "skip", "noisy")
SOCIALNAV_SCHEDULE = ["feedback_freq:10000", "queries_per_session:25"]
#: placeholder for the pre-trained SocialNav agent that every fine-tuning run starts from (RL Zoo's --trained-agent)
PRETRAINED = "<pretrained SocialNav agent>"


def pretrained_agent(out: str) -> str:
    """The agent of the suite's finished pre-training run (the newest RL Zoo run folder that saved one)."""
    pattern = os.path.join(out, "logs", "SocialNav-v0", "pretrain", "seed0", "ppo", "SocialNav-v0_*", "SocialNav-v0.zip")
    found = sorted(glob.glob(pattern), key=lambda p: int(p.split("_")[-1].split(os.sep)[0]))
    return found[-1] if found else pattern.replace("SocialNav-v0_*", "SocialNav-v0_1")  # not there yet: the CLI says so


def tier_runs(tier: str, envs: list[str] | None = None) -> list[dict[str, Any]]:
    """The runs of a tier: env, method, seed, timesteps and extra CLI arguments (``envs``: the quick tier's envs)."""
    runs = []
    if tier == "quick":
        for env in envs or MUJOCO:
            for method in METHODS:
                for seed in range(3):
                    pref = [] if method == "true" else [*CPU_PROFILE, *QUICK_SCHEDULE]
                    extra = [] if method == "true" else ["--max-feedback", "400"]
                    runs.append(dict(env=env, method=method, seed=seed, n=100_000, pref=pref, extra=extra, tag=method))
    elif tier == "first":
        # the README's first command (hyperparams/ppo_fast.yml) against true-reward PPO with the same settings
        conf = ["--conf-file", os.path.join(ROOT, "hyperparams", "ppo_fast.yml")]
        for env in envs or FIRST_ENVS:
            for method in ("true", "sequel"):
                for seed in range(3):
                    n = 150_000 if env == "InvertedPendulum-v5" else 300_000  # the YAML's n_timesteps
                    runs.append(dict(env=env, method=method, seed=seed, n=n, pref=[], extra=conf, tag=method))
    elif tier == "sequel":
        # the SEQUEL issue's comparison: the paper's schedule (50 queries every 20k steps, 1,000 labels) on the fast
        # PPO settings (hyperparams/ppo_fast.yml, the same for every arm), 3e5 steps, 5 seeds; "sequel_nosynth" fits
        # the VAE like SEQUEL but never synthesizes (its gate never opens), so the effect of synthesis is its own row
        conf = ["--conf-file", os.path.join(ROOT, "hyperparams", "ppo_fast.yml")]
        schedule = ["feedback_freq:20000", "queries_per_session:50", "true_reward:auto"]
        nosynth = [*schedule, "vae_max_error:1e-9"]
        variants = {"true": ("true", []), "pref": ("pref", schedule), "surf": ("surf", schedule),
                    "sequel": ("sequel", schedule), "sequel_nosynth": ("sequel", nosynth)}  # fmt: skip
        for seed in range(5):
            for env in envs or ("HalfCheetah-v5", "Walker2d-v5"):
                for tag, (method, pref) in variants.items():
                    extra = conf if method == "true" else [*conf, "--max-feedback", "1000"]
                    runs.append(dict(env=env, method=method, seed=seed, n=300_000, pref=pref, extra=extra, tag=tag))
    elif tier == "agreement":
        # per-session synthesis and pseudo-label statistics (benchmarks/agreement.py) on the envs the sequel tier does
        # not run: SEQUEL and SURF with exactly the sequel tier's commands, seeds 0-2
        conf = ["--conf-file", os.path.join(ROOT, "hyperparams", "ppo_fast.yml"), "--max-feedback", "1000"]
        schedule = ["feedback_freq:20000", "queries_per_session:50", "true_reward:auto"]
        for seed in range(3):
            for env in envs or ("HalfCheetah-v5", "Hopper-v5"):
                for method in ("sequel", "surf"):
                    runs.append(dict(env=env, method=method, seed=seed, n=300_000, pref=schedule, extra=conf, tag=method))
    elif tier == "vae":
        # the segment VAE on real segments of a learning policy, at the paper's schedule (a session every 20k steps,
        # 50 queries): benchmarks/vae_quality.py reads its held-out error at sessions 1, 3 and 10
        for env in envs or VAE_ENVS:
            pref = ["eval_queries:100"]
            runs.append(dict(env=env, method="sequel", seed=0, n=200_000, pref=pref, extra=["--max-feedback", "500"],
                             tag="vae"))  # fmt: skip
    elif tier == "full":
        # the paper's budget: 1e6 steps, a session every 20k steps with 50 queries (1,000 labels for locomotion,
        # the YAML's 500 for Reacher), hyperparams/ppo_fast.yml for every arm, 5 seeds, whole seeds first; the label
        # agreement of synthesized and pseudo-labeled pairs is logged (true_reward: a diagnostic the learner never sees)
        conf = ["--conf-file", os.path.join(ROOT, "hyperparams", "ppo_fast.yml")]
        schedule = ["feedback_freq:20000", "queries_per_session:50", "true_reward:auto"]
        for seed in range(5):
            for env in envs or FULL_ENVS:
                budget = ["--max-feedback", "500" if env == "Reacher-v5" else "1000"]
                for method in METHODS:
                    pref, extra = ([], conf) if method == "true" else (schedule, [*conf, *budget])
                    runs.append(dict(env=env, method=method, seed=seed, n=1_000_000, pref=pref, extra=extra, tag=method))
    elif tier == "screen":
        # the learning-quality screening: the full tier's pref command at 3e5 steps (15 sessions) on the cells that
        # stay below 0.8 of the true reward, one run per variant (SCREEN_VARIANTS), seeds 0-2, paired on seeds
        conf = ["--conf-file", os.path.join(ROOT, "hyperparams", "ppo_fast.yml")]
        schedule = ["feedback_freq:20000", "queries_per_session:50", "true_reward:auto"]
        for variant, settings in SCREEN_VARIANTS.items():
            for seed in range(3):
                for env in envs or SCREEN_ENVS:
                    budget = ["--max-feedback", "500" if env == "Reacher-v5" else "1000"]
                    runs.append(dict(env=env, method="pref", seed=seed, n=300_000, pref=[*schedule, *settings],
                                     extra=[*conf, *budget], tag=f"pref_{variant}"))  # fmt: skip
    elif tier == "metaworld":
        # the paper's Meta-World tasks with PPO (hyperparams/ppo_fast.yml's entries), 1e6 steps, 5 seeds, whole seeds
        # first; the preference arms' schedule and budget are the YAML entry's (a session every 20k steps)
        conf = ["--conf-file", os.path.join(ROOT, "hyperparams", "ppo_fast.yml")]
        for seed in range(5):
            for env in envs or METAWORLD_ENVS:
                for method in METHODS:
                    pref = [] if method == "true" else ["true_reward:auto"]
                    runs.append(dict(env=env, method=method, seed=seed, n=1_000_000, pref=pref, extra=conf, tag=method))
    elif tier == "ablation":
        variants = {
            "sequel_crop": ("sequel", ["temporal_crop:True"]),
            "sequel_tau0.8": ("sequel", ["tau:0.8"]),
            "sequel_tau0.95": ("sequel", ["tau:0.95"]),
            "sequel_delta0.05": ("sequel", ["delta:0.05"]),
            "surf_tau0.9": ("surf", ["tau:0.9"]),
        }
        for tag, (method, pref) in variants.items():
            for seed in range(3):
                runs.append(
                    dict(
                        env="Hopper-v5",
                        method=method,
                        seed=seed,
                        n=100_000,
                        pref=[*CPU_PROFILE, *QUICK_SCHEDULE, *pref],
                        extra=["--max-feedback", "400"],
                        tag=tag,
                    )
                )
    elif tier == "socialnav":
        # the paper's human-study protocol with scripted teachers that err like people: a policy pre-trained on
        # the default reward (5e5 steps), then fine-tuned from preferences; 30% of each session's queries drawn
        # uniformly, 20% of the answers held out to measure accuracy against the teacher's own labels
        runs.append(dict(env="SocialNav-v0", method="true", seed=0, n=500_000, pref=[], extra=[], tag="pretrain"))
        start = ["-i", PRETRAINED]
        for teacher in SOCIALNAV_TEACHERS:
            for method in ("pref", "surf", "sequel"):
                for seed in range(3):
                    pref = [*CPU_PROFILE, *SOCIALNAV_SCHEDULE, "uniform_fraction:0.3", "holdout_fraction:0.2"]
                    extra = ["--teacher", teacher, "--max-feedback", "250", *start]
                    tag = f"{method}_{teacher}"
                    runs.append(dict(env="SocialNav-v0", method=method, seed=seed, n=100_000, pref=pref, extra=extra, tag=tag))
        for seed in range(3):
            runs.append(dict(env="SocialNav-v0", method="true", seed=seed, n=100_000, pref=[], extra=start, tag="true"))
    else:
        raise ValueError(f"tier must be one of {', '.join(TIERS)}, got {tier!r}")
    return runs


def run_name(run: dict[str, Any]) -> str:
    return f"{run['env']}__{run['tag']}__seed{run['seed']}"


def command(run: dict[str, Any], out: str) -> list[str]:
    folder = run_folder(run, out)
    cmd = [
        "sb3-sequel",
        "train",
        "--env",
        run["env"],
        "--method",
        run["method"],
        "--seed",
        str(run["seed"]),
        "-n",
        str(run["n"]),
        "-f",
        folder,
        "--no-progress",
        "--eval-freq",
        "-1",
        "--num-threads",
        "1",
        *(pretrained_agent(out) if arg == PRETRAINED else arg for arg in run["extra"]),
    ]
    if run["pref"]:
        cmd += ["--pref", *run["pref"]]
    return cmd


def versions() -> dict[str, str]:
    out = {"python": platform.python_version()}
    for pkg in ("sb3-sequel", "stable-baselines3", "rl-zoo3", "torch", "gymnasium", "mujoco", "numpy"):
        try:
            out[pkg] = importlib.metadata.version(pkg)
        except importlib.metadata.PackageNotFoundError:
            out[pkg] = "missing"
    return out


def run_folder(run: dict[str, Any], out: str) -> str:
    """The ``-f`` log folder of a run (RL Zoo makes ``<folder>/<algo>/<env>_1`` inside)."""
    return os.path.join(out, "logs", run["env"], run["tag"], f"seed{run['seed']}")


#: where a run directory's checkpoint is: the PreferenceCallback's, or the RunCheckpoint's of a true-reward run
CHECKPOINTS = (os.path.join("preference", "checkpoint"), "checkpoint")


def _manifest(run_dir: str) -> str | None:
    found = [os.path.join(run_dir, c, "manifest.json") for c in CHECKPOINTS]
    return next((path for path in found if os.path.isfile(path)), None)


def killed_run_dir(folder: str) -> str | None:
    """The RL Zoo run directory of a run that was killed after its first checkpoint (``train --resume`` continues
    it), else None. A run directory without a checkpoint, or whose agent was saved at the end, is not one."""
    for run_dir in sorted(glob.glob(os.path.join(folder, "*", "*_*"))):
        if _manifest(run_dir) is None:
            continue
        env_folder = os.path.basename(run_dir).rsplit("_", 1)[0]
        if not os.path.isfile(os.path.join(run_dir, env_folder + ".zip")):
            return run_dir
    return None


#: the full tier's archive (committed: a fresh clone reports and skips the runs of earlier sittings)
DEFAULT_ARCHIVE = os.path.join(os.path.dirname(os.path.abspath(__file__)), "results", "full", "archive")
#: the archive of each tier that keeps one by default (``--archive`` overrides it)
TIER_ARCHIVES = {
    "full": DEFAULT_ARCHIVE,
    "screen": os.path.join(os.path.dirname(os.path.abspath(__file__)), "results", "screen", "archive"),
    "metaworld": os.path.join(os.path.dirname(os.path.abspath(__file__)), "results", "metaworld", "archive"),
}


def checkpoint_timesteps(run_dir: str) -> int:
    """The timesteps a killed run's last checkpoint holds (where ``train --resume`` continues it)."""
    manifest = _manifest(run_dir)
    assert manifest is not None, f"{run_dir} holds no checkpoint"
    with open(manifest) as f:
        return int(json.load(f)["num_timesteps"])


def set_aside_unfinished(folder: str) -> str | None:
    """Move a run's folder that holds no finished run and nothing to resume out of the way (renamed, never deleted:
    it may hold answers); returns its new name."""
    if not os.path.isdir(folder) or killed_run_dir(folder) is not None:
        return None
    aside = f"{folder}.unfinished-{time.strftime('%Y%m%dT%H%M%S')}"
    os.rename(folder, aside)
    return aside


#: what the archive keeps of a finished run (paths inside its RL Zoo run directory): enough for compare.py, analyze.py
#: and plotting (returns by timestep, the sessions' history, the run's settings), not the agent or the answers
ARCHIVED = ("run_info.json", "*.monitor.csv", os.path.join("preference", "progress.json"))


def finished_run_dir(folder: str) -> str | None:
    """The RL Zoo run directory of a run's folder that holds the agent saved at its end, else None."""
    for run_dir in sorted(glob.glob(os.path.join(folder, "*", "*_*"))):
        env_folder = os.path.basename(run_dir).rsplit("_", 1)[0]
        if os.path.isfile(os.path.join(run_dir, env_folder + ".zip")):
            return run_dir
    return None


def archive_run(record: dict[str, Any], out: str, archive: str) -> str:
    """Copy what ``ARCHIVED`` names of a finished run (``record``: its status record) from ``out`` to ``archive``,
    under the same paths, with the record as ``finished.json`` beside them and in ``archive/status``; returns the
    archived run directory.

    :raises FileNotFoundError: when the run's folder holds no finished run
    """
    folder = run_folder(record, out)
    source = finished_run_dir(folder)
    if source is None:
        raise FileNotFoundError(f"{folder} holds no finished run (an RL Zoo run directory with its final agent)")
    target = os.path.join(run_folder(record, archive), os.path.relpath(source, folder))
    for pattern in ARCHIVED:
        for path in sorted(glob.glob(os.path.join(source, pattern))):
            dest = os.path.join(target, os.path.relpath(path, source))
            os.makedirs(os.path.dirname(dest), exist_ok=True)
            shutil.copyfile(path, dest)
    for path in (os.path.join(target, "finished.json"), os.path.join(archive, "status", run_name(record) + ".json")):
        os.makedirs(os.path.dirname(path), exist_ok=True)
        with open(path, "w") as f:
            json.dump(record, f, indent=2)
    return target


def execute(run: dict[str, Any], out: str, archive: str | None = None) -> dict[str, Any]:
    """Run one ``sb3-sequel train`` command to its end and record it; a run killed after a checkpoint is continued
    with ``train --resume``, one killed before any checkpoint is set aside and started again. A finished run is
    archived at once (``archive``: see :func:`archive_run`), its archived directory in the record's ``archived``."""
    status_path = os.path.join(out, "status", run_name(run) + ".json")
    cmd = command(run, out)
    folder = run_folder(run, out)
    resumed_from = killed_run_dir(folder)
    resumed_at = None if resumed_from is None else checkpoint_timesteps(resumed_from)
    if resumed_from is not None:
        cmd = ["sb3-sequel", "train", "--resume", resumed_from, "--no-progress", "--num-threads", "1"]
    else:
        set_aside_unfinished(folder)
    log_path = os.path.join(out, "stdout", run_name(run) + ".log")
    os.makedirs(os.path.dirname(log_path), exist_ok=True)
    start = time.time()
    with open(log_path, "a" if resumed_from else "w") as log:
        # the CLI of this interpreter's sb3-sequel (a job's PATH need not hold the console script)
        argv = [sys.executable, "-m", "sb3_sequel.cli", *cmd[1:]]
        proc = subprocess.Popen(argv, stdout=log, stderr=subprocess.STDOUT, env={**os.environ, "MUJOCO_GL": "osmesa"})
        # wait4 gives this run's own CPU time, which other jobs on the machine do not inflate as they do wall time
        _, status, usage = os.wait4(proc.pid, 0)
        proc.returncode = os.waitstatus_to_exitcode(status)
    record = {
        **run,
        "command": " ".join(command(run, out)),
        "returncode": proc.returncode,
        "wall_seconds": round(time.time() - start, 1),
        "cpu_seconds": round(usage.ru_utime + usage.ru_stime, 1),
        "started": time.strftime("%Y-%m-%dT%H:%M:%S", time.localtime(start)),
        "versions": versions(),
        "machine": {"processor": platform.processor() or platform.machine(), "cores": os.cpu_count()},
    }
    if resumed_from is not None:
        record["resumed"] = " ".join(cmd)  # wall and CPU time are this sitting's only: those of its last
        record["resumed_at"] = resumed_at  # n - resumed_at timesteps
    if proc.returncode == 0:
        os.makedirs(os.path.dirname(status_path), exist_ok=True)
        with open(status_path, "w") as f:
            json.dump(record, f, indent=2)
        if archive is not None:
            record["archived"] = archive_run(record, out, archive)
    return record


#: where the runs of a suite execute: here (``local``, ``--jobs`` at a time), on Slurm through submitit
#: (``slurm``), or in submitit's local executor (``submitit-local``: the same job function and result files as on
#: Slurm, in subprocesses of this machine; what the tests use)
EXECUTORS = ("local", "slurm", "submitit-local")


def dispatch(runs: list[dict[str, Any]], out: str, executor: str = "local", jobs: int = 1,
             slurm: dict[str, Any] | None = None, archive: str | None = None,
             on_done: Callable[[dict[str, Any]], None] | None = None) -> list[dict[str, Any]]:  # fmt: skip
    """Execute ``runs`` and return their records, in the order given; each finished run is archived as it finishes
    (``archive``), and ``on_done`` is called with each record as soon as its run ends (in the order they end).

    ``slurm``: submitit parameters for ``executor="slurm"`` (e.g. ``slurm_partition``, ``timeout_min``,
    ``cpus_per_task``); each run is one Slurm job of a job array, at most ``jobs`` running at once.
    """
    if executor not in EXECUTORS:
        raise ValueError(f"executor must be one of {list(EXECUTORS)}, got {executor!r}")
    report = on_done or (lambda record: None)
    if executor == "local":
        with concurrent.futures.ThreadPoolExecutor(jobs) as pool:
            futures = [pool.submit(execute, r, out, archive) for r in runs]
            for future in concurrent.futures.as_completed(futures):
                report(future.result())
            return [future.result() for future in futures]
    import cloudpickle
    import submitit

    if __name__ != "__main__":  # benchmarks/ is no package: the jobs get this module's code, not its name
        cloudpickle.register_pickle_by_value(sys.modules[__name__])
    folder = os.path.join(out, "submitit")
    if executor == "slurm":
        engine: Any = submitit.AutoExecutor(folder=folder, cluster="slurm")
        engine.update_parameters(name="sb3-sequel", slurm_array_parallelism=jobs, **(slurm or {}))
    else:
        engine = submitit.LocalExecutor(folder=folder)
        engine.update_parameters(timeout_min=int((slurm or {}).get("timeout_min", 24 * 60)))
    submitted = engine.map_array(execute, runs, [out] * len(runs), [archive] * len(runs))
    for run, job in zip(runs, submitted):
        print(f"submitted {run_name(run)} as job {job.job_id}", flush=True)
    for job in submitit.helpers.as_completed(submitted, poll_frequency=1):
        report(job.result())
    return [job.result() for job in submitted]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--tier", default="quick", choices=TIERS)
    parser.add_argument("--jobs", type=int, default=max(1, (os.cpu_count() or 2)), help="runs in parallel")
    parser.add_argument("--out", default=None, help="default: benchmarks/runs/<tier>")
    parser.add_argument("--only", nargs="*", default=None, help="only runs whose name contains one of these strings")
    parser.add_argument("--envs", nargs="+", default=None, help="quick and first tiers: these envs instead of the default")
    parser.add_argument("--dry-run", action="store_true", help="print the commands and stop")
    parser.add_argument("--archive", default=None,
                        help="keep what the reports need of each finished run here, and skip the runs found here "
                             "(default: benchmarks/results/<tier>/archive for the full, screen and metaworld tiers, "
                             "none for the others; "
                             "'none': no archive)")  # fmt: skip
    parser.add_argument("--executor", default="local", choices=EXECUTORS, help="where the runs execute (see EXECUTORS)")
    parser.add_argument("--slurm-partition", default=None, help="--executor slurm: the partition")
    parser.add_argument("--slurm-timeout-min", type=int, default=240, help="--executor slurm: minutes per run")
    parser.add_argument("--slurm-cpus", type=int, default=2, help="--executor slurm: CPUs per run")
    parser.add_argument("--slurm-mem-gb", type=int, default=8, help="--executor slurm: memory per run")
    args = parser.parse_args(argv)
    out = args.out or os.path.join(os.path.dirname(os.path.abspath(__file__)), "runs", args.tier)
    with_envs = ("quick", "first", "vae", "sequel", "agreement", "full", "screen", "metaworld")
    if args.envs and args.tier not in with_envs:
        parser.error(f"--envs applies to --tier {', '.join(with_envs)} only")
    runs = tier_runs(args.tier, args.envs)
    if args.only:
        runs = [r for r in runs if any(s in run_name(r) for s in args.only)]
    archive = args.archive
    if archive is None:
        archive = TIER_ARCHIVES.get(args.tier)
    archive = None if archive == "none" else archive
    done_in = [out] if archive is None else [out, archive]
    if archive is not None and not args.dry_run:  # runs that finished without being archived (a suite stopped early)
        for r in runs:
            status = os.path.join(out, "status", run_name(r) + ".json")
            if os.path.isfile(status) and not os.path.isfile(os.path.join(archive, "status", run_name(r) + ".json")):
                with open(status) as f:
                    print(f"archived {run_name(r)} as {archive_run(json.load(f), out, archive)}", flush=True)
    todo = [r for r in runs if not any(os.path.exists(os.path.join(d, "status", run_name(r) + ".json")) for d in done_in)]
    # the slowest runs first, so that the last ones to finish are short
    todo.sort(key=lambda r: (r["method"] == "true", -r["n"], r["seed"]))
    # whole seeds first: an interrupted suite still compares every arm on the same seeds
    if args.tier in ("sequel", "agreement", "full", "metaworld"):
        todo.sort(key=lambda r: r["seed"])
    # screening: whole variants first, seed by seed, so that an interrupted screen pairs every variant it ran
    if args.tier == "screen":
        variants = [f"pref_{v}" for v in SCREEN_VARIANTS]
        todo.sort(key=lambda r: (variants.index(r["tag"]), r["seed"]))
    # SocialNav: the mistake teacher's runs, then the reference, then the other teachers
    rank = {"mistake": 0, "true": 1, **{t: 2 + k for k, t in enumerate(SOCIALNAV_TEACHERS[1:])}}
    if args.tier == "socialnav":
        todo.sort(key=lambda r: (rank.get(r["tag"].split("_")[-1], 0), r["seed"]))
    print(
        f"{len(runs)} runs in tier {args.tier}, {len(runs) - len(todo)} already done, {len(todo)} to run with {args.jobs} jobs"
    )
    if args.dry_run:
        for r in todo:
            print(" ".join(command(r, out)))
        return 0
    failed = 0
    slurm = {"timeout_min": args.slurm_timeout_min, "cpus_per_task": args.slurm_cpus, "mem_gb": args.slurm_mem_gb}
    if args.slurm_partition:
        slurm["slurm_partition"] = args.slurm_partition
    # runs that others start from (the SocialNav pre-training) go first, alone
    first = [r for r in todo if r["tag"] == "pretrain"]
    for batch in (first, [r for r in todo if r["tag"] != "pretrain"]):
        if failed or not batch:
            continue
        records = dispatch(batch, out, args.executor, args.jobs, slurm, archive, on_done=print_done)
        failed += sum(record["returncode"] != 0 for record in records)
    return 1 if failed else 0


def print_done(record: dict[str, Any]) -> None:
    """The console line of a run that ended (printed as it ends, not when its batch does)."""
    ok = record["returncode"] == 0
    resumed = " (resumed)" if "resumed" in record else ""
    archived = f", archived as {record['archived']}" if "archived" in record else ""
    print(f"{'done' if ok else 'FAILED'} {run_name(record)}{resumed} in {record['wall_seconds']} s{archived}", flush=True)


if __name__ == "__main__":
    sys.exit(main())
