"""PPO on a frozen learned reward, paid as it is and with a constant subtracted: does the reward's offset matter?

    RUN=benchmarks/runs/full/logs/Swimmer-v5/pref/seed0/ppo/Swimmer-v5_1     # a full-tier run's folder
    python benchmarks/frozen_reward.py $RUN/preference/reward_model.pt --env Swimmer-v5 --timesteps 300000 \\
        --out benchmarks/results/full/learned_return/Swimmer-v5/frozen_pref_seed0

A saved ``reward_model.pt`` is paid by :class:`~sb3_sequel.PreferenceRewardWrapper` (no callback: it never changes)
to PPO with the env's entry of ``hyperparams/ppo_fast.yml`` (``n_envs``, VecNormalize, the PPO settings), twice:

- ``as saved``: the reward the model pays (``predict_reward``);
- ``centred``: the same minus one constant, the model's mean reward over ``--random-steps`` steps of a uniformly
  random policy (env seed = ``--seed``).

A constant changes no preference (Bradley-Terry cannot see it) and, in an env without termination, no optimal
policy; the table says whether it changes what PPO learns. Every ``--every`` steps it logs the mean true return of
the last 20 episodes (the wrapper keeps the env's own reward of every episode).
"""

from __future__ import annotations

import argparse
import os
import sys

import gymnasium as gym
import numpy as np
import torch
from stable_baselines3 import PPO
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.vec_env import VecEnvWrapper, VecNormalize

from sb3_sequel import PreferenceRewardWrapper, RewardModel
from sb3_sequel.hyperparams import read_yaml

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
#: the PPO settings of a YAML entry this script passes on (an entry with others is refused)
PPO_KEYS = ("n_steps", "batch_size", "gamma", "learning_rate", "gae_lambda", "ent_coef", "clip_range", "n_epochs",
            "max_grad_norm", "vf_coef")  # fmt: skip
IGNORED = ("n_envs", "normalize", "policy", "n_timesteps", "vec_env_wrapper", "callback")


class Shift(VecEnvWrapper):
    """Pays the wrapped env's reward minus a constant."""

    def __init__(self, venv, constant: float) -> None:
        super().__init__(venv)
        self.constant = constant

    def reset(self):
        return self.venv.reset()

    def step_wait(self):
        obs, reward, done, info = self.venv.step_wait()
        return obs, reward - np.float32(self.constant), done, info


def random_policy_mean(model: RewardModel, env_id: str, steps: int, seed: int) -> float:
    """The model's mean paid reward over ``steps`` steps of a uniformly random policy."""
    env = gym.make(env_id)
    env.action_space.seed(seed)
    obs, _ = env.reset(seed=seed)
    observations, actions = [], []
    for _ in range(steps):
        action = env.action_space.sample()
        observations.append(np.asarray(obs, np.float32).ravel())
        actions.append(np.asarray(action, np.float32).ravel())
        obs, _, terminated, truncated, _ = env.step(action)
        if terminated or truncated:
            obs, _ = env.reset()
    env.close()
    return float(model.predict_reward(np.stack(observations), np.stack(actions)).mean())


def train(reward_model: str, env_id: str, entry: dict, constant: float, timesteps: int, every: int, seed: int):
    """[(timesteps, mean true return of the last 20 episodes)] of PPO paid the frozen reward minus ``constant``."""
    wrapper = PreferenceRewardWrapper(make_vec_env(env_id, n_envs=int(entry.get("n_envs", 1)), seed=seed),
                                      reward_model=reward_model)  # fmt: skip
    env = Shift(wrapper, constant) if constant else wrapper
    if entry.get("normalize"):
        env = VecNormalize(env, gamma=float(entry.get("gamma", 0.99)))
    kwargs = {k: entry[k] for k in PPO_KEYS if k in entry}
    agent = PPO(entry.get("policy", "MlpPolicy"), env, seed=seed, verbose=0, device="cpu", **kwargs)
    curve = []
    while agent.num_timesteps < timesteps:
        agent.learn(min(every, timesteps - agent.num_timesteps), reset_num_timesteps=False)
        returns = list(wrapper.true_episode_returns)[-20:]
        curve.append((int(agent.num_timesteps), float(np.mean(returns)) if returns else float("nan")))
    return curve


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("reward_model", help="a saved reward_model.pt")
    parser.add_argument("--env", required=True)
    parser.add_argument("--conf-file", default=os.path.join(ROOT, "hyperparams", "ppo_fast.yml"))
    parser.add_argument("--timesteps", type=int, default=300_000)
    parser.add_argument("--every", type=int, default=50_000, help="steps between two points of the curve")
    parser.add_argument("--random-steps", type=int, default=20_000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--paid", nargs="+", choices=("as-saved", "centred"), default=["as-saved", "centred"],
                        help="which rewards to train on (an env that terminates: as-saved alone, since a constant "
                             "there changes what dying is worth)")  # fmt: skip
    parser.add_argument("--out", default=None, help="folder for frozen_reward.csv and frozen_reward.md")
    args = parser.parse_args(argv)
    for name in ("timesteps", "every", "random_steps"):
        if getattr(args, name) < 1:
            parser.error(f"--{name.replace('_', '-')} must be at least 1, got {getattr(args, name)}")
    entries = read_yaml(args.conf_file)
    if args.env not in entries:
        parser.error(f"--env {args.env} has no entry in {args.conf_file}; it has {', '.join(sorted(entries))}")
    entry = entries[args.env]
    other = sorted(set(entry) - set(PPO_KEYS) - set(IGNORED))
    if other:
        parser.error(f"{args.conf_file}'s {args.env} entry sets {', '.join(other)}, which this script does not pass "
                     f"on (it passes {', '.join(PPO_KEYS)})")  # fmt: skip
    torch.set_num_threads(1)
    model = RewardModel.load(args.reward_model)
    constant = random_policy_mean(model, args.env, args.random_steps, args.seed)
    rows = []
    paid = [name for name in ("as saved", "centred") if name.replace(" ", "-") in args.paid]
    for name, shift in ((name, 0.0 if name == "as saved" else constant) for name in paid):
        for steps, ret in train(args.reward_model, args.env, entry, shift, args.timesteps, args.every, args.seed):
            rows.append({"reward": name, "constant": round(shift, 4), "timesteps": steps, "true_return": round(ret, 1)})
            print(f"{name}: {steps} steps, true return {ret:.1f}", file=sys.stderr, flush=True)
    points = sorted({r["timesteps"] for r in rows})
    text = [
        f"{args.env}, PPO ({os.path.basename(args.conf_file)}) on the frozen reward of `{args.reward_model}`, seed "
        f"{args.seed}: mean true return of the last 20 episodes."
        + (
            f" Centred: minus {constant:.4f}, the model's mean reward over {args.random_steps:,} random-policy steps."
            if "centred" in paid
            else ""
        ),
        "",
        "| reward paid | " + " | ".join(f"{p:,}" for p in points) + " |",
        "|---|" + "---|" * len(points),
    ]
    for name in paid:
        by = {r["timesteps"]: r["true_return"] for r in rows if r["reward"] == name}
        text.append(f"| {name} | " + " | ".join(f"{by[p]:,.1f}" if p in by else "" for p in points) + " |")
    from tables import write_results

    write_results(args.out, "frozen_reward", rows, "\n".join(text))
    return 0


if __name__ == "__main__":
    sys.exit(main())
