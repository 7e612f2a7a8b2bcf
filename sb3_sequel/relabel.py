"""Relabelling an off-policy replay buffer with the current reward model (PEBBLE's rule: after every reward update).

An off-policy agent keeps training on the rewards stored with its transitions; once the reward model has changed,
those rewards are recomputed, for the whole buffer, from the same flattened observation and action the model was
trained on (:class:`~sb3_sequel.spaces.SpaceFlattener`).
"""

from __future__ import annotations

from typing import Any

from gymnasium import spaces

from sb3_sequel.reward_model import RewardModel


def relabel_replay_buffer(algorithm: Any, wrapper: Any, model: RewardModel) -> int:
    """Recompute every stored reward of ``algorithm.replay_buffer`` with ``model``; returns the transitions relabelled.

    :param algorithm: an SB3 algorithm (no replay buffer, or an empty one: nothing is done)
    :param wrapper: the :class:`~sb3_sequel.PreferenceRewardWrapper` whose flattener and action space the model uses
    :param model: the reward model
    """
    rb = getattr(algorithm, "replay_buffer", None)
    if rb is None or (rb.buffer_size if rb.full else rb.pos) == 0:
        return 0
    n = rb.buffer_size if rb.full else rb.pos
    rows, fl, obs = n * rb.n_envs, wrapper.flattener, rb.observations
    if isinstance(obs, dict):
        flat_obs = fl.flatten_obs({k: v[:n].reshape(rows, *v.shape[2:]) for k, v in obs.items()}, rows)
    else:
        flat_obs = fl.flatten_obs(obs[:n].reshape(rows, *obs.shape[2:]), rows)
    actions = rb.actions[:n].reshape(rows, -1)
    if isinstance(wrapper.action_space, spaces.Box):
        # SB3 stores off-policy actions scaled to [-1, 1]; the reward model saw the env's actions. Unscaled in the
        # space's own shape: its bounds broadcast against that, not against the flat rows (e.g. a (2, 3) Box)
        shaped = actions.reshape(rows, *wrapper.action_space.shape)
        actions = algorithm.policy.unscale_action(shaped).reshape(rows, -1)
    flat_act = fl.flatten_actions(actions, rows)
    rb.rewards[:n] = model.predict_reward_chunked(flat_obs, flat_act).reshape(n, rb.n_envs)
    return rows
