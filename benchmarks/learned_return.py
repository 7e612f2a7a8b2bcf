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
Each row has the agent's mean episode length too (does it fall?), and on an env whose ``info`` reports
``x_velocity`` (the MuJoCo locomotion tasks) every reward, the env's included, is fitted per step as a + b·v against
the forward velocity v over every step played of a seed: a / b is the speed that one step alive is worth, so a
reward that pays staying up less against speed than the env does (a smaller a / b) shows there.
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


def play(env_id: str, agent, normalize, episodes: int, first_seed: int = 100) -> list[tuple[np.ndarray | None, ...]]:
    """``episodes`` deterministic episodes: (raw observations, actions as the env took them, the env's rewards, the
    forward velocity its ``info["x_velocity"]`` reported at each step, ``None`` for an env that reports none) each."""
    env = gym.make(env_id)
    out = []
    for k in range(episodes):
        obs, _ = env.reset(seed=first_seed + k)
        observations, actions, rewards, velocities, done = [], [], [], [], False
        while not done:
            seen = normalize.normalize_obs(obs[None]) if normalize is not None else obs[None]
            action = agent.predict(seen, deterministic=True)[0][0]
            if isinstance(env.action_space, gym.spaces.Box):
                action = np.clip(action, env.action_space.low, env.action_space.high)
            observations.append(np.asarray(obs, dtype=np.float32).ravel())
            actions.append(np.asarray(action, dtype=np.float32).ravel())
            obs, reward, terminated, truncated, info = env.step(action)
            rewards.append(float(reward))
            velocities.append(info.get("x_velocity"))
            done = terminated or truncated
        speed = None if any(v is None for v in velocities) else np.array(velocities, dtype=float)
        out.append((np.stack(observations), np.stack(actions), np.array(rewards), speed))
    env.close()
    return out


def speed_fit(reward: np.ndarray, velocity: np.ndarray) -> tuple[float, float]:
    """Least squares ``reward ≈ a + b·velocity`` over steps: ``(a, b)``. For a locomotion reward, ``a / b`` is how many
    m/s of forward speed one step of staying alive is worth (the env's own reward: its healthy bonus over its
    forward weight, less the mean control cost)."""
    design = np.stack([np.ones_like(velocity), velocity], axis=1)
    (a, b), *_ = np.linalg.lstsq(design, np.asarray(reward, dtype=float), rcond=None)
    return float(a), float(b)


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
    velocities = {}  # velocities[(seed, "env" or reward arm)]: (rewards, info["x_velocity"]) of every step played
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
            row = {
                "seed": seed,
                "policy": arm,
                "true_return": round(float(np.mean([r.sum() for _, _, r, _ in played])), 2),
                "episode_length": round(float(np.mean([len(r) for _, _, r, _ in played])), 1),
            }
            if all(v is not None for *_, v in played):
                env_r, speed = velocities.setdefault((seed, "env"), ([], []))
                env_r += [r for _, _, r, _ in played]
                speed += [v for *_, v in played]
            for name, model in models.items():
                learned = [model.predict_reward(o, a) for o, a, _, _ in played]
                row[f"learned_return_{name}"] = round(float(np.mean([p.sum() for p in learned])), 2)
                env_r, got = steps.setdefault((seed, name), ([], []))
                env_r += [r for _, _, r, _ in played]
                got += learned
                if all(v is not None for *_, v in played):
                    paid, speed = velocities.setdefault((seed, name), ([], []))
                    paid += learned
                    speed += [v for *_, v in played]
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
        "| seed | policy | true return | episode length | " + " | ".join(names) + " |",
        "|---|---|---|---|" + "---|" * len(names),
    ]
    for r in rows:
        cells = ["" if r[c] is None else f"{r[c]:,.1f}" for c in columns]
        text.append(f"| {r['seed']} | {r['policy']} | {r['true_return']:,.1f} | {r['episode_length']:,.1f} | "
                    + " | ".join(cells) + " |")  # fmt: skip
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
    for seed in args.seeds:
        fits = {name: speed_fit(*(np.concatenate(v) for v in velocities[seed, name]))
                for name in ("env", *PREFERENCE_ARMS) if (seed, name) in velocities}  # fmt: skip
        if fits:
            text.append(f"- seed {seed}, every step played, reward ≈ a + b·v against the forward velocity v (info "
                        "x_velocity): " + "; ".join(
                            f"{'the env' if name == 'env' else name}'s a = {a:.3f}, b = {b:.3f} (a / b = {a / b:.2f} m/s)"
                            for name, (a, b) in fits.items()))  # fmt: skip
    from tables import write_results

    write_results(args.out, "learned_return", rows, "\n".join(text))
    return 0


if __name__ == "__main__":
    sys.exit(main())
