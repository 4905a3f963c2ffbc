"""The mutation score table of the last `mutmut run` (scripts/mutation.sh), per module, as Markdown.

Run in the folder of the run (the repository, or a --snapshot folder). Reads
`mutmut results --all true` (one "name: status" line per mutant). Status names are mutmut's:
killed, survived, timeout, suspicious, no tests, skipped, not checked, segfault, caught by type check.
Score = killed (incl. timeouts and segfaults, which a test run also notices) / (all checked
mutants − equivalent ones), where the equivalent mutants are those listed in docs/testing.md
under "Equivalent mutants" (their names, one per line in `scripts/equivalent_mutants.txt`, next to
this script).
"""

from __future__ import annotations

import os
import subprocess
import sys
from collections import Counter, defaultdict

HERE = os.path.dirname(os.path.abspath(__file__))


def main() -> None:
    out = subprocess.run(["mutmut", "results", "--all", "true"], capture_output=True, text=True, check=True).stdout
    eq_file = os.path.join(HERE, "equivalent_mutants.txt")
    equivalent = set()
    if os.path.exists(eq_file):
        equivalent = {line.split("#")[0].strip() for line in open(eq_file) if line.split("#")[0].strip()}
    per_module: dict[str, Counter] = defaultdict(Counter)
    survivors = []
    for line in out.splitlines():
        if ":" not in line:
            continue
        name, status = (x.strip() for x in line.rsplit(":", 1))
        module = name.split(".x_")[0] if ".x_" in name else name.rsplit(".", 1)[0]
        if status == "survived" and name in equivalent:
            status = "equivalent"
        per_module[module][status] += 1
        if status == "survived":
            survivors.append(name)
    killed_like = ("killed", "timeout", "segfault", "caught by type check")
    print("| module | mutants | killed | survived | equivalent | no tests | not checked | score |")
    print("|---|---|---|---|---|---|---|---|")
    tot = Counter()
    for module in sorted(per_module):
        c = per_module[module]
        tot.update(c)
        _row(module, c, killed_like)
    _row("**total**", tot, killed_like)
    print(f"\n{len(survivors)} surviving (non-equivalent) mutants:", file=sys.stderr)
    for s in survivors:
        print("  " + s, file=sys.stderr)


def _row(name: str, c: Counter, killed_like) -> None:
    killed = sum(c[k] for k in killed_like)
    checked = killed + c["survived"] + c["suspicious"]
    score = f"{100 * killed / checked:.1f} %" if checked else "–"
    print(f"| {name} | {sum(c.values())} | {killed} | {c['survived'] + c['suspicious']} | {c['equivalent']} | {c['no tests']} | {c['not checked']} | {score} |")


if __name__ == "__main__":
    main()
