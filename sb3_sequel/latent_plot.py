"""The latent-space picture of the paper's Fig. 4: labeled queries and their interpolations, encoded and decoded.

``sb3-sequel latent RUN_DIR`` (:func:`latent_main`) reads the run's segment VAE (``vae.pt``) and labeled queries
(``preferences.npz/json``) and draws, side by side:

- **left**: a t-SNE projection of the encoded queries (encoder means μ of every labeled segment, grey), with a few
  highlighted pairs: the preferred segment in green, the other in red, and the interpolated latents of Eq. 6-7,
  z' = (1 − ζ) z_pref + ζ z_other for ζ = δ, 2δ, … in cyan → magenta, and the same from the other side in
  yellow → orange;
- **right**, one panel per highlighted pair: the (x, y) paths (``obs[:, :2]``, SocialNav's robot position) of the two
  original segments (solid), of their reconstructions (dotted: decoded at ζ = 0, which shows the VAE's own error)
  and of the decoded interpolated segments (dashed, same colours). Steps whose decoded mask is below 0.5 are left
  out: they are absorbing padding.

The t-SNE is a small exact implementation (:func:`tsne`, O(n²) per iteration, fine for the few hundred points drawn
here), so no extra dependency is needed.
"""

from __future__ import annotations

import argparse
import io
import os
import sys
from typing import Any

import numpy as np

from sb3_sequel.utils import atomic_write_bytes

PREFERRED, OTHER = "#1a9850", "#d73027"
#: Colour ramps of the interpolations: from the preferred side (cyan → magenta), from the other (yellow → orange).
FROM_PREFERRED = ("#00bcd4", "#d81b60")
FROM_OTHER = ("#fdd835", "#fb8c00")


def _ramp(colors: tuple[str, str], n: int) -> list[Any]:
    from matplotlib.colors import to_rgb

    a, b = np.array(to_rgb(colors[0])), np.array(to_rgb(colors[1]))
    return [tuple(a + (b - a) * (i / max(n - 1, 1))) for i in range(n)]


# ------------------------------------------------------------------------------------------------ t-SNE
def _affinities(distances: np.ndarray, perplexity: float, iterations: int = 64) -> np.ndarray:
    """Row-wise Gaussian affinities whose entropy matches log(perplexity), by bisection on the precision β."""
    n = len(distances)
    target = np.log(perplexity)
    low, high = np.full(n, 0.0), np.full(n, np.inf)
    beta = np.ones(n)
    off_diagonal = ~np.eye(n, dtype=bool)
    p = np.zeros_like(distances)
    for _ in range(iterations):
        logits = -distances * beta[:, None]
        logits[~off_diagonal] = -np.inf
        logits -= logits.max(axis=1, keepdims=True)
        p = np.exp(logits)
        p /= p.sum(axis=1, keepdims=True)
        entropy = -(p * np.log(np.maximum(p, 1e-300))).sum(axis=1)
        too_flat = entropy > target  # spread too wide: raise β
        low = np.where(too_flat, beta, low)
        high = np.where(too_flat, high, beta)
        beta = np.where(np.isinf(high), beta * 2.0, (low + high) / 2.0)
    return p


def tsne(x: np.ndarray, perplexity: float = 30.0, n_iter: int = 600, seed: int = 0) -> np.ndarray:
    """Exact t-SNE (van der Maaten & Hinton, 2008) of ``x`` (n, d) into 2-D.

    Standard schedule: early exaggeration 12 for the first 250 iterations, momentum 0.5 then 0.8, per-parameter
    gains, learning rate max(n / 48, 50) (the usual "auto" choice).

    :param x: (n, d) points, n >= 2
    :param perplexity: effective number of neighbours, clipped to (n − 1) / 3
    :param n_iter: gradient iterations (>= 250)
    :param seed: seed of the initial layout
    :return: (n, 2) embedding
    """
    x = np.asarray(x, dtype=np.float64)
    n = len(x)
    if x.ndim != 2 or n < 2:
        raise ValueError(f"x must be an (n, d) array with n >= 2, got shape {x.shape}")
    if n_iter < 250:
        raise ValueError(f"n_iter must be at least 250 (the early exaggeration phase), got {n_iter}")
    if n == 2:
        return np.array([[-1.0, 0.0], [1.0, 0.0]])
    perplexity = float(min(perplexity, (n - 1) / 3.0))
    sq = (x**2).sum(axis=1)
    distances = np.maximum(sq[:, None] + sq[None, :] - 2.0 * x @ x.T, 0.0)
    distances /= max(distances.max(), 1e-12)
    cond = _affinities(distances, perplexity)
    p = np.maximum((cond + cond.T) / (2.0 * n), 1e-12)
    rng = np.random.default_rng(seed)
    y = rng.normal(0.0, 1e-4, (n, 2))
    velocity = np.zeros_like(y)
    gains = np.ones_like(y)
    lr = max(n / 48.0, 50.0)
    for it in range(n_iter):
        exaggeration, momentum = (12.0, 0.5) if it < 250 else (1.0, 0.8)
        sq_y = (y**2).sum(axis=1)
        num = 1.0 / (1.0 + np.maximum(sq_y[:, None] + sq_y[None, :] - 2.0 * y @ y.T, 0.0))
        np.fill_diagonal(num, 0.0)
        q = np.maximum(num / num.sum(), 1e-12)
        # dC/dy_i = 4 Σ_j w_ij (y_i − y_j) with w = (P − Q) ⊙ num, written as matrix products
        w = (exaggeration * p - q) * num
        grad = 4.0 * (w.sum(axis=1)[:, None] * y - w @ y)
        same_sign = np.sign(grad) == np.sign(velocity)
        gains = np.maximum(np.where(same_sign, gains * 0.8, gains + 0.2), 0.01)
        velocity = momentum * velocity - lr * gains * grad
        y = y + velocity
        y -= y.mean(axis=0)
    return y


# ------------------------------------------------------------------------------------------------ data
def latent_figure_data(
    vae: Any,
    dataset: Any,
    n_pairs: int = 3,
    steps: int = 2,
    delta: float = 0.025,
    dims: tuple[int, int] = (0, 1),
    max_points: int = 300,
    perplexity: float = 30.0,
    seed: int = 0,
) -> dict[str, Any]:
    """Everything the figure shows, as arrays (see the module docstring).

    :param vae: a fitted :class:`~sb3_sequel.vae.SegmentVAE`
    :param dataset: the labeled queries (:class:`~sb3_sequel.dataset.PreferenceDataset`)
    :param n_pairs: how many pairs to highlight (pairs labeled "equal" have no preferred side and are not chosen)
    :param steps: interpolation steps ζ = δ … steps·δ (each < 0.5)
    :param delta: the interpolation increment δ
    :param dims: the two observation dimensions holding the (x, y) position
    :param max_points: at most this many labeled segments in the grey background of the t-SNE
    :param perplexity: t-SNE perplexity
    :param seed: seed of the choice of pairs, the background subsample and the t-SNE layout
    :return: dict with ``embedding`` (M, 2), ``kind`` (M,) strings, ``pair`` (M,) ints (−1 background), ``zeta``
        (M,), ``zetas`` (steps,), and ``paths``: per highlighted pair a dict of (T, 2) arrays ``preferred``, ``other``,
        ``decoded_preferred``, ``decoded_other`` and lists (one per ζ) ``from_preferred``, ``from_other``
    """
    if n_pairs < 1:
        raise ValueError(f"n_pairs must be at least 1, got {n_pairs}")
    if steps < 1:
        raise ValueError(f"steps must be at least 1, got {steps}")
    if delta <= 0 or steps * delta >= 0.5:
        raise ValueError(f"need 0 < delta and steps * delta < 0.5 (at 0.5 both sides meet), got delta={delta}, steps={steps}")
    if len(dataset) == 0:
        raise ValueError("the preference dataset holds no labeled query")
    seg0, seg1 = dataset.segments(0), dataset.segments(1)
    if min(dims) < 0 or max(dims) >= seg0.obs.shape[-1]:  # a negative one would be an action in the decoded features
        raise ValueError(f"dims {dims} must index the observation, 0 to {seg0.obs.shape[-1] - 1}")
    if seg0.length != vae.segment_length:
        raise ValueError(f"the VAE models segments of {vae.segment_length} steps, the dataset holds {seg0.length}")
    rng = np.random.default_rng(seed)
    labels = np.asarray(dataset.labels, dtype=np.float64)
    decided = np.flatnonzero(labels != 0.5)
    if len(decided) == 0:
        raise ValueError("every labeled query is 'equal': there is no preferred segment to highlight")
    chosen = rng.choice(decided, size=min(n_pairs, len(decided)), replace=False)

    mu0, _ = vae.encode(seg0.features(), seg0.mask)
    mu1, _ = vae.encode(seg1.features(), seg1.mask)
    z0, z1 = mu0.cpu().numpy().astype(np.float64), mu1.cpu().numpy().astype(np.float64)
    all_z = np.concatenate([z0, z1])
    background = rng.choice(len(all_z), size=min(max_points, len(all_z)), replace=False)

    zetas = delta * np.arange(1, steps + 1)
    points, kinds, pairs, zeta_of = (
        [all_z[background]],
        ["background"] * len(background),
        [-1] * len(background),
        [0.0] * len(background),
    )
    paths = []
    obs0, obs1 = seg0.obs, seg1.obs
    for k, q in enumerate(chosen):
        pref_first = labels[q] == 0.0  # y = 0: σ0 is preferred
        z_pref, z_other = (z0[q], z1[q]) if pref_first else (z1[q], z0[q])
        o_pref, o_other = (obs0[q], obs1[q]) if pref_first else (obs1[q], obs0[q])
        m_pref, m_other = (seg0.mask[q], seg1.mask[q]) if pref_first else (seg1.mask[q], seg0.mask[q])
        from_pref = np.stack([(1 - z) * z_pref + z * z_other for z in zetas])  # Eq. 6
        from_other = np.stack([(1 - z) * z_other + z * z_pref for z in zetas])  # Eq. 7
        points += [z_pref[None], z_other[None], from_pref, from_other]
        kinds += ["preferred", "other"] + ["from_preferred"] * steps + ["from_other"] * steps
        pairs += [k] * (2 + 2 * steps)
        zeta_of += [0.0, 0.0, *zetas, *zetas]
        # Decoded: both originals (ζ = 0, to tell reconstruction error from interpolation), then Eq. 6, then Eq. 7.
        feats, dmask = vae.decode(np.concatenate([z_pref[None], z_other[None], from_pref, from_other]).astype(np.float32))
        feats, dmask = feats.cpu().numpy(), dmask.cpu().numpy() > 0.5
        xy = [f[m][:, list(dims)] for f, m in zip(feats, dmask, strict=True)]
        paths.append(
            {
                "query": int(q),
                "label": float(labels[q]),
                "preferred": o_pref[m_pref][:, list(dims)],
                "other": o_other[m_other][:, list(dims)],
                "decoded_preferred": xy[0],
                "decoded_other": xy[1],
                "from_preferred": xy[2 : 2 + steps],
                "from_other": xy[2 + steps :],
            }
        )
    z_all = np.concatenate(points)
    # Raw encoder means: the interpolations of Eq. 6-7 live in this geometry (per-dimension scaling would blow up
    # the noise of collapsed latent dimensions).
    embedding = tsne(z_all, perplexity=perplexity, seed=seed)
    return {
        "embedding": embedding,
        "kind": np.array(kinds),
        "pair": np.array(pairs),
        "zeta": np.array(zeta_of),
        "zetas": zetas,
        "paths": paths,
    }


# ------------------------------------------------------------------------------------------------ figure
def plot_latent(data: dict[str, Any], title: str = "") -> Any:
    """A matplotlib Figure of :func:`latent_figure_data`'s output (no pyplot state involved)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    from matplotlib.lines import Line2D

    paths = data["paths"]
    steps = len(data["zetas"])
    ramp_p, ramp_o = _ramp(FROM_PREFERRED, steps), _ramp(FROM_OTHER, steps)
    n = len(paths)
    fig = Figure(figsize=(5.0 + 4.2 * n, 4.6), layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(1, 1 + n, squeeze=False)[0]
    emb, kind, pair, zeta = data["embedding"], data["kind"], data["pair"], data["zeta"]

    ax = axes[0]
    bg = kind == "background"
    ax.scatter(emb[bg, 0], emb[bg, 1], s=8, c="#b0b0b0", alpha=0.6, linewidths=0, label="labeled segments")
    for k in range(n):
        sel = pair == k
        idx = np.flatnonzero(sel)
        pref, other = idx[kind[idx] == "preferred"][0], idx[kind[idx] == "other"][0]
        ax.plot(emb[[pref, other], 0], emb[[pref, other], 1], color="#606060", lw=0.6, alpha=0.5)
        for j, z in enumerate(data["zetas"]):
            for name, ramp in (("from_preferred", ramp_p), ("from_other", ramp_o)):
                i = idx[(kind[idx] == name) & np.isclose(zeta[idx], z)]
                ax.scatter(emb[i, 0], emb[i, 1], s=36, color=ramp[j], edgecolors="k", linewidths=0.4, zorder=3)
        ax.scatter(*emb[pref], s=70, color=PREFERRED, edgecolors="k", linewidths=0.6, zorder=4)
        ax.scatter(*emb[other], s=70, color=OTHER, edgecolors="k", linewidths=0.6, zorder=4)
        ax.annotate(str(k + 1), emb[pref], textcoords="offset points", xytext=(5, 5), fontsize=9)
    ax.set_title("t-SNE of encoded queries")
    ax.set_xticks([])
    ax.set_yticks([])

    for k, info in enumerate(paths):
        ax = axes[1 + k]
        ax.plot(*info["preferred"].T, color=PREFERRED, lw=2.2)
        ax.plot(*info["other"].T, color=OTHER, lw=2.2)
        for xy, color in ((info["decoded_preferred"], PREFERRED), (info["decoded_other"], OTHER)):
            if len(xy):
                ax.plot(*xy.T, color=color, lw=1.2, ls=":")
        for j in range(steps):
            for xy, color in ((info["from_preferred"][j], ramp_p[j]), (info["from_other"][j], ramp_o[j])):
                if len(xy):
                    ax.plot(*xy.T, color=color, lw=1.4, ls="--")
        for xy, color in ((info["preferred"], PREFERRED), (info["other"], OTHER)):
            if len(xy):
                ax.scatter(*xy[0], s=25, color=color, marker="o", zorder=3)  # start of the segment
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_title(f"pair {k + 1} (query {info['query']}): decoded (x, y) paths")
        ax.set_xlabel("x")
        ax.set_ylabel("y")

    handles = [
        Line2D([], [], color=PREFERRED, lw=2.2, label="preferred segment"),
        Line2D([], [], color=OTHER, lw=2.2, label="non-preferred segment"),
        Line2D([], [], color="#555555", lw=1.2, ls=":", label="decoded (ζ = 0)"),
    ]
    for j, z in enumerate(data["zetas"]):
        handles.append(Line2D([], [], color=ramp_p[j], ls="--", label=f"ζ = {z:g} from preferred"))
    for j, z in enumerate(data["zetas"]):
        handles.append(Line2D([], [], color=ramp_o[j], ls="--", label=f"ζ = {z:g} from non-preferred"))
    fig.legend(handles=handles, loc="outside lower center", ncol=min(len(handles), 7), fontsize=8, frameon=False)
    if title:
        fig.suptitle(title)
    return fig


def save_figure(fig: Any, path: str | os.PathLike, dpi: int = 120) -> str:
    """Write the figure as a PNG, atomically."""
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi)
    atomic_write_bytes(path, buf.getvalue())
    return os.fspath(path)


# ------------------------------------------------------------------------------------------------ CLI
def latent_parser(parser: argparse.ArgumentParser | None = None) -> argparse.ArgumentParser:
    """The arguments of ``sb3-sequel latent`` (pass a subparser to add them to it)."""
    parser = parser or argparse.ArgumentParser(prog="sb3-sequel latent")
    parser.description = "Draw the VAE latent space of a run's labeled queries and their interpolations (paper Fig. 4)."
    parser.add_argument("run_dir", metavar="RUN_DIR", help="run directory holding vae.pt and preferences.npz/json")
    parser.add_argument("--out", default=None, help="PNG to write (default: RUN_DIR/latent.png)")
    parser.add_argument("--pairs", type=int, default=3, help="labeled pairs to highlight (default 3)")
    parser.add_argument("--steps", type=int, default=2, help="interpolation steps zeta = delta ... steps*delta (default 2)")
    parser.add_argument("--delta", type=float, default=0.025, help="interpolation increment delta (paper: 0.025)")
    parser.add_argument(
        "--dims",
        type=int,
        nargs=2,
        default=(0, 1),
        metavar=("X", "Y"),
        help="observation dimensions of the (x, y) position (SocialNav: 0 1)",
    )
    parser.add_argument("--max-points", type=int, default=300, help="labeled segments in the t-SNE background")
    parser.add_argument("--perplexity", type=float, default=30.0, help="t-SNE perplexity")
    parser.add_argument("--seed", type=int, default=0, help="seed of the pair choice and the t-SNE layout")
    return parser


def latent_main(argv: list[str] | None = None) -> int:
    """``sb3-sequel latent RUN_DIR``: write the latent-space figure of a run; returns the exit status."""
    return run_latent(latent_parser().parse_args(argv))


def run_latent(args: argparse.Namespace) -> int:
    """Body of ``sb3-sequel latent`` for already parsed arguments (see :func:`latent_parser`)."""
    from sb3_sequel.dataset import PreferenceDataset
    from sb3_sequel.vae import SegmentVAE

    vae_path = os.path.join(args.run_dir, "vae.pt")
    prefs = os.path.join(args.run_dir, "preferences")
    for path in (vae_path, prefs + ".json", prefs + ".npz"):
        if not os.path.exists(path):
            print(
                f"error: {path} does not exist (the latent picture needs a SEQUEL run: augmentation='sequel')", file=sys.stderr
            )
            return 2
    try:
        vae = SegmentVAE.load(vae_path)
        dataset = PreferenceDataset.load(prefs)
        data = latent_figure_data(
            vae, dataset, args.pairs, args.steps, args.delta, tuple(args.dims), args.max_points, args.perplexity, args.seed
        )
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    out = args.out or os.path.join(args.run_dir, "latent.png")
    fig = plot_latent(data, title=f"{os.path.basename(os.path.abspath(args.run_dir))}: {len(dataset)} labeled queries")
    save_figure(fig, out)
    print(f"[sb3-sequel] wrote {out}", flush=True)
    return 0
