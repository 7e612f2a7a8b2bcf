"""The mutation score by module, from a finished (or stopped) ``mutmut run``: a markdown table and the survivors.

    mutmut run --max-children 2 "sb3_sequel.segments.*"     # one module at a time, or everything: mutmut run
    python benchmarks/mutation_table.py --out benchmarks/results/mutation      # in the folder mutmut ran in

Score = killed / (killed + survived + no tests), over the mutants that were run; "not run" counts the rest. A mutant
that no selected test reaches ("no tests") counts as surviving. Writes ``score.md`` / ``score.csv`` and
``survivors.md`` (each survivor's diff), ``verdicts.json`` (every decided mutant's verdict), and prints the table.

A campaign longer than one sitting keeps its verdicts: ``--logs`` reads them from the output of ``mutmut run``
(one line per mutant: mutmut resets a module's verdicts when a test that reaches it changes, its log keeps them),
``--verdicts`` from an earlier ``verdicts.json``; later sources win, and mutmut's own results win over both where
they are decided (a survivor run again with ``mutmut run NAME`` against new tests). Tests only ever gain
assertions between the sources, so a mutant killed before stays killed.

    python benchmarks/mutation_table.py --out benchmarks/results/mutation \
        --verdicts benchmarks/results/mutation/verdicts.json --logs /tmp/mm_*.log
"""

from __future__ import annotations

import argparse
import collections
import csv
import json
import os
import subprocess
import sys

#: mutmut's words for a mutant's state, and the column each goes to
COLUMNS = {"killed": "killed", "survived": "survived", "no tests": "no tests", "not checked": "not run",
           "timeout": "killed", "suspicious": "survived", "skipped": "not run", "segfault": "killed",
           "caught by type check": "killed"}  # fmt: skip


def module_of(mutant: str) -> str:
    """``sb3_sequel.augment.pseudo_label.xǁPseudoLabelerǁbatch__mutmut_2`` → ``augment/pseudo_label.py``."""
    dotted = mutant.split(".x", 1)[0] if ".x" in mutant else mutant.rsplit(".", 1)[0]
    return dotted.removeprefix("sb3_sequel.").replace(".", "/") + ".py"


def read_results(mutmut: str) -> dict[str, str]:
    """Every mutant's state, from ``mutmut results --all true``."""
    out = subprocess.run([mutmut, "results", "--all", "true"], capture_output=True, text=True, check=True).stdout
    states = {}
    for line in out.splitlines():
        name, sep, state = line.strip().rpartition(": ")
        if sep and name.startswith("sb3_sequel."):
            states[name] = state
    return states


#: the symbol ``mutmut run`` prints before each finished mutant's name
SYMBOLS = {"🎉": "killed", "🙁": "survived", "⏰": "timeout", "🫥": "no tests", "🤔": "suspicious", "🔇": "skipped",
           "🧙": "caught by type check"}  # fmt: skip


def read_log(path: str) -> dict[str, str]:
    """Verdicts printed by one ``mutmut run`` (its output, spinner lines included)."""
    with open(path, encoding="utf-8", errors="replace") as f:
        text = f.read().replace("\r", "\n")
    out = {}
    for line in text.splitlines():
        symbol, _, name = line.strip().partition(" ")
        if symbol in SYMBOLS and name.startswith("sb3_sequel.") and " " not in name:
            out[name] = SYMBOLS[symbol]
    return out


def merge(mutmut_states: dict[str, str], earlier: list[dict[str, str]]) -> dict[str, str]:
    """Earlier verdicts (in order, later ones winning) under mutmut's decided results."""
    states = dict(mutmut_states)
    combined: dict[str, str] = {}
    for verdicts in earlier:
        combined.update(verdicts)
    for name, verdict in combined.items():
        if mutmut_states and name not in mutmut_states:
            continue  # a mutant of code that has changed since: it no longer exists
        if states.get(name, "not checked") in ("not checked", "skipped"):
            states[name] = verdict
    return states


def table(states: dict[str, str]) -> list[dict[str, object]]:
    counts: dict[str, collections.Counter] = collections.defaultdict(collections.Counter)
    for name, state in states.items():
        counts[module_of(name)][COLUMNS.get(state, "not run")] += 1
    rows = []
    for module in sorted(counts):
        c = counts[module]
        run = c["killed"] + c["survived"] + c["no tests"]
        score = c["killed"] / run if run else float("nan")
        rows.append({"module": module, "mutants": sum(c.values()), "killed": c["killed"], "survived": c["survived"],
                     "no tests": c["no tests"], "not run": c["not run"], "score": round(100 * score, 1)})  # fmt: skip
    return rows


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", required=True, help="folder for score.md, score.csv and survivors.md")
    parser.add_argument("--mutmut", default="mutmut", help="the mutmut executable")
    parser.add_argument("--title", default="", help="a line above the table (date, commit, machine)")
    parser.add_argument("--verdicts", nargs="*", default=[], help="verdicts.json files of earlier runs")
    parser.add_argument("--logs", nargs="*", default=[], help="outputs of mutmut run (after --verdicts)")
    parser.add_argument("--no-mutmut", action="store_true", help="only --verdicts and --logs (no mutants folder)")
    args = parser.parse_args(argv)
    earlier = []
    for path in args.verdicts:
        with open(path) as f:
            earlier.append(json.load(f))
    earlier += [read_log(path) for path in args.logs]
    states = merge({} if args.no_mutmut else read_results(args.mutmut), earlier)
    rows = table(states)
    os.makedirs(args.out, exist_ok=True)
    with open(os.path.join(args.out, "score.csv"), "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    lines = [args.title, ""] if args.title else []
    lines += ["| module | mutants | killed | survived | no test reaches it | not run | score (killed / run) |",
              "|---|---|---|---|---|---|---|"]  # fmt: skip
    for r in rows:
        lines.append(f"| {r['module']} | {r['mutants']} | {r['killed']} | {r['survived']} | {r['no tests']} | "
                     f"{r['not run']} | {r['score']}% |")  # fmt: skip
    text = "\n".join(lines) + "\n"
    with open(os.path.join(args.out, "score.md"), "w") as f:
        f.write(text)
    with open(os.path.join(args.out, "verdicts.json"), "w") as f:
        json.dump({n: v for n, v in sorted(states.items()) if v not in ("not checked", "skipped")}, f, indent=0,
                  ensure_ascii=False)  # fmt: skip
        f.write("\n")
    survivors = [n for n, s in sorted(states.items()) if COLUMNS.get(s) in ("survived", "no tests")]
    with open(os.path.join(args.out, "survivors.md"), "w") as f:
        f.write(f"# Surviving mutants ({len(survivors)})\n\n")
        for name in survivors:
            diff = "" if args.no_mutmut else subprocess.run([args.mutmut, "show", name], capture_output=True, text=True).stdout
            changed = [ln for ln in diff.splitlines() if ln[:1] in "+-" and not ln.startswith(("+++", "---"))]
            f.write(f"## {name} ({states[name]})\n\n```diff\n" + "\n".join(changed) + "\n```\n\n")
    sys.stdout.write(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
