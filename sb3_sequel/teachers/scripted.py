"""The simulated teacher of B-Pref: labels from the true rewards, with human-like noise."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from sb3_sequel.segments import Segments
from sb3_sequel.teachers.base import Teacher
from sb3_sequel.utils import check_choice, check_range

#: The named teachers of B-Pref (Lee et al. 2021).
PRESETS: dict[str, dict[str, float]] = {
    "oracle": {},
    "mistake": {"eps_mistake": 0.1},
    "noisy": {"beta": 1.0},
    "skip": {"eps_skip": 0.1},
    "myopic": {"gamma": 0.9},
    "equal": {"eps_equal": 0.1},
}


class ScriptedTeacher(Teacher):
    """A scripted oracle that prefers the segment with the higher (weighted) true return, with B-Pref's noise model.

    For a query (σ0, σ1) with true step rewards r, in this order:

    1. **skip**: the query is dropped (NaN) when both returns are below ``eps_skip × margin``, with the margin's
       sign as in B-Pref: where the mean return is negative (SocialNav), only queries whose two segments are both
       worse than ``eps_skip ×`` that mean are skipped (a threshold of ``eps_skip × |margin|`` would skip them all);
    2. **myopic**: step t of a segment of length H is weighted γ^(H−1−t) (later steps count more);
    3. **rationality**: with β = ∞ the label is 1 if R1 > R0, 0 if R0 > R1 (0.5 on an exact tie); otherwise
       y ~ Bernoulli(softmax(β·[R0, R1])[1]);
    4. **mistake**: a 0/1 label is flipped with probability ``eps_mistake``;
    5. **equal**: the label becomes 0.5 when |R0 − R1| < ``eps_equal × |margin|``, with the plain (unweighted)
       returns, as B-Pref (its equal test comes before the myopic weighting).

    ``margin`` is the mean true return of recent segments (B-Pref: mean episode return × segment length /
    episode length), given by the callback through :meth:`set_margin` before each session; until it is given,
    the mean return of the queried segments is used. Each ε multiplies the margin once (B-Pref applies
    it twice, a known bug).

    :param preset: one of ``oracle``, ``mistake``, ``noisy``, ``skip``, ``myopic``, ``equal``; explicit arguments
        override the preset's values
    :param beta: rationality β > 0, or ``math.inf`` / −1 for a perfectly rational teacher
    :param gamma: myopic discount in (0, 1]
    :param eps_mistake: probability of flipping a label, in [0, 1]
    :param eps_skip: skip threshold as a fraction of the margin, ≥ 0
    :param eps_equal: equal threshold as a fraction of the margin, ≥ 0
    :param seed: seed of the teacher's own random generator
    """

    def __init__(
        self,
        preset: str = "oracle",
        beta: float | None = None,
        gamma: float | None = None,
        eps_mistake: float | None = None,
        eps_skip: float | None = None,
        eps_equal: float | None = None,
        seed: int | None = 0,
    ) -> None:
        check_choice("preset", preset, PRESETS)
        params: dict[str, Any] = {"beta": math.inf, "gamma": 1.0, "eps_mistake": 0.0, "eps_skip": 0.0, "eps_equal": 0.0}
        params.update(PRESETS[preset])
        for key, value in (
            ("beta", beta),
            ("gamma", gamma),
            ("eps_mistake", eps_mistake),
            ("eps_skip", eps_skip),
            ("eps_equal", eps_equal),
        ):
            if value is not None:
                params[key] = value
        if params["beta"] == -1:
            params["beta"] = math.inf
        if not (isinstance(params["beta"], (int, float)) and not isinstance(params["beta"], bool) and params["beta"] > 0):
            raise ValueError(f"beta must be > 0, or math.inf / -1 for a perfectly rational teacher, got {params['beta']!r}")
        check_range("gamma", params["gamma"], 0.0, 1.0, low_inclusive=False)
        check_range("eps_mistake", params["eps_mistake"], 0.0, 1.0)
        check_range("eps_skip", params["eps_skip"], 0.0, None)
        check_range("eps_equal", params["eps_equal"], 0.0, None)
        self.preset = preset
        self.beta = float(params["beta"])
        self.gamma = float(params["gamma"])
        self.eps_mistake = float(params["eps_mistake"])
        self.eps_skip = float(params["eps_skip"])
        self.eps_equal = float(params["eps_equal"])
        self.seed = seed
        self.rng = np.random.default_rng(seed)
        self.margin: float | None = None
        self.name = f"scripted:{preset}"

    def config(self) -> dict[str, Any]:
        """The preset and the resolved noise parameters (a teacher built from them answers the same)."""
        return {
            "type": "scripted",
            "preset": self.preset,
            "beta": self.beta,
            "gamma": self.gamma,
            "eps_mistake": self.eps_mistake,
            "eps_skip": self.eps_skip,
            "eps_equal": self.eps_equal,
            "seed": self.seed,
        }

    @classmethod
    def oracle(cls, seed: int | None = 0) -> ScriptedTeacher:
        """The noiseless teacher used to measure reward accuracy."""
        return cls("oracle", seed=seed)

    def set_margin(self, margin: float) -> None:
        """The mean true return of recent segments (signed: it sets the skip threshold's sign)."""
        self.margin = float(margin)

    def weighted_returns(self, seg: Segments) -> np.ndarray:
        """Returns with the myopic weights γ^(H−1−t) applied."""
        if self.gamma == 1.0:
            return seg.rewards.sum(axis=1).astype(np.float64)
        h = seg.length
        weights = self.gamma ** np.arange(h - 1, -1, -1, dtype=np.float64)
        return seg.rewards.astype(np.float64) @ weights

    def label(self, seg0: Segments, seg1: Segments) -> np.ndarray:
        n = len(seg0)
        if len(seg1) != n:
            raise ValueError(f"seg0 and seg1 must hold the same number of segments, got {n} and {len(seg1)}")
        raw0, raw1 = seg0.returns().astype(np.float64), seg1.returns().astype(np.float64)
        margin = self.margin if self.margin is not None else float(np.mean(np.concatenate([raw0, raw1]))) if n else 0.0
        r0, r1 = self.weighted_returns(seg0), self.weighted_returns(seg1)
        if math.isinf(self.beta):
            labels = np.where(r1 > r0, 1.0, np.where(r0 > r1, 0.0, 0.5))
        else:
            z = np.clip(self.beta * (r1 - r0), -50, 50)
            p1 = 1.0 / (1.0 + np.exp(-z))
            labels = (self.rng.random(n) < p1).astype(np.float64)
        if self.eps_mistake > 0:
            flip = (self.rng.random(n) < self.eps_mistake) & (labels != 0.5)
            labels = np.where(flip, 1.0 - labels, labels)
        if self.eps_equal > 0:
            labels = np.where(np.abs(raw1 - raw0) < self.eps_equal * abs(margin), 0.5, labels)
        if self.eps_skip > 0:
            labels = np.where(np.maximum(raw0, raw1) < self.eps_skip * margin, np.nan, labels)
        return labels
