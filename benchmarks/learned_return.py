"""Does a learned reward rank whole behaviours the way the true reward does? Each arm's final policy, scored by
the true reward and by every preference arm's final reward model.

    python benchmarks/learned_return.py benchmarks/runs/full --env Swimmer-v5 --seeds 0 1 2 3 4 \\
        --out benchmarks/results/full/learned_return/Swimmer-v5

For every seed, the final agent of each arm found in ``SUITE/logs/<env>/<arm>/seed<k>/`` (``true``, ``pref``,
``surf``, ``sequel``; with its saved VecNormalize statistics, frozen) plays ``--episodes`` deterministic episodes
(env seeds 100, 101, ...); each episode's true return (the env's reward) and its learned return (the sum of
``RewardModel.predict_reward`` over the episode's raw observations and actions, the reward the wrapper pays) under
the final reward model of each preference arm of the same seed are averaged over the episodes.

The question it answers: when a preference arm ends far below the true-reward agent, is its reward model wrong
about the better behaviour (it scores the true-reward agent's episodes *below* its own policy's: a reward problem),
or right about it (it scores them above: the policy did not find what its reward asks for, an optimization or
exploration problem)? ``learned_return.md`` has one row per (seed, policy) and, per reward model, the seeds where it
scores the true-reward agent above its own arm's agent and the share of the true-reward agent's learned return that
its own agent reaches, and the Pearson correlation of its per-step reward with the env's over every step played.
"""

from __future__ import annotations

import argparse
import glob
import os
import sys

import gymnasium as gym
import numpy as np
import torch

from sb3_sequel import RewardModel

ARMS = ("true", "pref", "surf", "sequel")
PREFERENCE_ARMS = ARMS[1:]


def run_dir(suite: str, env_id: str, arm: str, seed: int) -> str | None:
    """The run folder that ``sb3-sequel train -f SUITE/logs/<env>/<arm>/seed<k>`` wrote (``<algo>/<env>_<n>``)."""
    found = sorted(glob.glob(os.path.join(suite, "logs", env_id, arm, f"seed{seed}", "*", f"{env_id}_*", f"{env_id}.zip")))
    return os.path.dirname(found[-1]) if found else None


def load_agent(folder: str, env_id: str):
    """The final agent of a run and its frozen observation normalization (``None`` when the run had none)."""
    from rl_zoo3 import ALGOS

    algo = os.path.basename(os.path.dirname(folder))
    agent = ALGOS[algo].load(os.path.join(folder, f"{env_id}.zip"), device="cpu")
    stats = os.path.join(folder, env_id, "vecnormalize.pkl")
    normalize = None
    if os.path.isfile(stats):
        from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

        normalize = VecNormalize.load(stats, DummyVecEnv([lambda: gym.make(env_id)]))
        normalize.training = False
    return agent, normalize


def play(env_id: str, agent, normalize, episodes: int, first_seed: int = 100) -> list[tuple[np.ndarray, ...]]:
    """``episodes`` deterministic episodes: (raw observations, actions as the env took them, the env's rewards) each."""
    env = gym.make(env_id)
    out = []
    for k in range(episodes):
        obs, _ = env.reset(seed=first_seed + k)
        observations, actions, rewards, done = [], [], [], False
        while not done:
            seen = normalize.normalize_obs(obs[None]) if normalize is not None else obs[None]
            action = agent.predict(seen, deterministic=True)[0][0]
            if isinstance(env.action_space, gym.spaces.Box):
                action = np.clip(action, env.action_space.low, env.action_space.high)
            observations.append(np.asarray(obs, dtype=np.float32).ravel())
            actions.append(np.asarray(action, dtype=np.float32).ravel())
            obs, reward, terminated, truncated, _ = env.step(action)
            rewards.append(float(reward))
            done = terminated or truncated
        out.append((np.stack(observations), np.stack(actions), np.array(rewards)))
    env.close()
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("suite", help="a suite's output folder (its logs/<env>/<arm>/seed<k>/ hold the final agents)")
    parser.add_argument("--env", required=True)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0])
    parser.add_argument("--episodes", type=int, default=3)
    parser.add_argument("--out", default=None, help="folder for learned_return.csv and learned_return.md")
    args = parser.parse_args(argv)
    if args.episodes < 1:
        parser.error(f"--episodes must be at least 1, got {args.episodes}")
    torch.set_num_threads(1)
    rows, steps = [], {}  # steps[(seed, reward arm)]: (env rewards, learned rewards) of every step played
    for seed in args.seeds:
        folders = {arm: run_dir(args.suite, args.env, arm, seed) for arm in ARMS}
        models = {}
        for arm in PREFERENCE_ARMS:
            path = os.path.join(folders[arm], "preference", "reward_model.pt") if folders[arm] else ""
            if os.path.isfile(path):
                models[arm] = RewardModel.load(path)
        if not models:
            print(f"learned_return: seed {seed}: no reward model below {args.suite} for {args.env}", file=sys.stderr)
            continue
        for arm in ARMS:
            if folders[arm] is None:
                continue
            agent, normalize = load_agent(folders[arm], args.env)
            played = play(args.env, agent, normalize, args.episodes)
            row = {"seed": seed, "policy": arm, "true_return": round(float(np.mean([r.sum() for _, _, r in played])), 2)}
            for name, model in models.items():
                learned = [model.predict_reward(o, a) for o, a, _ in played]
                row[f"learned_return_{name}"] = round(float(np.mean([p.sum() for p in learned])), 2)
                env_r, got = steps.setdefault((seed, name), ([], []))
                env_r += [r for _, _, r in played]
                got += learned
            rows.append(row)
    if not rows:
        return 1
    columns = sorted({k for r in rows for k in r if k.startswith("learned_return_")},
                     key=lambda k: PREFERENCE_ARMS.index(k.rsplit("_", 1)[1]))  # fmt: skip
    for r in rows:
        for c in columns:
            r.setdefault(c, None)
    names = [f"learned return, {c.rsplit('_', 1)[1]}'s reward" for c in columns]
    text = [
        f"{args.env}: mean over {args.episodes} deterministic episodes of each final agent (env seeds 100-"
        f"{99 + args.episodes}).",
        "",
        "| seed | policy | true return | " + " | ".join(names) + " |",
        "|---|---|---|" + "---|" * len(names),
    ]
    for r in rows:
        cells = ["" if r[c] is None else f"{r[c]:,.1f}" for c in columns]
        text.append(f"| {r['seed']} | {r['policy']} | {r['true_return']:,.1f} | " + " | ".join(cells) + " |")
    text.append("")
    for c in columns:
        arm = c.rsplit("_", 1)[1]
        above, shares, corr = [], [], []
        for seed in args.seeds:
            by_policy = {r["policy"]: r[c] for r in rows if r["seed"] == seed and r[c] is not None}
            if (seed, arm) in steps:
                env_r, got = (np.concatenate(v) for v in steps[seed, arm])
                corr.append(float(np.corrcoef(env_r, got)[0, 1]))
            if "true" in by_policy and arm in by_policy:
                above.append(by_policy["true"] > by_policy[arm])
                if by_policy["true"] > 0 and by_policy[arm] > 0:  # a share of a negative return means nothing
                    shares.append(by_policy[arm] / by_policy["true"])
        if above:
            share = f"; its own agent reaches {100 * np.mean(shares):.0f}% of it (mean)" if shares else ""
            text.append(f"- {arm}'s reward scores the true-reward agent above {arm}'s own agent in {sum(above)} of "
                        f"{len(above)} seeds{share}")  # fmt: skip
        if corr:
            text.append(f"- {arm}'s reward, per step, against the env's reward over every step played: Pearson r "
                        + ", ".join(f"{c:.2f}" for c in corr) + " (seeds " + ", ".join(str(s) for s, a in steps if a == arm)
                        + ")")  # fmt: skip
    from tables import write_results

    write_results(args.out, "learned_return", rows, "\n".join(text))
    return 0


if __name__ == "__main__":
    sys.exit(main())
