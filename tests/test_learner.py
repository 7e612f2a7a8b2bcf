"""PreferenceLearner without SB3, teachers that rebuild from their config, and checkpoints of the previous layout."""

import json
import os
import shutil
import sys

import gymnasium as gym
import numpy as np
import pytest
import torch
from stable_baselines3 import PPO
from stable_baselines3.common.vec_env import DummyVecEnv

from sb3_sequel import PreferenceCallback, PreferenceDataset, PreferenceRewardWrapper, RecordedTeacher, ScriptedTeacher
from sb3_sequel.checkpoint import load_agent, read_state
from sb3_sequel.learner import PreferenceLearner
from sb3_sequel.segments import SegmentBuffer, Segments
from sb3_sequel.teachers import make_teacher
from sb3_sequel.vae import SegmentVAE

DATA = os.path.join(os.path.dirname(__file__), "data")


def _segments(rng, n, length):
    """Random 3-dim observations whose first coordinate is the true reward of a step."""
    obs = rng.normal(size=(n, length, 3)).astype(np.float32)
    actions = rng.normal(size=(n, length, 1)).astype(np.float32)
    return Segments(obs, actions, obs[..., 0].copy(), np.ones((n, length), bool))


SETTINGS = dict(
    segment_length=10, max_feedback=150, queries_per_session=50, hidden_sizes=[32], reward_lr=3e-3, eval_queries=200,
    max_reward_steps=60, seed=0, save_path=None,
)  # fmt: skip


def test_sequel_with_a_crop_margin_has_its_synthesis_judged_on_the_judged_steps(monkeypatch):
    import sb3_sequel.learner as learner_module

    seen, real = [], learner_module.synthesize

    def spy(vae, model, f0, m0, f1, m1, *args, **kwargs):
        seen.append((f0.shape[1], kwargs.get("judged")))
        return real(vae, model, f0, m0, f1, m1, *args, **kwargs)

    monkeypatch.setattr(learner_module, "synthesize", spy)
    rng = np.random.default_rng(0)
    settings = {**SETTINGS, "max_feedback": 100, "vae_max_error": 1e9, "vae_max_steps": 5, "vae_epochs": 1}
    for crop, expected in ((True, (20, (5, 10))), (False, (10, None))):
        seen.clear()
        learner = PreferenceLearner.from_flat(obs_dim=3, act_dim=1, augmentation="sequel", temporal_crop=crop, **settings)
        for timestep in (1000, 2000):
            learner.add_segments(_segments(rng, 120, learner.stored_length))
            stats = learner.run_session(timestep=timestep)
        assert stats["synthesized_pairs"] > 0 and seen == [expected] * len(seen) and seen, crop


def test_a_reward_model_given_on_another_device_is_trained_on_the_runs_and_one_on_it_is_kept():
    from sb3_sequel import RewardModel
    from sb3_sequel.config import PreferenceConfig

    rng = np.random.default_rng(0)
    obs, act = rng.normal(size=(7, 3)).astype(np.float32), rng.normal(size=(7, 1)).astype(np.float32)
    given, twin = (RewardModel(3, 1, n_members=2, hidden_sizes=(8,), seed=3) for _ in range(2))
    given.device = torch.device("meta")  # stands for a device other than the run's CPU (this machine has one)
    config = PreferenceConfig.from_flat(**SETTINGS)
    moved = PreferenceLearner(config, obs_dim=3, act_dim=1, reward_model=given).reward_model
    assert moved is not given and moved.device == torch.device("cpu")
    assert next(moved.ensemble.parameters()).device.type == "cpu"
    np.testing.assert_array_equal(moved.predict_reward(obs, act), twin.predict_reward(obs, act))  # the same weights
    assert PreferenceLearner(config, obs_dim=3, act_dim=1, reward_model=twin).reward_model is twin


def test_a_scripted_teacher_draws_its_noise_from_a_stream_of_its_own():
    # before, teacher and query picking were both default_rng(seed): the same numbers
    for seed in (0, 3):
        learner = PreferenceLearner.from_flat("mistake", obs_dim=3, act_dim=1, **{**SETTINGS, "seed": seed})
        picks = learner.rng.integers(0, 1000, 200)
        noise = learner.teacher.rng.random(200)
        assert not np.array_equal(np.random.default_rng(seed).integers(0, 1000, 200), noise.astype(int))
        assert abs(np.corrcoef(picks, noise)[0, 1]) < 0.2
        assert learner.teacher.rng.bit_generator.state != np.random.default_rng(seed).bit_generator.state
    learner = PreferenceLearner.from_flat("mistake", obs_dim=3, act_dim=1, **SETTINGS)
    first = np.random.default_rng(0).random(5)
    assert not np.allclose(learner.teacher.rng.random(5), first)


def test_a_learner_driven_by_hand_with_numpy_segments_learns_the_reward():
    rng = np.random.default_rng(0)
    learner = PreferenceLearner.from_flat(obs_dim=3, act_dim=1, augmentation="surf", **SETTINGS)
    assert learner.stored_length == 10 + 2 * 5  # SURF's crop margin on each side of the judged steps
    learner.add_segments(_segments(rng, 300, learner.stored_length))
    session = learner.open_session(timestep=1000)  # step by step, as a notebook would
    answers = learner.query(session)
    assert len(answers) == session.stats["labels_answered"] == 50 and len(learner.dataset) == 50
    sources = learner.augment(session)
    assert [s.name for s in sources] == ["pseudo_label"] and learner.crop() is not None
    first = learner.close_session(session, learner.train_session(session))
    assert first["labels_used"] == 50 and first["reward_steps"] > 0 and "eval_accuracy" not in first
    for _ in range(2):  # the same, in one call
        learner.add_segments(_segments(rng, 100, learner.stored_length))
        stats = learner.run_session(timestep=2000)
    assert learner.labels_left == 0 and learner.n_sessions == 3 and stats["eval_accuracy"] > 0.8
    # the session's own accounting: evaluation, then training, then the deferred work (none for SURF)
    assert stats["eval_seconds"] > 0 and stats["train_seconds"] > 0 and 0 <= stats["deferred_seconds"] < 0.05
    assert "eval_seconds" not in first and first["train_seconds"] > 0
    assert learner.dataset.arrays()["timesteps"].tolist() == [1000] * 50 + [2000] * 100
    # the published reward follows the true one (the first observation coordinate)
    obs = rng.normal(size=(500, 3)).astype(np.float32)
    predicted = learner.reward_model.predict_reward(obs, np.zeros((500, 1), np.float32))
    assert np.corrcoef(predicted, obs[:, 0])[0, 1] > 0.8


def test_a_learner_continues_from_its_state_as_if_it_had_never_stopped():
    rng = np.random.default_rng(1)
    batches = [_segments(rng, 120, 10) for _ in range(3)]

    def fresh():
        return PreferenceLearner.from_flat("noisy", obs_dim=3, act_dim=1, augmentation="none", holdout_fraction=0.2,
                                           **SETTINGS)  # fmt: skip

    def session(learner, batch):
        learner.add_segments(batch)
        return learner.run_session()

    straight = fresh()
    for batch in batches:
        expected = session(straight, batch)
    stopped = fresh()
    for batch in batches[:2]:
        session(stopped, batch)
    state = stopped.state()
    assert set(state) >= {"teacher", "rng", "reward_model", "buffer", "synthesized", "n_labeled"}
    resumed = fresh()
    resumed.load_state(state, dataset=stopped.dataset, holdout=stopped.holdout, progress=stopped.progress())
    got = session(resumed, batches[2])

    def timeless(stats):
        return {k: v for k, v in stats.items() if "seconds" not in k}

    assert timeless(got) == timeless(expected)
    longer = PreferenceLearner.from_flat(obs_dim=3, act_dim=1, **{**SETTINGS, "segment_length": 12})
    with pytest.raises(ValueError, match=r"checkpoint stores segments of shape \(10, 3\), this run needs \(12, 3\)"):
        longer.load_state(state, dataset=stopped.dataset)


def test_the_segment_buffer_round_trips_through_its_state():
    rng = np.random.default_rng(2)
    buffer = SegmentBuffer(5, 4, 3, 1)
    buffer.add(_segments(rng, 7, 4))
    copy = SegmentBuffer(2, 4, 3, 1)
    copy.load_state(buffer.state())
    assert copy.capacity == 5 and copy.total_added == 7 and len(copy) == 5
    np.testing.assert_array_equal(copy.all().obs, buffer.all().obs)
    with pytest.raises(ValueError, match="this buffer stores"):
        SegmentBuffer(5, 6, 3, 1).load_state(buffer.state())


def test_every_teacher_type_rebuilds_from_its_config(tmp_path):
    scripted = ScriptedTeacher("mistake", eps_equal=0.05, seed=4)
    again = make_teacher(scripted.config())
    assert type(again) is ScriptedTeacher and again.config() == scripted.config()
    dataset = PreferenceDataset.load(os.path.join(DATA, "preferences_v1"))
    for given in (dataset, os.path.join(DATA, "preferences_v1")):  # in memory (its data is kept) or a file
        recorded = RecordedTeacher(given, on_missing="error", name="recording")
        rebuilt = make_teacher(recorded.config())
        assert isinstance(rebuilt, RecordedTeacher) and rebuilt.config()["on_missing"] == "error"
        s0, s1 = dataset.segments(0), dataset.segments(1)
        np.testing.assert_array_equal(rebuilt.label(s0, s1), recorded.label(s0, s1))
    pytest.importorskip("fastapi")
    from sb3_sequel.teachers.human import HumanTeacher

    human = HumanTeacher(tmp_path, env_id="Pendulum-v1", task="swing up", timeout=30, width=64, verbose=False)
    config = human.config()
    assert "token" not in config and make_teacher(config).config() == config
    assert HumanTeacher(tmp_path, render_fn=lambda segment: None).config() is None  # a function cannot be stored
    # a config with a setting the type does not have names it and what the type takes (not Python's TypeError)
    for kind, cls in (("recorded", "RecordedTeacher"), ("human", "HumanTeacher")):
        with pytest.raises(ValueError, match=rf"^teacher has no setting 'colour'; a {cls} may set: "):
            make_teacher({"type": kind, "colour": "red"})


def test_a_run_with_a_recorded_teacher_continues_with_it(tmp_path):
    run = tmp_path / "run"
    env = PreferenceRewardWrapper(DummyVecEnv([lambda: gym.make("Pendulum-v1")]))
    model = PPO("MlpPolicy", env, n_steps=256, batch_size=64, n_epochs=1, seed=0, policy_kwargs=dict(net_arch=[8]))
    recording = PreferenceDataset(20, 3, 1)  # Pendulum's sizes
    pairs = _segments(np.random.default_rng(3), 8, 20)
    recording.add(pairs[np.arange(4)], pairs[np.arange(4, 8)], [0.0, 1.0, 1.0, 0.5])
    recording.save(tmp_path / "recording")
    teacher = RecordedTeacher(tmp_path / "recording", name="recording")
    cb = PreferenceCallback(teacher, max_feedback=20, queries_per_session=10, feedback_freq=256, segment_length=20,
                            hidden_sizes=[8], min_segments=5, max_reward_steps=5, save_path=run, verbose=0)  # fmt: skip
    with pytest.warns(UserWarning, match="skipped all 10 queries"):  # the recording holds none of this run's pairs
        model.learn(256, callback=cb)
    assert read_state(str(run / "checkpoint"))["teacher"] == {
        "type": "recorded", "dataset": str(tmp_path / "recording"), "on_missing": "skip", "name": "recording"
    }  # fmt: skip
    resumed = PreferenceCallback.load(run)
    assert isinstance(resumed.teacher, RecordedTeacher) and resumed.teacher.name == "recording"
    assert len(resumed.teacher) == len(recording)


def test_a_checkpoint_of_the_previous_layout_continues_as_that_code_continued_it(tmp_path):
    """``run_v1_surf`` was written by the code before the learner existed (SURF, a mistaken teacher, a held-out
    share, 2 sessions); the numbers below are what that code did when it continued the run for 2 more sessions (the
    losses, training accuracies and weights as since SURF's unlabeled batch is compacted, which changed its crop
    draws, and since a session asks each pair once, which changed some of its queries; the counts and the
    accuracy on fresh pairs are the old code's, the held-out accuracy of session 4 5 of 8 where it was 4 of 8)."""
    run = tmp_path / "run"
    shutil.copytree(os.path.join(DATA, "run_v1_surf"), run)
    assert "type" not in read_state(str(run / "checkpoint"))["teacher"]  # the scripted teacher's arguments only
    torch.manual_seed(0)
    cb = PreferenceCallback.load(run, save_path=run)
    assert isinstance(cb.teacher, ScriptedTeacher) and cb.teacher.eps_mistake == 0.1
    agent = load_agent(run, PPO, PreferenceRewardWrapper(DummyVecEnv([lambda: gym.make("Pendulum-v1")])))
    agent.learn(512, callback=cb, reset_num_timesteps=False)
    keys = ("timesteps", "labels_used", "D_l_size", "holdout_size", "loss", "train_accuracy", "eval_accuracy",
            "holdout_accuracy", "pseudo_label_acceptance")  # fmt: skip
    assert [{k: round(h[k], 4) for k in keys} for h in cb.history[2:]] == [
        {"timesteps": 768.0, "labels_used": 30.0, "D_l_size": 24.0, "holdout_size": 6.0, "loss": 2.1686,
         "train_accuracy": 0.5573, "eval_accuracy": 0.55, "holdout_accuracy": 0.6667, "pseudo_label_acceptance": 0.303},
        {"timesteps": 1024.0, "labels_used": 40.0, "D_l_size": 32.0, "holdout_size": 8.0, "loss": 2.2827,
         "train_accuracy": 0.5521, "eval_accuracy": 0.2, "holdout_accuracy": 0.625, "pseudo_label_acceptance": 0.2361},
    ]  # fmt: skip
    weights = float(sum(p.detach().double().abs().sum() for p in cb.reward_model.ensemble.parameters()))
    assert round(weights, 4) == 35.1043 and (len(cb.dataset), len(cb.holdout)) == (32, 8)
    assert json.loads((run / "progress.json").read_text())["labels_used"] == 40


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="the process worker is forked")
def test_what_a_worker_sends_back_makes_the_learner_the_worker_s():
    """A session's work in a forked worker (reward training, then the VAE fit and synthesis): what it sends back
    (reward_result, deferred_result) makes the learner equal to one that did the work itself, D_u overflowing."""
    from sb3_sequel.schedule import BackgroundTraining, Stage

    torch.set_num_threads(1)  # as the worker

    def learner():
        built = PreferenceLearner.from_flat(obs_dim=3, act_dim=1, augmentation="sequel", synthesized_capacity=30,
                                            vae_max_error=1e9, vae_max_steps=5, vae_epochs=1, **SETTINGS)  # fmt: skip
        built.add_segments(_segments(np.random.default_rng(0), 300, built.stored_length))
        built.run_session(timestep=1000)
        return built

    itself, agent = learner(), learner()
    assert itself.synthesized.total_added == agent.synthesized.total_added > 30  # the first session overflowed D_u
    done = itself.run_session(timestep=2000)
    session = agent.open_session(timestep=2000)
    agent.query(session)
    agent.augment(session)
    before = agent.synthesized.total_added
    stages = [
        Stage(lambda: agent.train_session(session, deferred=False), agent.reward_result, agent.apply_reward_result),
        Stage(lambda: agent.run_deferred(session), lambda out: agent.deferred_result(session, out, before),
              lambda result: agent.apply_deferred_result(session, result)),
    ]  # fmt: skip
    background = BackgroundTraining("process")
    background.start(session, stages, 0)
    stats = agent.close_session(session, background.join()[1])
    assert agent.synthesized.total_added == itself.synthesized.total_added > before + 30  # more added than it holds
    for name in ("f0", "m0", "f1", "m1", "labels"):
        assert torch.equal(getattr(agent.synthesized.pairs, name), getattr(itself.synthesized.pairs, name)), name
    a, b = agent.reward_model.state(), itself.reward_model.state()
    assert a["n_updates"] == b["n_updates"] and all(torch.equal(a["ensemble"][k], b["ensemble"][k]) for k in a["ensemble"])
    va, vb = agent.vae.state_dict(), itself.vae.state_dict()
    assert all(torch.equal(va[k], vb[k]) for k in va)
    assert torch.equal(agent.torch_generator.get_state(), itself.torch_generator.get_state())
    timeless = {k: v for k, v in stats.items() if "seconds" not in k}
    assert timeless == {k: v for k, v in done.items() if "seconds" not in k} and timeless["D_u_size"] == 30


def test_a_session_s_vae_fit_stops_once_its_held_out_error_reaches_vae_stop_error():
    """The session budget (vae_epochs, vae_max_steps) ends early at the first check at or below vae_stop_error on
    D_σ's held-out segments, and the session logs the steps it took and that error; None: the whole budget."""
    rng = np.random.default_rng(0)
    segments = _segments(rng, 400, 10)
    done = {}
    for stop in (None, 10.0):  # 10: the random data's error is far below it at the first check
        learner = PreferenceLearner.from_flat(obs_dim=3, act_dim=1, augmentation="sequel", vae_max_steps=60,
                                              vae_stop_error=stop, **SETTINGS)  # fmt: skip
        learner.add_segments(segments)
        trained, unseen = learner.vae_segments()
        assert unseen is not None and len(unseen) == 20  # every 20th segment by serial
        done[stop] = out = learner.fit_vae()
        assert out["vae_heldout_error"] == learner.vae.reconstruction_error(unseen.features(), unseen.mask)
    assert done[None]["vae_steps"] == 3 * 60  # the first fit: three times the budget
    assert done[10.0]["vae_steps"] == SegmentVAE.CHECK_EVERY == 25
    assert done[10.0]["vae_heldout_error"] <= 10.0 and done[None]["vae_heldout_error"] < done[10.0]["vae_heldout_error"]


def test_reward_normalization_scales_the_paid_reward_to_unit_deviation_on_the_session_pool_and_survives_a_state():
    import gymnasium as gym
    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import DummyVecEnv

    from sb3_sequel import PreferenceCallback, PreferenceRewardWrapper, RewardModel

    def learn(**extra):
        env = PreferenceRewardWrapper(DummyVecEnv([lambda: gym.make("Pendulum-v1")]))
        model = PPO("MlpPolicy", env, n_steps=256, batch_size=64, seed=0, policy_kwargs=dict(net_arch=[16]))
        cb = PreferenceCallback(max_feedback=40, queries_per_session=20, feedback_freq=512, segment_length=20,
                                hidden_sizes=[16], min_segments=5, max_reward_steps=5, eval_queries=20, save_path=None,
                                background_training=False, verbose=0, **extra)  # fmt: skip
        model.learn(1024, callback=cb)
        return cb

    plain, normalized = learn(), learn(reward_normalization=True)
    assert "reward_scale" not in plain.history[-1] and plain.learner.reward_model.paid_scale == 1.0
    stats = normalized.history[-1]
    model = normalized.learner.reward_model
    assert stats["reward_scale"] == model.paid_scale == model.snapshot.scale != 1.0
    assert stats["reward_scale"] == pytest.approx(1.0 / stats["reward_std_unscaled"])
    # the weights are trained alike (the scale changes what the env pays, not what the model learns)
    pool = normalized.learner.recent_segments()
    real = pool.mask.astype(bool)
    paid = model.snapshot.predict(pool.obs[real], pool.actions[real])
    unscaled = RewardModel.from_state({**model.state(), "paid_scale": 1.0}).predict_reward(pool.obs[real], pool.actions[real])
    np.testing.assert_allclose(paid, unscaled * np.float32(model.paid_scale), rtol=1e-5, atol=1e-6)
    # a saved model pays the same scale; a model never normalized saves no scale (its files are as before)
    assert RewardModel.from_state(model.state()).snapshot.scale == model.paid_scale
    assert "paid_scale" not in plain.learner.reward_model.state()


def test_reward_target_accuracy_one_trains_the_whole_budget():
    from sb3_sequel.config import PreferenceConfig

    def steps(**extra):
        env = PreferenceRewardWrapper(DummyVecEnv([lambda: gym.make("Pendulum-v1")]))
        model = PPO("MlpPolicy", env, n_steps=256, batch_size=64, seed=0, policy_kwargs=dict(net_arch=[16]))
        cb = PreferenceCallback(teacher="mistake", max_feedback=20, queries_per_session=20, segment_length=20,
                                hidden_sizes=[16], min_segments=5, max_reward_steps=200, reward_epochs=400,
                                eval_queries=20, save_path=None, verbose=0, **extra)  # fmt: skip
        model.learn(256, callback=cb)
        return cb.history[0]["reward_steps"]

    # a mistaken teacher's labels (10% flipped): 80% is met well within the budget (400 epochs of 20 labels in
    # batches of 64: 125 steps), 100% is not
    early, whole = steps(reward_target_accuracy=0.8, reward_lr=3e-3), steps(reward_target_accuracy=1.0, reward_lr=3e-3)
    assert early < 125 and whole == 125
    with pytest.raises(ValueError, match="reward_target_accuracy"):
        PreferenceConfig.from_flat(reward_target_accuracy=0.4)
    with pytest.raises(ValueError, match="reward_target_accuracy"):
        PreferenceConfig.from_flat(reward_target_accuracy=1.5)
