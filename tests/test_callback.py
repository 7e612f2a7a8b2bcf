import json
import os
import time
from types import SimpleNamespace

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium import spaces
from stable_baselines3 import PPO, SAC
from stable_baselines3.common.buffers import DictReplayBuffer
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

from sb3_sequel import PreferenceCallback, PreferenceDataset, PreferenceRewardWrapper, RewardModel, ScriptedTeacher, plotting
from sb3_sequel.relabel import relabel_replay_buffer

SMALL = dict(hidden_sizes=(32, 32), eval_queries=100, segment_length=20, min_segments=10, verbose=0)


def test_schedule_budget_and_run_directory(tmp_path):
    env = VecNormalize(PreferenceRewardWrapper(DummyVecEnv([lambda: Monitor(gym.make("Pendulum-v1"))])), norm_reward=True)
    model = PPO("MlpPolicy", env, n_steps=256, batch_size=64, seed=0, policy_kwargs=dict(net_arch=[16]))
    cb = PreferenceCallback(
        ScriptedTeacher(), max_feedback=50, queries_per_session=20, feedback_freq=500, save_path=tmp_path, **SMALL
    )
    by_hand = []  # the accuracy of each evaluation, from the ensemble's own step rewards and the true returns
    oracle_label = cb.oracle.label

    def label_and_judge(seg0, seg1):
        import torch

        def member_returns(seg):  # (M, N): Σ_t r̂_m(s_t, a_t); Pendulum never terminates, every step is real
            x = torch.from_numpy(seg.features().reshape(-1, seg.features().shape[-1]))
            with torch.no_grad():
                return cb.reward_model.ensemble(x).reshape(-1, *seg.mask.shape).sum(-1).double()

        r0, r1 = seg0.returns().astype(np.float64), seg1.returns().astype(np.float64)
        p1 = torch.sigmoid(member_returns(seg1) - member_returns(seg0)).mean(0).numpy()
        decided = r0 != r1
        by_hand.append(float(np.mean((p1 > 0.5)[decided] == (r1 > r0)[decided])))
        return oracle_label(seg0, seg1)

    cb.oracle.label = label_and_judge
    model.learn(2048, callback=cb)
    # sessions at 256 (first rollout end), then ≥ 500 steps later: 768, 1280; the last one only gets the 10 labels left
    assert [h["timesteps"] for h in cb.history] == [256, 768, 1280]
    assert [h["labels_used"] for h in cb.history] == [20, 40, 50]
    assert cb.labels_left == 0
    ds = PreferenceDataset.load(tmp_path / "preferences")
    assert len(ds) == 50 and set(np.unique(ds.labels)) <= {0.0, 0.5, 1.0}
    assert ds.segments(0).obs.shape == (50, 20, 3)
    progress = json.loads((tmp_path / "progress.json").read_text())
    assert progress["labels_used"] == 50 and progress["sessions"] == 3
    rm = RewardModel.load(tmp_path / "reward_model.pt")
    obs, act = np.random.randn(4, 3).astype(np.float32), np.random.randn(4, 1).astype(np.float32)
    np.testing.assert_array_equal(rm.predict_reward(obs, act), cb.reward_model.predict_reward(obs, act))
    # Pendulum never terminates: every session's reward was paid from the members' mean over their labeled steps
    assert [h["reward_offset_absorbing"] for h in cb.history] == [0.0, 0.0, 0.0]
    assert cb.history[-1]["reward_offset"] == pytest.approx(float(cb.reward_model.snapshot.offset.mean()))
    assert len({h["reward_offset"] for h in cb.history}) == 3 and 0.0 not in {h["reward_offset"] for h in cb.history}
    # sessions 2 and 3 measured the model that the sessions before them trained, on fresh pairs (session 1 had none)
    assert "eval_accuracy" not in cb.history[0] and len(by_hand) == 2
    assert [h["eval_accuracy"] for h in cb.history[1:]] == pytest.approx(by_hand, abs=1e-9)
    # RL Zoo calls on_training_end twice: the second call is a no-op (nothing saved, the teacher not closed again)
    done = []
    cb.save, cb.learner.teacher.close = (lambda: done.append("save")), (lambda: done.append("close"))
    cb.on_training_end()
    assert done == []


def test_holdout_keeps_a_fifth_of_the_answers_out_of_training(tmp_path):
    env = PreferenceRewardWrapper(DummyVecEnv([lambda: Monitor(gym.make("Pendulum-v1"), str(tmp_path / "0"))]))
    model = PPO("MlpPolicy", env, n_steps=256, batch_size=64, seed=0, policy_kwargs=dict(net_arch=[16]))
    run = tmp_path / "preference"
    cb = PreferenceCallback(
        "mistake", max_feedback=60, queries_per_session=12, feedback_freq=256, holdout_fraction=0.2, save_path=run, **SMALL
    )
    model.learn(1536, callback=cb)
    train, held = PreferenceDataset.load(run / "preferences"), PreferenceDataset.load(run / "holdout")
    answered = [int(h["labels_answered"]) for h in cb.history]
    # every answer is kept, in exactly one of the two sets, and the held-out share stays at round(20%)
    assert len(train) + len(held) == sum(answered)
    assert len(held) == round(0.2 * sum(answered)) and len(held) > 0
    assert [int(h["holdout_size"]) for h in cb.history] == [round(0.2 * sum(answered[: k + 1])) for k in range(len(answered))]

    def pairs(ds):
        return {a.tobytes() + b.tobytes() for a, b in zip(ds.segments(0).obs, ds.segments(1).obs)}

    assert not pairs(train) & pairs(held)
    assert all(0.0 <= h["holdout_accuracy"] <= 1.0 for h in cb.history if h["holdout_size"] > 0)
    # the held-out labels are the teacher's, and the model never saw them
    expected = cb.reward_model.accuracy(held.segments(0).window(0, 20), held.segments(1).window(0, 20), held.labels)
    assert cb.history[-1]["holdout_accuracy"] == pytest.approx(expected)
    # the held-out accuracy curve is read back and drawn
    found = plotting.Run(str(tmp_path), "Pendulum-v1", "ppo", "pref", 0)
    steps, acc = found.accuracy("holdout_accuracy")
    assert list(steps) == [h["timesteps"] for h in cb.history if "holdout_accuracy" in h] and acc[-1] == pytest.approx(
        expected
    )
    written = plotting.plot([tmp_path], runs=[found], dpi=20)
    assert set(written) == {"learning_curves", "reward_accuracy", "holdout_accuracy"}
    assert os.path.getsize(written["holdout_accuracy"]) > 0


def test_wrapper_missing_is_a_clear_error():
    model = PPO("MlpPolicy", gym.make("Pendulum-v1"), n_steps=64, batch_size=32)
    with pytest.raises(ValueError, match="PreferenceRewardWrapper"):
        model.learn(64, callback=PreferenceCallback(save_path=None, verbose=0))


def test_segment_longer_than_the_episode_limit_is_refused():
    env = PreferenceRewardWrapper(gym.make("Pendulum-v1"))  # 200-step episodes
    model = PPO("MlpPolicy", env, n_steps=64, batch_size=32)
    with pytest.raises(ValueError, match="episode limit"):
        model.learn(64, callback=PreferenceCallback(segment_length=250, save_path=None, verbose=0))


@pytest.mark.parametrize(
    "kwargs,name",
    [
        ({"max_feedback": 10, "queries_per_session": 20}, "max_feedback"),
        ({"augmentation": "mixup"}, "augmentation"),
        ({"selection": "best"}, "selection"),
        ({"tau": 1.2}, "tau"),
        ({"delta": 0.5}, "delta"),
        ({"uniform_fraction": -0.1}, "uniform_fraction"),
        ({"segment_length": 1}, "segment_length"),
        ({"teacher": 42}, "teacher"),
        ({"teacher": "lazy"}, "preset"),
        ({"temporal_crop": True, "crop_window": 0}, "crop_window"),
        ({"mu": 0}, "mu"),
        ({"holdout_fraction": 1.0}, "holdout_fraction"),
        ({"seed": -1}, r"^seed must be in \[0, "),
        ({"save_path": 123}, r"^save_path must be a folder \(str or path\), 'auto' or None, got 123"),
        ({"teacher": {"bogus": 1}}, r"^teacher has no setting 'bogus'; a ScriptedTeacher may set: preset, beta"),
        ({"reward_lr": float("inf")}, r"^reward_lr must be a finite number, got inf"),
        ({"lambda_u": float("inf")}, r"^lambda_u must be a finite number, got inf"),
        ({"lambda_u": -0.5}, r"^lambda_u must be in \[0.0, inf\), got -0.5"),
        ({"vae_beta": float("inf")}, r"^vae_beta must be a finite number, got inf"),
        ({"reward_epochs": float("inf")}, r"^reward_epochs must be a finite number, got inf"),
        ({"device": "cuda:7"}, r"^device 'cuda:7' is not usable"),
    ],
)
def test_bad_arguments_name_the_argument(kwargs, name):
    with pytest.raises(ValueError, match=name):
        PreferenceCallback(**kwargs)


class _WordTeacher(ScriptedTeacher):
    def label(self, seg0, seg1):
        return ["left"] * len(seg0)


class _TwoTeacher(ScriptedTeacher):
    def label(self, seg0, seg1):
        return np.full(len(seg0), 2.0)


@pytest.mark.parametrize(("teacher", "message"), [
    (_WordTeacher(), r"must return 10 labels as numbers in \{0, 0.5, 1, NaN\}, got \(10,\) values of type <U4"),
    (_TwoTeacher(), r"returned labels \[2.\]; allowed are 0 \(left preferred\), 1 \(right\), 0.5 \(equal\) and NaN"),
])  # fmt: skip
def test_a_teacher_answering_something_else_than_labels_is_named(teacher, message, tmp_path):
    env = PreferenceRewardWrapper(DummyVecEnv([lambda: gym.make("Pendulum-v1")]))
    model = PPO("MlpPolicy", env, n_steps=256, batch_size=64, seed=0, policy_kwargs=dict(net_arch=[16]))
    cb = PreferenceCallback(teacher, max_feedback=20, queries_per_session=10, save_path=tmp_path, **SMALL)
    with pytest.raises(ValueError, match=message):
        model.learn(256, callback=cb)
    # nothing was stored from it: the run's D_l on disk is the empty one of the checkpoint written before its first
    # question
    assert len(PreferenceDataset.load(tmp_path / "preferences")) == 0


def test_a_fresh_run_refuses_a_save_path_that_holds_answers(tmp_path):
    env = PreferenceRewardWrapper(DummyVecEnv([lambda: gym.make("Pendulum-v1")]))
    model = PPO("MlpPolicy", env, n_steps=256, batch_size=64, seed=0, policy_kwargs=dict(net_arch=[16]))
    model.learn(256, callback=PreferenceCallback(max_feedback=10, queries_per_session=10, save_path=tmp_path, **SMALL))
    before = (tmp_path / "preferences.npz").read_bytes()
    with pytest.raises(ValueError, match=r"already holds preferences of a preference run .*\(10 queries\)\): continue"):
        model.learn(256, callback=PreferenceCallback(max_feedback=10, queries_per_session=10, save_path=tmp_path, **SMALL))
    assert (tmp_path / "preferences.npz").read_bytes() == before


def test_a_fresh_run_takes_over_the_empty_dataset_of_a_run_that_ended_before_its_first_session(tmp_path):
    env = PreferenceRewardWrapper(DummyVecEnv([lambda: gym.make("Pendulum-v1")]))
    model = PPO("MlpPolicy", env, n_steps=128, batch_size=64, n_epochs=1, seed=0, policy_kwargs=dict(net_arch=[16]))
    model.learn(128, callback=PreferenceCallback(feedback_freq=100_000, save_path=tmp_path, **SMALL))
    assert len(PreferenceDataset.load(tmp_path / "preferences")) == 0  # written at the end of training
    # a new run there asks its questions and saves its answers (before: refused at its first save, answers lost)
    cb = PreferenceCallback(max_feedback=10, queries_per_session=10, feedback_freq=128, save_path=tmp_path, **SMALL)
    model.learn(256, callback=cb)
    assert cb.labels_used == 10 and len(PreferenceDataset.load(tmp_path / "preferences")) == 10
    # files that are not a readable dataset are refused before anything is asked, and left as they were
    (tmp_path / "preferences.json").write_text("{not json")
    cb = PreferenceCallback(max_feedback=10, queries_per_session=10, feedback_freq=128, save_path=tmp_path, **SMALL)
    with pytest.raises(ValueError, match=r"already holds preferences .* not a readable preference dataset"):
        model.learn(256, callback=cb)
    assert cb.labels_used == 0 and (tmp_path / "preferences.json").read_text() == "{not json"


def test_learn_called_again_with_the_same_callback_continues_its_run(tmp_path):
    env = PreferenceRewardWrapper(DummyVecEnv([lambda: gym.make("Pendulum-v1")]))
    model = PPO("MlpPolicy", env, n_steps=256, batch_size=64, seed=0, policy_kwargs=dict(net_arch=[16]))
    cb = PreferenceCallback(max_feedback=20, queries_per_session=10, feedback_freq=256, save_path=tmp_path, **SMALL)
    model.learn(256, callback=cb)
    model.learn(256, callback=cb, reset_num_timesteps=False)  # its own answers on disk are no stranger's
    assert cb.labels_used == 20 and len(PreferenceDataset.load(tmp_path / "preferences")) == 20


def test_a_reward_model_given_with_the_env_is_paid_from_the_runs_device_from_the_start(tmp_path):
    given = RewardModel(3, 1, hidden_sizes=(32, 32), seed=0)
    given.device = torch.device("meta")  # stands for a device other than the run's CPU: paying it would fail
    env = PreferenceRewardWrapper(DummyVecEnv([lambda: gym.make("Pendulum-v1")]), reward_model=given)
    model = PPO("MlpPolicy", env, n_steps=64, batch_size=64, n_epochs=1, seed=0, policy_kwargs=dict(net_arch=[16]))
    cb = PreferenceCallback(max_feedback=10, queries_per_session=10, feedback_freq=10_000, save_path=None, **SMALL)
    model.learn(128, callback=cb)  # no session: every step so far paid by the given model's weights
    assert env.reward_model is cb.reward_model and cb.reward_model is not given
    assert cb.reward_model.device == torch.device("cpu") and len(cb.history) == 0


def test_augmentation_switches():
    assert (
        PreferenceCallback(augmentation="surf").use_pseudo_labels,
        PreferenceCallback(augmentation="surf").use_temporal_crop,
    ) == (True, True)
    seq = PreferenceCallback(augmentation="sequel")
    assert seq.use_latent_interpolation and not seq.use_pseudo_labels and seq.tau == 0.9
    assert PreferenceCallback(augmentation="surf").tau == 0.99
    abl = PreferenceCallback(augmentation="sequel", temporal_crop=True)
    assert abl.use_temporal_crop and abl.stored_length == 50 + 2 * 5


def test_a_random_policy_cannot_beat_a_good_one_by_dying():
    """With the absorbing-state shift, ending an episode early is worth 0 - never a gain when labels favour survival."""
    from sb3_sequel.segments import Segments

    rng = np.random.default_rng(0)
    n, length = 300, 20
    obs = rng.normal(size=(2 * n, length, 2)).astype(np.float32)
    ends = rng.integers(1, length + 1, 2 * n)
    mask = np.arange(length)[None] < ends[:, None]
    rewards = np.where(mask, 1.0, 0.0).astype(np.float32)  # CartPole-like: +1 per step alive
    segs = Segments(obs * mask[..., None], np.zeros((2 * n, length, 1), np.float32), rewards, mask)
    s0, s1 = segs[np.arange(n)], segs[np.arange(n, 2 * n)]
    labels = ScriptedTeacher().label(s0, s1)
    model = RewardModel(2, 1, hidden_sizes=(32, 32), lr=3e-3, batch_size=64, seed=0)
    from sb3_sequel.trainer import PairTensors, RewardTrainer

    RewardTrainer(model, length, epochs=100, max_steps=400, target_accuracy=2.0).train(
        PairTensors.from_numpy(s0.features(), s0.mask, s1.features(), s1.mask, labels), []
    )
    assert bool(model.ensemble.terminations_seen)  # so it is paid from the absorbing reward
    # the reward the policy sees is positive on alive states: dying (worth 0 afterwards) only loses reward
    alive = model.predict_reward(obs[mask][:500], np.zeros((500, 1), np.float32))
    assert (alive > 0).mean() > 0.95


@pytest.mark.slow
def test_ppo_learns_from_preferences_on_cartpole():
    """PPO trained only on the learned reward with 200 labels beats a random policy (≈ 22) by a wide margin."""
    env = PreferenceRewardWrapper(gym.make("CartPole-v1"))
    model = PPO("MlpPolicy", env, n_steps=512, batch_size=64, seed=0, policy_kwargs=dict(net_arch=[64, 64]))
    cb = PreferenceCallback(
        ScriptedTeacher(),
        max_feedback=200,
        queries_per_session=25,
        feedback_freq=2000,
        segment_length=25,
        hidden_sizes=(64, 64),
        eval_queries=200,
        min_segments=10,
        save_path=None,
        verbose=0,
    )
    model.learn(30_000, callback=cb)
    mean, _ = evaluate_policy(model, Monitor(gym.make("CartPole-v1")), n_eval_episodes=10)
    assert mean > 100, mean
    # once the policy balances, fresh pairs are all ties (equal returns) and accuracy is undefined: take the last defined
    accuracies = [h["eval_accuracy"] for h in cb.history if "eval_accuracy" in h and h["eval_accuracy"] == h["eval_accuracy"]]
    assert accuracies and accuracies[-1] > 0.9


@pytest.mark.slow
def test_sac_learns_from_preferences_on_pendulum_with_relabelling():
    """SAC on the learned reward (200 labels, replay buffer relabelled each session) beats a random policy (≈ -1200)."""
    env = PreferenceRewardWrapper(gym.make("Pendulum-v1"))
    model = SAC("MlpPolicy", env, seed=0, learning_starts=500, policy_kwargs=dict(net_arch=[64, 64]))
    cb = PreferenceCallback(
        ScriptedTeacher(),
        max_feedback=200,
        queries_per_session=25,
        feedback_freq=1000,
        segment_length=25,
        hidden_sizes=(64, 64),
        eval_queries=200,
        reward_epochs=50,
        max_reward_steps=200,
        min_segments=10,
        save_path=None,
        verbose=0,
    )
    model.learn(8000, callback=cb)
    # relabelled when the session's reward model took over (in the background: background_lag steps later)
    relabelled = int(cb.history[-1]["relabelled_transitions"])
    assert relabelled == cb.history[-1]["published_at"]
    rb = model.replay_buffer
    # the relabelled region is the buffer's head; the steps after the switch were paid by the wrapper itself
    assert not rb.full and 0 < relabelled < rb.pos
    obs, stored = rb.observations[:relabelled, 0], rb.rewards[:relabelled, 0]
    # SAC stores actions scaled to [-1, 1]; the reward model was trained on the env's torques in [-2, 2]
    env_actions = model.policy.unscale_action(rb.actions[:relabelled, 0])
    assert np.abs(env_actions).max() > 1.5
    # every relabelled reward is the final model's reward of the stored (observation, env action)
    np.testing.assert_allclose(stored, cb.reward_model.predict_reward(obs, env_actions), rtol=1e-5, atol=1e-6)
    # (the scaled actions would give other rewards: the check above can tell a missing unscale)
    assert np.abs(cb.reward_model.predict_reward(obs, rb.actions[:relabelled, 0]) - stored).max() > 1e-3
    mean, _ = evaluate_policy(model, Monitor(gym.make("Pendulum-v1")), n_eval_episodes=10)
    assert mean > -700, mean


def test_a_session_without_any_answer_warns():
    class Silent(ScriptedTeacher):
        def label(self, seg0, seg1):
            return np.full(len(seg0), np.nan)

    env = PreferenceRewardWrapper(DummyVecEnv([lambda: Monitor(gym.make("Pendulum-v1"))]))
    model = PPO("MlpPolicy", env, n_steps=256, batch_size=64, seed=0, policy_kwargs=dict(net_arch=[16]))
    cb = PreferenceCallback(Silent(), max_feedback=10, queries_per_session=10, save_path=None, **SMALL)
    with pytest.warns(UserWarning, match="skipped all 10 queries of session 1"):
        model.learn(256, callback=cb)
    assert cb.labels_used == 10 and len(cb.dataset) == 0


@pytest.mark.parametrize("judge", ["trained", "paper"])
def test_the_vae_gate_skips_synthesis_and_logs_zero_pairs_not_the_last_sessions(judge, tmp_path):
    env = PreferenceRewardWrapper(DummyVecEnv([lambda: gym.make("Pendulum-v1")]))
    model = PPO("MlpPolicy", env, n_steps=256, batch_size=64, seed=0, policy_kwargs=dict(net_arch=[16]))
    cb = PreferenceCallback(
        augmentation="sequel", synthesis_judge=judge, max_feedback=40, queries_per_session=20, feedback_freq=256,
        vae_max_error=1e9, vae_max_steps=5, vae_epochs=1, tau=0.55, save_path=None, **SMALL,
    )  # fmt: skip
    model.learn(256, callback=cb)
    first = cb.history[-1]
    assert first["synthesized_pairs"] > 0 and first["synthesis_skipped"] == 0.0
    cb.vae_max_error = 1e-12  # the VAE gate now refuses: the next session synthesizes nothing
    model.learn(256, callback=cb, reset_num_timesteps=False)
    second = cb.history[-1]
    assert second["vae_reconstruction_error"] > cb.vae_max_error and second["synthesis_skipped"] == 1.0
    assert (second["synthesized_pairs"], second["synthesized_per_query"], second["zeta_reached"]) == (0.0, 0.0, 0.0)
    assert second["D_u_size"] == first["D_u_size"]  # D_u keeps the earlier pairs, and says so


@pytest.mark.parametrize("judge", ["paper", "trained"])
def test_both_synthesis_judges_fit_the_vae_and_fill_d_u(judge, tmp_path):
    env = PreferenceRewardWrapper(DummyVecEnv([lambda: gym.make("Pendulum-v1")]))
    model = PPO("MlpPolicy", env, n_steps=256, batch_size=64, seed=0, policy_kwargs=dict(net_arch=[16]))
    cb = PreferenceCallback(
        augmentation="sequel", synthesis_judge=judge, max_feedback=40, queries_per_session=20, feedback_freq=256,
        vae_max_error=1e9, vae_max_steps=5, vae_epochs=1, save_path=None, **SMALL,
    )  # fmt: skip
    model.learn(512, callback=cb)
    first, second = cb.history
    assert first["vae_seconds"] > 0 and second["vae_seconds"] > 0
    assert first["synthesized_pairs"] > 0 and second["D_u_size"] == first["synthesized_pairs"] + second["synthesized_pairs"]
    if judge == "paper":  # judged by the untrained model of session 1: p = 0.5 < tau at the first step
        assert first["synthesized_per_query"] == 1.0 and first["zeta_reached"] == pytest.approx(0.025)
    with pytest.raises(ValueError, match=r"synthesis_judge must be one of \['trained', 'paper'\]"):
        PreferenceCallback(synthesis_judge="later")


def test_the_first_vae_fit_runs_on_the_thread_while_the_env_pays_the_first_reward():
    env = PreferenceRewardWrapper(DummyVecEnv([lambda: gym.make("Pendulum-v1")]))
    model = PPO("MlpPolicy", env, n_steps=256, batch_size=64, seed=0, policy_kwargs=dict(net_arch=[16]))
    cb = PreferenceCallback(
        augmentation="sequel", max_feedback=40, queries_per_session=20, feedback_freq=512, background_lag=256,
        vae_max_error=1e9, vae_max_steps=5, vae_epochs=1, save_path=None, **SMALL,
    )  # fmt: skip
    seen, started, joined = [], [], []
    run_session, join = cb.run_session, cb._join_background

    def watched():
        stats = run_session()
        pending = cb.background.pending
        snapshot = env.reward_snapshot
        seen.append((pending is not None, snapshot is not None and snapshot.version == cb.reward_model.n_updates > 0))
        started.append(pending.session.started)
        time.sleep(0.5)  # the agent's time, not the session's
        return stats

    def watched_join():
        join()
        joined.append(time.perf_counter())

    cb.run_session, cb._join_background = watched, watched_join
    model.learn(1024, callback=cb)
    # a session in the background costs the agent its preparation and the wait at the join, not the steps between
    for h, start, end in zip(cb.history, started, joined, strict=True):
        assert h["background_wait_seconds"] <= h["session_seconds"] < end - start - 0.45
    # session 1 trained the reward here and published it at once; its VAE fit went to the thread, joined 256 later
    assert seen == [(True, True), (True, True)]
    first, second = cb.history
    assert first["timesteps"] == first["published_at"] == 256 and second["published_at"] == 1024
    assert first["train_seconds"] > 0 and first["vae_seconds"] > 0 and first["synthesized_pairs"] > 0
    assert first["session_seconds"] >= first["train_seconds"]  # the agent waited for the first training
    assert second["D_u_size"] == first["synthesized_pairs"] + second["synthesized_pairs"]


def test_evaluate_judges_n_queries_pairs_of_the_segments_it_is_given():
    from sb3_sequel.segments import Segments

    env = PreferenceRewardWrapper(DummyVecEnv([lambda: gym.make("Pendulum-v1")]))
    model = PPO("MlpPolicy", env, n_steps=256, batch_size=64, seed=0, policy_kwargs=dict(net_arch=[16]))
    cb = PreferenceCallback(max_feedback=20, queries_per_session=20, save_path=None, **SMALL)
    model.learn(256, callback=cb)
    fresh = cb.learner.fresh_segments()
    given = Segments(fresh.obs + 100.0, fresh.actions, fresh.rewards, fresh.mask)  # told apart by their observations
    judged, label = [], cb.oracle.label

    def recording(seg0, seg1):
        judged.append((len(seg0), float(min(seg0.obs.min(), seg1.obs.min()))))
        return label(seg0, seg1)

    cb.oracle.label = recording
    cb.evaluate(given, 37)
    assert len(judged) == 1 and judged[0][0] == 37 and judged[0][1] > 90.0
    cb.evaluate(given)  # n_queries defaults to eval_queries
    assert judged[1][0] == cb.eval_queries == 100


def test_the_first_session_stays_in_the_foreground_when_a_replay_buffer_is_relabelled():
    env = PreferenceRewardWrapper(DummyVecEnv([lambda: gym.make("Pendulum-v1")]))
    model = SAC("MlpPolicy", env, learning_starts=100, train_freq=4, seed=0, policy_kwargs=dict(net_arch=[16]))
    cb = PreferenceCallback(
        augmentation="sequel", max_feedback=20, queries_per_session=20, feedback_freq=400, vae_max_error=1e9,
        vae_max_steps=5, vae_epochs=1, save_path=None, **SMALL,
    )  # fmt: skip
    model.learn(300, callback=cb)
    (first,) = cb.history
    # relabelled with the new reward when it was trained, at the session's own step, not background_lag later
    assert first["published_at"] == first["timesteps"] and first["relabelled_transitions"] == first["timesteps"]
    assert first["vae_seconds"] > 0 and "background_wait_seconds" not in first


# ---------------------------------------------------------------------- relabelling (sb3_sequel.relabel)
def _relabel_model(wrapper):
    fl = wrapper.flattener
    return RewardModel(fl.obs_dim, fl.act_dim, n_members=2, hidden_sizes=(8,), seed=0, space_description=fl.describe())


def test_a_full_buffer_of_two_envs_is_relabelled_row_by_row_with_unscaled_actions():
    wrapper = PreferenceRewardWrapper(DummyVecEnv([lambda: gym.make("Pendulum-v1")] * 2))
    agent = SAC("MlpPolicy", wrapper, buffer_size=40, learning_starts=10, batch_size=8, seed=0,
                policy_kwargs=dict(net_arch=[8]))  # fmt: skip
    agent.learn(60)  # 2 envs x 30 steps: the 20 slots of each env (SB3 splits buffer_size) were filled and wrapped
    rb = agent.replay_buffer
    assert rb.full and (rb.buffer_size, rb.n_envs) == (20, 2) and rb.pos != 0
    model = _relabel_model(wrapper)
    assert relabel_replay_buffer(agent, wrapper, model) == 40
    obs = rb.observations.reshape(40, 3)
    actions = agent.policy.unscale_action(rb.actions.reshape(40, 1))  # Pendulum's torque is in [-2, 2]
    expected = model.predict_reward(obs, actions).reshape(20, 2)
    np.testing.assert_allclose(rb.rewards, expected, rtol=1e-5, atol=1e-6)
    assert not np.allclose(expected, model.predict_reward(obs, rb.actions.reshape(40, 1)).reshape(20, 2))
    exact = SAC("MlpPolicy", wrapper, buffer_size=40, learning_starts=10, batch_size=8, seed=0,
                policy_kwargs=dict(net_arch=[8]))  # fmt: skip
    exact.learn(40)  # exactly full: the next write goes to slot 0 again
    assert exact.replay_buffer.full and exact.replay_buffer.pos == 0
    assert relabel_replay_buffer(exact, wrapper, model) == 40


class _MatrixActionEnv(gym.Env):
    """Actions are a (2, 3) matrix with bounds that differ per entry."""

    observation_space = spaces.Box(-1, 1, (3,), np.float32)
    action_space = spaces.Box(np.arange(-6.0, 0.0).reshape(2, 3), np.arange(1.0, 7.0).reshape(2, 3), dtype=np.float32)

    def reset(self, seed=None, options=None):
        super().reset(seed=seed)
        return self.np_random.uniform(-1, 1, 3).astype(np.float32), {}

    def step(self, action):
        return self.np_random.uniform(-1, 1, 3).astype(np.float32), 0.0, False, False, {}


def test_a_buffer_of_matrix_actions_is_relabelled_with_each_entry_unscaled_by_its_own_bounds():
    wrapper = PreferenceRewardWrapper(_MatrixActionEnv())
    agent = SAC("MlpPolicy", wrapper, buffer_size=40, learning_starts=100, seed=0, policy_kwargs=dict(net_arch=[8]))
    agent.learn(20)
    model = _relabel_model(wrapper)
    assert relabel_replay_buffer(agent, wrapper, model) == 20  # before: the (2, 3) bounds met (20, 6) rows, an error
    low, high = _MatrixActionEnv.action_space.low.reshape(-1), _MatrixActionEnv.action_space.high.reshape(-1)
    actions = low + 0.5 * (agent.replay_buffer.actions[:20, 0] + 1.0) * (high - low)  # scaled back entry by entry
    expected = model.predict_reward(agent.replay_buffer.observations[:20, 0], actions)
    np.testing.assert_allclose(agent.replay_buffer.rewards[:20, 0], expected, rtol=1e-5, atol=1e-6)


class _DictEnv(gym.Env):
    observation_space = spaces.Dict({"a": spaces.Box(-1, 1, (2,)), "b": spaces.Box(-1, 1, (3,))})
    action_space = spaces.Box(-1, 1, (2,))

    def reset(self, seed=None, options=None):
        return self.observation_space.sample(), {}

    def step(self, action):
        return self.observation_space.sample(), 0.0, False, False, {}


def test_dict_observations_are_flattened_as_the_wrapper_flattens_them():
    wrapper = PreferenceRewardWrapper(DummyVecEnv([_DictEnv]))
    rb = DictReplayBuffer(10, wrapper.observation_space, wrapper.action_space, n_envs=1)
    rng = np.random.default_rng(0)
    for _ in range(6):
        obs = {"a": rng.uniform(-1, 1, (1, 2)).astype(np.float32), "b": rng.uniform(-1, 1, (1, 3)).astype(np.float32)}
        rb.add(obs, obs, rng.uniform(-1, 1, (1, 2)).astype(np.float32), np.zeros(1), np.zeros(1), [{}])
    algorithm = SimpleNamespace(replay_buffer=rb, policy=SimpleNamespace(unscale_action=lambda a: a))
    model = _relabel_model(wrapper)
    assert relabel_replay_buffer(algorithm, wrapper, model) == 6
    flat = wrapper.flattener.flatten_obs({k: v[:6, 0] for k, v in rb.observations.items()}, 6)
    np.testing.assert_allclose(rb.rewards[:6, 0], model.predict_reward(flat, rb.actions[:6, 0]), rtol=1e-5, atol=1e-6)
    assert np.all(rb.rewards[6:] == 0)  # the empty slots stay as they were


def test_an_agent_without_a_replay_buffer_or_with_an_empty_one_is_left_alone():
    wrapper = PreferenceRewardWrapper(DummyVecEnv([lambda: gym.make("Pendulum-v1")]))
    model = _relabel_model(wrapper)
    assert relabel_replay_buffer(PPO("MlpPolicy", wrapper, n_steps=64, batch_size=64), wrapper, model) == 0
    sac = SAC("MlpPolicy", wrapper, buffer_size=20, policy_kwargs=dict(net_arch=[8]))
    assert relabel_replay_buffer(sac, wrapper, model) == 0 and np.all(sac.replay_buffer.rewards == 0)


@pytest.mark.parametrize("worker", ["thread", "process"])
def test_the_env_pays_the_trained_reward_from_the_switch_on(worker):
    """At ``background_lag`` steps after a session the env pays the weights that session trained, not the ones before
    it (the worker assigns its weights in place and a thread trains them in place: neither publishes them)."""
    env = PreferenceRewardWrapper(DummyVecEnv([lambda: gym.make("Pendulum-v1")]))
    model = PPO("MlpPolicy", env, n_steps=256, batch_size=64, seed=0, policy_kwargs=dict(net_arch=[16]))
    cb = PreferenceCallback(max_feedback=60, queries_per_session=20, feedback_freq=512, background_lag=256,
                            background_worker=worker, save_path=None, **SMALL)  # fmt: skip
    paid, take_over = [], cb._take_over_reward

    def watched():
        take_over()
        snapshot = env.reward_snapshot
        paid.append((cb.num_timesteps, snapshot.version, cb.reward_model.n_updates))

    cb._take_over_reward = watched
    model.learn(1280, callback=cb)
    switches = [h["published_at"] for h in cb.history[1:]]  # the first session trained in the foreground
    assert [t for t, _, _ in paid] == switches and len(paid) == 2  # the last one at the end of training
    assert switches[0] == cb.history[1]["timesteps"] + 256
    assert all(version == updates > 0 for _, version, updates in paid), paid
    assert paid[0][1] < paid[1][1]  # the later session trained on


def test_a_foreground_session_publishes_its_reward_once_and_the_env_pays_that_snapshot(monkeypatch):
    env = PreferenceRewardWrapper(DummyVecEnv([lambda: gym.make("Pendulum-v1")]))
    model = PPO("MlpPolicy", env, n_steps=256, batch_size=64, seed=0, policy_kwargs=dict(net_arch=[16]))
    cb = PreferenceCallback(max_feedback=40, queries_per_session=20, feedback_freq=500, save_path=None,
                            background_training=False, **SMALL)  # fmt: skip
    taken, publish = [], RewardModel.publish

    def counted(self):
        snapshot = publish(self)
        taken.append(snapshot)
        return snapshot

    monkeypatch.setattr(RewardModel, "publish", counted)
    model.learn(1024, callback=cb)
    versions = [snapshot.version for snapshot in taken]  # the untrained model's, then one per session, none twice
    assert len(cb.history) == 2 and len(versions) == 3 and versions[0] == 0 < versions[1] < versions[2], versions
    assert env.reward_snapshot is taken[-1] and versions[-1] == cb.reward_model.n_updates


def test_reward_input_scaling_standardizes_the_labeled_steps_each_session_and_the_env_pays_it(tmp_path):
    def run(scaling):
        env = PreferenceRewardWrapper(DummyVecEnv([lambda: Monitor(gym.make("Pendulum-v1"))]))
        model = PPO("MlpPolicy", env, n_steps=256, batch_size=64, seed=0, policy_kwargs=dict(net_arch=[16]))
        cb = PreferenceCallback(max_feedback=40, queries_per_session=20, feedback_freq=500, save_path=None,
                                background_training=False, reward_input_scaling=scaling, **SMALL)  # fmt: skip
        model.learn(1024, callback=cb)
        return cb, env

    plain, _ = run(False)
    assert torch.equal(plain.reward_model.ensemble.input_scale, torch.ones(4))
    assert torch.equal(plain.reward_model.ensemble.input_shift, torch.zeros(4))
    cb, env = run(True)
    assert [h["labels_used"] for h in cb.history] == [20, 40]
    # the statistics are those of the real steps of D_l (stored segments) after the last session's labels
    ds = cb.dataset
    feats = np.concatenate([ds.segments(0).features(), ds.segments(1).features()]).reshape(-1, 4)
    real = np.concatenate([ds.segments(0).mask, ds.segments(1).mask]).reshape(-1)
    np.testing.assert_allclose(cb.reward_model.ensemble.input_shift.numpy(), feats[real].mean(0), rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(cb.reward_model.ensemble.input_scale.numpy(), 1.0 / feats[real].std(0, ddof=1), rtol=1e-3)
    # Pendulum's angular velocity (obs[2], up to ±8) is scaled down, cos θ (within ±1) up
    assert float(cb.reward_model.ensemble.input_scale[2]) < 1.0 < float(cb.reward_model.ensemble.input_scale[0])
    obs, act = feats[:5, :3].astype(np.float32), feats[:5, 3:].astype(np.float32)
    with torch.no_grad():
        by_hand = cb.reward_model.ensemble(torch.from_numpy(feats[:5].astype(np.float32)))
        by_hand = (by_hand - cb.reward_model.ensemble.paid_offset()[:, None]).mean(0).numpy()
    np.testing.assert_allclose(env.reward_snapshot.predict(obs, act), by_hand, rtol=1e-5, atol=1e-6)


def test_ars_ranks_its_candidates_by_the_learned_return_under_a_vecmonitor(tmp_path, monkeypatch):
    """sb3-contrib ARS runs its callbacks under torch.no_grad() (the sessions' training failed: "does not require
    grad") and ranks candidates by evaluate_policy's returns, which the Monitor below the wrapper takes from the env's
    reward: refused without a VecMonitor over the wrapper, and with one the candidates are ranked by the learned
    return."""
    ars = pytest.importorskip("sb3_contrib.ars.ars")
    from stable_baselines3.common.vec_env import VecMonitor

    def make(monitor):
        env = PreferenceRewardWrapper(DummyVecEnv([lambda: Monitor(gym.make("Pendulum-v1"), str(tmp_path / "true"))]))
        return VecMonitor(env, str(tmp_path / "learned")) if monitor else env

    def callback():
        return PreferenceCallback(ScriptedTeacher(), max_feedback=20, queries_per_session=10, feedback_freq=400,
                                  max_reward_steps=5, vae_max_steps=5, seed=0, **SMALL)  # fmt: skip

    with pytest.raises(ValueError, match=r"^ARS ranks its candidates .* VecMonitor\(PreferenceRewardWrapper\(env\)\)"):
        ars.ARS("LinearPolicy", make(False), n_delta=2, n_top=2, seed=0).learn(400, callback=callback())

    class MyARS(ars.ARS):
        pass

    with pytest.raises(ValueError, match=r"^ARS ranks its candidates"):  # before: a subclass passed by its name
        MyARS("LinearPolicy", make(False), n_delta=2, n_top=2, seed=0).learn(400, callback=callback())
    ranked = []
    evaluate = ars.evaluate_policy

    def recording(*args, **kwargs):
        out = evaluate(*args, **kwargs)
        ranked.extend(out[0])
        return out

    monkeypatch.setattr(ars, "evaluate_policy", recording)
    cb = callback()
    ars.ARS("LinearPolicy", make(True), n_delta=2, n_top=2, seed=0).learn(2000, callback=cb)
    assert cb.labels_used == 20 and len(cb.history) == 2  # the sessions trained (before: RuntimeError)
    rows = {}
    for name in ("true", "learned"):
        lines = (tmp_path / f"{name}.monitor.csv").read_text().splitlines()[2:]
        rows[name] = np.array([float(line.split(",")[0]) for line in lines])
    k = len(ranked)
    assert k >= 8
    np.testing.assert_allclose(ranked, rows["learned"][-k:], rtol=1e-5)
    assert not np.allclose(ranked, rows["true"][-k:], rtol=1e-2)  # Pendulum's true returns are about -1,000


def test_her_replay_buffers_are_refused_naming_why():
    """HER pays its relabelled goals with env.compute_reward (the env's reward): 4 of 5 sampled transitions."""
    from stable_baselines3 import HerReplayBuffer
    from stable_baselines3.common.envs import BitFlippingEnv

    env = PreferenceRewardWrapper(DummyVecEnv([lambda: BitFlippingEnv(n_bits=4, continuous=True, max_steps=8)]))
    model = SAC("MultiInputPolicy", env, replay_buffer_class=HerReplayBuffer, learning_starts=16, seed=0)
    cb = PreferenceCallback(ScriptedTeacher(), max_feedback=20, queries_per_session=10, feedback_freq=400, **SMALL)
    with pytest.raises(ValueError, match=r"HerReplayBuffer: its relabelled goals are paid by env.compute_reward"):
        model.learn(64, callback=cb)


def _algorithm(name):
    import sb3_contrib
    import stable_baselines3

    return getattr(stable_baselines3, name, None) or getattr(sb3_contrib, name)


@pytest.mark.parametrize(
    "name, env_id, kwargs",
    [
        ("A2C", "CartPole-v1", dict(n_steps=16)),
        ("DQN", "CartPole-v1", dict(learning_starts=100, buffer_size=5000)),
        ("QRDQN", "CartPole-v1", dict(learning_starts=100, buffer_size=5000)),
        ("TRPO", "CartPole-v1", dict(n_steps=256, batch_size=64)),
        ("RecurrentPPO", "CartPole-v1", dict(n_steps=128, batch_size=64, n_epochs=2)),
        ("CrossQ", "Pendulum-v1", dict(learning_starts=100, buffer_size=5000, train_freq=4)),
    ],
)
def test_the_loop_runs_with_the_algorithms_the_readme_names(name, env_id, kwargs):
    """Every algorithm README lists: two sessions ask their labels, the env pays the learned reward, and an off-policy
    agent's replay buffer holds the learned reward of each stored (observation, action) after the last session."""
    wrapper = PreferenceRewardWrapper(gym.make(env_id))
    policy = "MlpLstmPolicy" if name == "RecurrentPPO" else "MlpPolicy"
    model = _algorithm(name)(policy, wrapper, seed=0, policy_kwargs=dict(net_arch=[16]) if name != "RecurrentPPO" else None,
                             **kwargs)  # fmt: skip
    cb = PreferenceCallback(ScriptedTeacher(), max_feedback=20, queries_per_session=10, feedback_freq=400,
                            max_reward_steps=5, vae_max_steps=5, seed=0, background_lag=0, **SMALL)  # fmt: skip
    model.learn(1200, callback=cb)
    assert (cb.labels_used, len(cb.history)) == (20, 2)
    obs = wrapper.reset()
    action = np.array([wrapper.action_space.sample()])
    paid = wrapper.step(action)[1]
    flat = wrapper.flattener.flatten_obs(obs, 1), wrapper.flattener.flatten_actions(action, 1)
    np.testing.assert_allclose(paid, cb.reward_model.predict_reward(*flat), rtol=1e-5)
    rb = getattr(model, "replay_buffer", None)
    if rb is not None:
        relabelled = int(cb.history[-1]["relabelled_transitions"])
        assert 0 < relabelled <= rb.pos
        actions = rb.actions[:relabelled, 0]
        if hasattr(model.policy, "unscale_action") and isinstance(wrapper.action_space, spaces.Box):
            actions = model.policy.unscale_action(actions)
        expected = cb.reward_model.predict_reward(
            wrapper.flattener.flatten_obs(rb.observations[:relabelled, 0], relabelled),
            wrapper.flattener.flatten_actions(actions, relabelled),
        )
        np.testing.assert_allclose(rb.rewards[:relabelled, 0], expected, rtol=1e-5, atol=1e-6)
