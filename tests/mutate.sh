#!/usr/bin/env bash
# Mutation testing of one module with mutmut (pinned in the `dev` extra; configured in pyproject.toml).
#
#   tests/mutate.sh MODULE [NAME_GLOB...]  e.g.  tests/mutate.sh trainers.stats
#                                                tests/mutate.sh trainers.qtable 'x_q_update*' 'x_epsilon_at*'
#
# Mutates MODULE only (NAME_GLOBs narrow to matching mutant names: 'x_verdict*' for a function,
# 'xǁParticleFilterǁstep*' for a method), collects only that module's test files (the table below) and runs, for
# each mutant, only the tests that call the mutated function. One worker, one thread. Prints the score
# (killed / mutants; a timeout counts as killed) and the mutants left; `mutmut show NAME` prints one's diff.
# The mutated tree is mutants/ (git-ignored); delete it to start from scratch.
set -euo pipefail
cd "$(dirname "$0")/.."

usage="usage: tests/mutate.sh MODULE [NAME_GLOB...]   (MODULE: torchpf.filter, trainers.stats, envs.grid, ...)"
module="${1:?$usage}"
shift
patterns=()
for g in "${@:-*}"; do patterns+=("$module.$g"); done
path="${module//.//}.py"
[ -f "$path" ] || { echo "no such module: $path" >&2; echo "$usage" >&2; exit 2; }

# The test files that exercise each module (the rest of the suite is not collected), and for some modules a -k
# selection of their tests (the trainers' end-to-end runs reach the update too, but take many seconds per mutant).
select=
case "$module" in
    torchpf.resampling) tests="test_resampling.py test_filter.py test_mutation_kills_torchpf.py" ;;
    torchpf.filter)     tests="test_filter.py test_resampling.py test_mutation_kills_torchpf.py" ;;
    torchpf.kalman)     tests="test_kalman.py test_transforms.py test_mutation_kills_torchpf.py" ;;
    torchpf.models)     tests="test_filter.py test_kalman.py test_mutation_kills_torchpf.py" ;;
    torchpf.transforms) tests="test_transforms.py test_fit_online.py test_rng.py test_mutation_kills_torchpf.py" ;;
    torchpf.fit)        tests="test_fit.py test_fit_online.py test_mutation_kills_torchpf.py" ;;
    torchpf.rng)        tests="test_rng.py" ;;
    envs.grid)          tests="test_grid.py test_transforms.py" ;;
    envs.car)           tests="test_car.py test_tracks.py" ;;
    envs.tracks)        tests="test_tracks.py test_car.py" ;;
    trainers.stats)     tests="test_stats.py test_stats_report.py test_mutation_kills_trainers.py" ;;
    trainers.report)    tests="test_stats_report.py test_mutation_kills_trainers.py" ;;
    trainers.qtable)    tests="test_qtable.py test_stats_report.py test_mutation_kills_trainers.py"
                        select="update or epsilon or node_index or state_index or phase_metrics" ;;
    trainers.neat|trainers.neat_batch|trainers.neat_state|trainers.feed_forward) tests="test_neat.py" ;;
    trainers.dqn)       tests="test_dqn.py" ;;
    trainers.rundir|trainers.cli) tests="test_rundir.py test_qtable.py" ;;
    trainers.experiments) tests="test_experiments.py" ;;
    *) echo "no test mapping for module '$module' (add one to tests/mutate.sh)" >&2; exit 2 ;;
esac

# Every other test file is --ignore'd; mutmut adds its own test ids after these options.
ignore=()
for f in tests/test_*.py; do
    case " $tests " in *" $(basename "$f") "*) ;; *) ignore+=("--ignore=$f") ;; esac
done
export OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 PYTEST_ADDOPTS="${ignore[*]}${select:+ -k '$select'}"

# Only this file is mutated (mutmut's only_mutate, set for this run: mutating the whole tree takes many minutes).
# Its mutated copy is rebuilt every run; the results of unchanged functions stay in mutants/$path.meta.
# Which tests call which function is collected afresh (a previous run may have mutated another module).
rm -f "mutants/$path" mutants/mutmut-stats.json
python - "$path" "${patterns[@]}" <<'PY'
import sys

from mutmut.configuration import config

config().only_mutate = [sys.argv[1]]
from mutmut.__main__ import cli  # noqa: E402

cli(["run", "--max-children", "1", *sys.argv[2:]], standalone_mode=False)
PY

# The score of this run's mutants, from mutmut's saved results.
mutmut results --all true | python -c '
import fnmatch, sys
patterns = sys.argv[1:]
rows = [line.strip().rsplit(": ", 1) for line in sys.stdin if ": " in line]
rows = [(k, s) for k, s in rows if any(fnmatch.fnmatch(k, p) for p in patterns)]
killed = sum(s in ("killed", "timeout") for _, s in rows)
names = " ".join(patterns)
print(f"\n{names}: {killed}/{len(rows)} mutants killed ({100 * killed / max(len(rows), 1):.1f} %)")
for k, s in rows:
    if s not in ("killed", "timeout"):
        print(f"    {s}: {k}")
' "${patterns[@]}"
