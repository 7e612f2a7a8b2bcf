"""The learned reward of an on-policy rollout, computed in one batch at the rollout's end.

An on-policy algorithm (PPO, A2C, TRPO, RecurrentPPO, MaskablePPO) reads a rollout's rewards only when it has
collected all of them: SB3 stores each step's reward in its rollout buffer and computes the returns and GAE
advantages after the last step. During a rollout the paid reward cannot change (a new reward is published at a
rollout's end, :class:`~sb3_sequel.PreferenceCallback`), so its ``n_steps × n_envs`` rewards can be computed at the
end as one matrix product instead of one ensemble forward per step: the same rewards, at a fraction of the cost
(one forward of one row per step was most of what the wrapper added to a step).

How (``reward_per_rollout=True``, the default):

1. At the rollout's start :meth:`PreferenceRewardWrapper.begin_rollout` makes the env pay a placeholder 0 and keep
   every step's (s_t, a_t) and done flags. The state of a ``VecNormalize`` above the wrapper (its running return and
   return statistics) is copied.
2. At the rollout's end, before anything else reads the buffer, :meth:`RolloutReward.finish` computes the rewards
   r̂(s_t, a_t) of all the steps in one batch; replays ``VecNormalize``'s reward normalization over them from the copied
   state, step by step as it would have run (the statistics it ends with are those of paying r̂ step by step); and
   adds them to the buffer's rewards (which hold SB3's bootstrap γ·V(s_T) of truncated episodes on top of the 0),
   returns and advantages. GAE is linear in the rewards: the advantages change by the GAE of the reward change,
   ``ΔA_t = Δr_t + γλ (1 − start_{t+1}) ΔA_{t+1}``, and the returns (advantages + values) by the same.

It is used only where the result is the same as paying step by step: an ``OnPolicyAlgorithm`` whose wrappers above
the :class:`~sb3_sequel.PreferenceRewardWrapper` pass the reward through or are one ``VecNormalize``
(:data:`TRANSPARENT`; a ``VecMonitor`` above it would record the placeholders), a learned reward being paid (not
PEBBLE's exploration reward, which depends on every state so far, nor the 0 before the first session), and a
rollout of at most :data:`MAX_FLOATS` input values (the wrapper keeps its own copy of the raw observations). Else
the env pays step by step, as it does without the callback.

What others see during a rollout: a callback reading ``locals["rewards"]`` or ``VecNormalize.get_original_reward()``
sees the placeholder, and so does one ordered *before* the PreferenceCallback in a ``CallbackList`` that reads the
rollout buffer at the rollout's end; a ``VecNormalize`` saved mid-rollout (``CheckpointCallback(save_vecnormalize=
True)``, RL Zoo's ``SaveVecNormalizeCallback`` at a new best evaluation) holds return statistics updated with the
placeholders since the rollout's start (its observation statistics are exact; the rollout's end puts the return
statistics right, and a save at a rollout's end or after ``learn()`` is exact). For any of these, set
``reward_per_rollout=False``.

A ``learn()`` that raises mid-rollout (Ctrl-C) calls no callback at its end: the env's next step is still kept (and
paid 0), the one after gives the rollout up (a warning) and is paid step by step; the next ``learn()`` replays a
``VecNormalize`` over the steps given up (its return statistics as if they had been paid; the step after the
interrupt counts as the rollout's).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np
from stable_baselines3.common.on_policy_algorithm import OnPolicyAlgorithm
from stable_baselines3.common.vec_env import (
    VecEnvWrapper,
    VecExtractDictObs,
    VecFrameStack,
    VecNormalize,
    VecTransposeImage,
    VecVideoRecorder,
)

if TYPE_CHECKING:
    from sb3_sequel.wrapper import PreferenceRewardWrapper

#: wrappers above the PreferenceRewardWrapper that pass the reward through unchanged (VecNormalize is replayed);
#: not VecCheckNan, which checks the reward paid (it would check the placeholders)
TRANSPARENT = (VecExtractDictObs, VecFrameStack, VecTransposeImage, VecVideoRecorder)
#: the most input values (rows × (obs_dim + act_dim)) a rollout keeps for its batch: 64 Mi floats, 256 MiB
MAX_FLOATS = 2**26


@dataclass
class PendingRollout:
    """What the wrapper keeps of a rollout whose rewards are computed at its end: (s_t, a_t) and the done flags of
    every step, and the rewards of the steps computed so far (a reward published mid-rollout computes the steps
    before it with the reward paid until then, :meth:`PreferenceRewardWrapper.publish`)."""

    obs: np.ndarray
    actions: np.ndarray
    dones: np.ndarray
    rewards: np.ndarray
    steps: int = 0
    computed: int = 0
    #: the steps the algorithm's loop has acknowledged (its callback's ``on_step``), when it must (``heartbeat``)
    acknowledged: int = 0
    heartbeat: bool = False

    @classmethod
    def allocate(cls, n_steps: int, n_envs: int, obs_dim: int, act_dim: int) -> PendingRollout:
        return cls(
            np.zeros((n_steps, n_envs, obs_dim), np.float32),
            np.zeros((n_steps, n_envs, act_dim), np.float32),
            np.zeros((n_steps, n_envs), bool),
            np.zeros((n_steps, n_envs), np.float32),
        )

    @property
    def left(self) -> bool:
        """Whether the loop that kept it has left it: it is full, or a step went unacknowledged (``heartbeat``)."""
        return self.steps == len(self.obs) or (self.heartbeat and self.acknowledged != self.steps)

    def add(self, obs: np.ndarray, actions: np.ndarray, dones: np.ndarray) -> None:
        t = self.steps
        self.obs[t] = obs
        self.actions[t] = actions
        self.dones[t] = dones
        self.steps = t + 1


@dataclass
class VecNormalizeState:
    """The reward side of a ``VecNormalize`` at a rollout's start: its running returns and return statistics."""

    returns: np.ndarray
    mean: Any
    var: Any
    count: float

    @classmethod
    def of(cls, vn: VecNormalize) -> VecNormalizeState:
        rms = vn.ret_rms
        return cls(np.array(vn.returns, copy=True), np.copy(rms.mean), np.copy(rms.var), float(rms.count))

    def replay(self, vn: VecNormalize, rewards: np.ndarray, dones: np.ndarray) -> np.ndarray:
        """Restore ``vn`` to this state and run its reward normalization over ``rewards`` (T, n_envs) step by step, as
        its ``step_wait`` would have: what it returns for each step (T, n_envs); ``vn`` ends as after the last step."""
        vn.returns = np.array(self.returns, copy=True)
        vn.ret_rms.mean, vn.ret_rms.var, vn.ret_rms.count = np.copy(self.mean), np.copy(self.var), self.count
        out = np.empty(rewards.shape, np.float64)
        for t in range(len(rewards)):
            if vn.training:
                vn._update_reward(rewards[t])
            out[t] = vn.normalize_reward(rewards[t])
            vn.returns[dones[t]] = 0
        return out


def wrappers_above(top: Any, wrapper: PreferenceRewardWrapper) -> list[VecEnvWrapper] | None:
    """The VecEnv wrappers from ``top`` down to ``wrapper`` (excluded); None when ``wrapper`` is not below ``top``."""
    above, venv = [], top
    while venv is not wrapper:
        if not isinstance(venv, VecEnvWrapper):
            return None
        above.append(venv)
        venv = venv.venv
    return above


@dataclass
class RolloutReward:
    """The callback's side of rollout-end rewards (see the module docstring): decides at each rollout's start whether
    the rollout's rewards are computed at its end, and fills them into the rollout buffer there.

    ``rollouts`` counts the rollouts whose rewards were computed at their end, ``steps`` their steps (per env); both
    are logged (``preference/rollout_reward_rollouts``) so that a run shows it happened.
    """

    enabled: bool = True
    vec_normalize: VecNormalize | None = None
    state: VecNormalizeState | None = None
    active: bool = False
    rollouts: int = 0
    steps: int = 0
    #: why the last rollout paid its reward step by step (None: it did not)
    reason: str | None = field(default=None)

    def start(self, model: Any, wrapper: PreferenceRewardWrapper) -> bool:
        """At a rollout's start: make ``wrapper`` keep the rollout for its end when the result is the same."""
        abandoned = wrapper.take_abandoned_rollout()  # steps a learn() that raised mid-rollout left behind
        if abandoned is not None:
            self._replay_statistics(*abandoned)
        self.active, self.state, self.vec_normalize = False, None, None
        self.reason = self._refusal(model, wrapper)
        if self.reason is not None:
            return False
        buffer = model.rollout_buffer
        wrapper.begin_rollout(buffer.buffer_size, heartbeat=True)
        if self.vec_normalize is not None:
            self.state = VecNormalizeState.of(self.vec_normalize)
        self.active = True
        return True

    def _refusal(self, model: Any, wrapper: PreferenceRewardWrapper) -> str | None:
        if not self.enabled:
            return "reward_per_rollout=False"
        if not isinstance(model, OnPolicyAlgorithm):
            return "not an on-policy algorithm"
        if not wrapper.training or wrapper.exploration is not None:
            return "exploration reward" if wrapper.exploration is not None else "wrapper not training"
        if wrapper.reward_snapshot is None and wrapper.reward_model is None:
            return "no reward model yet"
        above = wrappers_above(model.get_env(), wrapper)
        if above is None:
            return "wrapper not below the agent's env"
        normalizers = [w for w in above if isinstance(w, VecNormalize)]
        others = [w for w in above if not isinstance(w, (VecNormalize, *TRANSPARENT))]
        if others or len(normalizers) > 1:
            return f"{type((others or normalizers)[0]).__name__} above the wrapper"
        buffer = getattr(model, "rollout_buffer", None)
        if buffer is None or buffer.rewards.shape != (buffer.buffer_size, wrapper.num_envs):
            return "rollout buffer of another shape"
        if buffer.buffer_size * wrapper.num_envs * wrapper.flattener.input_dim > MAX_FLOATS:
            return "rollout too large to keep"
        self.vec_normalize = normalizers[0] if normalizers else None
        return None

    def finish(self, model: Any, wrapper: PreferenceRewardWrapper) -> int:
        """At the rollout's end: compute its rewards and put them into the rollout buffer (rewards, advantages and
        returns); returns the number of steps (per env), 0 when this rollout paid step by step."""
        if not self.active:
            return 0
        self.active = False
        if not wrapper.rollout_pending:
            raise RuntimeError(
                "the rollout kept for its end was given up during it (the env was reset, or stepped more often than "
                "the rollout buffer holds): something stepped or reset the training env outside the rollout; set "
                "reward_per_rollout=False"
            )
        rewards, dones = wrapper.end_rollout()
        buffer = model.rollout_buffer
        if len(rewards) != buffer.buffer_size or buffer.pos != buffer.buffer_size:
            raise RuntimeError(
                f"the rollout kept {len(rewards)} steps for its rewards, the rollout buffer holds {buffer.pos} of "
                f"{buffer.buffer_size}: something stepped the env outside the rollout; set reward_per_rollout=False"
            )
        paid = rewards if self.vec_normalize is None else self._replay(rewards, dones)
        add_rewards(buffer, paid)
        self.rollouts += 1
        self.steps += len(rewards)
        return len(rewards)

    def abandon(self, wrapper: PreferenceRewardWrapper) -> None:
        """A rollout that ended early (the training stopped mid-rollout): its rewards are computed only to leave a
        ``VecNormalize`` as it would be after paying them; the buffer is not trained on."""
        if not self.active:
            return
        self.active = False
        if wrapper.rollout_pending:
            rewards, dones = wrapper.end_rollout()
            if self.vec_normalize is not None:
                self._replay(rewards, dones)

    def _replay_statistics(self, rewards: np.ndarray, dones: np.ndarray) -> None:
        """VecNormalize's return statistics as if the steps of a rollout given up (:meth:`start`) had been paid; its
        running returns stay as they are now (the env was reset since, or the steps went on from them)."""
        vn, state = self.vec_normalize, self.state
        if vn is None or state is None:
            return
        returns = np.array(vn.returns, copy=True)
        state.replay(vn, rewards, dones)
        vn.returns = returns

    def _replay(self, rewards: np.ndarray, dones: np.ndarray) -> np.ndarray:
        assert self.vec_normalize is not None and self.state is not None
        return self.state.replay(self.vec_normalize, rewards, dones)


def add_rewards(buffer: Any, delta: np.ndarray) -> None:
    """Add ``delta`` (T, n_envs) to a full rollout buffer's rewards, and its GAE to the advantages and returns
    (``buffer.gamma``, ``buffer.gae_lambda``; an episode starting at t + 1 cuts the sum)."""
    delta = np.asarray(delta, dtype=np.float32)
    discount = np.float32(buffer.gamma * buffer.gae_lambda)
    gae = np.zeros_like(delta)
    carry = np.zeros(delta.shape[1], np.float32)
    for t in range(len(delta) - 1, -1, -1):
        carry = delta[t] + discount * carry
        gae[t] = carry
        if t > 0:
            carry = carry * (1.0 - buffer.episode_starts[t]).astype(np.float32)
    buffer.rewards += delta
    buffer.advantages += gae
    buffer.returns += gae
