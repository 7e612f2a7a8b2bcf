"""The true reward of benchmark envs as a function of a segment's features, for diagnostics only.

SEQUEL stores decoded segments with the label of the query they came from, and SURF labels unlabeled pairs with the
reward model's own prediction: neither label is checked by anyone. Where the env's reward can be computed from the
observation and the action of a step, the callback can say how often those labels are right (``true_reward`` of
:class:`~sb3_sequel.PreferenceCallback`; logged as ``preference/synthesized_label_agreement`` and
``preference/pseudo_label_agreement``). The learner never sees these functions.

A feature row is the flat observation s_t followed by the flat action a_t (:mod:`sb3_sequel.spaces`). The MuJoCo v5
rewards below use the velocity in s_t, at the start of the step; the env pays the velocity averaged over the step
(Reacher: the distance after it), so they agree closely but not exactly: on 10-step segments of a random policy
they order pairs as the env's own rewards do in 94% (HalfCheetah, Hopper) to 98% (Reacher) of the pairs, which
``tests/test_true_reward.py`` checks. Envs whose reward needs more than (s_t, a_t), such as InvertedPendulum's
(0 on the step where the pole falls, known only from s_t+1), are left out.

=========================  ===============================================================  ======================
env                        reward from (s_t, a_t)                                           obs index used
=========================  ===============================================================  ======================
``HalfCheetah-v5``         x-velocity − 0.1 · |a|²                                           8 (qvel[0])
``Hopper-v5``              1 (healthy) + x-velocity − 1e-3 · |a|²                           5 (qvel[0])
``Walker2d-v5``            1 (healthy) + x-velocity − 1e-3 · |a|²                           8 (qvel[0])
``Swimmer-v5``             x-velocity − 1e-4 · |a|²                                          3 (qvel[0])
``Reacher-v5``             −|fingertip − target| − |a|²                                     8, 9
=========================  ===============================================================  ======================
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

#: (…, obs_dim + act_dim) features → (…) rewards
FeatureReward = Callable[[np.ndarray, int], np.ndarray]


def _ctrl(features: np.ndarray, obs_dim: int) -> np.ndarray:
    return np.square(features[..., obs_dim:]).sum(axis=-1)


def half_cheetah(features: np.ndarray, obs_dim: int) -> np.ndarray:
    return features[..., 8] - 0.1 * _ctrl(features, obs_dim)


def hopper(features: np.ndarray, obs_dim: int) -> np.ndarray:
    return 1.0 + features[..., 5] - 1e-3 * _ctrl(features, obs_dim)


def walker2d(features: np.ndarray, obs_dim: int) -> np.ndarray:
    return 1.0 + features[..., 8] - 1e-3 * _ctrl(features, obs_dim)


def swimmer(features: np.ndarray, obs_dim: int) -> np.ndarray:
    return features[..., 3] - 1e-4 * _ctrl(features, obs_dim)


def reacher(features: np.ndarray, obs_dim: int) -> np.ndarray:
    return -np.linalg.norm(features[..., 8:10], axis=-1) - _ctrl(features, obs_dim)


#: env id → (reward function, obs_dim it expects)
TRUE_REWARDS: dict[str, tuple[FeatureReward, int]] = {
    "HalfCheetah-v5": (half_cheetah, 17),
    "Hopper-v5": (hopper, 11),
    "Walker2d-v5": (walker2d, 17),
    "Swimmer-v5": (swimmer, 8),
    "Reacher-v5": (reacher, 10),
}


def for_env(env_id: str | None, obs_dim: int) -> FeatureReward | None:
    """The reward function of ``env_id`` (None when it has none, or when the observation is not the default one)."""
    found = TRUE_REWARDS.get(env_id or "")
    if found is None or found[1] != obs_dim:
        return None
    return found[0]


def segment_returns(reward: FeatureReward, features: np.ndarray, mask: np.ndarray, obs_dim: int) -> np.ndarray:
    """(N,) returns of segments (N, L, D) under ``reward``, each step weighted by its mask (soft for decoded ones)."""
    return (reward(np.asarray(features, dtype=np.float64), obs_dim) * np.asarray(mask, dtype=np.float64)).sum(axis=1)


def label_agreement(labels: np.ndarray, return0: np.ndarray, return1: np.ndarray) -> tuple[float, int]:
    """The share of pairs whose label (1: σ1 better, 0: σ0 better) the true returns agree with, and how many counted.

    Pairs whose true returns are equal, and labels of 0.5, are left out. NaN when none is left.
    """
    labels = np.asarray(labels, dtype=np.float64)
    diff = np.asarray(return1, dtype=np.float64) - np.asarray(return0, dtype=np.float64)
    counted = (labels != 0.5) & (diff != 0)
    if not counted.any():
        return float("nan"), 0
    agree = (labels[counted] == 1.0) == (diff[counted] > 0)
    return float(agree.mean()), int(counted.sum())
