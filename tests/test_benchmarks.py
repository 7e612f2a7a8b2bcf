"""The statistics and tables of the benchmark reports (benchmarks/compare.py, analyze.py), against hand-computed values."""

import os
import sys

import numpy as np
import pytest
import torch

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "benchmarks"))

from compare import iqm, probability_of_improvement, stratified_bootstrap  # noqa: E402


def test_iqm_is_the_mean_of_the_middle_half():
    assert iqm(np.arange(8.0)) == 3.5  # 2, 3, 4, 5
    assert iqm(np.array([1.0, 2.0, 3.0, 4.0, 100.0])) == 3.0  # one run cut at each end: an outlier does not move it
    assert np.isnan(iqm(np.array([])))


def test_probability_of_improvement_counts_ties_half():
    assert probability_of_improvement(np.array([1.0, 2.0]), np.array([1.0, 0.0])) == 0.875  # (0.5 + 1 + 1 + 1) / 4
    assert probability_of_improvement(np.array([3.0]), np.array([3.0])) == 0.5
    assert probability_of_improvement(np.zeros(3), np.ones(5)) == 0.0


def test_stratified_bootstrap_resamples_within_each_group():
    rng = np.random.default_rng(0)
    samples = {"a": np.array([0.0, 0.0, 0.0]), "b": np.array([1.0, 2.0, 3.0])}
    low, high = stratified_bootstrap(samples, lambda d: d["b"].mean() - d["a"].mean(), rng, n=500)
    assert 1.0 <= low < 2.0 < high <= 3.0  # only b varies, within its own values
    constant = stratified_bootstrap({"a": np.full(4, 5.0)}, lambda d: d["a"].mean(), rng, n=50)
    assert constant == pytest.approx((5.0, 5.0))


def test_agreement_groups_sessions_and_weights_agreement_by_pairs_added():
    from agreement import group_stats

    history = [
        {"synthesized_pairs": 50.0, "synthesized_per_query": 1.0, "zeta_reached": 0.025, "synthesis_skipped": 0.0,
         "synthesized_label_agreement": 0.5},
        {"synthesized_pairs": 0.0, "synthesized_per_query": 0.0, "zeta_reached": 0.0, "synthesis_skipped": 1.0},
        {"synthesized_pairs": 100.0, "synthesized_per_query": 2.0, "zeta_reached": 0.05, "synthesis_skipped": 0.0,
         "synthesized_label_agreement": 0.9},
        {"synthesized_pairs": 300.0, "synthesized_per_query": 6.0, "zeta_reached": 0.15, "synthesis_skipped": 0.0,
         "synthesized_label_agreement": 0.98},
    ]  # fmt: skip
    early = group_stats([history], 1, 2)
    assert early["sessions"] == 2 and early["synthesized_per_query"] == 0.5 and early["synthesis_skipped"] == 0.5
    assert early["synthesized_label_agreement"] == 0.5  # the skipped session adds no pair and no weight
    late = group_stats([history, history[:3]], 3, None)
    assert late["sessions"] == 3
    assert late["synthesized_per_query"] == pytest.approx((2 + 6 + 2) / 3, abs=1e-3)
    # weighted by pairs: (100·0.9 + 300·0.98 + 100·0.9) / 500
    assert late["synthesized_label_agreement"] == pytest.approx(0.948, abs=1e-3)
    assert late["pseudo_label_acceptance"] is None
    # a resumed run whose session 2 was killed before its statistics: its third entry is session 3, not session 2
    resumed = [dict(h, sessions=float(k)) for k, h in ((1, history[0]), (3, history[2]), (4, history[3]))]
    assert group_stats([resumed], 1, 2)["sessions"] == 1
    assert group_stats([resumed], 3, 3)["synthesized_per_query"] == 2.0


def test_compare_keeps_the_rows_of_envs_run_in_an_earlier_sitting(tmp_path):
    from compare import keep_other_envs

    (tmp_path / "sequel.csv").write_text("env,arm,seeds,iqm_normalized\nA-v0,pref,5,0.8\nB-v0,pref,5,0.1\n")
    (tmp_path / "sequel.md").write_text(
        "| env | arm |\n|---|---|\n| A-v0 | pref |\n| B-v0 | pref |\n\n"
        "- A-v0: P(SEQUEL > pref) = 0.6\n- B-v0: P(SEQUEL > pref) = 0.1\n"
    )
    rows = [{"env": "B-v0", "arm": "pref", "seeds": 5, "iqm_normalized": 0.9}]
    table = ["| env | arm |", "|---|---|", "| B-v0 | pref |"]
    rows, table, lines = keep_other_envs(str(tmp_path), rows, table, ["- B-v0: P(SEQUEL > pref) = 0.7"])
    assert [(r["env"], str(r["iqm_normalized"])) for r in rows] == [("A-v0", "0.8"), ("B-v0", "0.9")]
    assert table == ["| env | arm |", "|---|---|", "| A-v0 | pref |", "| B-v0 | pref |"]
    assert lines == ["- A-v0: P(SEQUEL > pref) = 0.6", "- B-v0: P(SEQUEL > pref) = 0.7"]


def test_judge_table_numbers_each_session_by_the_number_it_logged(tmp_path):
    import json

    import judge_table

    for judge, history in (
        ("trained", [{"timesteps": 100, "sessions": 1}, {"timesteps": 300, "sessions": 3, "eval_accuracy": 0.8}]),
        ("paper", [{"timesteps": 100, "synthesized_per_query": 2.5}, {"timesteps": 200}]),  # written before `sessions`
    ):
        run = tmp_path / "runs" / judge / "ppo" / "X_1"
        (run / "preference").mkdir(parents=True)
        (run / "run_info.json").write_text(json.dumps({"env": "X", "algo": "ppo", "seed": 0, "method": "sequel"}))
        (run / "preference" / "progress.json").write_text(json.dumps({"history": history}))
    assert judge_table.main([str(tmp_path / "runs"), "--out", str(tmp_path / "out")]) == 0
    rows = (tmp_path / "out" / "judge.csv").read_text().splitlines()[1:]
    # a resumed run lacks session 2 (killed before its statistics): its last entry is session 3, not 2
    assert [r.split(",")[:4] for r in rows] == [["paper", "1", "100", "2.5"], ["paper", "2", "200", ""],
                                                ["trained", "1", "100", ""], ["trained", "3", "300", ""]]  # fmt: skip
    assert "| trained | 3 | 300 | – | – | – | – | 0.8 |" in (tmp_path / "out" / "judge.md").read_text()


def test_agreement_splits_confident_pairs_from_stopping_pairs_by_their_counts():
    from agreement import group_stats

    history = [
        {"synthesized_pairs": 100.0, "synthesized_per_query": 2.0, "synthesized_label_agreement": 0.9,
         "synthesized_below_tau": 0.5, "synthesized_label_agreement_confident": 1.0,
         "synthesized_label_agreement_below_tau": 0.8},
        {"synthesized_pairs": 300.0, "synthesized_per_query": 6.0, "synthesized_label_agreement": 0.9,
         "synthesized_below_tau": 1 / 6, "synthesized_label_agreement_confident": 0.92,
         "synthesized_label_agreement_below_tau": 0.8},
    ]  # fmt: skip
    stats = group_stats([history], 1, None)
    # confident: 50 pairs at 1.0 and 250 at 0.92; stopping: 50 at 0.8 and 50 at 0.8
    assert stats["agreement_confident"] == pytest.approx((50 * 1.0 + 250 * 0.92) / 300, abs=1e-3)
    assert stats["agreement_below_tau"] == pytest.approx(0.8, abs=1e-3)


def test_the_mutation_table_scores_killed_over_run_mutants_by_module():
    from mutation_table import module_of, table

    assert module_of("sb3_sequel.augment.pseudo_label.xǁPseudoLabelerǁbatch__mutmut_2") == "augment/pseudo_label.py"
    assert module_of("sb3_sequel.dataset.x__checked_arrays__mutmut_7") == "dataset.py"
    states = {"sb3_sequel.segments.x_a__mutmut_1": "killed", "sb3_sequel.segments.x_a__mutmut_2": "killed",
              "sb3_sequel.segments.x_a__mutmut_3": "survived", "sb3_sequel.segments.x_a__mutmut_4": "no tests",
              "sb3_sequel.segments.x_a__mutmut_5": "not checked", "sb3_sequel.wrapper.x_b__mutmut_1": "timeout"}  # fmt: skip
    assert table(states) == [
        {"module": "segments.py", "mutants": 5, "killed": 2, "survived": 1, "no tests": 1, "not run": 1, "score": 50.0},
        {"module": "wrapper.py", "mutants": 1, "killed": 1, "survived": 0, "no tests": 0, "not run": 0, "score": 100.0},
    ]


def test_validate_fast_archives_its_runs_and_keeps_the_rows_of_runs_it_no_longer_has(tmp_path):
    import csv
    import json

    import validate_fast

    run_dir = tmp_path / "runs" / "fast" / "ppo" / "Hopper-v5_1"
    run_dir.mkdir(parents=True)
    (run_dir / "run_info.json").write_text(json.dumps({"env": "Hopper-v5", "algo": "ppo", "method": "true", "seed": 1}))
    # two envs' Monitor files: episodes of 50k steps, returns 100, 200, ... in the order they ended
    for k in range(2):
        rows = [f"{100.0 * (2 * i + k + 1)},50000,{float(2 * i + k)}" for i in range(10)]
        (run_dir / f"{k}.monitor.csv").write_text('#{"t_start": 0.0, "env_id": "Hopper-v5"}\nr,l,t\n' + "\n".join(rows) + "\n")
    out = tmp_path / "out"
    out.mkdir()
    old = {"env": "Walker2d-v5", "seed": "0", "settings": "true, ppo.yml (RL Zoo)", "episodes": "7",
           "return_0_100000": "", "return_100000_200000": "", "return_200000_500000": "", "return_500000_1000000": "3997.0",
           "timesteps_reached": "999605", "wall_seconds_reached": "1.0"}  # fmt: skip
    with open(out / "validate.csv", "w", newline="") as f:
        w = csv.DictWriter(f, list(old))
        w.writeheader()
        w.writerow(old)
    validate_fast.main([str(tmp_path / "runs"), "--out", str(out), "--curves", str(out / "curves")])
    archived = out / "archive" / "fast" / "ppo" / "Hopper-v5_1"
    assert sorted(os.listdir(archived)) == ["0.monitor.csv", "1.monitor.csv", "run_info.json"]
    assert (out / "curves" / "learning_curves.png").is_file()
    with open(out / "validate.csv", newline="") as f:
        rows = {(r["env"], r["seed"]): r for r in csv.DictReader(f)}
    assert rows[("Walker2d-v5", "0")] == old  # its runs are gone: the row stays as it was
    hopper = rows[("Hopper-v5", "1")]
    # 20 episodes of 50k steps: 0-100k holds the first two (100, 200), 500k-1M the eleventh to the twentieth
    assert hopper["settings"] == "true, ppo_fast.yml" and hopper["episodes"] == "20"
    assert float(hopper["return_0_100000"]) == 150.0 and float(hopper["return_500000_1000000"]) == 1550.0
    assert hopper["timesteps_reached"] == "1000000"
    # a second call reads the archive alone once the runs are gone
    import shutil

    shutil.rmtree(tmp_path / "runs")
    (tmp_path / "runs").mkdir()
    validate_fast.main([str(tmp_path / "runs"), "--out", str(out), "--curves", str(out / "curves")])
    with open(out / "validate.csv", newline="") as f:
        assert {(r["env"], r["seed"]) for r in csv.DictReader(f)} == {("Walker2d-v5", "0"), ("Hopper-v5", "1")}


def test_validate_fast_archives_a_new_seed_beside_the_archived_run_whose_folder_name_it_got(tmp_path):
    import validate_fast

    archived = tmp_path / "out" / "archive" / "zoo" / "ppo" / "Hopper-v5_1"
    _monitor_run(archived, "Hopper-v5", 0, [100.0] * 10)
    seed0 = (archived / "0.monitor.csv").read_text()
    live = tmp_path / "runs" / "zoo" / "ppo"
    _monitor_run(live / "Hopper-v5_1", "Hopper-v5", 1, [300.0] * 10)  # RL Zoo numbered it 1: its folder was empty
    _monitor_run(live / "Hopper-v5_2", "Hopper-v5", 2, [400.0] * 5)
    validate_fast.main([str(tmp_path / "runs"), "--out", str(tmp_path / "out")])
    assert (archived / "0.monitor.csv").read_text() == seed0  # seed 0's files are untouched
    seed1 = tmp_path / "out" / "archive" / "zoo" / "ppo" / "Hopper-v5_1_seed1"
    assert "300.0" in (seed1 / "0.monitor.csv").read_text()
    assert "400.0" in (archived.parent / "Hopper-v5_2" / "0.monitor.csv").read_text()  # a free name is kept
    # a run still going is archived again into the folder that holds it
    _monitor_run(live.parent / "again" / "ppo" / "Hopper-v5_7", "Hopper-v5", 1, [350.0] * 11)
    root = str(tmp_path / "out" / "archive" / "zoo")
    (run,) = [r for r in validate_fast.find_runs([str(live.parent / "again")])]
    assert validate_fast.archive_target(root, run, "ppo/Hopper-v5_7") == str(seed1)
    import csv

    with open(tmp_path / "out" / "validate.csv", newline="") as f:
        assert sorted((r["seed"], r["return_0_100000"]) for r in csv.DictReader(f)) == [
            ("0", "100.0"), ("1", "300.0"), ("2", "400.0")]  # fmt: skip


def _monitor_run(run_dir, env, seed, returns, method="true"):
    """A run folder with its run info and one Monitor file: an episode of 100k steps per return."""
    import json

    os.makedirs(run_dir)
    with open(os.path.join(run_dir, "run_info.json"), "w") as f:
        json.dump({"env": env, "algo": "ppo", "method": method, "seed": seed}, f)
    rows = [f"{r},100000,{float(i)}" for i, r in enumerate(returns)]
    with open(os.path.join(run_dir, "0.monitor.csv"), "w") as f:
        f.write(f'#{{"t_start": 0.0, "env_id": "{env}"}}\nr,l,t\n' + "\n".join(rows) + "\n")


def test_validate_fast_draws_each_interval_from_its_own_runs_alone():
    import validate_fast

    def rows(fast_seeds):
        out = []
        fast, zoo = [5200.0, 4100.0, 5900.0, 4900.0, 5500.0][:fast_seeds], [5100.0, 4000.0, 4800.0, 4700.0, 4300.0]
        for key, values in (("fast", fast), ("zoo", zoo)):
            settings = f"true, {validate_fast.SETTINGS[key]}"
            out += [{"env": "HalfCheetah-v5", "settings": settings, "seed": str(seed), "return_500000_1000000": str(v),
                     "timesteps_reached": "1000000"} for seed, v in enumerate(values)]  # fmt: skip
        return out

    def cells(fast_seeds):
        line = validate_fast.summarize_settings(rows(fast_seeds), "return_500000_1000000")[-1]
        return [c.strip() for c in line.strip("|").split("|")]

    three, five = cells(3), cells(5)
    assert three[0] == five[0] == "HalfCheetah-v5" and three[1] != five[1]
    assert three[4] == five[4] and three[4].startswith("4,600 [")  # RL Zoo's IQM and interval: its own five seeds
    assert three[3] != five[3]


def test_validate_fast_reads_the_full_tiers_true_reward_runs_as_runs_of_their_settings(tmp_path):
    import csv

    import validate_fast

    # the validation's own runs: Hopper with both settings, seed 0
    _monitor_run(str(tmp_path / "runs" / "fast" / "ppo" / "Hopper-v5_1"), "Hopper-v5", 0, [10.0] * 10)
    _monitor_run(str(tmp_path / "runs" / "zoo" / "ppo" / "Hopper-v5_1"), "Hopper-v5", 0, [5.0] * 10)
    # the full tier: Hopper seeds 0 (the same run as the validation's; ignored), 1 and 2, a Walker2d seed (ppo_fast.yml
    # gives Walker2d RL Zoo's own settings) and a SEQUEL run (not a true-reward run)
    tier = tmp_path / "full" / "logs"
    for seed, value in [(0, 999.0), (1, 30.0), (2, 20.0)]:
        _monitor_run(str(tier / "Hopper-v5" / "true" / f"seed{seed}" / "ppo" / "Hopper-v5_1"), "Hopper-v5", seed, [value] * 10)
    _monitor_run(str(tier / "Walker2d-v5" / "true" / "seed3" / "ppo" / "Walker2d-v5_1"), "Walker2d-v5", 3, [7.0] * 10)
    _monitor_run(str(tier / "Hopper-v5" / "sequel" / "seed4" / "ppo" / "Hopper-v5_1"), "Hopper-v5", 4, [1.0] * 10, "sequel")
    # and an RL Zoo run still going: 600k steps, in the table as far as it got but not compared
    _monitor_run(str(tmp_path / "runs" / "zoo" / "ppo" / "Hopper-v5_2"), "Hopper-v5", 1, [50.0] * 6)
    out = tmp_path / "out"
    validate_fast.main([str(tmp_path / "runs"), "--out", str(out), "--full-tier", str(tmp_path / "full")])
    with open(out / "validate.csv", newline="") as f:
        rows = {(r["env"], r["settings"], r["seed"]): float(r["return_500000_1000000"]) for r in csv.DictReader(f)}
    assert rows == {
        ("Hopper-v5", "true, ppo_fast.yml", "0"): 10.0,  # the validation's run, not the full tier's copy
        ("Hopper-v5", "true, ppo_fast.yml", "1"): 30.0,
        ("Hopper-v5", "true, ppo_fast.yml", "2"): 20.0,
        ("Hopper-v5", "true, ppo.yml (RL Zoo)", "0"): 5.0,
        ("Hopper-v5", "true, ppo.yml (RL Zoo)", "1"): 50.0,
        ("Walker2d-v5", "true, ppo.yml (RL Zoo)", "3"): 7.0,
    }
    assert not (out / "archive" / "fast" / "ppo" / "Hopper-v5_2").exists()  # the full tier's runs stay in its archive
    summary = (out / "summary.md").read_text().splitlines()
    hopper = [ln for ln in summary if ln.startswith("| Hopper-v5 |")]
    # IQM of 10, 20, 30 (a quarter cut at each end of three runs: 20); every fast seed beats the one RL Zoo seed
    assert hopper == ["| Hopper-v5 | 0: 10, 1: 30, 2: 20 | 0: 5 | 20 [10, 30] | 5 [5, 5] | 1.00 [1.00, 1.00] |"]
    assert not any(ln.startswith("| Walker2d-v5 |") for ln in summary)  # one setting only: nothing to compare


def _fake_suite_run(suite, tag, seed, returns, history=(), aside=False, finished=True, length=100, env="Pendulum-v1"):
    """A run as the suite leaves it: logs/<env>/<tag>/seed<k>/ppo/<env>_1 with its Monitor file (episodes of
    ``length`` steps with ``returns``), run info, session history, final agent, and its status record."""
    import json

    folder = os.path.join(suite, "logs", env, tag, f"seed{seed}" + (".unfinished-20261217T100744" if aside else ""))
    run_dir = os.path.join(folder, "ppo", f"{env}_1")
    os.makedirs(os.path.join(run_dir, "preference"))
    with open(os.path.join(run_dir, "run_info.json"), "w") as f:
        json.dump({"algo": "ppo", "env": env, "method": tag, "seed": seed}, f)
    with open(os.path.join(run_dir, "0.monitor.csv"), "w") as f:
        f.write('#{"t_start": 0, "env_id": "' + env + '"}\nr,l,t\n')
        f.writelines(f"{r},{length},{k + 1}\n" for k, r in enumerate(returns))
    with open(os.path.join(run_dir, "preference", "progress.json"), "w") as f:
        json.dump({"labels_used": history[-1][1] if history else 0, "history": [
            {"timesteps": t, "labels_used": n, "eval_accuracy": 0.9} for t, n in history]}, f)  # fmt: skip
    if finished:
        open(os.path.join(run_dir, f"{env}.zip"), "wb").close()
    if not aside:
        os.makedirs(os.path.join(suite, "status"), exist_ok=True)
        with open(os.path.join(suite, "status", f"{env}__{tag}__seed{seed}.json"), "w") as f:
            json.dump({"env": env, "tag": tag, "seed": seed, "wall_seconds": 10.0, "cpu_seconds": 9.0}, f)
    return run_dir


def test_labels_to_reach_reads_the_seed_mean_curve_and_counts_labels_spent_before_it_got_there(tmp_path):
    from analyze import labels_to_reach

    from sb3_sequel.plotting import find_runs

    # sessions at 0, 500 and 1000 steps spend 10 labels each; episodes are 100 steps long
    history = [(0, 10), (500, 20), (1000, 30)]
    _fake_suite_run(str(tmp_path), "pref", 0, [0] * 6 + [10] * 14, history)  # reaches 10 at the 7th episode, 700 steps
    _fake_suite_run(str(tmp_path), "pref", 1, [0] * 8 + [10] * 12, history)  # at the 9th, 900 steps
    runs = find_runs([str(tmp_path / "logs")])
    assert labels_to_reach(runs, 5.0, smooth=1, points=2001) == 20  # the mean crosses 5 at 700 steps: 20 labels each
    assert labels_to_reach(runs, 10.0, smooth=1, points=2001) == 20  # both at 10 from 900 steps: 20 labels
    assert labels_to_reach(runs[:1], 10.0, smooth=2, points=2001) == 20  # a 2-episode mean gets to 10 at 800
    assert labels_to_reach(runs, 10.5, smooth=1) is None  # never
    # reached only after the last session: every label spent counts (not "not reached")
    late = _fake_suite_run(str(tmp_path / "late"), "pref", 0, [0] * 15 + [10] * 5, history)
    assert labels_to_reach(find_runs([late]), 10.0, smooth=1, points=2001) == 30


def test_analyze_and_compare_count_only_runs_that_reached_their_end(tmp_path):
    import analyze
    import compare

    suite = str(tmp_path / "suite")
    history = [(0, 10), (1000, 20)]
    for seed, final in ((0, -200.0), (1, -300.0)):
        _fake_suite_run(suite, "true", seed, [-1000.0] * 10 + [final] * 20)
        _fake_suite_run(suite, "pref", seed, [-1000.0] * 10 + [final + 100] * 20, history)
    # set aside by the suite: the same seed as a finished run, a far worse return, no final agent
    _fake_suite_run(suite, "true", 0, [-1500.0] * 30, aside=True, finished=False)
    # killed, with its status record from an earlier attempt: no final agent either
    _fake_suite_run(suite, "pref", 2, [0.0] * 30, history, finished=False)
    assert analyze.main([suite, "--out", str(tmp_path / "analyzed")]) == 0
    rows = (tmp_path / "analyzed" / "summary.md").read_text().splitlines()
    assert any(r.startswith("| Pendulum-v1 | true | 2 | -250.0 ± 50.0 | 1.00 |") for r in rows), rows
    assert any(r.startswith("| Pendulum-v1 | pref | 2 | -150.0 ± 50.0 |") for r in rows), rows
    assert compare.main([suite, "--out", str(tmp_path / "compared")]) == 0
    table = (tmp_path / "compared" / "sequel.md").read_text()
    assert "| Pendulum-v1 | true | 2 |" in table and "| Pendulum-v1 | pref | 2 |" in table
    assert "| -250.0 |" in table and "| -150.0 |" in table


def test_an_envs_intervals_do_not_depend_on_the_other_envs_in_the_report(tmp_path):
    import compare

    def arms(suite, env, base):
        for seed, spread in enumerate((0.0, 70.0, 15.0, 110.0, 40.0, 95.0, 5.0)):
            for tag, gain in (("true", 0.0), ("pref", 40.0), ("sequel", 60.0)):
                _fake_suite_run(suite, tag, seed, [base] * 10 + [base + gain + spread * (1 + len(tag))] * 20, env=env)

    suite = str(tmp_path / "suite")
    arms(suite, "Pendulum-v1", -300.0)
    assert compare.main([suite, "--out", str(tmp_path / "alone"), "--replace"]) == 0
    arms(suite, "Acrobot-v1", -400.0)  # reported first (the envs are sorted), so its bootstrap comes first
    assert compare.main([suite, "--out", str(tmp_path / "both"), "--replace"]) == 0

    def pendulum(out):
        return [ln for ln in (tmp_path / out / "sequel.md").read_text().splitlines() if "Pendulum-v1" in ln]

    assert len(pendulum("alone")) == 4 and any(ln.startswith("- Pendulum-v1: P(SEQUEL > pref)") for ln in pendulum("alone"))
    assert pendulum("both") == pendulum("alone")
    assert any("| Acrobot-v1 | sequel | 7 |" in ln for ln in (tmp_path / "both" / "sequel.md").read_text().splitlines())


def test_an_arms_interval_does_not_depend_on_the_other_arms_of_its_env(tmp_path):
    import compare

    suite = str(tmp_path / "suite")
    for seed, spread in enumerate((0.0, 70.0, 15.0, 110.0, 40.0)):
        for tag, gain in (("true", 0.0), ("pref", 40.0), ("sequel", 60.0)):
            _fake_suite_run(suite, tag, seed, [-300.0] * 10 + [-300.0 + gain + spread * (1 + len(tag))] * 20)
    assert compare.main([suite, "--out", str(tmp_path / "without"), "--replace"]) == 0
    for seed, spread in enumerate((30.0, 5.0, 90.0, 60.0, 10.0)):  # "surf" sorts between pref and sequel in ARMS
        _fake_suite_run(suite, "surf", seed, [-300.0] * 10 + [-300.0 + spread] * 20)
    assert compare.main([suite, "--out", str(tmp_path / "with"), "--replace"]) == 0

    def lines(out):
        return (tmp_path / out / "sequel.md").read_text().splitlines()

    kept = [ln for ln in lines("with") if "surf" not in ln and "Pendulum" in ln]
    assert kept == [ln for ln in lines("without") if "Pendulum" in ln] and len(kept) == 4
    assert any(ln.startswith("| Pendulum-v1 | surf | 5 |") for ln in lines("with"))
    assert any(ln.startswith("- Pendulum-v1: P(SEQUEL > surf)") for ln in lines("with"))


def test_the_seed_mean_stops_where_the_shortest_run_stops():
    from sb3_sequel.plotting import seed_mean

    long = (np.array([100.0, 1000.0]), np.array([10.0, 10.0]))
    short = (np.array([100.0, 500.0]), np.array([20.0, 40.0]))  # ends at 500: its seeds' mean must not jump after it
    x, mean, se = seed_mean([long, short], np.linspace(0, 1000, 11))
    assert x.tolist() == [100.0, 200.0, 300.0, 400.0, 500.0]
    assert mean.tolist() == pytest.approx([15.0, 17.5, 20.0, 22.5, 25.0])
    assert se.tolist() == pytest.approx([5.0, 7.5, 10.0, 12.5, 15.0])  # std of two values / sqrt(2) = half their gap


def test_the_across_env_table_says_each_envs_seeds_and_a_methods_interval_is_its_own():
    import analyze

    refs = {"A-v0": (0.0, 100.0), "B-v0": (-50.0, 50.0)}
    rows = [{"env": "A-v0", "method": "pref", "final_return": v} for v in (80.0, 95.0, 60.0, 110.0, 70.0)]
    rows += [{"env": "B-v0", "method": "pref", "final_return": v} for v in (40.0, 10.0)]
    (alone,) = analyze.across_envs(rows, refs)
    assert alone["method"] == "pref" and alone["envs"] == 2 and alone["seeds"] == "A-v0 5, B-v0 2"
    assert alone["normalized"] == f"{(0.83 + 0.75) / 2:.2f}"  # A: mean 83 of 100; B: (40 + 10) / 2 + 50 = 75 of 100
    surf = [{"env": e, "method": "surf", "final_return": v} for e in refs for v in (5.0, 45.0, 25.0)]
    both = analyze.across_envs(rows + surf, refs)
    assert [o["method"] for o in both] == ["pref", "surf"] and both[0] == alone
    assert both[1]["seeds"] == "A-v0 3, B-v0 3"


def test_learned_return_scores_each_arms_final_agent_by_every_reward_model_of_its_seed(tmp_path):
    import contextlib
    import io

    import gymnasium as gym
    import learned_return
    from stable_baselines3 import PPO

    from sb3_sequel import RewardModel, cli

    suite = tmp_path / "suite"
    tiny = ["--pref", "hidden_sizes:[32,32]", "max_reward_steps:5", "vae_max_steps:5", "vae_epochs:1",
            "eval_queries:20", "feedback_freq:256", "min_segments:4", "queries_per_session:10",
            "--max-feedback", "20"]  # fmt: skip
    algo = ["--hyperparams", "n_steps:256", "policy_kwargs:dict(net_arch=[32,32])", "normalize:True"]
    for arm in ("true", "sequel"):
        with contextlib.redirect_stdout(io.StringIO()):
            code = cli.main(["train", "--no-progress", "--verbose", "0", "--env", "Pendulum-v1", "--method", arm,
                             "--seed", "3", "-n", "512", "-f", str(suite / "logs" / "Pendulum-v1" / arm / "seed3"),
                             *algo, *([] if arm == "true" else tiny)])  # fmt: skip
        assert code == 0
    out = tmp_path / "out"
    args = [str(suite), "--env", "Pendulum-v1", "--seeds", "3", "--episodes", "2", "--out", str(out)]
    assert learned_return.main(args) == 0
    rows = (out / "learned_return.csv").read_text().splitlines()
    assert rows[0] == "seed,policy,true_return,episode_length,learned_return_sequel"  # no pref or surf arm here
    assert len(rows) == 3 and [r.split(",")[3] for r in rows[1:]] == ["200.0", "200.0"]  # Pendulum's time limit
    first = (out / "learned_return.md").read_text()
    assert learned_return.main(args) == 0 and (out / "learned_return.md").read_text() == first  # deterministic

    # the same numbers, played here by hand: each agent's episodes (env seeds 100, 101) under sequel's reward model
    model = RewardModel.load(os.path.join(learned_return.run_dir(str(suite), "Pendulum-v1", "sequel", 3),
                                          "preference", "reward_model.pt"))  # fmt: skip
    env = gym.make("Pendulum-v1")
    every_env_r, every_learned = [], []
    for line, arm in zip(rows[1:], ("true", "sequel")):
        folder = learned_return.run_dir(str(suite), "Pendulum-v1", arm, 3)
        agent = PPO.load(os.path.join(folder, "Pendulum-v1.zip"), device="cpu")
        _, normalize = learned_return.load_agent(folder, "Pendulum-v1")
        true, learned = [], []
        for k in (100, 101):
            obs, _ = env.reset(seed=k)
            ret, pred = 0.0, 0.0
            for _ in range(200):  # Pendulum's time limit
                act = np.clip(agent.predict(normalize.normalize_obs(obs[None]), deterministic=True)[0][0], -2.0, 2.0)
                step = float(model.predict_reward(obs[None].astype(np.float32), act[None].astype(np.float32))[0])
                obs, r, *_ = env.step(act)
                ret, pred = ret + float(r), pred + step
                every_env_r.append(float(r))
                every_learned.append(step)
            true.append(ret)
            learned.append(pred)
        cells = line.split(",")
        assert cells[:2] == ["3", arm]
        assert float(cells[2]) == pytest.approx(np.mean(true), abs=0.01)
        assert float(cells[4]) == pytest.approx(np.mean(learned), abs=0.02)
    above = float(rows[1].split(",")[4]) > float(rows[2].split(",")[4])
    assert f"- sequel's reward scores the true-reward agent above sequel's own agent in {int(above)} of 1 seeds" in first
    r = np.corrcoef(every_env_r, every_learned)[0, 1]
    assert f"over every step played: Pearson r {r:.2f} (seeds 3)" in first
    assert "x_velocity" not in first  # Pendulum reports no forward velocity: no speed fit

    with pytest.raises(SystemExit):
        learned_return.main([str(suite), "--env", "Pendulum-v1", "--episodes", "0"])


def test_speed_fit_recovers_what_one_step_alive_is_worth_in_forward_speed():
    import learned_return

    velocity = np.random.default_rng(0).uniform(-1.0, 4.0, size=500)
    a, b = learned_return.speed_fit(1.0 + 1.0 * velocity, velocity)  # Walker2d's own reward, without control cost
    assert (a, b) == (pytest.approx(1.0), pytest.approx(1.0))
    a, b = learned_return.speed_fit(0.5 + 0.1 * velocity, velocity)  # staying up worth 5 m/s of forward speed
    assert (a, b, a / b) == (pytest.approx(0.5), pytest.approx(0.1), pytest.approx(5.0))


def test_frozen_reward_trains_on_a_saved_reward_as_paid_and_minus_its_random_policy_mean(tmp_path):
    import frozen_reward

    from sb3_sequel import RewardModel

    path = tmp_path / "reward_model.pt"
    RewardModel(3, 1, n_members=2, hidden_sizes=(16,), seed=4).save(path)
    conf = tmp_path / "ppo.yml"
    conf.write_text("Pendulum-v1:\n  n_envs: 2\n  normalize: true\n  n_steps: 100\n  batch_size: 50\n  gamma: 0.9\n")
    out = tmp_path / "out"
    args = [str(path), "--env", "Pendulum-v1", "--conf-file", str(conf), "--timesteps", "800", "--every", "400",
            "--random-steps", "300", "--seed", "2", "--out", str(out)]  # fmt: skip
    assert frozen_reward.main(args) == 0
    rows = (out / "frozen_reward.csv").read_text().splitlines()
    assert rows[0] == "reward,constant,timesteps,true_return" and len(rows) == 5
    constant = frozen_reward.random_policy_mean(RewardModel.load(path), "Pendulum-v1", 300, 2)
    assert constant != 0.0
    assert [r.split(",")[:3] for r in rows[1:]] == [["as saved", "0.0", "400"], ["as saved", "0.0", "800"],
                                                    ["centred", str(round(constant, 4)), "400"],
                                                    ["centred", str(round(constant, 4)), "800"]]  # fmt: skip
    # true returns of 200-step Pendulum episodes: each in [-16.3 × 200, 0]
    assert all(-3300.0 < float(r.split(",")[3]) < 0.0 for r in rows[1:])
    md = (out / "frozen_reward.md").read_text()
    assert f"Centred: minus {constant:.4f}" in md and "| reward paid | 400 | 800 |" in md
    first = [r.split(",") for r in rows[1:3]]
    assert frozen_reward.main([*args, "--paid", "as-saved"]) == 0  # alone: the same run, seeded, and nothing else
    assert [r.split(",") for r in (out / "frozen_reward.csv").read_text().splitlines()[1:]] == first
    alone = (out / "frozen_reward.md").read_text()
    assert "| centred |" not in alone and "Centred" not in alone

    conf.write_text("Pendulum-v1:\n  n_steps: 100\n  policy_kwargs: dict(net_arch=[8])\n")
    with pytest.raises(SystemExit):
        frozen_reward.main([str(path), "--env", "Pendulum-v1", "--conf-file", str(conf)])
    with pytest.raises(SystemExit):
        frozen_reward.main([str(path), "--env", "Nope-v0", "--conf-file", str(conf)])


def test_after_budget_reads_each_run_before_its_budget_ran_out_and_at_its_end_beside_the_true_run(tmp_path, capsys):
    import json

    import after_budget

    def run(method, seed, lengths, returns, history=None):
        folder = tmp_path / "archive" / method / f"seed{seed}" / "ppo" / "X_1"
        folder.mkdir(parents=True)
        (folder / "run_info.json").write_text(json.dumps({"env": "X", "algo": "ppo", "seed": seed, "method": method}))
        rows = "".join(f"{r},{n},{k}\n" for k, (n, r) in enumerate(zip(lengths, returns)))
        (folder / "0.monitor.csv").write_text('#{"t_start": 0}\nr,l,t\n' + rows)
        if history is not None:
            (folder / "preference").mkdir()
            (folder / "preference" / "progress.json").write_text(json.dumps({"history": history}))

    spent = [{"timesteps": 200, "labels_left": 50}, {"timesteps": 400, "labels_left": 0}, {"timesteps": 600, "labels_left": 0}]
    run("pref", 0, [100] * 10, range(1, 11), spent)  # episodes end at 100, 200, ..., 1000
    run("surf", 0, [100] * 10, range(1, 11), spent[:1])  # budget not spent: left out
    run("true", 0, [200] * 5, [10, 20, 30, 40, 50])  # episodes end at 200, 400, ..., 1000
    out = tmp_path / "out"
    assert after_budget.main([str(tmp_path / "archive"), "--env", "X", "--window", "250", "--out", str(out)]) == 0
    (row,) = after_budget.table([str(tmp_path / "archive")], "X", 250)
    # (150, 400]: pref's episodes ending at 200, 300, 400, true's at 200, 400; (750, 1000]: 800, 900, 1000 and 800, 1000
    assert row == {"method": "pref", "seed": 0, "budget_spent_at": 400, "end": 1000,
                   "length_at_budget": 100.0, "return_at_budget": 3.0, "length_at_end": 100.0, "return_at_end": 9.0,
                   "true_length_at_budget": 200.0, "true_return_at_budget": 15.0,
                   "true_length_at_end": 200.0, "true_return_at_end": 45.0}  # fmt: skip
    assert "| pref | 0 | 400 | 100 / 3 | 100 / 9 | 200 / 15 | 200 / 45 |" in (out / "after_budget.md").read_text()
    with pytest.raises(SystemExit):
        after_budget.main([str(tmp_path / "archive"), "--env", "Y"])
    assert "no preference run of Y" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        after_budget.main([str(tmp_path / "archive"), "--env", "X", "--window", "0"])
    assert "--window must be a positive number of steps, got 0" in capsys.readouterr().err


def test_session_budget_s_shadow_of_the_driver_s_own_budget_is_the_driver_to_the_last_bit():
    """benchmarks/session_budget.py pairs learners inside one run: a shadow with the driver's own settings gets the
    same answers, fits the same VAE, synthesizes the same pairs and trains the same reward, so its accuracy on the
    fresh pairs equals the driver's at every session; one with another budget differs."""
    from session_budget import ShadowCallback
    from stable_baselines3 import PPO
    from stable_baselines3.common.env_util import make_vec_env

    from sb3_sequel import PreferenceRewardWrapper

    settings = dict(teacher="oracle", augmentation="sequel", seed=0, background_training=False, segment_length=10,
                    queries_per_session=20, max_feedback=60, feedback_freq=256, min_segments=10, hidden_sizes=[16],
                    vae_epochs=2, vae_max_error=1e9, eval_queries=30)  # fmt: skip
    budgets = {"driver": {"vae_max_steps": 8}, "twin": {"vae_max_steps": 8}, "other": {"vae_max_steps": 1}}
    rows: list[dict] = []
    env = PreferenceRewardWrapper(make_vec_env("Pendulum-v1", n_envs=2, seed=0))
    callback = ShadowCallback(settings, "driver", budgets, 200, rows, verbose=0, save_path=None)
    PPO("MlpPolicy", env, n_steps=64, batch_size=64, n_epochs=1, seed=0).learn(768, callback=callback)
    judged = [r for r in rows if "driver_accuracy" in r]
    assert len(rows) == 3 and len(judged) == 2
    assert [r["twin_accuracy"] for r in judged] == [r["driver_accuracy"] for r in judged]
    assert [r["twin_synthesized_pairs"] for r in rows] == [r["driver_synthesized_pairs"] for r in rows]
    assert all(r["twin_vae_steps"] == r["driver_vae_steps"] > r["other_vae_steps"] for r in rows[1:])
    assert sum(r["driver_synthesized_pairs"] for r in rows) > 0
    shadow = callback.shadows["twin"]
    assert shadow.dataset is callback.learner.dataset and shadow.buffer is callback.learner.buffer
    for a, b in zip(shadow.reward_model.ensemble.parameters(), callback.learner.reward_model.ensemble.parameters()):
        assert torch.equal(a, b)


def test_every_session_budget_and_overhead_profile_is_a_valid_setting_of_a_run():
    """The budgets of benchmarks/session_budget.py and the profiles of benchmarks/overhead.py are flat settings of a
    run: each builds a PreferenceConfig that holds the values it names (a misspelled key or a bad value is refused)."""
    from overhead import PROFILES
    from session_budget import BUDGETS

    from sb3_sequel.config import PreferenceConfig

    assert {"vae100", "lean", "vae100_lag"} <= set(PROFILES) and {"vae100", "mu2", "mu2_vae100"} <= set(BUDGETS)
    for settings in [*PROFILES.values(), *BUDGETS.values()]:
        config = PreferenceConfig.from_flat(augmentation="sequel", **settings)
        for name, value in settings.items():
            assert config.get(name) == (tuple(value) if isinstance(value, list) else value), name
    assert PreferenceConfig.from_flat(**PROFILES["lean"]).get("mu") == 2
    with pytest.raises((TypeError, ValueError)):
        PreferenceConfig.from_flat(vae_max_step=100)


def test_contention_times_plain_ppo_beside_each_load_and_writes_every_run(tmp_path):
    """benchmarks/contention.py runs plain fast PPO alone and beside a busy process, and writes one line per run."""
    import contention

    contention.main(["--timesteps", "256", "--repeats", "1", "--loads", "none", "python", "--out", str(tmp_path)])
    lines = (tmp_path / "contention.txt").read_text().splitlines()
    assert len(lines) == 3 and "256 timesteps" in lines[0]
    assert "other core: none" in lines[1] and "other core: python" in lines[2]
    for line in lines[1:]:
        wall = float(line.split("PPO wall")[1].split("s,")[0])
        cpu = float(line.split("thread CPU")[1].split("s")[0])
        assert 0 < cpu <= wall + 0.5


def test_the_screen_report_normalizes_by_the_reference_at_the_same_timesteps_and_pairs_each_remedy_with_base(
    tmp_path, monkeypatch
):
    import screen

    monkeypatch.setattr(screen, "random_return", lambda env: -1000.0)
    reference, runs = str(tmp_path / "full"), str(tmp_path / "screen")
    for seed in (0, 1):  # the reference: -1000 until 3,000 steps (the screen's length), then far better
        _fake_suite_run(reference, "true", seed, [-1000.0] * 10 + [0.0] * 20 + [500.0] * 20)
    for seed, base, gain in ((0, -500.0, 250.0), (1, -250.0, 250.0), (2, -500.0, 0.0)):
        _fake_suite_run(runs, "pref_base", seed, [base] * 30)
        if seed < 2:  # the remedy ran on seeds 0 and 1 only
            _fake_suite_run(runs, "pref_norm", seed, [base + gain] * 30)
    assert screen.main([runs, "--reference", reference, "--timesteps", "3000", "--out", str(tmp_path / "out")]) == 0
    rows = (tmp_path / "out" / "screen.md").read_text().splitlines()
    # reference at 3,000 steps: 0.0 (not 500, its end); base 0.5, 0.75, 0.5 → IQM 0.58; norm 0.75, 1.0 (+0.25 on both
    # shared seeds)
    assert any(r.startswith("| Pendulum-v1 | pref_base | 3 | 0.58 ") for r in rows), rows
    assert any(r.startswith("| Pendulum-v1 | pref_norm | 2 | 0.88 ") and "+0.25 [+0.25, +0.25] (2 seeds)" in r for r in rows)
