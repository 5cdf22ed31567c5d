#!/usr/bin/env bash
# Mutation testing of one core module with cosmic-ray (the `dev` extra), in a scratch
# copy of the tree so the working tree is never left mutated:
#
#   tools/mutation.sh MODULE TESTS [TIMEOUT_S]
#   tools/mutation.sh src/mbplan/mpc.py "tests/test_mpc.py tests/test_mpc_simulator.py"
#   SINCE=7893f8e tools/mutation.sh src/mbplan/training.py "tests/models/test_training.py"
#
# (SINCE: only the mutants of the lines changed since that commit; the others skipped)
#
# Prints cosmic-ray's report (each surviving mutant's diff) and the kill count; the
# session database is kept in runs/mutation/ so a stopped run continues where it was,
# and its finished mutants are written to docs/mutation/NAME.csv.gz whenever it stops
# (tools/mutation_carry.py): committed, that file carries a long session to a new
# machine, where a fresh session of the same file starts from it.
# Long (a test run per mutant): not part of CI.
set -euo pipefail
module=$1; tests=$2; timeout=${3:-120}
root=$(cd "$(dirname "$0")/.." && pwd)
name=$(basename "$module" .py)
work=/tmp/mbplan-mutation-$name
out=$root/runs/mutation; mkdir -p "$out"
rm -rf "$work" && mkdir -p "$work"
(cd "$root" && git ls-files -co --exclude-standard | tar cf - -T - | tar xf - -C "$work")
# cosmic-ray's own timeout is 30 s past the server's, which kills a mutant's tests at
# TIMEOUT and answers 124 (killed): otherwise cosmic-ray killed the waiting client first
# and the server, replying to it, died (tools/mutation_forkserver.py)
cat > "$work/cosmic-ray.toml" <<TOML
[cosmic-ray]
module-path = "$module"
timeout = $((timeout + 30))
excluded-modules = []
test-command = "python3 $work/tools/mutation_forkserver.py run $work/forkserver.sock $timeout -- $tests"

[cosmic-ray.distributor]
name = "local"
TOML
cd "$work"
# torch imported once, each mutant's tests in a fork of it (tools/mutation_forkserver.py):
# ~2 s a mutant of base.py where a fresh pytest took 7-15 s, mostly importing torch
PYTHONPATH=$work/src:$work OMP_NUM_THREADS=1 python3 tools/mutation_forkserver.py serve forkserver.sock &
server=$!
db=$out/$name.sqlite
carried=$root/docs/mutation/$name.csv.gz
source=$out/$name.source  # the module as the session began: what its carried results are of
carry_out() {
  kill $server 2>/dev/null || true
  # (not a SINCE session's: its skips are not results a full session could carry on from)
  [ -f "$db" ] && [ -z "${SINCE:-}" ] && python3 "$root/tools/mutation_carry.py" export "$db" "$carried" "$source" || true
}
trap carry_out EXIT
trap 'exit 130' INT TERM  # so that a stopped run takes its server with it
while [ ! -S forkserver.sock ]; do kill -0 $server || exit 1; sleep 0.5; done
if [ ! -f "$db" ]; then
  cosmic-ray init cosmic-ray.toml "$db"
  rm -rf "$source" && mkdir -p "$source/$(dirname "$module")" && cp "$module" "$source/$module"
  python3 "$root/tools/mutation_annotations.py" "$db"  # equivalent by construction: not run
  # SINCE=REV: only the mutants of the lines changed since REV (tools/mutation_since.py)
  if [ -n "${SINCE:-}" ]; then python3 "$root/tools/mutation_since.py" "$db" "$SINCE" "$root/$module"; fi
  # a session begun on another machine: its finished mutants, if made from this file
  # (not into a SINCE session: the carried file is a whole session's, most often of an
  # older version of the module, the one whose changed lines the SINCE session re-checks)
  if [ -f "$carried" ] && [ -z "${SINCE:-}" ]; then python3 "$root/tools/mutation_carry.py" import "$db" "$carried"; fi
fi
cosmic-ray baseline cosmic-ray.toml
cosmic-ray exec cosmic-ray.toml "$db"
cr-report "$db" --show-pending | tee "$out/$name.report.txt" | tail -5
