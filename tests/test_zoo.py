"""RL Zoo integration: the shipped YAML files, the entry checks, and real rl_zoo3 train / enjoy / -optimize runs."""

import json
import os
import re
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import gymnasium as gym
import numpy as np
import pytest
import yaml

from sb3_sequel import zoo

ROOT = Path(__file__).resolve().parents[1]
PAPER_ENVS = [
    "Hopper-v5", "Walker2d-v5", "HalfCheetah-v5", "Swimmer-v5", "Reacher-v5",
    "MetaWorld-door-close-v3", "MetaWorld-drawer-close-v3", "MetaWorld-window-close-v3", "MetaWorld-reach-v3",
    "FetchReach-v4", "SocialNav-v0",
]  # fmt: skip
# Pendulum: 200-step episodes without termination, so every episode gives exactly 4 segments of 50 steps and the
# feedback schedule is known in advance.
TINY_PREFERENCE = """
        max_feedback: 25
        queries_per_session: 10
        feedback_freq: 500
        min_segments: 4
        hidden_sizes: [32, 32]
        max_reward_steps: 5
        vae_max_steps: 5
        vae_epochs: 1
        eval_queries: 20
"""
PENDULUM_YAML = f"""
Pendulum-v1:
  n_timesteps: 1536
  policy: MlpPolicy
  n_steps: 256
  batch_size: 64
  n_epochs: 2
  normalize: true
  policy_kwargs: "dict(net_arch=[32, 32])"
  vec_env_wrapper: sb3_sequel.PreferenceRewardWrapper
  callback:
    - sb3_sequel.PreferenceCallback:
        augmentation: sequel{TINY_PREFERENCE}"""
PENDULUM_SAC_YAML = f"""
Pendulum-v1:
  n_timesteps: 1300
  policy: MlpPolicy
  learning_starts: 1000
  policy_kwargs: "dict(net_arch=[32, 32])"
  vec_env_wrapper: sb3_sequel.PreferenceRewardWrapper
  callback:
    - sb3_sequel.PreferenceCallback:
        augmentation: surf{TINY_PREFERENCE}"""


def expected_schedule(n_timesteps, rollout, stored=50, max_feedback=25, per_session=10, freq=500, min_segments=4):
    """(timesteps, labels_used) of each session the callback's schedule implies for Pendulum's 200-step episodes.

    ``stored``: steps per stored segment (l, or l + 2w with SURF's crop); a truncated episode drops its last partial one.
    """
    sessions, labels, next_at = [], 0, 0
    for t in range(rollout, n_timesteps + 1, rollout):
        segments = (t // 200) * (200 // stored) + (t % 200) // stored  # full windows so far
        if labels < max_feedback and t >= next_at and segments >= min_segments:
            labels += min(per_session, max_feedback - labels)
            sessions.append((t, labels))
            next_at = t + freq
    return sessions


def run(args, cwd, timeout=300, **env_vars):
    env = {**os.environ, "MUJOCO_GL": "osmesa", **env_vars}
    return subprocess.run([sys.executable, *args], cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout)


def zoo_train(tmp, conf_text, algo="ppo", extra=()):
    conf = Path(tmp) / "conf.yml"
    conf.write_text(conf_text)
    args = ["-m", "rl_zoo3.train", "--algo", algo, "--env", "Pendulum-v1", "--conf-file", str(conf), "--gym-packages",
            "sb3_sequel.zoo", "--seed", "1", "--num-threads", "1", "-f", "logs", "--eval-freq", "-1", *extra]  # fmt: skip
    return run(args, tmp)


# ----------------------------------------------------------------------------------------------- YAML files
@pytest.mark.parametrize("algo", ["ppo", "sac", "td3", "tqc"])
def test_every_entry_resolves_and_names_a_registered_env(algo):
    pytest.importorskip("gymnasium_robotics")  # registers FetchReach-v4
    entries = yaml.safe_load((ROOT / "hyperparams" / f"{algo}.yml").read_text())
    envs = [k for k in entries if not k.startswith("x-")]
    if algo in ("ppo", "sac"):
        assert set(PAPER_ENVS) <= set(envs)
    for env_id in envs:
        assert env_id in gym.registry, env_id
        resolved = zoo.resolve_hyperparams(entries[env_id], seed=3, env_id=env_id)
        settings = zoo.preference_settings(resolved)
        assert zoo.method_of(resolved) == "sequel" and settings["seed"] == 3
        limit = gym.spec(env_id).max_episode_steps
        assert settings.get("segment_length", 50) + 10 <= limit  # room for SURF's crop too


@pytest.mark.parametrize(("ours", "theirs"), [("Hopper-v5", "Hopper-v4"), ("Walker2d-v5", "Walker2d-v4"),
                                               ("HalfCheetah-v5", "HalfCheetah-v4"), ("Swimmer-v5", "Swimmer-v4"),
                                               ("Reacher-v5", "Reacher-v2")])  # fmt: skip
def test_ppo_settings_are_rl_zoo_tuned_ones(ours, theirs):
    import rl_zoo3

    zoo_entries = yaml.safe_load((Path(rl_zoo3.__file__).parent / "hyperparams" / "ppo.yml").read_text())
    entry = yaml.safe_load((ROOT / "hyperparams" / "ppo.yml").read_text())[ours]
    algo_part = {k: v for k, v in entry.items() if k not in ("vec_env_wrapper", "callback")}
    assert algo_part == zoo_entries[theirs]


def test_metaworld_alias_makes_the_task():
    pytest.importorskip("metaworld")
    env = gym.make(zoo.metaworld_id("door-close-v3"))
    obs, _ = env.reset(seed=0)
    assert obs.shape == (39,) and env.action_space.shape == (4,)
    assert gym.spec("MetaWorld-door-close-v3").max_episode_steps == 500
    env.close()


# ---------------------------------------------------------------------------------------------- entry checks
BASE = {"policy": "MlpPolicy", "n_timesteps": 1000, "vec_env_wrapper": "sb3_sequel.PreferenceRewardWrapper"}


def entry(**callback_kwargs):
    return {**BASE, "callback": [{"sb3_sequel.PreferenceCallback": callback_kwargs}]}


@pytest.mark.parametrize(
    ("hyperparams", "kwargs", "expected"),
    [
        (entry(augmentation="foo"), {}, "augmentation must be one of ['none', 'surf', 'sequel'], got 'foo'"),
        (entry(feedback_frq=10), {}, "has no setting 'feedback_frq' (did you mean 'feedback_freq'?)"),
        (entry(teacher="grumpy"), {}, "preset must be one of"),
        ({**entry(), "vec_env_wrapper": None}, {}, "needs vec_env_wrapper: sb3_sequel.PreferenceRewardWrapper"),
        ({**BASE, "preference": {"tau": 0.9}}, {}, "the entry has no PreferenceCallback"),
        ({**BASE, "callback": ["sb3_sequel.PreferenceCallback", {"sb3_sequel.PreferenceCallback": {"tau": 0.9}}]}, {},
         "callback lists a PreferenceCallback 2 times"),
        (entry(augmentation="surf"), {"env_id": "Reacher-v5"}, "longer than an episode of Reacher-v5 (50 steps)"),
        ({**BASE, "vec_env_wrapper": [{"sb3_sequel.PreferenceRewardWrapper": {"rewardmodel": "x"}}]}, {},
         "has no setting 'rewardmodel' (did you mean 'reward_model'?)"),
    ],
)  # fmt: skip
def test_resolve_names_the_wrong_key_or_value(hyperparams, kwargs, expected):
    with pytest.raises(zoo.PreferenceConfigError) as info:
        zoo.resolve_hyperparams(hyperparams, where="ppo.yml [X]: ", **kwargs)
    assert expected in str(info.value) and str(info.value).startswith("ppo.yml [X]: ")


def test_resolve_merges_overrides_seeds_and_points_enjoy_at_the_reward_model():
    hyperparams = {
        **entry(augmentation="sequel", max_feedback=100),
        "preference": {"augmentation": "surf"},
        "env_wrapper": None,
    }
    resolved = zoo.resolve_hyperparams(hyperparams, seed=7, run_dir="logs/ppo/X_1")
    assert "preference" not in resolved and "env_wrapper" not in resolved
    assert zoo.preference_settings(resolved) == {"augmentation": "surf", "max_feedback": 100, "seed": 7}
    wrapper = resolved["vec_env_wrapper"][0]["sb3_sequel.PreferenceRewardWrapper"]
    assert wrapper == {"reward_model": os.path.join("logs/ppo/X_1", "preference", "reward_model.pt")}
    assert hyperparams["callback"][0]["sb3_sequel.PreferenceCallback"] == {"augmentation": "sequel", "max_feedback": 100}


@pytest.mark.parametrize(
    ("callback", "method"),
    [({"augmentation": "sequel"}, "sequel"), ({"augmentation": "surf"}, "surf"), ({}, "pref"),
     ({"augmentation": "sequel", "temporal_crop": True}, "sequel+crop"), (None, "reuse")],
)  # fmt: skip
def test_method_of(callback, method):
    hyperparams = dict(BASE) if callback is None else entry(**callback)
    assert zoo.method_of(hyperparams) == method
    assert zoo.method_of({"policy": "MlpPolicy"}) == "true"


def test_load_trial_routes_preference_params_to_the_callback(tmp_path):
    optuna = pytest.importorskip("optuna")
    from sb3_sequel.zoo_manager import SequelExperimentManager

    storage = f"sqlite:///{tmp_path / 'study.db'}"
    study = optuna.create_study(storage=storage, study_name="s", direction="maximize")
    study.enqueue_trial({"tau": 0.8, "queries_per_session": 25, "gamma": 0.99})
    study.optimize(lambda t: t.suggest_float("tau", 0.7, 0.99) + t.suggest_categorical("queries_per_session", [10, 25])
                   + t.suggest_float("gamma", 0.9, 0.999), 1)  # fmt: skip
    manager = SequelExperimentManager(SimpleNamespace(), "ppo", "Pendulum-v1", str(tmp_path))
    loaded = manager.load_trial(storage, "s", 0, convert=False)
    assert loaded == {"gamma": 0.99, "preference": {"tau": 0.8, "queries_per_session": 25}}
    resolved = zoo.resolve_hyperparams({**entry(augmentation="sequel"), **loaded})
    assert zoo.preference_settings(resolved) == {"augmentation": "sequel", "tau": 0.8, "queries_per_session": 25}
    assert resolved["gamma"] == 0.99


def test_rl_zoo_is_left_as_it_is_but_for_two_hooks_of_plain_rl_zoo_runs():
    """``sb3-sequel train`` changes nothing on RL Zoo; ``--gym-packages sb3_sequel.zoo`` adds the YAML check and the
    saving of the run's files, and nothing else."""
    code = (
        "import sys, inspect\n"
        "from rl_zoo3 import exp_manager, hyperparams_opt, train\n"
        "before = dict(vars(exp_manager.ExperimentManager)); samplers = dict(hyperparams_opt.HYPERPARAMS_SAMPLER)\n"
        "functions = dict(vars(exp_manager)); mains = dict(vars(train))\n"
        "import importlib; importlib.import_module(sys.argv[1])\n"
        "changed = sorted(k for k, v in vars(exp_manager.ExperimentManager).items() if before.get(k) is not v)\n"
        "changed += sorted(k for k, v in vars(exp_manager).items() if functions.get(k) is not v)\n"
        "changed += sorted(k for k, v in vars(train).items() if mains.get(k) is not v)\n"
        "changed += sorted(k for k, v in hyperparams_opt.HYPERPARAMS_SAMPLER.items() if samplers.get(k) is not v)\n"
        "print(changed)\n"
    )
    for module in ("sb3_sequel.zoo_manager", "sb3_sequel.zoo", "sb3_sequel"):
        result = subprocess.run([sys.executable, "-c", code, module], capture_output=True, text=True, timeout=120)
        assert result.returncode == 0, result.stderr[-2000:]
        assert result.stdout.strip().splitlines()[-1] == "['_preprocess_hyperparams', '_save_config', '_sb3_sequel_hooks']"


def test_the_plain_rl_zoo_hooks_let_the_sb3_sequel_manager_check_its_entry_once(tmp_path, monkeypatch):
    from sb3_sequel.zoo_manager import SequelExperimentManager

    zoo.install()
    checked = []
    original = zoo.checked_hyperparams
    monkeypatch.setattr(zoo, "checked_hyperparams", lambda m, h: checked.append(h) or original(m, h))
    manager = SequelExperimentManager(SimpleNamespace(), "ppo", "Pendulum-v1", str(tmp_path), seed=3)
    hyperparams = {**entry(augmentation="surf"), "policy": "MlpPolicy", "n_envs": 1}
    processed, _, callbacks, vec_env_wrapper = manager._preprocess_hyperparams(hyperparams)
    assert len(checked) == 1
    (callback,) = callbacks
    assert callback.config.augmentation.use_pseudo_labels and callback.seed == 3  # the run's seed reached it
    with pytest.raises(SystemExit, match=r"sb3-sequel: error: .*\[Pendulum-v1\]: callback .* has no setting 'tua'"):
        manager._preprocess_hyperparams({**entry(augmentation="surf", tua=0.9), "policy": "MlpPolicy", "n_envs": 1})


def test_the_train_call_puts_rl_zoo_back_as_it_found_it(tmp_path, monkeypatch):
    from rl_zoo3 import exp_manager
    from rl_zoo3 import train as rl_zoo_train

    from sb3_sequel import zoo_manager

    seen = []

    def fake_train():
        seen.append((rl_zoo_train.ExperimentManager, list(sys.argv)))
        raise RuntimeError("stop")

    monkeypatch.setattr(rl_zoo_train, "train", fake_train)
    with pytest.raises(RuntimeError, match="stop"):
        zoo_manager.train(["--algo", "ppo"])
    ((manager_class, argv),) = seen
    assert issubclass(manager_class, zoo_manager.SequelExperimentManager) and argv == ["rl_zoo3.train", "--algo", "ppo"]
    assert rl_zoo_train.ExperimentManager is exp_manager.ExperimentManager and sys.argv[0] != "rl_zoo3.train"


def test_auto_save_path_is_next_to_the_monitor_files(tmp_path):
    """Without the hooks (plain SB3, or rl_zoo3 with --gym-packages sb3_sequel) the Monitor folder is the run folder."""
    from stable_baselines3 import PPO
    from stable_baselines3.common.env_util import make_vec_env

    from sb3_sequel import PreferenceCallback, PreferenceRewardWrapper

    env = PreferenceRewardWrapper(make_vec_env("Pendulum-v1", n_envs=2, seed=0, monitor_dir=str(tmp_path / "run")))
    kwargs = {k: v for k, v in yaml.safe_load(TINY_PREFERENCE).items() if k != "feedback_freq"}
    callback = PreferenceCallback(**kwargs, verbose=0)
    PPO("MlpPolicy", env, n_steps=128, batch_size=64, n_epochs=1, policy_kwargs={"net_arch": [16]}, seed=0).learn(
        256, callback
    )
    assert callback.save_path == str(tmp_path / "run" / "preference")
    assert (tmp_path / "run" / "preference" / "reward_model.pt").is_file()


# --------------------------------------------------------------------------------------- real RL Zoo runs
@pytest.fixture(scope="module")
def ppo_run(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("zoo_ppo")
    result = zoo_train(tmp, PENDULUM_YAML)
    assert result.returncode == 0, result.stderr[-3000:]
    return tmp, tmp / "logs" / "ppo" / "Pendulum-v1_1"


def test_rl_zoo_train_writes_agent_and_preference_data_into_the_run_directory(ppo_run):
    _, run_dir = ppo_run
    for name in ["Pendulum-v1.zip", "0.monitor.csv", "Pendulum-v1/vecnormalize.pkl", "preference/reward_model.pt",
                 "preference/vae.pt", "preference/preferences.npz", "preference/preferences.json"]:  # fmt: skip
        assert (run_dir / name).is_file(), name
    progress = json.loads((run_dir / "preference" / "progress.json").read_text())
    schedule = expected_schedule(1536, rollout=256)
    assert schedule == [(256, 10), (768, 20), (1280, 25)]  # the last session asks only what is left of the budget
    assert progress["labels_used"] == 25 and progress["sessions"] == 3
    assert [(h["timesteps"], h["labels_used"]) for h in progress["history"]] == schedule
    dataset = json.loads((run_dir / "preference" / "preferences.json").read_text())
    assert dataset["n_queries"] == 25
    info = json.loads((run_dir / "run_info.json").read_text())
    assert info == {**info, "env": "Pendulum-v1", "algo": "ppo", "seed": 1, "method": "sequel", "max_feedback": 25}
    config = zoo.load_run_file(run_dir / "Pendulum-v1" / "config.yml")
    wrapper = config["vec_env_wrapper"][0]["sb3_sequel.PreferenceRewardWrapper"]
    assert wrapper["reward_model"] == "logs/ppo/Pendulum-v1_1/preference/reward_model.pt"
    assert zoo.preference_settings(config)["seed"] == 1  # the run's --seed reached the callback


def test_rl_zoo_enjoy_rebuilds_the_wrapper_with_the_saved_reward_model(ppo_run):
    tmp, _ = ppo_run
    enjoy = ["-m", "rl_zoo3.enjoy", "--algo", "ppo", "--env", "Pendulum-v1", "-f", "logs", "--no-render", "-n", "410",
             "--num-threads", "1", "--gym-packages", "sb3_sequel.zoo"]  # fmt: skip
    result = run(enjoy, tmp, SB3_SEQUEL_ENJOY_REWARD="learned")
    assert result.returncode == 0, result.stderr[-3000:]
    returns = [float(x) for x in re.findall(r"Episode Reward: (-?[\d.]+)", result.stdout)]
    assert len(returns) == 2
    # With a learned reward in (-1, 1) per step the 200-step returns are non-zero and bounded; a wrapper without the
    # reward model would pay exactly 0 and Pendulum's own reward is far below -200.
    assert all(r != 0.0 and abs(r) <= 400 for r in returns)
    # by default enjoy reports the true return (Pendulum's: far below -200)
    true = run(enjoy, tmp)
    assert true.returncode == 0 and "the episode rewards below are the environment's true reward" in true.stderr
    assert all(float(x) < -200 for x in re.findall(r"Episode Reward: (-?[\d.]+)", true.stdout))


def test_rl_zoo_train_sac_relabels_the_replay_buffer(tmp_path):
    result = zoo_train(tmp_path, PENDULUM_SAC_YAML, algo="sac")
    assert result.returncode == 0, result.stderr[-3000:]
    run_dir = tmp_path / "logs" / "sac" / "Pendulum-v1_1"
    assert (run_dir / "Pendulum-v1.zip").is_file() and (run_dir / "preference" / "reward_model.pt").is_file()
    history = json.loads((run_dir / "preference" / "progress.json").read_text())["history"]
    # an off-policy "rollout" is one step (train_freq 1): sessions start as soon as the schedule allows; SURF
    # stores 50 + 2 * 5 steps per segment for its crops, three per episode
    schedule = expected_schedule(1300, rollout=1, stored=60)
    assert schedule == [(260, 10), (760, 20), (1260, 25)]
    assert [(h["timesteps"], h["labels_used"]) for h in history] == schedule
    # the whole buffer is relabelled when the session's reward model takes over (later with background training)
    assert [h["relabelled_transitions"] for h in history] == [h.get("published_at", h["timesteps"]) for h in history]
    assert json.loads((run_dir / "run_info.json").read_text())["method"] == "surf"


def test_a_wrong_yaml_key_stops_rl_zoo_with_one_clear_line(tmp_path):
    result = zoo_train(tmp_path, PENDULUM_YAML.replace("feedback_freq:", "feedback_frq:"))
    assert result.returncode != 0
    assert "Traceback" not in result.stderr
    last = result.stderr.strip().splitlines()[-1]
    assert last.startswith("sb3-sequel: error: ") and "[Pendulum-v1]" in last
    assert "has no setting 'feedback_frq' (did you mean 'feedback_freq'?)" in last


def test_optimize_tunes_preference_params_in_a_shared_storage(tmp_path):
    """``sb3-sequel train -- -optimize``: the preference settings are drawn per trial, the algorithm keeps its own."""
    optuna = pytest.importorskip("optuna")
    storage = f"sqlite:///{tmp_path / 'study.db'}"
    conf = tmp_path / "conf.yml"
    conf.write_text(PENDULUM_YAML.replace("n_timesteps: 1536", "n_timesteps: 512"))
    result = run(["-m", "sb3_sequel.cli", "train", "--env", "Pendulum-v1", "--conf-file", str(conf), "--seed", "1",
        "--num-threads", "1", "-f", "logs", "--eval-freq", "-1", "--no-progress", "--",
        "-optimize", "--n-trials", "2", "--storage", storage, "--study-name", "pref", "--n-evaluations", "1",
        "--pruner", "none", "--sampler", "random", "--no-optim-plots", "--eval-episodes", "1"], tmp_path)  # fmt: skip
    assert result.returncode == 0, result.stderr[-3000:]
    trials = optuna.load_study(study_name="pref", storage=storage).trials
    assert len(trials) == 2 and all(t.state == optuna.trial.TrialState.COMPLETE for t in trials)
    for trial in trials:
        # SEQUEL: τ, λ, δ and the session size; the algorithm keeps its YAML settings
        assert set(trial.params) == {"tau", "lambda_u", "delta", "queries_per_session"}
        assert trial.params["queries_per_session"] in (10, 25) and 0.7 <= trial.params["tau"] <= 0.995
        assert np.isfinite(trial.value)
