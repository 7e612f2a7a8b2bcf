"""Unsupervised pre-training before preference learning: a particle-based state-entropy reward (PEBBLE).

PEBBLE (Lee, Smith & Abbeel, ICML 2021, Sec. 4.1) starts preference learning only after a phase in which the agent
maximizes the entropy of its state visitation, so that the first queries compare diverse behaviour instead of a
motionless robot. The entropy is estimated with a k-nearest-neighbour (particle) estimator
(Kozachenko & Leonenko 1987; Singh et al. 2003): a state far from its k-th nearest neighbour among the states visited
lies in a sparsely visited region, and the intrinsic reward grows with that distance,

    r_int(s) = log(1 + ||s − s^(k)||) / σ,

in PEBBLE's Eq. 3 form r_int(s) = log(c + ||s − s^(k)||) with c = 1, divided by the running standard deviation σ of
the values paid so far (PEBBLE normalizes the same way); s^(k) is the k-th nearest neighbour of s among recently
visited states. :class:`StateEntropyReward` computes it for a batch of states at
once against a FIFO of the last ``capacity`` states, in chunks, which costs O(n × capacity × d) per step: cheap on a
CPU for the sizes used here (8 envs × 10,000 states × 39 dims).

After the phase, PEBBLE re-initializes the critic of the off-policy agent (its Q-values estimate the intrinsic
return) and relabels the replay buffer with the learned reward; :func:`reset_critic` does the first, the callback's
relabelling after its first session the second.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import torch

from sb3_sequel.utils import check_int


def knn_distances(queries: np.ndarray, references: np.ndarray, k: int, exclude_self: bool = False,
                  chunk: int = 2048) -> np.ndarray:  # fmt: skip
    """Euclidean distance from each query to its k-th nearest reference, computed in chunks of queries.

    :param queries: (n, d)
    :param references: (m, d)
    :param k: which neighbour (1 = the nearest)
    :param exclude_self: the queries are the references (same rows, same order): a row is not its own neighbour
    """
    k = check_int("k", k, 1)
    queries, references = np.asarray(queries, np.float64), np.asarray(references, np.float64)
    kth = k + 1 if exclude_self else k
    if len(references) < kth:
        raise ValueError(f"k={k} needs at least {kth} reference states, got {len(references)}")
    ref_sq = (references**2).sum(1)
    out = np.empty(len(queries))
    for start in range(0, len(queries), chunk):
        q = queries[start : start + chunk]
        d2 = np.maximum((q**2).sum(1)[:, None] + ref_sq[None, :] - 2.0 * q @ references.T, 0.0)
        out[start : start + len(q)] = np.sqrt(np.partition(d2, kth - 1, axis=1)[:, kth - 1])
    return out


def knn_entropy(samples: np.ndarray, k: int = 5) -> float:
    """The Kozachenko-Leonenko estimate of the differential entropy (nats) of the distribution ``samples`` (n, d)
    were drawn from: ψ(n) − ψ(k) + log V_d + d · mean(log ε_i), with ε_i the distance of sample i to its k-th
    nearest other sample and V_d the volume of the unit d-ball. The intrinsic reward maximizes its last term."""
    x = np.asarray(samples, np.float64)
    n, d = x.shape
    eps = knn_distances(x, x, k, exclude_self=True)
    log_unit_ball = d / 2 * math.log(math.pi) - math.lgamma(d / 2 + 1)
    return float(_digamma(n) - _digamma(k) + log_unit_ball + d * np.mean(np.log(np.maximum(eps, 1e-300))))


def _digamma(n: int) -> float:
    """ψ(n) for a positive integer: −γ + Σ_{i<n} 1/i."""
    return -0.5772156649015329 + float(np.sum(1.0 / np.arange(1, n)))


class StateEntropyReward:
    """PEBBLE's intrinsic reward for a batch of visited states (see the module docstring).

    Each call pays ``log(1 + distance to the k-th nearest of the last capacity states) / running std`` and then adds
    the states to that memory. Until ``k`` states are remembered the reward is 0.

    :param obs_dim: size of a (flattened) state
    :param k: the neighbour (PEBBLE: 5)
    :param capacity: how many recent states the neighbours are looked up among
    """

    #: the recent states the callback's estimate looks its neighbours up among
    CAPACITY = 10_000

    def __init__(self, obs_dim: int, k: int = 5, capacity: int = CAPACITY) -> None:
        self.k = check_int("pretrain_k", k, 1)
        self.capacity = check_int("capacity", capacity, self.k + 1)
        self.memory = np.zeros((self.capacity, check_int("obs_dim", obs_dim, 1)), np.float32)
        self.size = 0
        self.pos = 0
        self._count, self._mean, self._m2 = 0, 0.0, 0.0  # Welford's running moments of log(1 + distance)
        self.paid = 0

    def __call__(self, states: np.ndarray) -> np.ndarray:
        states = np.asarray(states, np.float32)
        if self.size >= self.k:
            dist = np.log1p(knn_distances(states, self.memory[: self.size], self.k))
            for value in dist:
                self._count += 1
                delta = value - self._mean
                self._mean += delta / self._count
                self._m2 += delta * (value - self._mean)
            std = math.sqrt(self._m2 / self._count) if self._count > 1 else 0.0
            rewards = (dist / std if std > 0 else np.zeros(len(states))).astype(np.float32)
        else:
            rewards = np.zeros(len(states), np.float32)
        for row in states:
            self.memory[self.pos] = row
            self.pos = (self.pos + 1) % self.capacity
            self.size = min(self.size + 1, self.capacity)
        self.paid += len(states)
        return rewards

    @property
    def std(self) -> float:
        """The running standard deviation that log(1 + distance) is divided by."""
        return math.sqrt(self._m2 / self._count) if self._count > 1 else 0.0


def reset_critic(algorithm: Any) -> bool:
    """Re-initialize the critic (and its target, and its optimizer) of an off-policy SB3 agent (SAC, TD3, TQC):
    after the pre-training its Q-values estimate the intrinsic return, which the learned reward replaces. A features
    extractor the critic shares with the actor (``share_features_extractor=True``) is the actor's too and is kept.
    Returns whether there was a critic to reset."""
    policy = getattr(algorithm, "policy", None)
    critic, target = getattr(policy, "critic", None), getattr(policy, "critic_target", None)
    if not isinstance(critic, torch.nn.Module) or not isinstance(target, torch.nn.Module):
        return False
    # a seeded re-initialization that leaves the agent's own random streams where they were: the CPU's and every GPU's
    # (torch.manual_seed seeds them all; the reward model may be on a GPU while the agent is not)
    gpus = list(range(torch.cuda.device_count())) if torch.cuda.is_initialized() else []
    # modules the critic shares with the actor (SAC/TD3 with share_features_extractor=True) keep the actor's weights
    actor = getattr(policy, "actor", None)
    shared = {id(m) for m in actor.modules()} if isinstance(actor, torch.nn.Module) else set()
    with torch.random.fork_rng(devices=gpus):
        torch.manual_seed(int(getattr(algorithm, "seed", None) or 0) + 7919)
        for module in critic.modules():
            reset = getattr(module, "reset_parameters", None)
            if module is not critic and id(module) not in shared and callable(reset):
                reset()
    target.load_state_dict(critic.state_dict())
    optimizer = getattr(critic, "optimizer", None)
    if optimizer is not None:
        optimizer.state.clear()
    return True


def end_pretraining(wrapper: Any, algorithm: Any) -> dict[str, float]:
    """End the state-entropy phase of ``wrapper`` (a :class:`~sb3_sequel.PreferenceRewardWrapper`): it stops paying
    the intrinsic reward and the critic of ``algorithm`` is re-initialized (:func:`reset_critic`). Returns what the
    phase did: ``pretrain_steps`` (transitions paid), ``pretrain_critic_reset`` (1 or 0), ``pretrain_entropy_std``."""
    exploration, wrapper.exploration = wrapper.exploration, None
    if exploration is None:
        raise ValueError("end_pretraining needs a wrapper whose exploration reward is set")
    reset = reset_critic(algorithm)
    return {"pretrain_steps": float(exploration.paid), "pretrain_critic_reset": float(reset),
            "pretrain_entropy_std": exploration.std}  # fmt: skip
