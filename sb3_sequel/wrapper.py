"""PreferenceRewardWrapper: where the learned reward enters the environment stack."""

from __future__ import annotations

import io
import os
import warnings
from collections import deque
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from stable_baselines3.common.env_util import is_wrapped
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import DummyVecEnv, VecEnv, VecEnvWrapper, VecNormalize
from stable_baselines3.common.vec_env.base_vec_env import VecEnvObs, VecEnvStepReturn

from sb3_sequel.exploration import StateEntropyReward
from sb3_sequel.reward_model import RewardModel, RewardSnapshot
from sb3_sequel.rollout_reward import PendingRollout
from sb3_sequel.segments import SegmentRecorder
from sb3_sequel.spaces import SpaceFlattener
from sb3_sequel.utils import atomic_write_bytes, check_bool, check_choice, named_settings, safe_torch_load

#: rows of one numpy forward of a kept rollout's published reward: OpenBLAS stays on one thread (on two cores, one
#: of them busy with the session's training in the background, its threaded matrix products waited for that core: a
#: 2,048-row rollout of ppo_fast.yml took ~48 ms in one call inside a run, ~5 ms in chunks of 64 rows alone) and the
#: (members, rows, hidden) activations stay in the cache. The model's torch forward (no snapshot yet) takes 65,536.
CHUNK_ROWS = 64
TORCH_CHUNK_ROWS = 65_536
#: what a wrapper may pay (``pay``): the learned reward, or the env's own (a replay that reports the true return)
PAY = ("learned", "true")


class EnvWorkerDiedError(RuntimeError):
    """A subprocess of a SubprocVecEnv died while stepping."""


class PreferenceRewardWrapper(VecEnvWrapper):
    """Replaces the environment's reward with the learned reward r̂(s_t, a_t), for all envs in one batched forward.

    Place it directly above the (Monitor-wrapped) environments and *below* ``VecNormalize``: it must see raw
    observations, Monitor below it keeps reporting the true return, and VecNormalize above it normalizes the
    learned reward (a VecNormalize below it is refused). A plain ``gym.Env`` (or a string id) is accepted and put in a
    ``DummyVecEnv``, wrapped in ``Monitor`` first unless it is already (as SB3 does with a ``gym.Env``).

    What it returns:

    - the reward is the ensemble mean of ``r̂(s_t, a_t) − r̂_abs`` (see :mod:`sb3_sequel.reward_model`; the
      absorbing state after termination is worth 0);
    - **before any reward model exists** (no model given and no feedback session has run yet) the reward is 0.0
      for every step, so the first rollout is pure exploration guided by the policy's entropy;
    - during the callback's unsupervised pre-training (``pretrain_steps``), PEBBLE's state-entropy reward of
      s_{t+1} (:attr:`exploration`, :mod:`sb3_sequel.exploration`);
    - ``info["true_reward"]`` holds the environment's own reward, and finished episodes' true returns are kept in
      :attr:`true_episode_returns` (also without Monitor).

    When a :class:`~sb3_sequel.PreferenceCallback` is attached it adds a segment recorder; then every transition
    (s_t, a_t, r_t) is recorded, along with ``info["render_state"]`` when the env provides one. After each feedback
    session the callback :meth:`publish` es the new reward: the env then pays that immutable
    :class:`~sb3_sequel.reward_model.RewardSnapshot` while the next session's training changes the model.

    :param venv: a VecEnv, a gymnasium env, or an env id for ``gym.make``
    :param reward_model: a :class:`~sb3_sequel.reward_model.RewardModel`, the path of a saved one, or None
    :param training: when False (evaluation), no transitions are recorded
    :param check_finite: raise a ValueError naming the env index and step when an observation or reward is NaN/inf
    :param record_render_states: record each step's physics/render state (``info["render_state"]``) so that the
        segments shown to a person can be re-rendered as clips; only for a gymnasium env or id (for a VecEnv, build
        its envs with ``wrapper_class=sb3_sequel.render.with_render_state``, or RL Zoo's ``env_wrapper``)
    :param pay: ``"learned"`` (the learned reward, what training needs) or ``"true"`` (the env's own reward passes
        through: a replay or an evaluation that reports the true return, as ``rl_zoo3.enjoy`` does with
        ``--gym-packages sb3_sequel.zoo``); None: :attr:`default_pay`
    """

    #: what a wrapper built with ``pay=None`` pays; ``sb3_sequel.zoo`` sets it to ``"true"`` inside ``rl_zoo3.enjoy``
    default_pay: str = "learned"

    @named_settings
    def __init__(
        self,
        venv: VecEnv | gym.Env | str,
        reward_model: RewardModel | str | os.PathLike | None = None,
        training: bool = True,
        check_finite: bool = True,
        record_render_states: bool = False,
        pay: str | None = None,
    ) -> None:
        pay = type(self).default_pay if pay is None else pay
        check_choice("pay", pay, PAY)
        for name, flag in (("training", training), ("check_finite", check_finite),
                           ("record_render_states", record_render_states)):  # fmt: skip
            check_bool(name, flag)
        if isinstance(venv, str):
            env_id = venv
            try:
                venv = gym.make(env_id)
            except (gym.error.Error, ImportError) as exc:
                raise ValueError(f"venv {env_id!r} could not be made with gym.make: {exc}") from exc
        if isinstance(venv, gym.Env):
            env = venv
            SpaceFlattener(env.observation_space, env.action_space)  # our error for a space we cannot learn from
            if record_render_states:
                from sb3_sequel.render import with_render_state

                env = with_render_state(env)
            if not is_wrapped(env, Monitor):  # as SB3 does with a gym.Env: the episode statistics it logs come from Monitor
                env = Monitor(env)
            venv = DummyVecEnv([lambda: env])
        elif record_render_states:
            raise ValueError(
                "record_render_states=True needs a gymnasium env or id; for a VecEnv, build its envs with "
                "wrapper_class=sb3_sequel.render.with_render_state (RL Zoo: env_wrapper: sb3_sequel.render.with_render_state)"
            )
        elif not isinstance(venv, VecEnv):
            raise ValueError(f"venv must be a gymnasium Env, an SB3 VecEnv or an env id, got {type(venv).__name__}")
        below = venv
        while isinstance(below, VecEnvWrapper):
            if isinstance(below, VecNormalize):  # the reward model would see drifting normalized observations, and
                raise ValueError(  # an off-policy agent would store the env's reward (SB3's get_original_reward)
                    "venv holds a VecNormalize: put the PreferenceRewardWrapper below it "
                    "(VecNormalize(PreferenceRewardWrapper(venv)), as RL Zoo does with normalize: true)"
                )
            below = below.venv
        super().__init__(venv)
        self.flattener = SpaceFlattener(self.observation_space, self.action_space)
        if isinstance(reward_model, (str, os.PathLike)):
            reward_model = RewardModel.load(reward_model)
        if reward_model is not None:
            if not isinstance(reward_model, RewardModel):
                raise ValueError(f"reward_model must be a RewardModel, a path or None, got {type(reward_model).__name__}")
            reward_model.check_compatible(self.flattener.describe())
        self.reward_model: RewardModel | None = reward_model
        self.pay = pay
        #: the reward the env pays, once one was published (:meth:`publish`); until then, ``reward_model``'s own
        self.reward_snapshot: RewardSnapshot | None = None
        self.training = training
        self.check_finite = check_finite
        self.recorder: SegmentRecorder | None = None
        #: while set (the callback's ``pretrain_steps``), the env pays this intrinsic reward instead of the learned one
        self.exploration: StateEntropyReward | None = None
        n = self.num_envs
        self._last_obs = np.zeros((n, self.flattener.obs_dim), dtype=np.float32)
        self._actions = np.zeros((n, self.flattener.act_dim), dtype=np.float32)
        self._zeros = np.zeros(n, dtype=np.float32)
        self._episode_true_return = np.zeros(n, dtype=np.float64)
        self.true_episode_returns: deque[float] = deque(maxlen=100)
        self.total_steps = 0
        #: a rollout whose learned rewards are computed at its end (:meth:`begin_rollout`); None: paid step by step
        self._rollout: PendingRollout | None = None
        #: the rewards and dones of steps of rollouts given up before their end (:meth:`take_abandoned_rollout`)
        self._abandoned: tuple[np.ndarray, np.ndarray] | None = None

    # ------------------------------------------------------------------------------------------------ VecEnv API
    def reset(self) -> VecEnvObs:
        if self._rollout is not None:  # a reset ends any rollout (learn() resets before its first one)
            self._abandon_rollout("the env was reset before the rollout it kept for its end was ended")
        obs = self.venv.reset()
        self._last_obs = self.flattener.flatten_obs(obs, self.num_envs)
        if self.check_finite:
            self._check_finite(self._last_obs, self._zeros, when="reset")
        self._episode_true_return[:] = 0.0
        if self.recorder is not None:
            self.recorder.reset()
        return obs

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = self.flattener.flatten_actions(actions, self.num_envs)
        self.venv.step_async(actions)

    def step_wait(self) -> VecEnvStepReturn:
        try:
            obs, true_rewards, dones, infos = self.venv.step_wait()
        except (EOFError, BrokenPipeError, ConnectionResetError) as exc:
            raise EnvWorkerDiedError(
                f"an environment worker process died at step {self.total_steps // self.num_envs} "
                f"({type(exc).__name__}); the preference data on disk is complete up to the last feedback session"
            ) from exc
        n = self.num_envs
        flat_obs = self.flattener.flatten_obs(obs, n)
        if self._rollout is not None and self._rollout.left:  # its learn() raised mid-rollout
            self._abandon_rollout("the rollout it kept for its end was left before its end")
        if self.pay == "true":  # a replay: the env's own reward
            rewards = np.asarray(true_rewards, dtype=np.float32).copy()
        elif self._rollout is not None:  # computed at the rollout's end (end_rollout): a placeholder 0 now
            self._rollout.add(self._last_obs, self._actions, dones)
            rewards = self._zeros.copy()
        elif self.exploration is not None:  # unsupervised pre-training: the state-entropy reward of s_{t+1}
            rewards = self.exploration(self._reached(flat_obs, dones, infos))
        else:
            rewards = self._learned_reward(self._last_obs, self._actions)
        if self.check_finite:
            self._check_finite(flat_obs, true_rewards)
        for i in range(n):
            infos[i]["true_reward"] = float(true_rewards[i])
        if self.recorder is not None and self.training:
            truncated = np.fromiter((info.get("TimeLimit.truncated", False) for info in infos), dtype=bool, count=n)
            states = None
            if "render_state" in infos[0]:
                states = np.stack([info["render_state"] for info in infos])
            self.recorder.add(self._last_obs, self._actions, true_rewards, dones & ~truncated, dones & truncated, states)
        self._episode_true_return += true_rewards
        if dones.any():
            self.true_episode_returns.extend(self._episode_true_return[dones].tolist())
            self._episode_true_return[dones] = 0.0
        self._last_obs = flat_obs
        self.total_steps += n
        return obs, rewards, dones, infos

    def _learned_reward(self, obs: np.ndarray, actions: np.ndarray) -> np.ndarray:
        """The reward paid for rows of flat (obs, action): the published snapshot's, else the model's current one,
        else 0 (no model yet)."""
        if self.reward_snapshot is not None:
            return self.reward_snapshot.predict(obs, actions)
        if self.reward_model is None:
            return np.zeros(len(obs), dtype=np.float32)
        return self.reward_model.predict_reward(obs, actions)

    # -------------------------------------------------------------------------------------- rollout-end rewards
    def begin_rollout(self, n_steps: int, heartbeat: bool = False) -> None:
        """Pay a placeholder 0 for the next ``n_steps`` steps and keep their (s_t, a_t): :meth:`end_rollout` computes
        their learned rewards in one batch (:mod:`sb3_sequel.rollout_reward`, used by the callback for on-policy
        algorithms). Not while the exploration reward is paid (it depends on every state reached before).

        The rollout is given up, and the env pays step by step again (:meth:`take_abandoned_rollout` has its rewards),
        at a reset, at a step beyond ``n_steps``, and with ``heartbeat`` at a step that follows one the algorithm's
        loop did not acknowledge (:meth:`acknowledge_step`): its ``learn()`` raised (Ctrl-C) and someone else steps."""
        if self.exploration is not None:
            raise RuntimeError("the exploration reward is paid step by step: a rollout's rewards cannot wait for its end")
        fl = self.flattener
        self._rollout = PendingRollout.allocate(int(n_steps), self.num_envs, fl.obs_dim, fl.act_dim)
        self._rollout.heartbeat = bool(heartbeat)

    def acknowledge_step(self) -> None:
        """The algorithm's loop took the last step of a rollout begun with ``heartbeat`` (its callback's on_step)."""
        if self._rollout is not None:
            self._rollout.acknowledged = self._rollout.steps

    def end_rollout(self) -> tuple[np.ndarray, np.ndarray]:
        """The learned rewards (T, n_envs) of the T steps since :meth:`begin_rollout` and their done flags (T, n_envs);
        from now on the env pays step by step again."""
        if self._rollout is None:
            raise RuntimeError("end_rollout without begin_rollout: no rollout's rewards are waiting")
        self._compute_pending()
        pending, self._rollout = self._rollout, None
        return pending.rewards[: pending.steps], pending.dones[: pending.steps]

    @property
    def rollout_pending(self) -> bool:
        """Whether a rollout begun with :meth:`begin_rollout` waits for :meth:`end_rollout`."""
        return self._rollout is not None

    def take_abandoned_rollout(self) -> tuple[np.ndarray, np.ndarray] | None:
        """The rewards and done flags of the steps of a rollout that was never ended (:meth:`end_rollout`), kept since
        it was given up (see :meth:`_abandon_rollout`), or None; taken once. The rollout still pending, if any, is
        given up first."""
        if self._rollout is not None:
            self._abandon_rollout(None)
        abandoned, self._abandoned = self._abandoned, None
        return abandoned

    def _abandon_rollout(self, why: str | None) -> None:
        """Give up the pending rollout (its ``learn()`` raised or was interrupted): its rewards are computed and kept
        for the callback (a VecNormalize above is replayed over them at the next rollout's start), and the env pays
        step by step until a new one begins."""
        if why is not None:
            warnings.warn(f"PreferenceRewardWrapper: {why}; paying the learned reward step by step", stacklevel=3)
        rewards, dones = self.end_rollout()
        if self._abandoned is not None:
            rewards = np.concatenate([self._abandoned[0], rewards])
            dones = np.concatenate([self._abandoned[1], dones])
        self._abandoned = (rewards, dones)

    def _compute_pending(self) -> None:
        """The rewards of the kept steps not computed yet, with the reward paid now (before it changes)."""
        pending = self._rollout
        if pending is None or pending.computed == pending.steps:
            return
        rows = slice(pending.computed, pending.steps)
        n = (pending.steps - pending.computed) * self.num_envs
        obs = pending.obs[rows].reshape(n, -1)
        actions = pending.actions[rows].reshape(n, -1)
        rewards = np.empty(n, np.float32)
        step = CHUNK_ROWS if self.reward_snapshot is not None else TORCH_CHUNK_ROWS
        for start in range(0, n, step):  # the ensemble's activations are (members, rows, hidden)
            chunk = slice(start, start + step)
            rewards[chunk] = self._learned_reward(obs[chunk], actions[chunk])
        pending.rewards[rows] = rewards.reshape(-1, self.num_envs)
        pending.computed = pending.steps

    def _reached(self, flat_obs: np.ndarray, dones: np.ndarray, infos: list[dict[str, Any]]) -> np.ndarray:
        """s_{t+1} of every env: where the VecEnv reset an env at this step, the state its episode ended in (SB3 puts
        it in ``info["terminal_observation"]``; the observation returned is the next episode's first)."""
        if not dones.any():
            return flat_obs
        reached = flat_obs.copy()
        for i in np.flatnonzero(dones):
            terminal = infos[i].get("terminal_observation")
            if terminal is not None:
                reached[i] = self.flattener.flatten_obs(terminal, 1)[0]
        return reached

    def _check_finite(self, flat: np.ndarray, rewards: np.ndarray, when: str | None = None) -> None:
        at = when or f"step {self.total_steps // self.num_envs}"
        if not np.isfinite(rewards).all():
            i = int(np.flatnonzero(~np.isfinite(rewards))[0])
            raise ValueError(f"env {i} returned a non-finite reward {rewards[i]} at {at}")
        if not np.isfinite(flat).all():
            i = int(np.flatnonzero(~np.isfinite(flat).all(axis=1))[0])
            raise ValueError(
                f"env {i} returned a non-finite observation at {at}: {flat[i]}; "
                "set check_finite=False to let such values through"
            )

    # --------------------------------------------------------------------------------------------- persistence
    def set_reward_model(self, reward_model: RewardModel | None) -> None:
        """Pay ``reward_model`` (its current weights, as they change) from now on; None pays 0. The steps of a rollout
        kept for its end (:meth:`begin_rollout`) are paid the weights they have when it ends (or at the next call of
        this or :meth:`publish`, which computes the steps kept so far first)."""
        if reward_model is not None:
            reward_model.check_compatible(self.flattener.describe())
        self._compute_pending()  # the steps of a kept rollout so far are paid the reward until now
        self.reward_model = reward_model
        self.reward_snapshot = None

    def publish(self, reward_model: RewardModel) -> None:
        """Pay ``reward_model``'s published :attr:`~sb3_sequel.reward_model.RewardModel.snapshot` from now on, until
        the next publish: the model may train meanwhile (the callback trains it on another thread)."""
        if reward_model is not self.reward_model:
            self.set_reward_model(reward_model)
        self._compute_pending()
        self.reward_snapshot = reward_model.snapshot

    def save(self, path: str | os.PathLike) -> None:
        """Save the wrapper's settings and reward model (not the env), like ``VecNormalize.save``."""
        state = {
            "format": "sb3_sequel.wrapper",
            "version": 1,
            "training": self.training,
            "check_finite": self.check_finite,
            "reward_model": None if self.reward_model is None else self.reward_model.state(),
        }
        buf = io.BytesIO()
        torch.save(state, buf)
        atomic_write_bytes(path, buf.getvalue())

    @classmethod
    def load(cls, path: str | os.PathLike, venv: VecEnv | gym.Env | str) -> PreferenceRewardWrapper:
        """Rebuild a wrapper saved with :meth:`save` around ``venv``."""
        state = safe_torch_load(path, "wrapper file")
        if not isinstance(state, dict) or state.get("format") != "sb3_sequel.wrapper":
            raise ValueError(f"{path} is not an sb3-sequel wrapper file")
        if state.get("version") != 1:
            raise ValueError(f"{path} is a wrapper file of version {state.get('version')!r}; this sb3-sequel reads version 1")
        model = None if state["reward_model"] is None else RewardModel.from_state(state["reward_model"])
        return cls(venv, reward_model=model, training=state["training"], check_finite=state["check_finite"])

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        del state["venv"]
        del state["class_attributes"]
        state["recorder"] = None
        state["exploration"] = None
        state["_rollout"] = None
        state["_abandoned"] = None
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update({"exploration": None, "_rollout": None, "_abandoned": None, **state})
        assert "venv" not in state
        self.venv = None  # type: ignore[assignment]

    def set_venv(self, venv: VecEnv) -> None:
        """Attach an unpickled wrapper to an env (as ``VecNormalize.set_venv``)."""
        VecEnvWrapper.__init__(self, venv)
