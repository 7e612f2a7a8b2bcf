"""The sb3-sequel command line: the subcommand registry, ``train`` on the shipped YAML, ``plot`` on what it wrote."""

import contextlib
import io
import json
import os
import re
import shutil
import subprocess
import sys
import types
from pathlib import Path

import numpy as np
import pytest

from sb3_sequel import cli, plotting, zoo

ROOT = Path(__file__).resolve().parents[1]

# Small enough for seconds per run: tiny networks, a session at every 256-step rollout.
TINY = ["--pref", "hidden_sizes:[32,32]", "max_reward_steps:5", "vae_max_steps:5", "vae_epochs:1", "eval_queries:20",
        "feedback_freq:256", "min_segments:4", "queries_per_session:10",
        "--hyperparams", "n_steps:256", "policy_kwargs:dict(net_arch=[32,32])"]  # fmt: skip


def train(*args):
    """Run ``sb3-sequel train`` in this process; returns the run directory it printed last."""
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        code = cli.main(["train", "--no-progress", "--verbose", "0", *args])
    assert code == 0
    return re.findall(r"^Run directory: (.+)$", out.getvalue(), re.M)[-1]


@pytest.fixture(scope="module")
def log_folder(tmp_path_factory):
    return str(tmp_path_factory.mktemp("cli") / "logs")


@pytest.fixture(scope="module")
def runs(log_folder):
    algo = TINY[TINY.index("--hyperparams") :]  # the true-reward runs take no preference settings
    common = ["-n", "1024", "-f", log_folder]
    return {
        ("sequel", 0): train(
            "--env", "Hopper-v5", "--method", "sequel", "--seed", "0", "--max-feedback", "40", *common, *TINY
        ),
        ("sequel", 1): train(
            "--env", "Hopper-v5", "--method", "sequel", "--seed", "1", "--max-feedback", "40", *common, *TINY
        ),
        ("true", 0): train("--env", "Hopper-v5", "--method", "true", "--seed", "0", *common, *algo),
        ("true", "reacher"): train("--env", "Reacher-v5", "--method", "true", "-n", "512", "-f", log_folder, *algo),
    }


# ------------------------------------------------------------------------------------------------ registry
SUBCOMMANDS = ("train", "plot", "label", "latent", "reward-fit", "dataset")


def test_console_script_lists_the_subcommands():
    exe = shutil.which("sb3-sequel")
    args = [exe, "--help"] if exe else [sys.executable, "-m", "sb3_sequel.cli", "--help"]
    result = subprocess.run(args, capture_output=True, text=True, timeout=60)
    assert result.returncode == 0
    listed = re.findall(r"^    (\S+)", result.stdout, re.M)
    assert listed == list(SUBCOMMANDS)


def test_top_level_help_imports_no_subcommand_module():
    code = (
        "import sys\nfrom sb3_sequel import cli\ntry:\n    cli.main(['--help'])\nexcept SystemExit:\n    pass\n"
        "print(sorted(m for m in sys.modules if m in ('rl_zoo3', 'sb3_sequel.teachers.human', 'sb3_sequel.offline', "
        "'sb3_sequel.latent_plot', 'sb3_sequel.plotting', 'matplotlib')))"
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert result.stdout.strip().splitlines()[-1] == "[]"


@pytest.mark.parametrize(
    ("argv", "option"),
    [
        (["label"], "--port"),
        (["latent"], "--perplexity"),
        (["reward-fit"], "--holdout"),
        (["dataset"], "merge"),
        (["dataset", "info"], "--json"),
        (["train"], "--resume"),
    ],
)
def test_every_subcommand_has_its_help(argv, option, capsys):
    with pytest.raises(SystemExit) as exit_info:
        cli.main([*argv, "--help"])
    assert exit_info.value.code == 0
    out = capsys.readouterr().out
    assert out.startswith(f"usage: sb3-sequel {' '.join(argv)} ") and option in out


def test_a_new_subcommand_is_a_few_lines():
    def arguments(parser):
        parser.add_argument("run_dir")

    @cli.command("echo-test", help="print the run directory", arguments=arguments)
    def echo(args):
        return 7 if args.run_dir == "x" else 0

    try:
        assert cli.main(["echo-test", "x"]) == 7
        with pytest.raises(ValueError, match="registered twice"):
            cli.command("echo-test", help="", arguments=arguments)(echo)
    finally:
        del cli.COMMANDS["echo-test"]


# ----------------------------------------------------------------------------------------------- mistakes
@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--env", "Hoper-v5"], "--env Hoper-v5 is not a registered gymnasium environment (did you mean Hopper-v5?)"),
        (["--env", "Hopper-v5", "--pref", "augmentation:foo"], "augmentation must be one of ['none', 'surf', 'sequel']"),
        (["--env", "Hopper-v5", "--pref", "feedback_frq:10"], "has no setting 'feedback_frq' (did you mean 'feedback_freq'?)"),
        (["--env", "Hopper-v5", "--method", "true", "--teacher", "noisy"], "need a preference method"),
        (["--env", "Hopper-v5", "--hyperparams", "callback:None"], "--hyperparams callback is set by --method"),
        (["--env", "CartPole-v1", "--conf-file", str(ROOT / "hyperparams" / "ppo.yml")], "has no entry for CartPole-v1"),
        (["--env", "Hopper-v5", "--algo", "nosuch"], "unknown algorithm --algo 'nosuch'"),
        (["--env", "Hopper-v5", "--gym-packages", "no_such_module"], "--gym-packages no_such_module cannot be imported"),
        (["--env", "Hopper-v5", "-i", "missing.zip"], "--trained-agent must be an existing agent .zip file"),
    ],
)  # fmt: skip
def test_train_mistakes_are_one_line(args, message, capfd):
    assert cli.main(["train", *args]) == 2
    err = capfd.readouterr().err
    last = err.strip().splitlines()[-1]
    assert last.startswith("sb3-sequel: error: ") and message in last and "Traceback" not in err


def test_parse_pairs_reads_literals_and_words():
    assert cli.parse_pairs(["tau:0.9", "hidden_sizes:[32, 32]", "teacher:noisy", "x:None"], "--pref") == {
        "tau": 0.9, "hidden_sizes": [32, 32], "teacher": "noisy", "x": None}  # fmt: skip
    with pytest.raises(cli.CLIError, match="KEY:VALUE"):
        cli.parse_pairs(["tau=0.9"], "--pref")


# ------------------------------------------------------------------------------------------- train + plot
def test_train_runs_rl_zoo_with_the_method_set_by_one_value(runs):
    for (method, seed), run_dir in runs.items():
        info = json.loads(Path(run_dir, "run_info.json").read_text())
        assert info["method"] == method and info["env"] == ("Reacher-v5" if seed == "reacher" else "Hopper-v5")
        config = zoo.load_run_file(os.path.join(run_dir, info["env"], "config.yml"))
        if method == "true":
            assert "vec_env_wrapper" not in config and not os.path.exists(os.path.join(run_dir, "preference"))
            # the YAML's PreferenceCallback replaced by a RunCheckpoint, every 20k timesteps (none in a 1,024-step run)
            assert config["callback"] == [{"sb3_sequel.RunCheckpoint": {"checkpoint_freq": 20000, "save_path": "auto"}}]
            assert not os.path.exists(os.path.join(run_dir, "checkpoint"))
        else:
            assert info["seed"] == seed and zoo.preference_settings(config)["seed"] == seed
            assert zoo.preference_settings(config)["augmentation"] == "sequel"
            progress = json.loads(Path(run_dir, "preference", "progress.json").read_text())
            assert progress["labels_used"] == 40 and progress["sessions"] == 4  # 10 a session at 256, 512, 768, 1024
        assert os.path.isfile(os.path.join(run_dir, f"{info['env']}.zip"))


def test_a_true_reward_agent_is_fine_tuned_from_preferences(runs, tmp_path):
    from stable_baselines3 import PPO

    pretrained = os.path.join(runs[("true", 0)], "Hopper-v5.zip")
    run_dir = train("--env", "Hopper-v5", "--method", "pref", "-i", pretrained, "-n", "512", "-f", str(tmp_path), *TINY)
    progress = json.loads(Path(run_dir, "preference", "progress.json").read_text())
    assert progress["labels_used"] == 20 and progress["sessions"] == 2  # the loop ran on the loaded agent

    def weights(path):
        return np.concatenate([p.detach().numpy().ravel() for p in PPO.load(path).policy.parameters()])

    before, after = weights(pretrained), weights(os.path.join(run_dir, "Hopper-v5.zip"))
    other = weights(os.path.join(runs[("sequel", 1)], "Hopper-v5.zip"))  # another init, trained as long
    # it trained (the weights moved) from the pre-trained weights (it stayed far closer to them than another run)
    assert 0 < np.linalg.norm(after - before) < 0.5 * np.linalg.norm(other - before)
    args = zoo.load_run_file(os.path.join(run_dir, "Hopper-v5", "args.yml"))
    assert args["trained_agent"] == pretrained


# Any registered env: RL Zoo's tuned entry (same id, or the same task under another version), else SB3's defaults;
# the preference part is ours. n_envs is set to 1 so that the schedule below is the same for all.
ANY_ENV = [
    ("Pendulum-v1", (), "RL Zoo's tuned", {"gamma": 0.9, "use_sde": True}),
    ("CartPole-v1", (), "RL Zoo's tuned", {"gamma": 0.98, "n_epochs": 20}),
    ("InvertedDoublePendulum-v5", (), "RL Zoo's tuned", {"gamma": 0.98, "clip_range": 0.4}),
    ("PointMaze_UMaze-v3", ("--gym-packages", "gymnasium_robotics"), "SB3's defaults", {"policy": "MultiInputPolicy"}),
]  # fmt: skip


@pytest.mark.parametrize(("env_id", "extra", "source", "expected"), ANY_ENV, ids=[e[0] for e in ANY_ENV])
def test_any_registered_env_trains_with_rl_zoo_or_default_hyperparameters(env_id, extra, source, expected, tmp_path):
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        code = cli.main(["train", "--no-progress", "--verbose", "0", "--env", env_id, *extra, "--method", "pref",
                         "-n", "1024", "-f", str(tmp_path), "--max-feedback", "20", *TINY, "n_envs:1"])  # fmt: skip
    assert code == 0
    printed = out.getvalue()
    assert f"sb3-sequel: hyperparameters: {source}" in printed
    run_dir = re.findall(r"^Run directory: (.+)$", printed, re.M)[-1]
    config = zoo.load_run_file(os.path.join(run_dir, env_id, "config.yml"))
    for key, value in expected.items():
        assert config[key] == value, key
    assert config["n_steps"] == 256  # --hyperparams still override
    assert zoo.preference_settings(config)["augmentation"] == "none"
    progress = json.loads(Path(run_dir, "preference", "progress.json").read_text())
    assert progress["labels_used"] == 20 and progress["sessions"] == 2  # the preference loop ran
    generated = Path(tmp_path, "hyperparams", f"ppo-{env_id}.yml")
    assert generated.is_file() and source in generated.read_text().splitlines()[0]


def test_ars_trains_from_rl_zoos_entry_ranking_by_the_learned_return(tmp_path):
    """RL Zoo's ARS entry gets a VecMonitor over our wrapper (else the callback refuses ARS: it would rank its
    candidates by the env's return)."""
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        code = cli.main(["train", "--no-progress", "--verbose", "0", "--algo", "ars", "--env", "Pendulum-v1",
                         "--method", "pref", "-n", "4800", "-f", str(tmp_path), "--max-feedback", "20",
                         "--pref", "hidden_sizes:[32,32]", "max_reward_steps:5", "vae_max_steps:5", "eval_queries:20",
                         "feedback_freq:400", "min_segments:4", "queries_per_session:10"])  # fmt: skip
    assert code == 0
    run_dir = re.findall(r"^Run directory: (.+)$", out.getvalue(), re.M)[-1]
    config = zoo.load_run_file(os.path.join(run_dir, "Pendulum-v1", "config.yml"))
    wrappers = config["vec_env_wrapper"]
    assert "sb3_sequel.PreferenceRewardWrapper" in wrappers[0]  # (the run's config names the reward model it pays)
    assert wrappers[1] == "stable_baselines3.common.vec_env.VecMonitor"
    progress = json.loads(Path(run_dir, "preference", "progress.json").read_text())
    assert progress["labels_used"] == 20 and progress["sessions"] == 2


def test_summarize_reads_final_and_best_return_from_the_monitor_files(tmp_path):
    rows = [(float(r), 10, float(t)) for t, r in enumerate([0, 10, 20, 30, 40, 50, 5, 5])]
    for rank, part in enumerate((rows[0::2], rows[1::2])):  # two envs' files interleave by time
        lines = ['#{"t_start": 0.0, "env_id": "X"}', "r,l,t", *(f"{r},{l},{t}" for r, l, t in part)]
        (tmp_path / f"{rank}.monitor.csv").write_text("\n".join(lines) + "\n")
    (tmp_path / "run_info.json").write_text(json.dumps({"env": "X", "algo": "ppo", "seed": 0, "method": "true"}))
    summary = plotting.summarize(tmp_path, last=2)
    assert summary["episodes"] == 8
    episodes = plotting.Run(str(tmp_path), "X", "ppo", "true", 0).episodes()  # both files' rows, in the order they ended
    assert [float(e["r"]) for e in episodes] == [0, 10, 20, 30, 40, 50, 5, 5]
    # two envs stepped together: each episode ends at 2 x its own env's steps, the agent's clock at that moment (the
    # sum of finished lengths, 10, 20, ..., would lag by the other env's running episode)
    assert plotting.Run(str(tmp_path), "X", "ppo", "true", 0).returns()[0].tolist() == [20, 20, 40, 40, 60, 60, 80, 80]
    one = [{"l": "5"}, {"l": "7"}]  # one env (or rows without their file): the lengths summed
    assert plotting.episode_ends(one).tolist() == [5, 12]
    cut = [{"l": "10", "monitor_file": "0"}, {"l": "30", "monitor_file": "1"}, {"l": "5", "monitor_file": "0"}]
    assert plotting.episode_ends(cut).tolist() == [20, 60, 60]  # a resume cut env 0's episode short: never back
    # three envs, one without a finished episode yet: still 3 x each env's own steps (before: 2 x)
    (tmp_path / "2.monitor.csv").write_text('#{"t_start": 0.0, "env_id": "X"}\nr,l,t\n')
    assert plotting.Run(str(tmp_path), "X", "ppo", "true", 0).returns()[0].tolist() == [30, 30, 60, 60, 90, 90, 120, 120]
    (tmp_path / "2.monitor.csv").unlink()
    assert summary["final_return"] == 5.0  # the last two episodes
    assert summary["best_return"] == 45.0  # episodes 4 and 5
    assert summary["labels_used"] is None and summary["final_accuracy"] is None
    history = [{"timesteps": 5}] + [
        {"timesteps": t, "eval_accuracy": a} for t, a in ((10, 0.8), (20, 0.9), (30, float("nan")))
    ]
    (tmp_path / "preference").mkdir()
    (tmp_path / "preference" / "progress.json").write_text(
        json.dumps({"labels_used": 30, "max_feedback": 50, "sessions": 4, "history": history})
    )
    summary = plotting.summarize(tmp_path)
    # the last session whose fresh pairs were not all ties; session 1 had no model to measure
    assert (summary["final_accuracy"], summary["accuracy_session"], summary["labels_used"]) == (0.9, 3, 30)
    # a resumed run's history lacks the session killed before its statistics: each entry says its own number
    numbered = [{"timesteps": 5, "sessions": 1}, {"timesteps": 20, "eval_accuracy": 0.7, "sessions": 3}]
    (tmp_path / "preference" / "progress.json").write_text(
        json.dumps({"labels_used": 30, "max_feedback": 50, "sessions": 3, "history": numbered})
    )
    assert plotting.summarize(tmp_path)["accuracy_session"] == 3


def _monitor_file(path, t_start, rows):
    lines = [f'#{{"t_start": {t_start}, "env_id": "X"}}', "r,l,t", *(f"{r},{l},{t}" for r, l, t in rows)]
    path.write_text("\n".join(lines) + "\n")


def test_episodes_follow_their_wall_time_not_each_files_relative_time(tmp_path):
    (tmp_path / "run_info.json").write_text(json.dumps({"env": "X", "algo": "ppo", "seed": 0, "method": "true"}))
    # env 1's Monitor started 50 ms after env 0's: its episode (own step 20, wall 100.13) has the smaller relative t
    # but ended after env 0's first (own step 10, wall 100.10)
    _monitor_file(tmp_path / "0.monitor.csv", 100.0, [(1.0, 10, 0.10), (3.0, 30, 0.30)])
    _monitor_file(tmp_path / "1.monitor.csv", 100.05, [(2.0, 20, 0.08)])
    run = plotting.Run(str(tmp_path), "X", "ppo", "true", 0)
    steps, returns = run.returns()
    assert (steps.tolist(), returns.tolist()) == ([20, 40, 80], [1.0, 2.0, 3.0])  # before: [40, 40, 80], [2, 1, 3]
    summary = plotting.summarize(tmp_path, last=2)
    assert (summary["final_return"], summary["final_episodes"]) == (2.5, 2)  # before: 2.0 (episodes 1 and 3)


def test_final_return_keeps_every_episode_that_ended_on_the_step_of_its_first(tmp_path):
    (tmp_path / "run_info.json").write_text(json.dumps({"env": "X", "algo": "ppo", "seed": 0, "method": "true"}))
    # two envs with fixed 10-step episodes: both end at agent steps 20, 40, 60; env 1's file started later, so its
    # relative times are the smaller ones
    _monitor_file(tmp_path / "0.monitor.csv", 10.0, [(0.0, 10, 1.0), (10.0, 10, 2.0), (20.0, 10, 3.0)])
    _monitor_file(tmp_path / "1.monitor.csv", 10.5, [(100.0, 10, 0.6), (200.0, 10, 1.6), (300.0, 10, 2.6)])
    episodes = plotting.Run(str(tmp_path), "X", "ppo", "true", 0).episodes()
    assert [float(e["r"]) for e in episodes] == [0.0, 100.0, 10.0, 200.0, 20.0, 300.0]  # ties: wall time
    summary = plotting.summarize(tmp_path, last=3)
    # the last 3 would cut the pair that ended at step 40 in two (which one a tie-break's choice): both are kept
    assert summary["final_episodes"] == 4
    assert summary["final_return"] == pytest.approx((10.0 + 200.0 + 20.0 + 300.0) / 4)
    assert summary["best_return"] == pytest.approx((200.0 + 20.0 + 300.0) / 3)
    assert plotting.last_episodes(np.array([20.0, 20.0, 40.0]), 5) == slice(0, 3)
    assert plotting.last_episodes(np.zeros(0), 20) == slice(0, 0)


def test_a_resumed_runs_episodes_keep_their_order_and_a_row_cut_by_a_kill_is_left_out(tmp_path):
    """The resume drops the episode each env was in at the kill (each file's own step count lags by another amount):
    the order is the episodes' wall time, which the resume keeps, not each file's step count."""
    from sb3_sequel.runinfo import continue_monitor_files

    (tmp_path / "run_info.json").write_text(json.dumps({"env": "X", "algo": "ppo", "seed": 0, "method": "true"}))
    _monitor_file(tmp_path / "0.monitor.csv", 1000.0, [(1.0, 100, 1.0), (2.0, 100, 2.0)])
    _monitor_file(tmp_path / "1.monitor.csv", 1000.0, [(3.0, 300, 3.0)])
    continue_monitor_files(tmp_path, until=1003.5, now=2000.0)
    with open(tmp_path / "0.monitor.csv", "a") as f:
        f.write("10.0,40,0.5\n")  # after the resume: env 0 ends an episode at wall time 2000.5 ...
    with open(tmp_path / "1.monitor.csv", "a") as f:
        f.write("20.0,60,0.8\n5.0,1")  # ... env 1 at 2000.8, then a row the next kill cut short
    episodes = plotting.Run(str(tmp_path), "X", "ppo", "true", 0).episodes()
    # before: env 0's episode after the resume came before env 1's of before the kill; the cut row raised TypeError
    assert [float(e["r"]) for e in episodes] == [1.0, 2.0, 3.0, 10.0, 20.0]
    assert plotting.summarize(tmp_path)["episodes"] == 5


def test_train_ends_with_a_summary_a_person_can_read(tmp_path):
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        assert cli.main(["train", "--no-progress", "--env", "Hopper-v5", "--method", "sequel", "-n", "1024",
                         "--max-feedback", "40", "-f", str(tmp_path), *TINY]) == 0  # fmt: skip
    printed = out.getvalue()
    run_dir = re.findall(r"^Run directory: (.+)$", printed, re.M)[-1]
    summary = plotting.summarize(run_dir)
    assert re.search(r"^sb3-sequel: finished in 0 min \d\d s$", printed, re.M)
    assert "  labels used:     40 of 40, in 4 sessions\n" in printed
    n = summary["final_episodes"]
    assert min(20, summary["episodes"]) <= n <= summary["episodes"]  # the last 20, with those ending on their step
    expected = f"  true return:     {summary['final_return']:.1f} (mean of the last {n} of {summary['episodes']} episodes"
    assert expected in printed
    assert f"  reward accuracy: {100 * summary['final_accuracy']:.1f}% on fresh oracle-judged queries" in printed
    assert "| rollout/" not in printed  # SB3's tables only with --verbose


def test_rl_zoo_run_options_pass_through(tmp_path):
    tb = tmp_path / "tb"
    run_dir = train("--env", "Pendulum-v1", "--method", "true", "-n", "512", "-f", str(tmp_path / "logs"),
                    "--vec-env", "subproc", "-tb", str(tb), "--n-eval-envs", "2",
                    "--hyperparams", "n_steps:128", "n_envs:2", "policy_kwargs:dict(net_arch=[16])")  # fmt: skip
    args = zoo.load_run_file(os.path.join(run_dir, "Pendulum-v1", "args.yml"))
    assert (args["vec_env"], args["tensorboard_log"], args["n_eval_envs"]) == ("subproc", str(tb), 2)
    assert list(tb.rglob("events.out.tfevents.*")), "no TensorBoard events written"


def test_track_reaches_rl_zoo(monkeypatch, tmp_path):
    seen = []
    monkeypatch.setattr(cli, "run_rl_zoo_train", lambda argv, stored_args=None: seen.append(argv))
    assert cli.main(["train", "--env", "Pendulum-v1", "--method", "true", "--track", "-f", str(tmp_path)]) == 0
    assert "--track" in seen[0] and seen[0][seen[0].index("--vec-env") + 1] == "dummy"


def test_plot_writes_png_of_the_expected_size(runs, log_folder, tmp_path, capsys):
    from PIL import Image

    out = tmp_path / "figs"
    assert cli.main(["plot", log_folder, "--out", str(out), "--dpi", "50", "--panel-size", "4", "3"]) == 0
    # one panel per env: Hopper and Reacher for the return, only Hopper measured reward accuracy
    assert Image.open(out / "learning_curves.png").size == (2 * 4 * 50, 3 * 50)
    assert Image.open(out / "reward_accuracy.png").size == (4 * 50, 3 * 50)
    assert cli.main(["plot", log_folder, "--out", str(out), "--envs", "Hopper-v5", "--max-cols", "1", "--dpi", "20"]) == 0
    assert Image.open(out / "learning_curves.png").size == (80, 60)


def test_plot_reads_method_and_seed_back_from_rl_zoo_files(runs, tmp_path):
    run_dir = runs[("sequel", 1)]
    copy = tmp_path / "copy" / "ppo" / os.path.basename(run_dir)
    shutil.copytree(run_dir, copy)
    expected = json.loads((copy / "run_info.json").read_text())
    (copy / "run_info.json").unlink()  # a run made without the sb3-sequel hooks has only RL Zoo's files
    (found,) = plotting.find_runs([tmp_path / "copy"])
    assert (found.env, found.algo, found.method, found.seed) == ("Hopper-v5", "ppo", "sequel", 1)
    assert found.info == {k: v for k, v in expected.items() if k != "n_timesteps"}
    steps, returns = found.returns()
    assert steps[-1] <= 1024 and len(steps) == len(returns) > 0
    times, accuracy = found.accuracy()
    # exactly what the sessions logged (sessions 2-4; session 1 had no model to measure), read from the copy's files
    logged = json.loads((copy / "preference" / "progress.json").read_text())["history"]
    assert [h["timesteps"] for h in logged] == [256, 512, 768, 1024] and "eval_accuracy" not in logged[0]
    assert list(times) == [512, 768, 1024]
    np.testing.assert_array_equal(accuracy, [h["eval_accuracy"] for h in logged[1:]])


# ---------------------------------------------------------------------- label, latent, reward-fit, dataset
def test_label_without_human_sessions_says_so(tmp_path, capsys):
    assert cli.main(["label", str(tmp_path)]) == 2
    assert "no labeling session was ever written" in capsys.readouterr().err


def test_latent_draws_the_figure_of_a_sequel_run(runs, tmp_path, capsys):
    from PIL import Image

    out = tmp_path / "latent.png"
    run_dir = runs[("sequel", 0)]  # the RL Zoo run directory: latent reads its preference/ folder
    assert cli.main(["latent", run_dir, "--out", str(out), "--pairs", "2", "--max-points", "30", "--perplexity", "5"]) == 0
    assert f"wrote {out}" in capsys.readouterr().out
    # plot_latent's figure is (5 + 4.2 × pairs) × 4.6 inches, saved at 120 dpi: the t-SNE panel and one per pair
    assert Image.open(out).size == (round((5.0 + 4.2 * 2) * 120), round(4.6 * 120))


def test_reward_fit_and_dataset_info_on_the_dataset_a_run_wrote(runs, tmp_path, capsys):
    from sb3_sequel import RewardModel

    dataset = os.path.join(runs[("sequel", 0)], "preference", "preferences")
    assert cli.main(["dataset", "info", dataset, "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["n_queries"] == 40 and info["sessions"] == [0, 1, 2, 3]  # 4 sessions of 10 queries, all answered

    out = tmp_path / "rm.pt"
    argv = ["reward-fit", dataset, "--out", str(out), "--epochs", "2", "--hidden-sizes", "8", "--n-members", "2"]
    assert cli.main([*argv, "--holdout", "0.25", "--quiet"]) == 0
    report = json.loads(out.with_suffix(".json").read_text())
    assert (report["n_train"], report["n_heldout"]) == (30, 10)
    model = RewardModel.load(out)
    hopper_obs, hopper_act = 11, 3
    assert model.predict_reward(np.zeros((5, hopper_obs), np.float32), np.zeros((5, hopper_act), np.float32)).shape == (5,)
    assert cli.main(["reward-fit", str(tmp_path / "missing")]) == 2


def test_aggregate_is_mean_and_standard_error_over_seeds():
    grid = np.array([0.0, 1.0, 2.0, 3.0])
    curves = [(np.array([0.0, 2.0]), np.array([0.0, 2.0])), (np.array([0.0, 3.0]), np.array([2.0, 5.0]))]
    mean, se, count = plotting.aggregate(curves, grid)
    assert list(count) == [2, 2, 2, 1]
    np.testing.assert_allclose(mean, [1.0, 2.0, 3.0, 5.0])
    np.testing.assert_allclose(se, [1.0, 1.0, 1.0, 0.0])  # std (ddof 1) of two values a, b is |a - b| / sqrt(2)
    np.testing.assert_allclose(plotting.moving_average(np.array([1.0, 3.0, 5.0]), 2), [1.0, 2.0, 4.0])


def test_a_variant_never_shares_a_colour_with_a_method_beside_it():
    from matplotlib.colors import to_hex

    palette = ["#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b"]  # matplotlib's first six
    colors = plotting.line_colors(["sequel", "pref", "surf_tau0.9", "sequel_nosynth"], False, palette)
    # the methods keep their own; the variants take red and brown, the palette colours no method has
    assert colors == {"sequel": "tab:blue", "pref": "tab:green", "surf_tau0.9": "#d62728", "sequel_nosynth": "#8c564b"}
    assert len({to_hex(c) for c in colors.values()}) == 4  # before: surf_tau0.9 got palette[2], pref's green
    assert plotting.line_colors(["a", "b"], True, palette) == {"a": "#1f77b4", "b": "#ff7f0e"}


def test_success_is_read_from_the_monitor_files(tmp_path):
    def monitor(name, key, values, lengths, t0):
        lines = ['#{"t_start": 0, "env_id": "x"}', f"r,l,t,{key}"]
        lines += [f"1.0,{n},{t0 + k},{v}" for k, (v, n) in enumerate(zip(values, lengths))]
        (tmp_path / name).write_text("\n".join(lines) + "\n")

    run = plotting.Run(str(tmp_path), "SocialNav-v0", "ppo", "sequel", 0)
    (tmp_path / "0.monitor.csv").write_text('#{"t_start": 0}\nr,l,t\n1.0,10,0.5\n')
    assert run.successes() is None  # no success column: nothing to report
    monitor("0.monitor.csv", "is_success", ["False", "True", "True"], [250, 100, 120], 0.0)
    monitor("1.monitor.csv", "is_success", ["False"], [250], 0.5)  # a second env, interleaved by wall time
    steps, flags = run.successes()
    np.testing.assert_array_equal(steps, [500, 500, 700, 940])  # two envs stepped together: 2 x each env's own steps
    np.testing.assert_array_equal(flags, [0.0, 0.0, 1.0, 1.0])
    (tmp_path / "1.monitor.csv").unlink()
    monitor("0.monitor.csv", "success", ["0.0", "1.0"], [500, 500], 0.0)  # Meta-World writes floats
    np.testing.assert_array_equal(run.successes()[1], [0.0, 1.0])


def test_variant_lines_are_named_after_their_method():
    assert plotting._line_label("surf_tau0.9") == "SURF (tau0.9)"
    assert plotting._line_label("sequel:sac") == "SEQUEL (SAC)"
    assert plotting._line_label("custom_thing") == "custom_thing"


def test_a_conf_file_preference_block_reaches_the_callback_and_a_true_run_ignores_it(tmp_path):
    # the entry's top-level preference block overrides the callback's settings; the command line's --pref and
    # --method go over both (before, RL Zoo replaced the block with the command line's, dropping it silently)
    conf = tmp_path / "mine.yml"
    conf.write_text(
        "CartPole-v1:\n  policy: MlpPolicy\n  n_timesteps: 512\n  n_steps: 256\n  batch_size: 64\n  n_epochs: 1\n"
        "  policy_kwargs: 'dict(net_arch=[16])'\n  vec_env_wrapper: sb3_sequel.PreferenceRewardWrapper\n"
        "  preference: {queries_per_session: 5, tau: 0.95, max_feedback: 30}\n"
        "  callback:\n    - sb3_sequel.PreferenceCallback:\n        feedback_freq: 256\n        queries_per_session: 7\n"
        "        hidden_sizes: [16]\n        eval_queries: 0\n        min_segments: 4\n"
    )
    run_dir = train("--env", "CartPole-v1", "--method", "pref", "--conf-file", str(conf), "-f", str(tmp_path / "logs"),
                    "--pref", "max_feedback:40")  # fmt: skip
    progress = json.loads((Path(run_dir) / "preference" / "progress.json").read_text())
    assert (progress["labels_used"], progress["max_feedback"]) == (10, 40)  # two sessions of the block's 5 queries
    settings = zoo.preference_settings(zoo.load_run_file(os.path.join(run_dir, "CartPole-v1", "config.yml")))
    assert (settings["tau"], settings["queries_per_session"], settings["augmentation"]) == (0.95, 5, "none")
    true_dir = train("--env", "CartPole-v1", "--method", "true", "--conf-file", str(conf), "-f", str(tmp_path / "t"))
    assert not (Path(true_dir) / "preference").exists()


def test_options_after_the_double_dash_that_train_sets_itself_are_refused(monkeypatch, tmp_path, capsys):
    seen = []
    monkeypatch.setattr(cli, "run_rl_zoo_train", lambda argv, stored_args=None: seen.append(argv))
    base = ["train", "--env", "Pendulum-v1", "--method", "pref", "-f", str(tmp_path), "--"]
    refused = [("--seed", ["--seed", "3"]), ("--seed", ["--se", "3"]),  # a prefix is the option itself to argparse
               ("--hyperparams / --pref", ["-params", "n_envs:4"]), ("-n", ["--n-timesteps=100"]),
               ("--conf-file", ["-conf", "x.yml"])]  # fmt: skip
    for ours, words in refused:
        assert cli.main([*base, *words]) == 2
        err = capsys.readouterr().err
        assert f"{words[0]} after -- would override what train sets: use train's {ours} instead" in err, err
    assert seen == []
    assert cli.main([*base, "--save-freq", "1000", "--eval-episodes", "2"]) == 0  # RL Zoo's other options pass
    assert seen[0][-4:] == ["--save-freq", "1000", "--eval-episodes", "2"]


def test_resume_imports_the_run_s_gym_packages_before_it_checks_the_env(monkeypatch, tmp_path):
    (tmp_path / "my_envs_for_resume.py").write_text(
        "import gymnasium as gym\n"
        "gym.register(id='MyResumeEnv-v0', entry_point='gymnasium.envs.classic_control:PendulumEnv', max_episode_steps=200)\n"
    )
    monkeypatch.syspath_prepend(str(tmp_path))
    from sb3_sequel import zoo, zoo_manager

    plan = types.SimpleNamespace(env="MyResumeEnv-v0", algo="ppo", args={"gym_packages": ["my_envs_for_resume"]},
                                 run_dir=str(tmp_path / "logs" / "ppo" / "MyResumeEnv-v0_1"), config_file="c.yml",
                                 agent="a.zip", n_timesteps=1000, done=500)  # fmt: skip
    started = []
    monkeypatch.setattr(zoo, "plan_resume", lambda run_dir: plan)
    monkeypatch.setattr(zoo_manager, "run_experiment", lambda stored, resume: started.append(stored) or plan.run_dir)
    monkeypatch.setattr(cli, "_print_summary", lambda *a: None)
    monkeypatch.setattr(cli, "_print_run", lambda *a: None)
    assert cli.main(["train", "--resume", plan.run_dir]) == 0  # before: "not a registered gymnasium environment"
    assert started[0]["gym_packages"] == ["sb3_sequel.zoo", "my_envs_for_resume"]


def test_a_conf_file_default_entry_is_used_for_an_env_it_does_not_list(tmp_path):
    conf = tmp_path / "mine.yml"
    conf.write_text(
        "default:\n  policy: MlpPolicy\n  n_timesteps: 512\n  n_steps: 256\n  batch_size: 64\n  n_epochs: 1\n"
        "  gamma: 0.9\n  policy_kwargs: 'dict(net_arch=[16])'\n  vec_env_wrapper: sb3_sequel.PreferenceRewardWrapper\n"
        "  callback:\n    - sb3_sequel.PreferenceCallback:\n        feedback_freq: 256\n        queries_per_session: 7\n"
        "        hidden_sizes: [16]\n        eval_queries: 0\n        min_segments: 4\n"
    )
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        assert cli.main(["train", "--no-progress", "--env", "CartPole-v1", "--method", "pref", "--conf-file",
                         str(conf), "-f", str(tmp_path / "logs")]) == 0  # fmt: skip
    assert f"sb3-sequel: hyperparameters: {conf} [default]" in out.getvalue()
    run_dir = re.findall(r"^Run directory: (.+)$", out.getvalue(), re.M)[-1]
    config = dict(zoo.load_run_file(os.path.join(run_dir, "CartPole-v1", "config.yml")))
    assert config["gamma"] == 0.9 and config["n_epochs"] == 1
    progress = json.loads((Path(run_dir) / "preference" / "progress.json").read_text())
    assert progress["labels_used"] == 14  # two sessions of the default entry's 7 queries in 512 steps


def test_final_success_is_the_success_rate_of_the_final_episodes(tmp_path):
    (tmp_path / "run_info.json").write_text(json.dumps({"env": "X", "algo": "sac", "seed": 0, "method": "pref"}))
    lines = ['#{"t_start": 0.0, "env_id": "X"}', "r,l,t,is_success", "1,10,1,0", "2,10,2,1", "3,10,3,1.0", "4,10,4,False"]
    (tmp_path / "0.monitor.csv").write_text("\n".join(lines) + "\n")
    assert plotting.summarize(tmp_path, last=3)["final_success"] == pytest.approx(2 / 3)
    steps, flags = plotting.Run(str(tmp_path), "X", "sac", "pref", 0).successes()
    assert steps.tolist() == [10, 20, 30, 40] and flags.tolist() == [0.0, 1.0, 1.0, 0.0]
