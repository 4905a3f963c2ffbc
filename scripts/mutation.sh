#!/usr/bin/env bash
# Mutation testing of pgpe_rl/estimators and pgpe_rl/objectives with mutmut 3 (the `dev` extra:
# pip install -c constraints.txt -e ".[dev]"). Configured in pyproject.toml [tool.mutmut]: mutants are
# tested against tests/estimators and tests/objectives only. Not part of CI (about two hours on
# 2 shared cores); docs/testing.md has the last score table and the surviving mutants with reasons.
#
#   scripts/mutation.sh                                   # every mutant, in this working tree
#   scripts/mutation.sh 'pgpe_rl.estimators.baselines*'   # one module (mutmut's name globs)
#   scripts/mutation.sh --snapshot /tmp/mut               # on a copy of HEAD (see below)
#   scripts/mutation.sh --report [DIR]                    # the score table of the last run
#
# --snapshot DIR runs on `git archive HEAD` in DIR: for a tree that others are editing (mutmut
# needs the selected tests green before it starts, and copies the sources once). The copy gets
# its own pgpe_rl/configs, since the editable install would map pgpe_rl.configs to this tree's.
#
# mutmut writes into mutants/ (git-ignored) and keeps results between runs: a rerun only tests
# mutants whose function changed. Delete mutants/ for a clean run.
set -euo pipefail
cd "$(dirname "$0")/.."
repo=$PWD

if [[ "${1:-}" == "--report" ]]; then
    cd "${2:-.}"
    exec python "$repo/scripts/mutation_report.py"
fi
if [[ "${1:-}" == "--snapshot" ]]; then
    dir=$2
    shift 2
    rm -rf "$dir" && mkdir -p "$dir"
    git archive HEAD | tar -x -C "$dir"
    cp -r configs "$dir/pgpe_rl/configs"
    printf 'use_git_change_detection = false\n' >> "$dir/pyproject.toml"  # no .git there
    cd "$dir"
fi
# one thread per worker, niced: the machine is shared
export OMP_NUM_THREADS=1 MKL_NUM_THREADS=1
nice -n 10 mutmut run --max-children "${MUTMUT_CHILDREN:-2}" "$@" || true
python "$repo/scripts/mutation_report.py"
