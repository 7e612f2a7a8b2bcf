"""The ``sb3-sequel`` command line: ``train`` (RL Zoo underneath; ``--resume`` continues a killed run), ``plot``,
``label`` (the browser labeling page), ``latent`` (the VAE latent-space figure), ``reward-fit`` (a reward model from a
saved dataset) and ``dataset`` (inspect, merge, split, export); more subcommands plug in here.

A subcommand is a function registered with :func:`command`::

    def _label_arguments(parser: argparse.ArgumentParser) -> None:
        parser.add_argument("run_dir")

    @command("label", help="label queries of a run in the browser", arguments=_label_arguments)
    def label(args: argparse.Namespace) -> int:
        ...
        return 0

Put it in this module, or in a module of its own listed in :data:`COMMAND_MODULES`. Keep heavy imports inside
the functions so that ``sb3-sequel --help`` stays fast: a subcommand's ``arguments`` function runs only when that
subcommand is on the command line, so it may import its module. Raise :class:`CLIError` for a user's mistake: it is
printed as one line, without a traceback. Arguments after a lone ``--`` reach the command as
``args.passthrough`` (``train`` hands them to ``rl_zoo3.train``).
"""

from __future__ import annotations

import argparse
import ast
import contextlib
import difflib
import importlib
import importlib.util
import os
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from sb3_sequel.augment import registry
from sb3_sequel.version import __version__

#: ``--method`` → the callback's ``augmentation`` (``true``: no wrapper and no PreferenceCallback, the true-reward
#: reference, checkpointed by a :class:`~sb3_sequel.RunCheckpoint`);
#: derived from the augmentation registry (:mod:`sb3_sequel.augment.registry`), so a registered one is a method too.
METHODS = registry.METHODS
#: The B-Pref teachers (:data:`sb3_sequel.teachers.scripted.PRESETS`), listed here to keep ``--help`` light.
TEACHERS = ("oracle", "mistake", "noisy", "skip", "myopic", "equal")
#: Modules that register more subcommands when imported.
COMMAND_MODULES: tuple[str, ...] = ()
#: ``train`` options that say what a run is, with their defaults; ``--resume`` reads them from the run instead.
RUN_SETTINGS: dict[str, Any] = {
    "env": None, "method": "sequel", "algo": "ppo", "seed": 0, "n_timesteps": None, "max_feedback": None, "teacher": None,
    "log_folder": "logs", "conf_file": None, "pref": None, "hyperparams": None, "eval_freq": None,
    "trained_agent": None, "gym_packages": (), "tensorboard_log": "", "track": False, "vec_env": "dummy",
    "n_eval_envs": None, "checkpoint_freq": None,
}  # fmt: skip


#: What a subcommand runs: parsed arguments in, exit status out (None: 0).
Runner = Callable[[argparse.Namespace], "int | None"]


class CLIError(Exception):
    """A user's mistake on the command line, printed as ``sb3-sequel: error: <message>``."""


@dataclass(frozen=True)
class Command:
    """A subcommand: its name, one line of help, a function adding its arguments and the function running it."""

    name: str
    help: str
    arguments: Callable[[argparse.ArgumentParser], None]
    run: Runner


COMMANDS: dict[str, Command] = {}


def command(name: str, help: str, arguments: Callable[[argparse.ArgumentParser], None]) -> Callable[[Runner], Runner]:
    """Register the decorated function as the subcommand ``name``; ``arguments`` adds its options to its parser."""

    def decorator(run: Runner) -> Runner:
        if name in COMMANDS:
            raise ValueError(f"the subcommand {name!r} is registered twice")
        COMMANDS[name] = Command(name, help, arguments, run)
        return run

    return decorator


# -------------------------------------------------------------------------------------------------- helpers
def parse_pairs(items: Sequence[str] | None, option: str) -> dict[str, Any]:
    """``["tau:0.95", "hidden_sizes:[32, 32]", "teacher:noisy"]`` → a dict; values are Python literals or strings."""
    out: dict[str, Any] = {}
    for item in items or ():
        key, sep, text = item.partition(":")
        if not sep or not key:
            raise CLIError(f"{option} expects KEY:VALUE items, got {item!r}")
        try:
            out[key] = ast.literal_eval(text)
        except (ValueError, SyntaxError):
            out[key] = text
    return out


def our_conf_file(algo: str) -> str | None:
    """sb3-sequel's ``hyperparams/<algo>.yml`` (inside the package, or at the root of a source checkout), or None."""
    package = Path(__file__).resolve().parent
    for folder in (package / "hyperparams", package.parent / "hyperparams"):
        path = folder / f"{algo}.yml"
        if path.is_file():
            return str(path)
    return None


def check_algo(algo: str) -> None:
    """Refuse an ``--algo`` RL Zoo does not know, naming the closest one and the known ones."""
    from rl_zoo3.utils import ALGOS

    if algo not in ALGOS:
        close = difflib.get_close_matches(algo, list(ALGOS), n=1)
        hint = f" (did you mean {close[0]!r}?)" if close else ""
        raise CLIError(f"unknown algorithm --algo {algo!r}{hint}; RL Zoo knows {', '.join(sorted(ALGOS))}")


#: entry keys RL Zoo takes for itself, not passed to the algorithm's constructor
ZOO_ENTRY_KEYS = ("n_timesteps", "n_envs", "normalize", "normalize_kwargs", "env_wrapper", "vec_env_wrapper", "callback",
                  "frame_stack", "monitor_kwargs", "env_kwargs", "noise_type", "noise_std", "policy")  # fmt: skip


def check_algo_setting(algo: str, key: str) -> None:
    """Refuse a ``--hyperparams`` key that neither RL Zoo nor the algorithm takes (RL Zoo would stop with the
    algorithm's raw TypeError after its slow start), naming the closest one."""
    import inspect

    from rl_zoo3.utils import ALGOS

    if algo not in ALGOS or key in ZOO_ENTRY_KEYS:
        return
    cls = ALGOS[algo]
    parameters = inspect.signature(cls.__init__).parameters
    if key in parameters or any(p.kind is inspect.Parameter.VAR_KEYWORD for p in parameters.values()):
        return
    names = [n for n in parameters if n not in ("self", "env")] + list(ZOO_ENTRY_KEYS)
    close = difflib.get_close_matches(key, names, n=1)
    hint = f" (did you mean {close[0]!r}?)" if close else ""
    raise CLIError(f"--hyperparams {key}: {cls.__name__} has no such setting{hint}")


def default_conf_file(algo: str) -> str:
    """sb3-sequel's ``hyperparams/<algo>.yml``; a CLIError when it ships none for ``algo``."""
    path = our_conf_file(algo)
    if path is None:
        raise CLIError(f"sb3-sequel ships no hyperparameters for --algo {algo}; give a YAML file with --conf-file")
    return path


def _resolve_entry(args: argparse.Namespace) -> tuple[str, dict[str, Any]]:
    """The conf file to hand to ``rl_zoo3.train`` and the env's entry, from ``--conf-file`` or :mod:`sb3_sequel.hyperparams`.

    Without ``--conf-file``, an env that our YAML does not list gets RL Zoo's tuned entry (or SB3's defaults) with our
    preference settings, written to ``<log folder>/hyperparams/<algo>-<env>.yml``. Prints where the entry came from.
    """
    import yaml

    from sb3_sequel import hyperparams

    if args.conf_file is not None:
        entry, key = _load_entry(args.conf_file, args.env)
        print(f"sb3-sequel: hyperparameters: {args.conf_file} [{key}]")
        return args.conf_file, entry
    ours = our_conf_file(args.algo)
    try:
        source = hyperparams.find(args.env, args.algo, ours)
    except (OSError, ValueError, yaml.YAMLError) as exc:
        raise CLIError(f"cannot read the hyperparameters for --algo {args.algo}: {exc}") from None
    if source is None:
        raise CLIError(
            f"neither sb3-sequel nor RL Zoo has hyperparameters for --algo {args.algo}; give a YAML file with --conf-file"
        )
    print(f"sb3-sequel: {source.describe(args.env)}")
    if source.kind == "sb3-sequel":
        return source.file, source.entry
    block = hyperparams.read_yaml(ours or default_conf_file("ppo")).get(hyperparams.PREFERENCE_BLOCK) or {}
    entry = hyperparams.add_preference(source.entry, dict(block), args.env, args.algo)
    name = f"{args.algo}-{args.env.replace('/', '_').replace(os.sep, '_')}.yml"
    return hyperparams.write_entry(os.path.join(args.log_folder, "hyperparams", name), args.env, entry, source), entry


def _load_entry(conf_file: str, env_id: str) -> tuple[dict[str, Any], str]:
    """The entry of ``env_id`` in ``conf_file``, else its ``default`` entry (as RL Zoo's), and the key used."""
    import yaml

    try:
        with open(conf_file) as f:
            entries = yaml.safe_load(f)
    except OSError as exc:
        raise CLIError(f"cannot read --conf-file {conf_file}: {exc}") from None
    except yaml.YAMLError as exc:
        raise CLIError(f"{conf_file} is not valid YAML: {exc}") from None
    if not isinstance(entries, dict):
        raise CLIError(f"{conf_file} must map env ids to settings")
    if env_id in entries:
        return dict(entries[env_id]), env_id
    if "default" in entries:
        return dict(entries["default"]), "default"
    envs = sorted(k for k in entries if not str(k).startswith("x-"))
    close = difflib.get_close_matches(env_id, envs, n=1)
    hint = f" (did you mean {close[0]}?)" if close else ""
    raise CLIError(f"{conf_file} has no entry for {env_id}{hint}; it has: {', '.join(envs)}")


def _gym_packages(env_id: str, extra: Sequence[str] = ()) -> list[str]:
    """Modules ``rl_zoo3.train`` must import for ``env_id`` to exist (checked here, so a typo fails fast).

    :param extra: modules the user named with ``--gym-packages`` (imported here first, as RL Zoo will)
    """
    import gymnasium as gym

    from sb3_sequel import zoo

    zoo.register_envs()
    packages = ["sb3_sequel.zoo"]
    for module in extra:
        try:
            importlib.import_module(module)
        except ImportError as exc:
            raise CLIError(f"--gym-packages {module} cannot be imported: {exc}") from None
        if module not in packages:
            packages.append(module)
    if env_id not in gym.registry and importlib.util.find_spec("gymnasium_robotics") is not None:
        importlib.import_module("gymnasium_robotics")
        if env_id in gym.registry:
            packages.append("gymnasium_robotics")
    if env_id not in gym.registry:
        close = difflib.get_close_matches(env_id, list(gym.registry), n=1)
        hint = f" (did you mean {close[0]}?)" if close else ""
        raise CLIError(f"--env {env_id} is not a registered gymnasium environment{hint}")
    return packages


def run_rl_zoo_train(argv: list[str]) -> str | None:
    """Run ``python -m rl_zoo3.train *argv`` in this process with sb3-sequel's ExperimentManager
    (:mod:`sb3_sequel.zoo_manager`); returns the run directory."""
    from sb3_sequel import zoo_manager

    return zoo_manager.train(argv)


def _print_summary(run_dir: str, seconds: float) -> None:
    """A few lines a person can read at the end of ``train``: labels, final return, reward accuracy, time."""
    from sb3_sequel.plotting import summarize

    summary = summarize(run_dir)
    minutes, secs = divmod(int(round(seconds)), 60)
    print(f"sb3-sequel: finished in {minutes} min {secs:02d} s")
    if summary["labels_used"] is not None:
        sessions = summary["sessions"]
        print(f"  labels used:     {summary['labels_used']} of {summary['max_feedback']}, in {sessions} "
              f"session{'' if sessions == 1 else 's'}")  # fmt: skip
    if summary["final_return"] is not None:
        n, window = summary["final_episodes"], min(20, summary["episodes"])
        print(
            f"  true return:     {summary['final_return']:.1f} (mean of the last {n} of {summary['episodes']} episodes; "
            f"best {window}-episode mean {summary['best_return']:.1f})"
        )
    if summary["final_success"] is not None:
        print(f"  success rate:    {100 * summary['final_success']:.0f}% of the last episodes")
    if summary["final_accuracy"] is not None:
        which = "last session" if summary["accuracy_session"] == summary["sessions"] else (
            f"session {summary['accuracy_session']}; the fresh pairs of later sessions were all ties"
        )  # fmt: skip
        print(f"  reward accuracy: {100 * summary['final_accuracy']:.1f}% on fresh oracle-judged queries ({which})")


def headless() -> bool:
    """Whether this machine has no display to render a replay on (no X11 or Wayland display; Windows and macOS
    always have one)."""
    if sys.platform in ("win32", "darwin"):
        return False
    return not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def replay_command(run_dir: str, algo: str, env: str, log_folder: str, gym_packages: Sequence[str]) -> str:
    """The ``rl_zoo3.enjoy`` command that replays a run: it reports the true episode return (``sb3_sequel.zoo``
    makes the wrapper pay the env's reward there), and on a machine without a display it does not render."""
    command = (
        f"python -m rl_zoo3.enjoy --algo {algo} --env {env} -f {log_folder} "
        f"--exp-id {run_dir.rsplit('_', 1)[-1]} --gym-packages {' '.join(gym_packages)}"
    )
    return command + " --no-render" if headless() else command


def _print_run(run_dir: str, algo: str, env: str, log_folder: str, gym_packages: Sequence[str]) -> None:
    print(f"Run directory: {run_dir}")
    print(f"  replay it: {replay_command(run_dir, algo, env, log_folder, gym_packages)}")
    print("             (reports the true episode return; SB3_SEQUEL_ENJOY_REWARD=learned for the learned one)")
    print(f"  plot it:   sb3-sequel plot {log_folder}")


# ---------------------------------------------------------------------------------------------------- train
def _train_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--env", help="gymnasium env id, e.g. Hopper-v5, MetaWorld-door-close-v3 (required)")
    parser.add_argument(
        "--resume",
        metavar="RUN_DIR",
        default=None,
        help="continue a killed run from its last checkpoint, in its own directory, with the settings it was started "
        "with (give none of --env, --method, ...)",
    )
    parser.add_argument(
        "--method",
        choices=list(METHODS),
        help="sequel (default), surf, pref (no augmentation) or true (the true reward, no preferences)",
    )
    parser.add_argument("--algo", help="RL Zoo algorithm: ppo (default), sac, td3, tqc, ...")
    parser.add_argument("--seed", type=int, help="seed of the run and of the preference loop (default 0)")
    parser.add_argument("-n", "--n-timesteps", type=int, default=None, help="timesteps (default: the YAML's)")
    parser.add_argument("--max-feedback", type=int, default=None, help="the label budget (default: the YAML's)")
    parser.add_argument("--teacher", choices=TEACHERS, default=None, help="B-Pref scripted teacher (default: the YAML's)")
    parser.add_argument("-f", "--log-folder", help="RL Zoo log folder (default logs; runs go to <folder>/<algo>/<env>_<n>)")
    parser.add_argument("--num-threads", type=int, default=1, help="torch threads (1 is fastest for small networks on CPU)")
    parser.add_argument("--progress", action=argparse.BooleanOptionalAction, default=True, help="show a progress bar")
    parser.add_argument("--conf-file", default=None, help="YAML file (default: sb3-sequel's hyperparams/<algo>.yml)")
    parser.add_argument(
        "--pref",
        nargs="+",
        metavar="KEY:VALUE",
        default=None,
        help="PreferenceCallback settings, e.g. --pref tau:0.95 hidden_sizes:[64,64]",
    )
    parser.add_argument(
        "-params",
        "--hyperparams",
        nargs="+",
        metavar="KEY:VALUE",
        default=None,
        help="RL Zoo hyperparameter overrides, as rl_zoo3.train's --hyperparams",
    )
    parser.add_argument("--eval-freq", type=int, default=None, help="RL Zoo's evaluation period (-1: none)")
    parser.add_argument(
        "--checkpoint-freq",
        type=int,
        default=None,
        metavar="N",
        help="timesteps between two checkpoints (what --resume continues from; default: the YAML's checkpoint_freq, "
        "else feedback_freq; --method true: 20000). 0: at feedback sessions only; --method true: none",
    )
    parser.add_argument(
        "-i",
        "--trained-agent",
        metavar="AGENT_ZIP",
        default=None,
        help="start from this saved agent (RL Zoo's --trained-agent), e.g. one pre-trained on the true reward, and "
        "fine-tune it from preferences",
    )
    parser.add_argument(
        "--gym-packages",
        nargs="+",
        default=None,
        metavar="MODULE",
        help="modules that register the env (imported first, as by rl_zoo3.train), e.g. gymnasium_robotics",
    )
    parser.add_argument("-tb", "--tensorboard-log", default=None, help="TensorBoard log folder (rl_zoo3.train's)")
    parser.add_argument("--track", action="store_true", default=None, help="track the run with Weights & Biases (rl_zoo3's)")
    parser.add_argument("--vec-env", choices=("dummy", "subproc"), default=None, help="VecEnv type (rl_zoo3.train's)")
    parser.add_argument("--n-eval-envs", type=int, default=None, help="envs for evaluation (rl_zoo3.train's)")
    parser.add_argument(
        "--verbose",
        type=int,
        nargs="?",
        const=1,
        default=0,
        help="RL Zoo's verbosity: 0 (default) a line per feedback session and a summary at the end; --verbose (1) "
        "adds SB3's per-iteration tables",
    )


@command("train", help="train an agent from preferences (or the true reward) with RL Zoo", arguments=_train_arguments)
def train(args: argparse.Namespace) -> int:
    """Resolve method, teacher and budget into RL Zoo ``--hyperparams`` and run ``rl_zoo3.train``."""
    if importlib.util.find_spec("rl_zoo3") is None:
        raise CLIError("train runs RL Zoo, and rl_zoo3 is not installed: pip install 'sb3-sequel[zoo]'")
    if args.resume is not None:
        return resume(args)
    if args.env is None:
        raise CLIError("train needs --env ENV (or --resume RUN_DIR)")
    for name, default in RUN_SETTINGS.items():
        if getattr(args, name) is None:
            setattr(args, name, default)
    check_algo(args.algo)
    gym_packages = _gym_packages(args.env, args.gym_packages or ())
    written_dir = os.path.join(args.log_folder, "hyperparams")
    existed = set(os.listdir(written_dir)) if os.path.isdir(written_dir) else None
    conf_file, entry = _resolve_entry(args)
    written = os.path.dirname(os.path.abspath(conf_file)) == os.path.abspath(written_dir) and (
        existed is None or os.path.basename(conf_file) not in existed
    )
    try:
        return _train_entry(args, conf_file, entry, gym_packages, written)
    except CLIError:
        if written:  # a file this command wrote for a run that never started: not left behind
            with contextlib.suppress(OSError):
                os.unlink(conf_file)
                if existed is None:
                    os.rmdir(written_dir)
        raise


def _train_entry(
    args: argparse.Namespace, conf_file: str, entry: dict[str, Any], gym_packages: list[str], written: bool
) -> int:
    """The part of ``train`` after its entry was found: check the settings and run RL Zoo."""
    from sb3_sequel import zoo
    from sb3_sequel.config import PreferenceConfig
    from sb3_sequel.run_checkpoint import DEFAULT_CHECKPOINT_FREQ, RunCheckpoint

    for item in args.hyperparams or ():
        if item.partition(":")[0] in ("callback", "vec_env_wrapper", zoo.PREFERENCE_KEY):
            raise CLIError(
                f"--hyperparams {item.partition(':')[0]} is set by --method; change preference settings with --pref"
            )
        check_algo_setting(args.algo, item.partition(":")[0])
    pref = parse_pairs(args.pref, "--pref")
    # an entry this command wrote (RL Zoo's tuned one with our settings) is named by its env, not by a file the user
    # never wrote
    where = f"[{args.env}]: " if written else f"{conf_file} [{args.env}]: "
    items = list(args.hyperparams or ())
    if args.checkpoint_freq is not None and args.checkpoint_freq < 0:
        raise CLIError(f"--checkpoint-freq must be a number of timesteps (0 or more), got {args.checkpoint_freq}")
    if METHODS[args.method] is None:
        if pref or args.teacher or args.max_feedback is not None:
            raise CLIError("--pref, --teacher and --max-feedback need a preference method, not --method true")
        stripped = zoo.strip_preference(entry)
        if stripped.get(zoo.PREFERENCE_KEY) is not None:  # the entry's preference block has no callback to set now
            stripped[zoo.PREFERENCE_KEY] = None
            items.append(f"{zoo.PREFERENCE_KEY}:None")
        kept = [(name, kwargs) for name, kwargs in zoo._items(stripped.get("callback"), "callback", "")
                if not issubclass(zoo._resolve_class(name) or object, RunCheckpoint)]  # fmt: skip
        listed = zoo.callback_settings(stripped, RunCheckpoint) or {}
        searching = any(a in ("-optimize", "--optimize", "--optimize-hyperparameters") for a in args.passthrough)
        # a RunCheckpoint (the entry's own settings kept), so that --resume continues the run; none in a search
        if args.checkpoint_freq != 0 and not searching:
            every = args.checkpoint_freq or listed.get("checkpoint_freq", DEFAULT_CHECKPOINT_FREQ)
            kept.append(("sb3_sequel.RunCheckpoint", {"save_path": "auto", **listed, "checkpoint_freq": every}))
        stripped["callback"] = zoo._spec(kept) or None
        for key in ("vec_env_wrapper", "callback"):
            if key in stripped and stripped[key] != entry.get(key):
                items.append(f"{key}:{stripped[key]!r}")
        entry = stripped
    else:
        settings = zoo.preference_settings(entry)
        if settings is None:
            raise CLIError(
                f"{where}no sb3_sequel.PreferenceCallback under callback: --method {args.method} needs one "
                "(or use --method true)"
            )
        # RL Zoo replaces the entry's whole preference block with the one given on its command line: the entry's own
        # settings go in first, then what the command line sets
        block = entry.get(zoo.PREFERENCE_KEY) or {}
        if not isinstance(block, dict):
            raise CLIError(f"{where}{zoo.PREFERENCE_KEY} must be a dict of PreferenceCallback settings, got {block!r}")
        overrides: dict[str, Any] = {**block, "augmentation": METHODS[args.method], "seed": args.seed}
        if args.teacher:
            overrides["teacher"] = args.teacher
        if args.max_feedback is not None:
            overrides["max_feedback"] = args.max_feedback
        if args.checkpoint_freq is not None:
            if "checkpoint_freq" in pref:
                raise CLIError("give the checkpoint period once: --checkpoint-freq or --pref checkpoint_freq:N")
            overrides["checkpoint_freq"] = args.checkpoint_freq
        overrides.update(pref)
        budget = {**PreferenceConfig().to_dict(), **settings, **overrides}
        if (
            isinstance(budget["max_feedback"], int)
            and isinstance(budget["queries_per_session"], int)
            and budget["queries_per_session"] > budget["max_feedback"] > 0
        ):
            overrides["queries_per_session"] = budget["max_feedback"]
            print(f"sb3-sequel: queries_per_session lowered to the budget, {budget['max_feedback']}")
        items.append(f"{zoo.PREFERENCE_KEY}:{overrides!r}")
        entry[zoo.PREFERENCE_KEY] = overrides
        n_timesteps = args.n_timesteps if args.n_timesteps is not None else entry.get("n_timesteps")
        note = schedule_note({**budget, **overrides}, n_timesteps)
        if note:
            print(f"sb3-sequel: warning: {note}")
    try:  # the same checks rl_zoo3.train will make, before its slow start
        zoo.resolve_hyperparams(entry, seed=args.seed, where=where, env_id=args.env)
    except zoo.PreferenceConfigError as exc:
        raise CLIError(str(exc)) from None

    argv = ["--algo", args.algo, "--env", args.env, "--conf-file", conf_file, "--gym-packages", *gym_packages]
    argv += ["--seed", str(args.seed), "--log-folder", args.log_folder, "--num-threads", str(args.num_threads)]
    argv += ["--verbose", str(args.verbose)]
    if args.n_timesteps is not None:
        argv += ["--n-timesteps", str(args.n_timesteps)]
    if args.eval_freq is not None:
        argv += ["--eval-freq", str(args.eval_freq)]
    if args.n_eval_envs is not None:
        argv += ["--n-eval-envs", str(args.n_eval_envs)]
    if args.tensorboard_log:
        argv += ["--tensorboard-log", args.tensorboard_log]
    if args.track:
        argv.append("--track")
    argv += ["--vec-env", args.vec_env]
    if args.trained_agent is not None:
        if not (args.trained_agent.endswith(".zip") and os.path.isfile(args.trained_agent)):
            raise CLIError(f"--trained-agent must be an existing agent .zip file, got {args.trained_agent!r}")
        argv += ["--trained-agent", args.trained_agent]
    if args.progress:
        argv.append("--progress")
    if items:
        argv += ["--hyperparams", *items]
    _check_passthrough(args.passthrough)
    argv += args.passthrough
    started = time.perf_counter()
    run_dir = run_rl_zoo_train(argv)
    if run_dir is None:  # -optimize passed through: RL Zoo wrote its report instead
        return 0
    _print_summary(run_dir, time.perf_counter() - started)
    _print_run(run_dir, args.algo, args.env, args.log_folder, gym_packages)
    return 0


def schedule_note(settings: dict[str, Any], n_timesteps: Any) -> str | None:
    """A warning for a run too short for its feedback schedule (``-n`` below what the sessions need to spend the label
    budget), naming the ``--pref feedback_freq:N`` that spends it; None when the schedule fits.

    The schedule is not scaled by itself: ``feedback_freq`` is a setting of the method (the paper's 20,000), and a
    run that silently changed it would not be the run its YAML describes.
    """
    try:
        n = int(float(n_timesteps))
        freq, per, budget = (int(settings[k]) for k in ("feedback_freq", "queries_per_session", "max_feedback"))
    except (TypeError, ValueError, KeyError):
        return None
    if n <= 0 or freq <= 0 or per <= 0:
        return None
    sessions = 1 + max(0, (n - 1) // freq)  # the first one as soon as enough segments exist, then one every freq
    needed = -(-budget // per)
    if sessions >= needed:
        return None
    fit = max(1, n // (needed + 1))
    return (
        f"-n {n} leaves room for {sessions} feedback session(s) every {freq} timesteps: {min(budget, sessions * per)} "
        f"of the {budget} labels will be asked; to spend them all, add --pref feedback_freq:{fit} ({needed} sessions "
        f"of {per} queries)"
    )


#: rl_zoo3.train's options that ``train`` sets itself, each mapped to train's own option: after ``--`` they would
#: override it silently (argparse keeps the last value, RL Zoo's -params replaces the whole dict)
ZOO_OPTIONS_SET = {
    ("--algo",): "--algo", ("--env",): "--env", ("-conf", "--conf-file"): "--conf-file",
    ("--gym-packages",): "--gym-packages", ("--seed",): "--seed", ("-f", "--log-folder"): "-f",
    ("--num-threads",): "--num-threads", ("--verbose",): "--verbose", ("-n", "--n-timesteps"): "-n",
    ("--eval-freq",): "--eval-freq", ("--n-eval-envs",): "--n-eval-envs", ("-tb", "--tensorboard-log"): "-tb",
    ("--track",): "--track", ("--vec-env",): "--vec-env", ("-i", "--trained-agent"): "--trained-agent",
    ("-P", "--progress"): "--progress / --no-progress", ("-params", "--hyperparams"): "--hyperparams / --pref",
}  # fmt: skip


def _check_passthrough(words: Sequence[str]) -> None:
    """Refuse an option after ``--`` that ``train`` sets itself, naming the option to use instead."""
    longs = [name for names in ZOO_OPTIONS_SET for name in names if name.startswith("--")]
    for word in words:
        flag = word.partition("=")[0]
        if not flag.startswith("-") or flag == "-":
            continue
        # argparse takes a unique prefix of a long option for the option itself (--se is --seed)
        matches = [n for n in longs if n.startswith(flag)] if flag.startswith("--") and flag not in longs else [flag]
        for names, ours in ZOO_OPTIONS_SET.items():
            if any(m in names for m in matches):
                raise CLIError(f"{word} after -- would override what train sets: use train's {ours} instead")


def resume(args: argparse.Namespace) -> int:
    """``train --resume RUN_DIR``: continue a killed run in its own directory, from its last checkpoint.

    Everything comes from the run directory: ``rl_zoo3.train``'s arguments from ``<env>/args.yml`` (``-n`` from
    ``run_info.json``), the hyperparameters from ``<env>/config.yml`` (method, teacher, budget and ``--pref`` already
    merged in), agent, replay buffer and VecNormalize from the checkpoint; the callback continues its schedule, data
    and budget from there (``resume_from``), and the timestep counter, the progress bar's end and the Monitor files
    continue the run's. Only ``--num-threads``, ``--progress`` and ``--verbose`` apply to this process.
    """
    from sb3_sequel import zoo

    given = [f"--{name.replace('_', '-')}" for name in RUN_SETTINGS if getattr(args, name) is not None]
    if given:
        raise CLIError(f"--resume continues {args.resume} with the settings it was started with: drop {' '.join(given)}")
    if args.passthrough:
        raise CLIError(f"--resume continues {args.resume} with the rl_zoo3.train arguments it was started with: drop -- ...")
    try:
        plan = zoo.plan_resume(args.resume)
    except (OSError, ValueError) as exc:
        raise CLIError(str(exc)) from None
    stored_packages = [m for m in plan.args.get("gym_packages") or () if m != "sb3_sequel.zoo"]
    gym_packages = _gym_packages(plan.env, stored_packages)  # the run's own modules first: they may register its env
    log_folder = os.path.dirname(os.path.dirname(plan.run_dir)) or "."  # <log>/<algo>/<env>_<n>
    stored = {
        **plan.args,
        "conf_file": plan.config_file,  # read by the resume hook, and named in RL Zoo's messages
        "trained_agent": plan.agent,
        "n_timesteps": plan.n_timesteps,
        "log_folder": log_folder,
        "gym_packages": gym_packages,
        "hyperparams": None,  # already in config.yml
        "uuid": False,
        "num_threads": args.num_threads,
        "progress": args.progress,
        "verbose": args.verbose,
    }
    from sb3_sequel import runlock, zoo_manager

    try:  # before RL Zoo writes anything: a second process on the run is refused here, at once
        lock = runlock.acquire(getattr(plan, "preference_dir", None) or plan.run_dir, "the resume")
    except (runlock.RunDirectoryLocked, ValueError) as exc:
        raise CLIError(str(exc)) from None
    print(f"sb3-sequel: resuming {plan.run_dir} at {plan.done} of {plan.n_timesteps} timesteps")
    started = time.perf_counter()
    try:
        run_dir = zoo_manager.run_experiment(stored, resume=plan)
    finally:
        runlock.release(lock)
    _print_summary(run_dir, time.perf_counter() - started)
    _print_run(run_dir, plan.algo, plan.env, log_folder, gym_packages)
    return 0


# ----------------------------------------------------------------------------------------------------- plot
def _plot_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("log_folders", nargs="+", metavar="LOG_FOLDER", help="folders holding runs (searched recursively)")
    parser.add_argument("-o", "--out", default=None, help="folder for the PNG files (default: the first LOG_FOLDER)")
    parser.add_argument("--smooth", type=int, default=10, help="average the return over this many episodes")
    parser.add_argument("--points", type=int, default=200, help="timesteps at which seeds are averaged")
    parser.add_argument(
        "--panel-size", type=float, nargs=2, default=(4.0, 3.0), metavar=("W", "H"), help="size of one panel in inches"
    )
    parser.add_argument("--max-cols", type=int, default=5, help="panels per row")
    parser.add_argument("--dpi", type=int, default=100, help="pixels per inch")
    parser.add_argument("--envs", nargs="+", default=None, help="only these envs")
    parser.add_argument("--methods", nargs="+", default=None, help="only these methods (sequel, surf, pref, true, ...)")


@command("plot", help="plot learning curves and reward accuracy (mean ± s.e. over seeds)", arguments=_plot_arguments)
def plot(args: argparse.Namespace) -> int:
    from sb3_sequel import plotting

    for folder in args.log_folders:
        if not os.path.isdir(folder):
            raise CLIError(f"LOG_FOLDER {folder} is not a folder")
    for name in ("smooth", "points", "max_cols", "dpi"):
        if getattr(args, name) < 1:
            raise CLIError(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    try:
        written = plotting.plot(
            args.log_folders,
            args.out,
            smooth=args.smooth,
            points=args.points,
            panel_size=tuple(args.panel_size),
            max_cols=args.max_cols,
            dpi=args.dpi,
            envs=args.envs,
            methods=args.methods,
        )
    except ValueError as exc:
        raise CLIError(str(exc)) from None
    for path in written.values():
        print(path)
    if "reward_accuracy" not in written:
        print("sb3-sequel: no run measured reward accuracy (eval_queries > 0 and two sessions are needed)")
    return 0


# ---------------------------------------------------------------------------------------------------- label
def _label_arguments(parser: argparse.ArgumentParser) -> None:
    try:
        from sb3_sequel.teachers.human import label_parser
    except ImportError as exc:
        raise CLIError(f"label needs the human extra (pip install 'sb3-sequel[human]'): {exc}") from None
    label_parser(parser)


@command("label", help="label the pending queries of a run in the browser", arguments=_label_arguments)
def label(args: argparse.Namespace) -> int:
    from sb3_sequel.teachers.human import run_label

    return run_label(args)


# --------------------------------------------------------------------------------------------------- latent
def _latent_arguments(parser: argparse.ArgumentParser) -> None:
    from sb3_sequel.latent_plot import latent_parser

    latent_parser(parser)


@command("latent", help="draw the VAE latent space of a run's queries and interpolations (paper Fig. 4)",
         arguments=_latent_arguments)  # fmt: skip
def latent(args: argparse.Namespace) -> int:
    from sb3_sequel.latent_plot import run_latent

    pref = os.path.join(args.run_dir, "preference")  # an RL Zoo run directory: the callback saved into preference/
    if not os.path.exists(os.path.join(args.run_dir, "vae.pt")) and os.path.exists(os.path.join(pref, "vae.pt")):
        args.run_dir = pref
    return run_latent(args)


# ----------------------------------------------------------------------------------------- reward-fit, dataset
def _reward_fit_arguments(parser: argparse.ArgumentParser) -> None:
    from sb3_sequel.offline import add_reward_fit_arguments

    add_reward_fit_arguments(parser)


@command("reward-fit", help="fit a reward model on a saved preference dataset, without RL", arguments=_reward_fit_arguments)
def reward_fit(args: argparse.Namespace) -> int:
    from sb3_sequel.offline import run_reward_fit

    return run_reward_fit(args)


def _dataset_arguments(parser: argparse.ArgumentParser) -> None:
    from sb3_sequel.offline import add_dataset_arguments

    add_dataset_arguments(parser)


@command("dataset", help="inspect, merge, split or export preference datasets", arguments=_dataset_arguments)
def dataset(args: argparse.Namespace) -> int:
    from sb3_sequel.offline import run_dataset

    return run_dataset(args)


# ----------------------------------------------------------------------------------------------------- main
def build_parser(argv: Sequence[str] | None = None) -> argparse.ArgumentParser:
    """The ``sb3-sequel`` parser; with ``argv``, only the subcommand it names gets its arguments (their functions may
    import heavy modules, which ``sb3-sequel --help`` should not wait for)."""
    for module in COMMAND_MODULES:
        importlib.import_module(module)
    # the top-level options take no value, so the first word that is not an option names the subcommand
    selected = None if argv is None else next((a for a in argv if not a.startswith("-")), "")
    parser = argparse.ArgumentParser(prog="sb3-sequel", description="Preference-based RL for Stable-Baselines3.")
    parser.add_argument("--version", action="version", version=f"sb3-sequel {__version__}")
    subparsers = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for cmd in COMMANDS.values():
        sub = subparsers.add_parser(cmd.name, help=cmd.help, description=cmd.help)
        if selected is None or selected == cmd.name:
            cmd.arguments(sub)
        sub.set_defaults(_run=cmd.run)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``sb3-sequel`` console script."""
    argv = list(sys.argv[1:] if argv is None else argv)
    passthrough: list[str] = []
    if "--" in argv:
        cut = argv.index("--")
        argv, passthrough = argv[:cut], argv[cut + 1 :]
    args = None
    try:
        args = build_parser(argv).parse_args(argv)
        args.passthrough = passthrough
        if passthrough and args.command != "train":
            raise CLIError(f"{args.command} takes no arguments after --")
        return int(args._run(args) or 0)
    except CLIError as exc:
        print(f"sb3-sequel: error: {exc}", file=sys.stderr)
        return 2
    except (OSError, RuntimeError, RecursionError) as exc:
        line = fault_line(exc)
        if line is None:
            raise
        log = _write_traceback(exc, getattr(args, "log_folder", None) or getattr(args, "resume", None))
        print(f"sb3-sequel: error: {line} (the traceback is in {log})", file=sys.stderr)
        return 1


def fault_line(exc: BaseException) -> str | None:
    """One line for a fault of the machine rather than of the user's settings: a full disk, a write-protected
    folder, a failed background worker, a file nested too deeply; None for any other error (its traceback is shown).
    The cause chain is searched, so an OSError that surfaced as another exception is still named with its file."""
    import errno

    seen: set[int] = set()
    chain: list[BaseException] = []
    current: BaseException | None = exc
    while current is not None and id(current) not in seen:
        seen.add(id(current))
        chain.append(current)
        current = current.__cause__ or current.__context__
    for error in chain:
        if isinstance(error, OSError) and error.errno in (errno.ENOSPC, errno.EDQUOT, errno.EACCES, errno.EPERM, errno.EROFS):
            where = f" ({error.filename})" if error.filename else ""
            hint = {errno.ENOSPC: "the disk is full", errno.EDQUOT: "the disk quota is used up"}.get(
                error.errno or 0, "the folder is write-protected"
            )
            return f"{error.strerror or error}{where}: {hint}; the answers written before it are on disk"
    for error in chain:
        if isinstance(error, RuntimeError) and "the preference data on disk is complete" in str(error):
            return str(error).splitlines()[0]  # the background worker's failure, named by its session
        if isinstance(error, RecursionError):
            return f"a file nested too deeply to read ({error})"
    return None


def _write_traceback(exc: BaseException, folder: str | None) -> str:
    """Write ``exc``'s traceback (the background worker's with it) to ``<folder>/sb3-sequel-error-<time>.log``, or to
    the temporary folder where that cannot be written; returns the path."""
    import tempfile
    import traceback

    text = "".join(traceback.format_exception(exc))
    name = f"sb3-sequel-error-{time.strftime('%Y%m%dT%H%M%S')}-{os.getpid()}.log"
    for where in (folder, tempfile.gettempdir()):
        if not where or not os.path.isdir(where):
            continue
        path = os.path.join(where, name)
        try:
            with open(path, "w") as f:
                f.write(text)
            return path
        except OSError:
            continue
    return "(nowhere: no folder could be written)"


if __name__ == "__main__":
    sys.exit(main())
