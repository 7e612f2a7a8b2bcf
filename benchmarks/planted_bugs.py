"""Plant known bugs one at a time in a copy of the package and check that the tests named for each catch it.

    python benchmarks/planted_bugs.py --out benchmarks/results/planted_bugs

Each row is a small textual change to one module (the bugs of the tests issue: an in-place write, a checkpoint that
deletes its previous generation first, a missing-file check dropped, answers newer than the checkpoint ignored on
resume, the VAE gate removed, relabelling without ``unscale_action``, the ``lambda_u`` check removed, λ_u forced to
0, the YAML ``default`` entry ignored, the reward's logit sign flipped, ζ multiplied by 0, one ζ step kept,
truncation recorded as termination). The copy (package and tests) lives in a temporary folder and is the one
imported (its path is checked); the real tree is never changed. A row is "caught" when at least one of its tests
fails, and the table names which. A planted change whose text is not found fails the script: the table would
otherwise test nothing.
"""

from __future__ import annotations

import argparse
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time

from tables import write_results

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

#: (module, planted bug, file, original text, planted text, tests that must catch it); a bug implemented by several
#: edits gives a list of (original, planted) pairs and None
BUGS = [
    ("utils.py", "atomic write done in place (`open(path, 'wb')`)", "sb3_sequel/utils.py",
     '    os.makedirs(directory, exist_ok=True)\n    fd, tmp = tempfile.mkstemp(prefix=".tmp-", dir=directory)',
     '    os.makedirs(directory, exist_ok=True)\n    with open(path, "wb") as f:\n        f.write(data)\n    return\n'
     '    fd, tmp = tempfile.mkstemp(prefix=".tmp-", dir=directory)',
     ["tests/test_crash_safety.py"]),
    ("checkpoint.py", "the old generation deleted before the new one is written", "sb3_sequel/checkpoint.py",
     "    files: dict[str, str] = {}\n    buf = io.BytesIO()",
     "    for old in glob.glob(os.path.join(folder, '*')):\n        os.unlink(old)\n"
     "    files: dict[str, str] = {}\n    buf = io.BytesIO()",
     ["tests/test_crash_safety.py"]),
    ("checkpoint.py", 'the "manifest names a missing file" check dropped', "sb3_sequel/checkpoint.py",
     "        if not os.path.isfile(path):\n            return f\"it names {name}, which is missing\"\n", "",
     ["tests/test_crash_safety.py"]),
    ("rundir.py (resume)", "answers newer than the checkpoint ignored", "sb3_sequel/rundir.py",
     [('    if on_disk is not None and on_disk.get("labels_used", 0) > progress["labels_used"]:', "    if False:"),
      ("    parts = [d.arrays() for d in answers if d is not None and len(d)]", "    parts = []")], None,
     ["tests/test_reliability.py::test_answers_saved_after_the_last_checkpoint_are_kept_and_counted_on_resume"]),
    ("rundir.py (resume)", "answers whose progress was never written not counted", "sb3_sequel/rundir.py",
     "    parts = [d.arrays() for d in answers if d is not None and len(d)]", "    parts = []",
     ["tests/test_reliability.py::test_answers_on_disk_whose_progress_was_never_written_count_against_the_budget"]),
    ("augment/registry.py", "VAE quality gate removed (`ready = True`)", "sb3_sequel/augment/registry.py",
     '            ready = session.stats["vae_reconstruction_error"] <= host.config.vae.vae_max_error',
     "            ready = True",
     ["tests/test_callback.py::test_the_vae_gate_skips_synthesis_and_logs_zero_pairs_not_the_last_sessions"]),
    ("relabel.py", "relabel without `unscale_action`", "sb3_sequel/relabel.py",
     "        actions = algorithm.policy.unscale_action(actions)\n",
     "        pass\n",
     ["tests/test_callback.py::test_a_full_buffer_of_two_envs_is_relabelled_row_by_row_with_unscaled_actions",
      "tests/test_callback.py::test_sac_learns_from_preferences_on_pendulum_with_relabelling"]),
    ("config.py", "the `lambda_u` check removed", "sb3_sequel/config.py",
     '        check_range("lambda_u", self.lambda_u, 0.0, None, finite=True)\n', "",
     ["tests/test_callback.py::test_bad_arguments_name_the_argument"]),
    ("trainer.py", "λ_u forced to 0 (D_u never trains)", "sb3_sequel/trainer.py",
     "result = self.model.train_step(lab, unl, self.lambda_u)", "result = self.model.train_step(lab, unl, 0.0)",
     ["tests/test_trainer.py::test_the_unlabeled_loss_trains_the_model_with_weight_lambda_u"]),
    ("cli.py", "the YAML `default` entry ignored", "sb3_sequel/cli.py",
     '    if "default" in entries:\n        return dict(entries["default"]), "default"\n', "",
     ["tests/test_cli.py::test_a_conf_file_default_entry_is_used_for_an_env_it_does_not_list"]),
    ("reward_model.py", "logit sign flipped (the learned reward is inverted)", "sb3_sequel/reward_model.py",
     "    return returns[:, n:] - returns[:, :n]", "    return returns[:, :n] - returns[:, n:]",
     ["tests/test_reward_model.py"]),
    ("latent_interpolation.py", "ζ·0 (returns the original pair)", "sb3_sequel/augment/latent_interpolation.py",
     "        zeta = torch.as_tensor(zetas[steps], dtype=z.dtype)",
     "        zeta = 0 * torch.as_tensor(zetas[steps], dtype=z.dtype)",
     ["tests/test_augment.py::test_a_real_vae_and_a_model_that_fitted_the_labels_walk_more_than_one_zeta_step"]),
    ("latent_interpolation.py", "only one ζ step kept", "sb3_sequel/augment/latent_interpolation.py",
     "    keep_n = steps_to_keep(confidence, tau)", "    keep_n = np.minimum(steps_to_keep(confidence, tau), 1)",
     ["tests/test_augment.py::test_a_real_vae_and_a_model_that_fitted_the_labels_walk_more_than_one_zeta_step"]),
    ("wrapper.py", "truncation recorded as termination", "sb3_sequel/wrapper.py",
     "true_rewards, dones & ~truncated, dones & truncated, states)", "true_rewards, dones, dones & False, states)",
     ["tests/test_wrapper.py::test_a_time_limit_is_recorded_as_truncation_and_a_fall_as_termination"]),
]  # fmt: skip


def plant(copy: str, path: str, old: str | list[tuple[str, str]], new: str | None) -> None:
    """Replace ``old`` by ``new`` in the copy's ``path`` (``old`` may be a list of (old, new) edits, all applied)."""
    target = os.path.join(copy, path)
    with open(target) as f:
        text = f.read()
    for before, after in old if isinstance(old, list) else [(old, new or "")]:
        if text.count(before) != 1:
            raise SystemExit(f"{path}: the text to change was found {text.count(before)} times, expected once:\n{before}")
        text = text.replace(before, after)
    with open(target, "w") as f:
        f.write(text)


def run_tests(copy: str, tests: list[str]) -> tuple[bool, list[str], float]:
    """(caught, failed test ids, seconds): pytest in the copy, which must import the copy's package."""
    env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "osmesa"), "PYTHONPATH": copy}
    check = subprocess.run([sys.executable, "-c", "import sb3_sequel; print(sb3_sequel.__file__)"], cwd=copy,
                           env=env, capture_output=True, text=True)  # fmt: skip
    if not check.stdout.strip().startswith(copy):
        raise SystemExit(f"the copy's package is not the one imported: {check.stdout or check.stderr}")
    start = time.perf_counter()
    out = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "-x", *tests], cwd=copy,
                         env=env, capture_output=True, text=True)  # fmt: skip
    failed = re.findall(r"^(?:FAILED|ERROR) (\S+)", out.stdout, re.M)
    return out.returncode != 0, failed, time.perf_counter() - start


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", default=None, help="folder for planted_bugs.csv and planted_bugs.md")
    parser.add_argument("--only", nargs="*", default=None, help="rows whose module contains one of these strings")
    args = parser.parse_args(argv)
    rows = []
    base = tempfile.mkdtemp(prefix="planted-")
    try:
        for module, bug, path, old, new, tests in BUGS:
            if args.only and not any(s in module for s in args.only):
                continue
            copy = os.path.join(base, "copy")
            shutil.rmtree(copy, ignore_errors=True)
            os.makedirs(copy)
            for name in ("sb3_sequel", "tests", "hyperparams", "examples", "benchmarks", "pyproject.toml"):
                src = os.path.join(ROOT, name)
                (shutil.copytree if os.path.isdir(src) else shutil.copy)(src, os.path.join(copy, name))
            plant(copy, path, old, new)
            caught, failed, seconds = run_tests(copy, tests)
            rows.append({"module": module, "planted bug": bug, "caught": "caught" if caught else "NOT CAUGHT",
                         "by": ", ".join(f.split("::")[-1] for f in failed) or ("–" if not caught else "collection"),
                         "seconds": round(seconds, 1)})  # fmt: skip
            print(f"{rows[-1]['caught']}: {module}: {bug} ({seconds:.0f} s)", flush=True)
    finally:
        shutil.rmtree(base, ignore_errors=True)
    lines = ["| module | planted bug | result | failing test | seconds |", "|---|---|---|---|---|"]
    lines += [f"| {r['module']} | {r['planted bug']} | {r['caught']} | {r['by']} | {r['seconds']} |" for r in rows]
    write_results(args.out, "planted_bugs", rows, "\n".join(lines))
    return 0 if all(r["caught"] == "caught" for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
