"""Reward learning without RL: fit a reward model on a saved preference dataset, and manage datasets.

``sb3-sequel reward-fit DATASET`` (:func:`reward_fit_main`) holds out a seeded fraction of the queries (the paper holds
out 20%), trains a reward ensemble on the rest with the package's Bradley-Terry trainer, and writes a normal
:class:`~sb3_sequel.reward_model.RewardModel` file, which ``PreferenceRewardWrapper(env, reward_model=path)`` loads
(and refuses for an env whose spaces differ), plus a JSON report of train and held-out accuracy (``--report``,
default ``--out`` with suffix ``.json``). Neither is ever written over a preference dataset's ``.npz``/``.json``
(checked before fitting: ``--out data/prefs.pt`` would put its report on ``data/prefs.json``); an existing reward
model or report is replaced.

Augmentations, on the training queries only (held-out queries never enter any loss):

- ``none``: ``epochs`` passes over the labeled queries D_l;
- ``surf``: the same, plus SURF's pseudo-labels on uniformly drawn pairs of the training segments (Eq. 3, τ = 0.99)
  and, when the dataset has a crop margin, temporal cropping;
- ``sequel``: half of the passes on D_l alone, then the segment VAE is fitted on the training segments, every
  training query is interpolated in latent space (Algorithm 1, lines 13-23, with the confidence of the model trained so
  far) and the other half of the passes use D_u as well (Eq. 4). Online, synthesis happens after every session;
  offline there is one "session", and a model trained first gives the stopping rule a meaningful confidence. As in
  the callback, synthesis is skipped (the report says so) while the VAE's reconstruction error is above
  ``vae_max_error``.

Accuracies are the fraction of non-equal labels the ensemble mean predicts (ties left out), on the judged steps.

``sb3-sequel dataset`` (:func:`dataset_main`) has ``info``, ``merge``, ``split`` and ``export`` subcommands.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from typing import TYPE_CHECKING, Any

from sb3_sequel.augment.registry import AUGMENTATIONS
from sb3_sequel.dataset import EXPORT_FORMATS, PreferenceDataset, dataset_base, dataset_files
from sb3_sequel.utils import atomic_write_json, check_choice, check_range

if TYPE_CHECKING:
    from sb3_sequel.reward_model import RewardModel


def _finite_or_none(value: float) -> float | None:
    return None if value is None or not math.isfinite(value) else float(value)


def fit_reward_model(
    dataset: PreferenceDataset,
    epochs: float = 50.0,
    hidden_sizes: tuple[int, ...] | list[int] = (256, 256, 256),
    n_members: int = 3,
    lr: float = 3e-4,
    batch_size: int = 128,
    holdout: float = 0.2,
    seed: int = 0,
    augmentation: str = "none",
    tau: float | None = None,
    mu: int = 4,
    lambda_u: float = 1.0,
    crop_window: int | None = None,
    unlabeled_ratio: int = 10,
    delta: float = 0.025,
    vae_latent_dim: int = 32,
    vae_epochs: int = 50,
    vae_max_error: float = 0.5,
    input_scaling: bool = False,
    device: str = "cpu",
) -> tuple[RewardModel, dict[str, Any]]:
    """Fit a reward model on ``dataset`` and measure it on a held-out split; returns (model, report).

    :param dataset: the labeled queries
    :param epochs: passes over the training queries (SURF trains ~50 per session)
    :param hidden_sizes: hidden widths of every ensemble member
    :param n_members: ensemble size
    :param lr: Adam learning rate
    :param batch_size: labeled pairs per gradient step
    :param holdout: fraction of the queries held out for accuracy, in [0, 1) (paper: 0.2)
    :param seed: seed of the split, the weights and the augmentations
    :param augmentation: ``none``, ``surf`` or ``sequel`` (see the module docstring)
    :param tau: confidence threshold τ (None: 0.99 for SURF, 0.9 for SEQUEL)
    :param mu: unlabeled batch ratio μ
    :param lambda_u: unlabeled loss weight λ
    :param crop_window: margin w of the stored segments (None: the dataset's ``crop_window``)
    :param unlabeled_ratio: SURF's unlabeled pairs per training query
    :param delta: SEQUEL's interpolation increment δ
    :param vae_latent_dim: latent size of SEQUEL's segment VAE
    :param vae_epochs: VAE passes over the training segments
    :param vae_max_error: synthesize only when the VAE's reconstruction error (MSE in normalized units; 1 is what the
        mean segment gets) is at most this, as the callback does
    :param input_scaling: standardize the reward networks' inputs over the training steps first
        (``reward_input_scaling`` of the callback)
    :param device: torch device
    """
    from sb3_sequel.augment.latent_interpolation import zeta_schedule
    from sb3_sequel.config import AugmentationConfig, PreferenceConfig
    from sb3_sequel.learner import PreferenceLearner
    from sb3_sequel.reward_model import RewardModel
    from sb3_sequel.segments import Segments
    from sb3_sequel.session import Answers, Session

    if not isinstance(dataset, PreferenceDataset):
        raise ValueError(f"dataset must be a PreferenceDataset, got {type(dataset).__name__}")
    check_range("epochs", epochs, 0.0, None, low_inclusive=False)
    check_range("holdout", holdout, 0.0, 1.0, high_inclusive=False)
    check_choice("augmentation", augmentation, list(AUGMENTATIONS))
    check_range("mu", mu, 1, None, integer=True)
    check_range("lambda_u", lambda_u, 0.0, None)
    check_range("unlabeled_ratio", unlabeled_ratio, 1, None, integer=True)
    check_range("vae_latent_dim", vae_latent_dim, 1, None, integer=True)
    check_range("vae_epochs", vae_epochs, 1, None, integer=True)
    check_range("vae_max_error", vae_max_error, 0.0, None, low_inclusive=False)
    parts = AugmentationConfig(augmentation, tau=tau)  # τ's default is the one of the augmentation's parts
    w = dataset.crop_window if crop_window is None else crop_window
    check_range("crop_window", w, 0, (dataset.length - 1) // 2, integer=True)
    w = int(w)
    seg_len = dataset.length - 2 * w
    train, held = dataset.split(holdout, seed)
    if len(train) == 0:
        raise ValueError(f"no training queries: the dataset holds {len(dataset)} and {len(held)} are held out")

    t0 = time.perf_counter()
    model = RewardModel(
        dataset.obs_dim,
        dataset.act_dim,
        n_members,
        hidden_sizes,
        lr,
        batch_size,
        seed=seed,
        device=device,
        space_description=dataset.spaces,
    )
    settings: dict[str, Any] = dict(augmentation=augmentation, tau=tau, mu=mu, lambda_u=lambda_u, seed=seed,
                                    unlabeled_ratio=unlabeled_ratio, vae_latent_dim=vae_latent_dim,
                                    vae_epochs=vae_epochs, vae_max_error=vae_max_error, device=device,
                                    reward_input_scaling=input_scaling,
                                    buffer_capacity=2, save_path=None, verbose=0)  # fmt: skip
    cropped = w > 0 and any(part.needs_margin for part in parts.parts)  # the data's margin lets the crop move
    settings.update(temporal_crop=cropped, crop_window=w if cropped else 0, segment_length=max(2, seg_len))
    if parts.use_latent_interpolation:  # D_u keeps every pair synthesized from the training queries
        settings.update(delta=delta, synthesized_capacity=max(1, len(train) * len(zeta_schedule(delta))))
    learner = PreferenceLearner(PreferenceConfig.from_flat(**settings), dataset=train, reward_model=model, margin=w)
    s0, s1 = train.segments(0), train.segments(1)
    both = Segments.concatenate([s0, s1])
    extra: dict[str, float] = {}

    if parts.use_latent_interpolation:
        first = learner.train(epochs=epochs / 2)
        extra["vae_reconstruction_error"] = learner.fit_vae(both, epochs=vae_epochs)["vae_reconstruction_error"]
        if extra["vae_reconstruction_error"] <= vae_max_error:
            learner.synthesize(s0, s1, train.labels)  # judged by the model of the first half
        else:  # a decoder that cannot reproduce segments would turn labeled queries into noise with confident labels
            extra["synthesis_skipped"] = 1.0
        pool = learner.synthesized
        stats = learner.train([pool] if len(pool) else [], epochs=epochs / 2)
        stats["reward_steps"] += first["reward_steps"]
        extra.update(pool.stats())
    else:  # one session whose queries are the training queries, and whose unlabeled pool their segments
        session = Session(0, 0, t0, both, len(train), answers=Answers(s0, s1, train.labels))
        sources = learner.augment(session)
        stats = learner.train(sources, epochs=epochs, labeled=session.labeled)
        for source in sources:
            extra.update(source.stats())
        extra["temporal_crop"] = float(learner.crop() is not None)
    learner.publish()

    def accuracy(part: PreferenceDataset) -> float | None:
        if len(part) == 0:
            return None
        judged = [part.segments(i).window(w, seg_len) for i in (0, 1)]
        return _finite_or_none(model.accuracy(judged[0], judged[1], part.labels))

    report: dict[str, Any] = {
        "n_queries": len(dataset),
        "n_train": len(train),
        "n_heldout": len(held),
        "holdout": float(holdout),
        "seed": int(seed),
        "augmentation": augmentation,
        "epochs": float(epochs),
        "gradient_steps": int(stats["reward_steps"]),
        "segment_length": seg_len,
        "crop_window": w,
        "n_members": model.n_members,
        "hidden_sizes": list(model.hidden_sizes),
        "input_scaling": bool(input_scaling),
        "train_accuracy": accuracy(train),
        "heldout_accuracy": accuracy(held),
        "train_loss": _finite_or_none(stats.get("loss_labeled", float("nan"))),
        "teachers": dataset.teachers,
        "seconds": time.perf_counter() - t0,
    }
    if augmentation != "none":
        report["augmentation_stats"] = {k: _finite_or_none(v) for k, v in extra.items()}
    return model, report


# ---------------------------------------------------------------------------------------------- reward-fit CLI
def add_reward_fit_arguments(parser: argparse.ArgumentParser) -> None:
    """The arguments of ``sb3-sequel reward-fit`` (for the CLI's subcommand registry)."""
    parser.add_argument(
        "dataset", metavar="DATASET", help="preference dataset (path of preferences.npz/.json, suffix optional)"
    )
    parser.add_argument("--out", default="reward_model.pt", help="where to write the reward model (default: %(default)s)")
    parser.add_argument(
        "--drop-invalid",
        action="store_true",
        help="leave out queries whose segments hold NaN or infinite values (refused otherwise)",
    )
    parser.add_argument("--report", default=None, help="where to write the JSON report (default: --out with suffix .json)")
    parser.add_argument("--epochs", type=float, default=50.0, help="passes over the training queries (default: %(default)s)")
    parser.add_argument(
        "--hidden-sizes",
        type=int,
        nargs="+",
        default=[256, 256, 256],
        metavar="N",
        help="hidden widths of each member (default: 256 256 256)",
    )
    parser.add_argument("--n-members", type=int, default=3, help="ensemble size (default: %(default)s)")
    parser.add_argument("--lr", type=float, default=3e-4, help="Adam learning rate (default: %(default)s)")
    parser.add_argument("--batch-size", type=int, default=128, help="labeled pairs per step (default: %(default)s)")
    parser.add_argument("--holdout", type=float, default=0.2, help="held-out fraction for accuracy (default: %(default)s)")
    parser.add_argument("--seed", type=int, default=0, help="seed of split, weights and augmentations (default: %(default)s)")
    parser.add_argument("--augmentation", choices=list(AUGMENTATIONS), default="none", help="default: %(default)s")
    parser.add_argument("--tau", type=float, default=None, help="confidence threshold (default: 0.99 SURF, 0.9 SEQUEL)")
    parser.add_argument(
        "--crop-window", type=int, default=None, help="margin w of the stored segments (default: the dataset's)"
    )
    parser.add_argument(
        "--vae-epochs", type=int, default=50, help="SEQUEL: VAE passes over the segments (default: %(default)s)"
    )
    parser.add_argument(
        "--vae-max-error", type=float, default=0.5, help="SEQUEL: synthesize only below this VAE error (default: %(default)s)"
    )
    parser.add_argument(
        "--input-scaling",
        action="store_true",
        help="standardize each input dimension of the reward networks over the training steps first",
    )
    parser.add_argument("--device", default="cpu", help="torch device (default: %(default)s)")
    parser.add_argument("--quiet", action="store_true", help="print nothing but errors")


def _error(command: str, exc: BaseException) -> int:
    print(f"sb3-sequel {command}: error: {exc}", file=sys.stderr)
    return 2


def _check_outputs(dataset: str | os.PathLike, outputs: dict[str, str]) -> None:
    """Refuse outputs that would write over a preference dataset (the one read, or any other: e.g. ``--out
    data/prefs.pt`` puts its report on ``data/prefs.json``) or over each other; a reward model or report already
    there is replaced (both are made again from the dataset)."""
    inputs = {os.path.abspath(f) for f in dataset_files(dataset)}
    for option, path in outputs.items():
        if os.path.abspath(path) in inputs or (path.endswith((".npz", ".json")) and len(dataset_files(path)) == 2):
            what = "the dataset read" if os.path.abspath(path) in inputs else "a preference dataset"
            raise ValueError(f"{option} {path} is a file of {what}: choose another path (answers are never written over)")
    if os.path.abspath(outputs["--out"]) == os.path.abspath(outputs["--report"]):
        raise ValueError(f"--out and --report are the same file {outputs['--out']}: choose two paths")


def run_reward_fit(args: argparse.Namespace) -> int:
    """Run ``sb3-sequel reward-fit`` with parsed arguments; user errors print one line and return 2."""
    out = os.fspath(args.out)
    report_path = args.report or os.path.splitext(out)[0] + ".json"
    try:
        _check_outputs(args.dataset, {"--out": out, "--report": report_path})
        dataset = PreferenceDataset.load(args.dataset, drop_invalid=args.drop_invalid)
        model, report = fit_reward_model(
            dataset,
            epochs=args.epochs,
            hidden_sizes=args.hidden_sizes,
            n_members=args.n_members,
            lr=args.lr,
            batch_size=args.batch_size,
            holdout=args.holdout,
            seed=args.seed,
            augmentation=args.augmentation,
            tau=args.tau,
            crop_window=args.crop_window,
            vae_epochs=args.vae_epochs,
            vae_max_error=args.vae_max_error,
            input_scaling=args.input_scaling,
            device=args.device,
        )
    except (ValueError, FileNotFoundError) as exc:
        return _error("reward-fit", exc)
    report = {"dataset": os.fspath(args.dataset), "reward_model": out, **report}
    model.save(out)
    atomic_write_json(report_path, report)
    if not args.quiet:

        def pct(x: float | None) -> str:
            return "n/a" if x is None else f"{100 * x:.1f}%"

        print(
            f"reward-fit: {report['n_train']} training / {report['n_heldout']} held-out queries, "
            f"{report['n_members']} x {report['hidden_sizes']} ensemble, {report['gradient_steps']} gradient steps, "
            f"augmentation {report['augmentation']} ({report['seconds']:.1f}s)"
        )
        print(f"train accuracy {pct(report['train_accuracy'])}, held-out accuracy {pct(report['heldout_accuracy'])}")
        print(f"wrote {out} and {report_path}")
    return 0


def reward_fit_main(argv: list[str] | None = None) -> int:
    """``sb3-sequel reward-fit DATASET [options]``: fit a reward model on a dataset (see the module docstring)."""
    parser = argparse.ArgumentParser(prog="sb3-sequel reward-fit", description="fit a reward model on a preference dataset")
    add_reward_fit_arguments(parser)
    return run_reward_fit(parser.parse_args(argv))


# ------------------------------------------------------------------------------------------------ dataset CLI
def add_dataset_arguments(parser: argparse.ArgumentParser) -> None:
    """The arguments of ``sb3-sequel dataset info|merge|split|export`` (for the CLI's subcommand registry)."""
    sub = parser.add_subparsers(dest="action", required=True, metavar="ACTION")
    p = sub.add_parser("info", help="print a summary of a dataset")
    p.add_argument("dataset", metavar="DATASET")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p = sub.add_parser("merge", help="merge datasets (same segment length and spaces) into one")
    p.add_argument("out", metavar="OUT", help="the merged dataset to write")
    p.add_argument("datasets", metavar="DATASET", nargs="+")
    p.add_argument("--overwrite", action="store_true",
                   help="replace what is at OUT (another dataset, or files that are not one); one of the DATASETs "
                        "may be OUT itself then")  # fmt: skip
    p = sub.add_parser("split", help="write a seeded train / held-out split")
    p.add_argument("dataset", metavar="DATASET")
    p.add_argument("--holdout", type=float, default=0.2, help="held-out fraction (default: %(default)s)")
    p.add_argument("--seed", type=int, default=0, help="default: %(default)s")
    p.add_argument("--train", required=True, metavar="OUT", help="where to write the training part")
    p.add_argument("--heldout", required=True, metavar="OUT", help="where to write the held-out part")
    p = sub.add_parser("export", help="export to CSV (labels and metadata) or JSON lines (self-contained queries)")
    p.add_argument("dataset", metavar="DATASET")
    p.add_argument("out", metavar="OUT", help="output file, .csv or .jsonl")
    p.add_argument("--format", choices=EXPORT_FORMATS, default=None, help="default: from OUT's suffix")
    p.add_argument("--overwrite", action="store_true", help="replace an existing OUT (never a dataset's own files)")


def run_dataset(args: argparse.Namespace) -> int:
    """Run ``sb3-sequel dataset ACTION`` with parsed arguments; user errors print one line and return 2."""
    try:
        if args.action == "info":
            info = PreferenceDataset.load(args.dataset).info()
            if args.json:
                print(json.dumps(info, indent=2))
            else:
                for key, value in info.items():
                    print(f"{key}: {value}")
        elif args.action == "merge":
            bases = [_dataset_identity(p) for p in args.datasets]  # a link to a dataset is that dataset
            twice = sorted({p for p, b in zip(args.datasets, bases) if bases.count(b) > 1})
            if twice:  # its answers would be counted twice, and a later split could put copies on both sides
                raise ValueError(f"merge names a dataset more than once: {', '.join(twice)}")
            merged = PreferenceDataset.merge(*(PreferenceDataset.load(p) for p in args.datasets))
            merged.save(args.out, overwrite=args.overwrite)
            print(f"wrote {len(merged)} queries from {len(args.datasets)} datasets to {args.out}")
        elif args.action == "split":
            named = {"DATASET": args.dataset, "--train": args.train, "--heldout": args.heldout}
            bases = [_dataset_identity(p) for p in named.values()]
            if len(set(bases)) < 3:  # writing one part over the input or the other part loses answers
                raise ValueError(f"split needs three different paths, got {named}")
            train, held = PreferenceDataset.load(args.dataset).split(args.holdout, args.seed)
            for out in (args.train, args.heldout):  # neither part is written while the other would be refused
                if dataset_files(out):
                    raise ValueError(f"refusing to overwrite {out}: it exists; move it away or choose another path")
            train.save(args.train)
            held.save(args.heldout)
            print(f"wrote {len(train)} training queries to {args.train} and {len(held)} held-out queries to {args.heldout}")
        else:
            path = PreferenceDataset.load(args.dataset).export(args.out, args.format, overwrite=args.overwrite)
            print(f"wrote {path}")
    except (ValueError, FileNotFoundError) as exc:
        return _error("dataset", exc)
    return 0


def _dataset_identity(path: str) -> Any:
    """What tells two dataset paths apart: the device and inode of the ``.npz`` (so a symbolic or hard link names
    the dataset it points to, as ``os.path.samefile`` says), else the absolute path of a dataset not written yet."""
    base = dataset_base(path)
    try:
        info = os.stat(base + ".npz")
    except OSError:
        return os.path.abspath(base)
    return (info.st_dev, info.st_ino)


def dataset_main(argv: list[str] | None = None) -> int:
    """``sb3-sequel dataset info|merge|split|export ...``: inspect and combine preference datasets."""
    parser = argparse.ArgumentParser(prog="sb3-sequel dataset", description="inspect and combine preference datasets")
    add_dataset_arguments(parser)
    return run_dataset(parser.parse_args(argv))
