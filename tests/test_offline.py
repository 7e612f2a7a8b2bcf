"""Offline use of recorded preferences: the recorded teacher, ``reward-fit`` and the ``dataset`` commands."""

import json

import gymnasium as gym
import numpy as np
import pytest
import torch
from stable_baselines3 import PPO

from sb3_sequel import PreferenceCallback, PreferenceDataset, PreferenceRewardWrapper, RecordedTeacher, RewardModel
from sb3_sequel.offline import dataset_main, fit_reward_model, reward_fit_main
from sb3_sequel.segments import Segments
from sb3_sequel.spaces import SpaceFlattener
from sb3_sequel.teachers import ScriptedTeacher

PENDULUM = gym.make("Pendulum-v1")
PENDULUM_SPACES = SpaceFlattener(PENDULUM.observation_space, PENDULUM.action_space).describe()
SMALL_FIT = dict(epochs=30, hidden_sizes=(32, 32), lr=1e-2, batch_size=64)


def pendulum_segments(rng, n, length):
    """Random segments in Pendulum's spaces whose true reward is a fixed linear function of (obs, action)."""
    obs = rng.normal(size=(n, length, 3)).astype(np.float32)
    actions = rng.uniform(-2, 2, size=(n, length, 1)).astype(np.float32)
    rewards = (obs[..., 0] - 0.5 * obs[..., 2] + 0.25 * actions[..., 0]).astype(np.float32)
    return Segments(obs, actions, rewards, np.ones((n, length), bool))


def pendulum_dataset(n=200, length=8, crop_window=2, seed=0):
    """Oracle labels on the central ``length - 2 * crop_window`` steps, as the callback records them."""
    rng = np.random.default_rng(seed)
    ds = PreferenceDataset(length, 3, 1, PENDULUM_SPACES, crop_window=crop_window)
    s0, s1 = pendulum_segments(rng, n, length), pendulum_segments(rng, n, length)
    judged = length - 2 * crop_window
    labels = ScriptedTeacher.oracle().label(s0.window(crop_window, judged), s1.window(crop_window, judged))
    ds.add(s0[np.arange(n // 2)], s1[np.arange(n // 2)], labels[: n // 2], teacher="scripted:oracle", session=0)
    ds.add(s0[np.arange(n // 2, n)], s1[np.arange(n // 2, n)], labels[n // 2 :], teacher="human", session=1)
    return ds


# --------------------------------------------------------------------------------------------- recorded teacher
def test_recorded_teacher_answers_recorded_queries_in_either_order():
    ds = pendulum_dataset(20, crop_window=0)
    ds.arrays()["labels"][:4] = [0.5, 0.0, 1.0, 0.5]
    teacher = RecordedTeacher(ds)
    s0, s1 = ds.segments(0), ds.segments(1)
    np.testing.assert_array_equal(teacher.label(s0, s1), ds.labels)
    np.testing.assert_array_equal(teacher.label(s1, s0), 1.0 - ds.labels)  # 0.5 stays 0.5
    order = np.array([5, 2, 9])
    np.testing.assert_array_equal(teacher.label(s0[order], s1[order]), ds.labels[order])
    assert teacher.name == "recorded:scripted:oracle+human"
    assert (teacher.n_answered, teacher.n_missing) == (43, 0)


def test_recorded_teacher_matches_the_judged_centre_of_stored_segments():
    ds = pendulum_dataset(10, length=8, crop_window=2)
    teacher = RecordedTeacher(ds)
    centre0, centre1 = ds.segments(0).window(2, 4), ds.segments(1).window(2, 4)  # what the callback shows the teacher
    np.testing.assert_array_equal(teacher.label(centre0, centre1), ds.labels)
    np.testing.assert_array_equal(teacher.label(centre1, centre0), 1.0 - ds.labels)
    np.testing.assert_array_equal(teacher.label(ds.segments(0), ds.segments(1)), ds.labels)  # whole stored segments
    assert np.isnan(teacher.label(ds.segments(0).window(1, 4), ds.segments(1).window(1, 4))).all()  # off-centre
    with pytest.raises(ValueError, match="queries have 5 steps but the recording holds segments of 8 steps"):
        teacher.label(ds.segments(0).window(0, 5), ds.segments(1).window(0, 5))


def test_unknown_queries_are_skipped_or_an_error():
    ds = pendulum_dataset(10, crop_window=0)
    s0, s1 = ds.segments(0), ds.segments(1)
    nudged = Segments(s0.obs.copy(), s0.actions, s0.rewards, s0.mask)
    nudged.obs[3, 4, 1] = np.nextafter(nudged.obs[3, 4, 1], np.float32(np.inf))  # one bit differs
    shuffled = s1[np.roll(np.arange(10), 1)]  # every segment was recorded, but not in these pairs
    skip = RecordedTeacher(ds, on_missing="skip")
    labels = skip.label(nudged, s1)
    assert np.isnan(labels[3]) and not np.isnan(np.delete(labels, 3)).any()
    assert np.isnan(skip.label(s0, shuffled)).all()
    assert (skip.n_answered, skip.n_missing) == (9, 11)
    error = RecordedTeacher(ds, on_missing="error")
    with pytest.raises(ValueError, match="1 of 10 queries were not recorded \\(the first is query 3\\)"):
        error.label(nudged, s1)
    with pytest.raises(ValueError, match="on_missing must be one of"):
        RecordedTeacher(ds, on_missing="guess")
    with pytest.raises(ValueError, match="obs_dim 4 and act_dim 1"):
        skip.label(Segments(np.zeros((1, 8, 4), np.float32), s0.actions[:1], s0.rewards[:1], s0.mask[:1]), s1[0])


def test_replay_hands_out_the_recorded_queries_in_order(tmp_path):
    ds = pendulum_dataset(7)
    ds.save(tmp_path / "prefs")
    teacher = RecordedTeacher(tmp_path / "prefs.json")
    batches = [teacher.next_queries(3) for _ in range(4)]
    assert [len(b[0]) for b in batches] == [3, 3, 1, 0] and teacher.remaining == 0
    replayed0 = Segments.concatenate([b[0] for b in batches])
    np.testing.assert_array_equal(replayed0.obs, ds.segments(0).obs)
    np.testing.assert_array_equal(np.concatenate([teacher.label(*b) for b in batches]), ds.labels)
    teacher.reset()
    assert teacher.remaining == 7
    np.testing.assert_array_equal(teacher.next_queries(1)[1].obs, ds.segments(1).obs[:1])


def test_conflicting_recorded_answers_keep_the_latest():
    ds = pendulum_dataset(4, crop_window=0)
    again = ds.subset([1])
    again.arrays()["labels"][:] = 1.0 - ds.labels[1]  # another teacher disagreed later about query 1
    teacher = RecordedTeacher(PreferenceDataset.merge(ds, again))
    np.testing.assert_array_equal(
        teacher.label(ds.segments(0), ds.segments(1)), [ds.labels[0], 1.0 - ds.labels[1], ds.labels[2], ds.labels[3]]
    )
    assert teacher.n_conflicts == 1
    thrice = RecordedTeacher(PreferenceDataset.merge(ds, again, ds.subset([1])))  # one pair, answered 3 times
    thrice.label(ds.segments(0), ds.segments(1))
    thrice.label(ds.segments(0)[[0]], ds.segments(1)[[0]])  # looked up again: still one pair
    assert thrice.n_conflicts == 1


def test_a_run_with_the_recorded_teacher_asks_and_gets_the_same_answers(tmp_path):
    """Record a run's answers, rerun it with the same seeds and the recording as the teacher: nothing is missing."""

    def run(teacher, folder):
        env = PreferenceRewardWrapper(gym.make("Pendulum-v1"))
        model = PPO("MlpPolicy", env, n_steps=128, batch_size=64, n_epochs=1, seed=0, policy_kwargs=dict(net_arch=[8]))
        cb = PreferenceCallback(
            teacher,
            max_feedback=30,
            queries_per_session=10,
            feedback_freq=128,
            segment_length=10,
            min_segments=8,
            hidden_sizes=(8,),
            eval_queries=0,
            background_training=False,
            max_reward_steps=5,
            save_path=folder,
            verbose=0,
        )
        model.learn(384, callback=cb)
        return PreferenceDataset.load(folder / "preferences")

    recorded = run(ScriptedTeacher.oracle(), tmp_path / "a")
    teacher = RecordedTeacher(recorded, on_missing="error")
    replayed = run(teacher, tmp_path / "b")
    assert len(recorded) == 30 and teacher.n_answered == 30 and teacher.n_missing == 0
    np.testing.assert_array_equal(replayed.labels, recorded.labels)
    np.testing.assert_array_equal(replayed.segments(0).obs, recorded.segments(0).obs)
    assert replayed.teachers == ["recorded:scripted:oracle"]


# ---------------------------------------------------------------------------------------------------- reward-fit
def test_fit_learns_the_preferences_and_measures_held_out_accuracy():
    ds = pendulum_dataset(200)
    model, report = fit_reward_model(ds, holdout=0.2, seed=0, **SMALL_FIT)
    assert (report["n_train"], report["n_heldout"], report["segment_length"], report["crop_window"]) == (160, 40, 4, 2)
    assert report["train_accuracy"] >= 0.9 and report["heldout_accuracy"] >= 0.85
    assert report["gradient_steps"] == 75  # ceil(30 epochs × 160 pairs / 64)
    assert model.space_description == PENDULUM_SPACES
    again, report2 = fit_reward_model(ds, holdout=0.2, seed=0, **SMALL_FIT)
    x = np.random.default_rng(1).normal(size=(16, 4)).astype(np.float32)
    np.testing.assert_array_equal(model.predict_reward(x[:, :3], x[:, 3:]), again.predict_reward(x[:, :3], x[:, 3:]))
    assert report2["heldout_accuracy"] == report["heldout_accuracy"]


def test_held_out_labels_never_reach_the_model():
    ds = pendulum_dataset(50)
    ds.arrays()["timesteps"][:] = np.arange(50)  # a query id to find the held-out queries by
    held = ds.split(0.2, seed=0)[1].arrays()["timesteps"]
    assert len(held) == 10
    flipped = ds.subset(np.arange(50))
    flipped.arrays()["labels"][held] = 1.0 - ds.labels[held]
    a, ra = fit_reward_model(ds, **{**SMALL_FIT, "epochs": 5})
    b, rb = fit_reward_model(flipped, **{**SMALL_FIT, "epochs": 5})
    x = np.random.default_rng(2).normal(size=(8, 4)).astype(np.float32)
    np.testing.assert_array_equal(a.predict_reward(x[:, :3], x[:, 3:]), b.predict_reward(x[:, :3], x[:, 3:]))
    assert ra["train_accuracy"] == rb["train_accuracy"]


def test_fit_with_surf(monkeypatch):
    import torch

    import sb3_sequel.augment.pseudo_label as pseudo_label

    seen = []  # every P[σ1 ≻ σ0] the model gave the unlabeled pairs it drew, with the threshold it was held to
    labels_of = pseudo_label.pseudo_labels
    monkeypatch.setattr(pseudo_label, "pseudo_labels", lambda p, tau: seen.append((p.clone(), tau)) or labels_of(p, tau))
    ds = pendulum_dataset(60)
    # τ = 0.9 and 30 epochs (23 steps): 13% of the drawn pairs are confident; after 4 epochs (3 steps) none are, and at
    # the default τ = 0.99 only 0.3% are (measured), which would compare next to nothing
    _, report = fit_reward_model(ds, augmentation="surf", tau=0.9, **SMALL_FIT)
    stats = report["augmentation_stats"]
    assert report["augmentation"] == "surf" and len(seen) == report["gradient_steps"] == 23
    assert all(tau == 0.9 and p.shape == (3, 4 * 64) for p, tau in seen)  # each member draws μ·B = 4 × 64 pairs
    confident = sum(int((torch.maximum(p, 1 - p) >= 0.9).sum()) for p, _ in seen)
    assert stats["pseudo_label_acceptance"] == pytest.approx(confident / (23 * 3 * 4 * 64), abs=1e-12)
    assert 0.05 < stats["pseudo_label_acceptance"] < 0.3  # seeds 0-4 of data and model: 0.13-0.17
    assert stats["temporal_crop"] == 1.0 and stats["unlabeled_pool_size"] == 10 * report["n_train"]


def test_fit_with_sequel_synthesizes_only_with_a_good_enough_vae():
    ds = pendulum_dataset(60)
    _, report = fit_reward_model(ds, augmentation="sequel", vae_epochs=2, vae_max_error=100.0, **{**SMALL_FIT, "epochs": 4})
    stats = report["augmentation_stats"]
    assert stats["synthesized_pairs"] >= report["n_train"]  # at least one interpolated pair per decided query
    assert stats["D_u_size"] == stats["synthesized_pairs"] and "synthesis_skipped" not in stats
    _, strict = fit_reward_model(ds, augmentation="sequel", vae_epochs=2, vae_max_error=1e-6, **{**SMALL_FIT, "epochs": 4})
    assert strict["augmentation_stats"]["synthesis_skipped"] == 1.0 and strict["augmentation_stats"]["D_u_size"] == 0
    assert strict["augmentation_stats"]["vae_reconstruction_error"] == stats["vae_reconstruction_error"]


def test_fit_arguments_are_checked():
    ds = pendulum_dataset(10)
    with pytest.raises(ValueError, match=r"holdout must be in \[0.0, 1.0\)"):
        fit_reward_model(ds, holdout=1.0)
    with pytest.raises(ValueError, match="augmentation must be one of"):
        fit_reward_model(ds, augmentation="mixup")
    with pytest.raises(ValueError, match="no training queries"):
        fit_reward_model(PreferenceDataset(8, 3, 1))
    with pytest.raises(ValueError, match=r"crop_window must be in \[0, 3\]"):
        fit_reward_model(ds, crop_window=4)


def test_reward_fit_command_writes_a_model_the_wrapper_loads(tmp_path, capsys):
    pendulum_dataset(100).save(tmp_path / "preferences")
    out = tmp_path / "rm.pt"
    rc = reward_fit_main(
        [
            str(tmp_path / "preferences"),
            "--out",
            str(out),
            "--epochs",
            "20",
            "--hidden-sizes",
            "16",
            "16",
            "--lr",
            "0.01",
            "--holdout",
            "0.2",
            "--seed",
            "1",
        ]
    )
    assert rc == 0
    printed = capsys.readouterr().out
    report = json.loads((tmp_path / "rm.json").read_text())
    assert report["n_train"] == 80 and report["n_heldout"] == 20 and report["hidden_sizes"] == [16, 16]
    assert f"held-out accuracy {100 * report['heldout_accuracy']:.1f}%" in printed
    assert report["reward_model"] == str(out) and report["teachers"] == ["scripted:oracle", "human"]
    wrapper = PreferenceRewardWrapper(gym.make("Pendulum-v1"), reward_model=out)
    wrapper.reset()
    _, reward, _, _ = wrapper.step(np.array([[0.5]], np.float32))
    assert reward.shape == (1,) and np.isfinite(reward).all() and reward[0] != 0.0
    assert RewardModel.load(out).space_description == PENDULUM_SPACES
    with pytest.raises(ValueError, match="trained for observation/action spaces"):
        PreferenceRewardWrapper(gym.make("CartPole-v1"), reward_model=out)


def test_reward_fit_command_reports_bad_datasets(tmp_path, capsys):
    assert reward_fit_main([str(tmp_path / "missing")]) == 2
    assert "sb3-sequel reward-fit: error: no preference dataset at" in capsys.readouterr().err
    pendulum_dataset(10).save(tmp_path / "p")
    (tmp_path / "p.json").write_text("{")
    assert reward_fit_main([str(tmp_path / "p"), "--out", str(tmp_path / "rm.pt")]) == 2
    assert "p.json is not valid JSON" in capsys.readouterr().err
    assert not (tmp_path / "rm.pt").exists()


def test_reward_fit_never_writes_its_model_or_report_over_a_dataset(tmp_path, capsys):
    data = tmp_path / "data"
    data.mkdir()
    pendulum_dataset(10).save(data / "prefs")
    pendulum_dataset(4, seed=3).save(data / "other")
    files = {p.name: p.read_bytes() for p in data.iterdir()}
    for options, message in (
        (["--out", str(data / "prefs.pt")], f"--report {data / 'prefs.json'} is a file of the dataset read"),
        (["--out", str(data / "prefs.npz")], f"--out {data / 'prefs.npz'} is a file of the dataset read"),
        (["--report", str(data / "other.json")], f"--report {data / 'other.json'} is a file of a preference dataset"),
        (["--out", str(tmp_path / "r.pt"), "--report", str(tmp_path / "r.pt")], "--out and --report are the same"),
    ):
        assert reward_fit_main([str(data / "prefs"), *options, "--epochs", "1", "--quiet"]) == 2, options
        assert message in capsys.readouterr().err, options
        assert {p.name: p.read_bytes() for p in data.iterdir()} == files  # nothing written, nothing fitted
    assert not (tmp_path / "r.pt").exists()
    # beside the dataset under another name: written, and the dataset still loads
    assert reward_fit_main([str(data / "prefs"), "--out", str(data / "rm.pt"), "--epochs", "1", "--quiet"]) == 0
    assert (data / "rm.pt").exists() and (data / "rm.json").exists() and len(PreferenceDataset.load(data / "prefs")) == 10


# ------------------------------------------------------------------------------------------------ dataset command
def test_dataset_command(tmp_path, capsys):
    a, b = pendulum_dataset(10, seed=1), pendulum_dataset(6, seed=2)
    a.save(tmp_path / "a")
    b.save(tmp_path / "b")
    assert dataset_main(["merge", str(tmp_path / "m"), str(tmp_path / "a"), str(tmp_path / "b")]) == 0
    merged = PreferenceDataset.load(tmp_path / "m")
    assert len(merged) == 16 and merged.teachers == ["scripted:oracle", "human"]
    capsys.readouterr()
    assert dataset_main(["info", str(tmp_path / "m"), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["n_queries"] == 16 and info["teachers"] == {"scripted:oracle": 8, "human": 8}
    assert (
        dataset_main(
            [
                "split",
                str(tmp_path / "m"),
                "--holdout",
                "0.25",
                "--train",
                str(tmp_path / "tr"),
                "--heldout",
                str(tmp_path / "ho"),
            ]
        )
        == 0
    )
    assert (len(PreferenceDataset.load(tmp_path / "tr")), len(PreferenceDataset.load(tmp_path / "ho"))) == (12, 4)
    assert dataset_main(["export", str(tmp_path / "m"), str(tmp_path / "m.csv")]) == 0
    assert len((tmp_path / "m.csv").read_text().splitlines()) == 17
    other = PreferenceDataset(8, 4, 1, crop_window=2)
    other.save(tmp_path / "other")
    capsys.readouterr()
    assert dataset_main(["merge", str(tmp_path / "x"), str(tmp_path / "a"), str(tmp_path / "other")]) == 2
    assert "cannot merge datasets with different obs_dim" in capsys.readouterr().err


def test_dataset_command_never_writes_over_answers_it_was_not_told_to(tmp_path, capsys):
    pendulum_dataset(10, seed=1).save(tmp_path / "a")
    pendulum_dataset(6, seed=2).save(tmp_path / "b")
    (tmp_path / "notes.csv").write_text("someone's notes\n")
    files = lambda: {p.name: p.read_bytes() for p in sorted(tmp_path.iterdir())}  # noqa: E731
    before = files()
    a, b = str(tmp_path / "a"), str(tmp_path / "b")
    refused = {  # (argv, what the one-line error says); nothing on disk changes
        "split over its input": (["split", a, "--train", a, "--heldout", str(tmp_path / "h")], "three different paths"),
        "split's parts on one path": (
            ["split", a, "--train", str(tmp_path / "t"), "--heldout", str(tmp_path / "t.npz")],
            "three different paths",
        ),  # fmt: skip
        "split over a dataset": (["split", a, "--train", str(tmp_path / "t"), "--heldout", b], f"refusing to overwrite {b}"),
        "merge over a dataset": (["merge", b, a], "holds another preference dataset (6 queries)"),
        "merge of one dataset twice": (["merge", str(tmp_path / "m2"), a, a + ".npz"], "names a dataset more than once"),
        "export over a dataset's half": (
            ["export", a, b + ".npz", "--format", "csv", "--overwrite"],
            "half of the preference",
        ),
        "export over a file": (["export", a, str(tmp_path / "notes.csv")], "refusing to overwrite"),
    }
    for name, (argv, message) in refused.items():
        assert dataset_main(argv) == 2, name
        assert message in capsys.readouterr().err, name
        assert files() == before, name
    assert not (tmp_path / "t.npz").exists() and not (tmp_path / "h.npz").exists()
    # told to: a merge may replace one of its own inputs (it holds all of it), an export an old export
    assert dataset_main(["merge", a, a, b, "--overwrite"]) == 0
    assert len(PreferenceDataset.load(a)) == 16
    (tmp_path / "a.csv").write_text("old\n")
    assert dataset_main(["export", a, str(tmp_path / "a.csv")]) == 2
    assert dataset_main(["export", a, str(tmp_path / "a.csv"), "--overwrite"]) == 0
    assert len((tmp_path / "a.csv").read_text().splitlines()) == 17


def test_reward_fit_scales_the_inputs_when_asked(tmp_path):
    pendulum_dataset(60).save(tmp_path / "preferences")
    reports = {}
    for flag in ([], ["--input-scaling"]):
        out = tmp_path / f"rm{len(flag)}.pt"
        assert reward_fit_main([str(tmp_path / "preferences"), "--out", str(out), "--epochs", "5", "--hidden-sizes", "8",
                                "--quiet", *flag]) == 0  # fmt: skip
        reports[bool(flag)] = (json.loads(out.with_suffix(".json").read_text()), RewardModel.load(out).ensemble)
    assert reports[False][0]["input_scaling"] is False and torch.equal(reports[False][1].input_scale, torch.ones(4))
    assert reports[True][0]["input_scaling"] is True
    # Pendulum's angular velocity (obs[2], ±8) is scaled down; statistics of the training queries' real steps
    assert float(reports[True][1].input_scale[2]) < 1.0 and float(reports[True][1].input_shift.abs().sum()) > 0
