"""Regenerate every experiment of the thesis (EXPERIMENTS.md): one command.

    python recipes/reproduce_all.py                    # thesis scale, one recipe after another
    python recipes/reproduce_all.py --quick            # the seconds-long smoke versions
    python recipes/reproduce_all.py --only fig4_1 table4_1
    python recipes/reproduce_all.py --update-figures   # also copy each <id>.png to docs/figures/
    python recipes/reproduce_all.py --skip-done        # after an interruption: run only what is missing

Each recipe runs as its own process (``recipes/<id>.py``) with its output in
``outputs/reproduce/<id>/``; a table of wall times and outcomes is printed at the end and written
to ``outputs/reproduce/summary.md``.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import subprocess
import sys
import time

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
NOT_EXPERIMENTS = {"train.py", "reproduce_all.py"}


def recipes() -> list[str]:
    return sorted(f[:-3] for f in os.listdir(os.path.join(REPO, "recipes")) if f.endswith(".py") and f not in NOT_EXPERIMENTS)


def _children_cpu() -> float:
    """CPU seconds (user + system) of the finished child processes so far."""
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def _finished(summary_path: str, quick: bool) -> dict | None:
    """The summary a finished recipe wrote, if it is there, readable and of this scale."""
    try:
        with open(summary_path) as f:
            summary = json.load(f)
    except (OSError, ValueError):
        return None
    if summary.get("quick") is not bool(quick) or not isinstance(summary.get("wall_time_s"), (int, float)):
        return None
    return summary


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="run the smoke versions")
    p.add_argument("--only", nargs="+", metavar="ID", help="recipe ids to run (default: all)")
    p.add_argument("--out", default=os.path.join("outputs", "reproduce"))
    p.add_argument("--update-figures", action="store_true", help="copy each <id>.png to docs/figures/")
    p.add_argument("--skip-done", action="store_true",
                   help="do not rerun a recipe whose <out>/<id>/<id>.json (written when it finishes) is there "
                        "from a run at the same scale (--quick or not): continue an interrupted reproduction")
    a = p.parse_args(argv)
    ids = a.only or recipes()
    unknown = sorted(set(ids) - set(recipes()))
    if unknown:
        p.error(f"unknown recipe ids {unknown}; known: {recipes()}")
    if os.path.exists(a.out) and not os.path.isdir(a.out):  # before session 44: a traceback after the first recipe ran
        p.error(f"--out {a.out}: a file, not a directory")
    rows, failed = [], []
    for rid in ids:
        out = os.path.abspath(os.path.join(a.out, rid))
        cmd = [sys.executable, os.path.join(REPO, "recipes", f"{rid}.py"), f"hydra.run.dir={out}"]
        if a.quick:
            cmd.append("quick=true")
        summary_path = os.path.join(out, f"{rid}.json")
        done = _finished(summary_path, a.quick) if a.skip_done else None
        if done is not None:
            print(f"== {rid}: done earlier ({summary_path}), skipped", flush=True)
            rows.append((rid, done["wall_time_s"], None, "done earlier (--skip-done): wall time of that run"))
            continue
        print(f"== {rid}: {' '.join(cmd[1:])}", flush=True)
        t0, c0 = time.perf_counter(), _children_cpu()
        try:
            proc = subprocess.run(cmd, cwd=REPO)
        except KeyboardInterrupt:  # Ctrl-C reaches the recipe too, which says so itself
            again = [a for a in (argv if argv is not None else sys.argv[1:]) if a != "--skip-done"]
            print(f"\nreproduce_all: interrupted in {rid}; the recipes finished so far keep their outputs. Go on with\n"
                  f"    python recipes/reproduce_all.py {' '.join([*again, '--skip-done'])}", file=sys.stderr)
            return 130
        wall, cpu = time.perf_counter() - t0, _children_cpu() - c0
        if proc.returncode != 0 or not os.path.exists(summary_path):
            failed.append(rid)
            rows.append((rid, wall, cpu, "FAILED"))
            continue
        with open(summary_path) as f:
            summary = json.load(f)
        rows.append((rid, wall, cpu, f"{summary['wall_time_s']:.1f} s in the recipe"))
        if a.update_figures:
            os.makedirs(os.path.join(REPO, "docs", "figures"), exist_ok=True)
            for name in os.listdir(out):
                if name.endswith(".png") and name.startswith(rid):
                    shutil.copy(os.path.join(out, name), os.path.join(REPO, "docs", "figures", name))
    lines = ["| recipe | wall time (process) | CPU time (user + system) | outcome |", "| --- | --- | --- | --- |"]
    lines += [f"| {rid} | {wall:.1f} s | {'–' if cpu is None else f'{cpu:.1f} s'} | {outcome} |" for rid, wall, cpu, outcome in rows]
    total_wall, total_cpu = sum(r[1] for r in rows), sum(r[2] or 0.0 for r in rows)
    skipped = sum(r[2] is None for r in rows)
    lines.append(f"| **all** | {total_wall:.1f} s | {total_cpu:.1f} s{' (this run)' if skipped else ''} | "
                 f"{len(rows) - len(failed) - skipped} of {len(rows)} ran{f', {skipped} done earlier' if skipped else ''} |")
    table = "\n".join(lines)
    os.makedirs(a.out, exist_ok=True)
    with open(os.path.join(a.out, "summary.md"), "w") as f:
        f.write(table + "\n")
    print(table)
    if failed:
        print(f"failed: {failed}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
