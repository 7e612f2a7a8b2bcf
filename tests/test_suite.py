"""The benchmark suite runs in chunks: finished runs are skipped, killed ones resume, runs go to an executor."""

import json
import os
import sys

import pytest

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "benchmarks"))

import suite  # noqa: E402


def _fake_run_dir(folder, env="Hopper-v5", n=1, checkpoint=True, finished=False, where=("preference", "checkpoint")):
    run_dir = os.path.join(folder, "ppo", f"{env}_{n}")
    os.makedirs(os.path.join(run_dir, env))
    if checkpoint:
        os.makedirs(os.path.join(run_dir, *where))
        with open(os.path.join(run_dir, *where, "manifest.json"), "w") as f:
            json.dump({"num_timesteps": 40960 if len(where) == 2 else 20480}, f)
    if finished:
        open(os.path.join(run_dir, f"{env}.zip"), "wb").close()
    return run_dir


def test_a_killed_run_is_found_by_its_checkpoint_and_a_finished_or_empty_one_is_not(tmp_path):
    assert suite.killed_run_dir(str(tmp_path / "missing")) is None
    killed = _fake_run_dir(str(tmp_path / "a"))
    assert suite.killed_run_dir(str(tmp_path / "a")) == killed
    _fake_run_dir(str(tmp_path / "b"), finished=True)
    assert suite.killed_run_dir(str(tmp_path / "b")) is None
    _fake_run_dir(str(tmp_path / "c"), checkpoint=False)
    assert suite.killed_run_dir(str(tmp_path / "c")) is None
    assert suite.checkpoint_timesteps(killed) == 40960  # where it resumes: its status record says so
    true_run = _fake_run_dir(str(tmp_path / "d"), where=("checkpoint",))  # a true-reward run's RunCheckpoint
    assert suite.killed_run_dir(str(tmp_path / "d")) == true_run and suite.checkpoint_timesteps(true_run) == 20480


def test_an_unfinished_run_without_a_checkpoint_is_set_aside_not_deleted(tmp_path):
    folder = str(tmp_path / "run")
    run_dir = _fake_run_dir(folder, checkpoint=False)
    with open(os.path.join(run_dir, "answers.jsonl"), "w") as f:
        f.write("{}\n")
    aside = suite.set_aside_unfinished(folder)
    assert aside is not None and aside.startswith(folder + ".unfinished-") and not os.path.exists(folder)
    assert os.path.isfile(os.path.join(aside, "ppo", "Hopper-v5_1", "answers.jsonl"))
    killed = str(tmp_path / "killed")
    _fake_run_dir(killed)
    assert suite.set_aside_unfinished(killed) is None and os.path.isdir(killed)  # it resumes instead


def test_the_full_tier_is_the_paper_budget_on_five_envs_with_whole_seeds_first():
    runs = suite.tier_runs("full")
    assert len(runs) == 5 * 4 * 5
    assert {r["env"] for r in runs} == {"Hopper-v5", "Walker2d-v5", "HalfCheetah-v5", "Swimmer-v5", "Reacher-v5"}
    assert {r["n"] for r in runs} == {1_000_000}
    cmd = " ".join(suite.command(next(r for r in runs if r["env"] == "Reacher-v5" and r["method"] == "sequel"), "o"))
    assert "--max-feedback 500" in cmd and "feedback_freq:20000 queries_per_session:50 true_reward:auto" in cmd
    assert "ppo_fast.yml" in cmd


def test_the_screen_tier_pairs_every_remedy_with_today_s_defaults_on_the_failing_cells():
    runs = suite.tier_runs("screen")
    assert len(runs) == len(suite.SCREEN_VARIANTS) * 3 * 3
    assert {r["env"] for r in runs} == set(suite.SCREEN_ENVS) and {r["n"] for r in runs} == {300_000}
    base = {(r["env"], r["seed"]): r for r in runs if r["tag"] == "pref_base"}
    for r in runs:  # each variant is the base command plus its own settings, nothing else
        assert r["pref"] == base[r["env"], r["seed"]]["pref"] + suite.SCREEN_VARIANTS[r["tag"].removeprefix("pref_")]
        assert r["extra"] == base[r["env"], r["seed"]]["extra"]
    # every variant's settings are valid preference settings (a misspelled key would only fail in the run)
    from sb3_sequel.cli import parse_pairs
    from sb3_sequel.config import PreferenceConfig

    for settings in suite.SCREEN_VARIANTS.values():
        PreferenceConfig.from_flat(**parse_pairs(settings, "--pref"))


def test_the_metaworld_tier_runs_the_paper_s_four_tasks_with_ppo_and_their_yaml_entries():
    from sb3_sequel.cli import _load_entry

    runs = suite.tier_runs("metaworld")
    assert len(runs) == 4 * 4 * 5 and {r["n"] for r in runs} == {1_000_000}
    assert [r["seed"] for r in runs] == sorted(r["seed"] for r in runs)  # whole seeds first
    conf = os.path.join(suite.ROOT, "hyperparams", "ppo_fast.yml")
    for env in suite.METAWORLD_ENVS:
        entry, key = _load_entry(conf, env)
        assert key == env and entry["n_timesteps"] == 1e6 and "success" in entry["monitor_kwargs"]


def test_runs_dispatched_to_submitit_s_local_executor_finish_and_record_their_status(tmp_path, capsys):
    pytest.importorskip("submitit")
    runs = [dict(env="Pendulum-v1", method="true", seed=s, n=256, pref=[], extra=[], tag="true") for s in (0, 1)]
    reported = []
    records = suite.dispatch(runs, str(tmp_path), executor="submitit-local", jobs=2, on_done=reported.append)
    assert [r["returncode"] for r in records] == [0, 0] and [r["seed"] for r in records] == [0, 1]
    assert sorted(r["seed"] for r in reported) == [0, 1]  # each once, in the order they ended
    for run in runs:
        status = json.loads((tmp_path / "status" / f"{suite.run_name(run)}.json").read_text())
        assert status["returncode"] == 0 and status["cpu_seconds"] > 0
        assert os.path.isfile(os.path.join(suite.run_folder(run, str(tmp_path)), "ppo", "Pendulum-v1_1", "Pendulum-v1.zip"))
    assert "submitted Pendulum-v1__true__seed0 as job" in capsys.readouterr().out
    assert (tmp_path / "submitit").is_dir()  # submitit's own job files
    with pytest.raises(ValueError, match=r"executor must be one of \['local', 'slurm', 'submitit-local'\], got 'ray'"):
        suite.dispatch(runs, str(tmp_path), executor="ray")


def test_each_run_is_reported_when_it_ends_not_when_its_batch_does(tmp_path):
    runs = [dict(env="Pendulum-v1", method="true", seed=s, n=256, pref=[], extra=[], tag="true") for s in (0, 1)]
    seen = []

    def on_done(record):  # one job at a time: when the first run is reported the second has not finished
        later = [r for r in runs if r["seed"] != record["seed"]]
        finished = [os.path.isfile(tmp_path / "status" / f"{suite.run_name(r)}.json") for r in later]
        seen.append((record["seed"], finished))

    records = suite.dispatch(runs, str(tmp_path), executor="local", jobs=1, on_done=on_done)
    assert [r["seed"] for r in records] == [0, 1]  # the records come back in the order given
    assert seen == [(0, [False]), (1, [True])]


def test_finished_runs_are_archived_skipped_from_the_archive_and_reported_from_it(tmp_path, capsys):
    import compare

    out, archive = str(tmp_path / "runs"), str(tmp_path / "archive")
    runs = [dict(env="Pendulum-v1", method="true", seed=0, n=600, pref=[], extra=[], tag=tag) for tag in ("true", "pref")]
    records = [suite.execute(runs[0], out, archive), suite.execute(runs[1], out)]
    assert [r["returncode"] for r in records] == [0, 0]
    assert "archived" not in records[1]  # archived at the start of the next suite (or by hand, here)
    for record in records:
        target = record["archived"] if "archived" in record else suite.archive_run(record, out, archive)
        assert target == os.path.join(suite.run_folder(record, archive), "ppo", "Pendulum-v1_1")
        kept = sorted(os.path.relpath(os.path.join(d, f), target) for d, _, files in os.walk(target) for f in files)
        source = os.path.join(suite.run_folder(record, out), "ppo", "Pendulum-v1_1")
        monitors = sorted(f for f in os.listdir(source) if f.endswith(".monitor.csv"))
        assert len(monitors) >= 1 and os.path.isfile(os.path.join(source, "Pendulum-v1.zip"))
        # no agent, no saved env statistics, no answers (a true-reward run has no session)
        assert kept == [*monitors, "finished.json", "run_info.json"]
        status = os.path.join(archive, "status", suite.run_name(record) + ".json")
        with open(status) as f:
            assert json.load(f)["returncode"] == 0
    with open(os.path.join(target, "0.monitor.csv")) as a, open(os.path.join(source, "0.monitor.csv")) as b:
        assert a.read() == b.read()
    # compare.py reads the archive alone (the runs folder is gone): an archived run counts as finished
    import shutil

    shutil.rmtree(out)
    assert compare.main([archive, "--out", str(tmp_path / "report")]) == 0
    table = (tmp_path / "report" / "sequel.md").read_text()
    assert "| Pendulum-v1 | true | 1 | 1.00 [1.00, 1.00] |" in table
    assert "| Pendulum-v1 | pref | 1 | 1.00 [1.00, 1.00] |" in table
    # an env whose true-reward run has not finished yet is named as not reported, with what it has
    shutil.copytree(os.path.join(archive, "logs", "Pendulum-v1", "pref"), os.path.join(archive, "logs", "Other-v0", "pref"))
    assert compare.main([archive, "--out", str(tmp_path / "report2")]) == 0
    table = (tmp_path / "report2" / "sequel.md").read_text()
    assert "- Other-v0: not reported yet, no finished true-reward run to normalize by (finished: pref 1)" in table
    assert "| Other-v0 |" not in table
    shutil.rmtree(os.path.join(archive, "logs", "Other-v0"))
    # a run whose folder holds no finished run cannot be archived
    with pytest.raises(FileNotFoundError, match="holds no finished run"):
        suite.archive_run({**runs[0], "seed": 7}, out, archive)
    # the full tier skips what its archive holds
    name = "Hopper-v5__true__seed0"
    os.makedirs(os.path.join(archive, "status"), exist_ok=True)
    with open(os.path.join(archive, "status", name + ".json"), "w") as f:
        json.dump({"returncode": 0}, f)
    capsys.readouterr()
    assert suite.main(["--tier", "full", "--only", name, "--out", out, "--archive", archive, "--dry-run"]) == 0
    assert "1 runs in tier full, 1 already done, 0 to run" in capsys.readouterr().out
    assert suite.main(["--tier", "full", "--only", name, "--out", out, "--archive", "none", "--dry-run"]) == 0
    assert "1 already done" not in capsys.readouterr().out


def test_a_resumed_run_records_where_it_resumed_and_a_failed_one_records_no_status(tmp_path):
    run = dict(env="Pendulum-v1", method="true", seed=0, n=600, pref=[], extra=[], tag="true")
    out = str(tmp_path)
    _fake_run_dir(suite.run_folder(run, out), env="Pendulum-v1")  # killed at 40,960 steps (a checkpoint, no agent)
    record = suite.execute(run, out)
    assert record["resumed_at"] == 40960 and record["resumed"].startswith("sb3-sequel train --resume ")
    assert record["returncode"] != 0  # the fake run directory holds nothing to resume from
    assert not (tmp_path / "status" / "Pendulum-v1__true__seed0.json").exists()  # a failed run is not done
    assert "is not an RL Zoo run directory" in (tmp_path / "stdout" / "Pendulum-v1__true__seed0.log").read_text()


def test_git_keeps_what_the_archive_holds():
    """The archive exists so that a fresh clone reports and skips the runs of earlier sittings: its run files must be
    committed, not ignored like a run's ``logs/`` folder elsewhere."""
    import shutil
    import subprocess

    root = os.path.join(os.path.dirname(__file__), "..")
    if shutil.which("git") is None or not os.path.isdir(os.path.join(root, ".git")):
        pytest.skip("not a git checkout")
    archived = os.path.join(suite.DEFAULT_ARCHIVE, "logs", "Hopper-v5", "sequel", "seed0", "ppo", "Hopper-v5_1")
    kept = ("0.monitor.csv", "run_info.json", os.path.join("preference", "progress.json"), "finished.json")
    paths = [os.path.relpath(os.path.join(archived, name), root) for name in kept]
    paths += ["logs/Hopper-v5/x", "benchmarks/runs/x"]  # a run's own folders stay out
    ignored = subprocess.run(["git", "check-ignore", *paths], cwd=root, capture_output=True, text=True).stdout.split()
    assert ignored == ["logs/Hopper-v5/x", "benchmarks/runs/x"]
