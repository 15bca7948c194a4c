#!/usr/bin/env bash
# One time-limited slot of a study (experiments.sweep) on a machine that may not keep its disk between
# slots. Run from the repository root, with the project on PYTHONPATH:
#
#   OUT=<folder to ship back> bash experiments/sweep_slot.sh SECONDS --tasks=a,b,... [experiments.sweep flags]
#
# 1. Generates the tasks' files into runs/ds (deterministic: every machine makes the same bytes), one
#    process per env side by side, the first env's with all cores; the sweep starts on an env's cells as
#    soon as that env's files are there.
# 2. Restores unfinished lane groups from runs_carry/*.tgz.part* (and /tmp/runs_carry, see run_leg.sh
#    --stage) and finished cells from runs_carry/results.tgz, when this machine lacks them.
# 3. Runs the sweep in runs/study with --time_budget_s, env by env, until SECONDS after its start minus
#    MARGIN (default 60 s; SWEEP_BUDGET=S gives each env's sweep S seconds instead, e.g. 0: one epoch, then
#    a resumable stop); a stopped group resumes from its checkpoint on the next call. A sweep still running
#    PACK seconds (default 20) before the slot's end is killed, and what it saved ships as below.
# 4. Ships $OUT/results.tgz (every finished cell: summary, curve), $OUT/logs.tgz and, for each group without
#    results (unfinished, or killed before the sweep wrote them), its run with only the newest step checkpoint
#    as 15 MiB pieces NAME.tgz.partNN. An IQL group of 3 hopper cells
#    × 4 seeds packs to ~42 MiB: with the working tree and the wheels that is more than one 64 MiB call
#    carries, so stage some pieces in a first call (`bash experiments/run_leg.sh --stage`).
set -u
SECONDS_TOTAL=$1; shift
T0=$(date +%s)
OUT=${OUT:?set OUT to the folder to ship back}
MARGIN=${MARGIN:-60}
PACK=${PACK:-20}  # seconds kept after a killed sweep to pack and ship
STAGE=${LEG_TMP:-/tmp}/runs_carry  # where run_leg.sh --stage puts pieces (it moves with LEG_TMP too)
LOGS=$OUT/logs  # one logs.tgz at the end: a call ships back only a few files
mkdir -p runs/ds runs/study "$LOGS"
export COCOA_JAX_DATASET_DIR=runs/ds  # relative: no machine path in the results
TASKS=$(printf '%s\n' "$@" | sed -n 's/^--tasks=//p')
SIZE=$(printf '%s\n' "$@" | sed -n 's/^--dataset_size=//p')
[ -n "$TASKS" ] || { echo "sweep_slot: give --tasks=..."; exit 1; }
# env -> its tasks' kinds, in the order the tasks name them (medium-expert needs medium and expert first)
read -r -d '' PLAN < <(python3 -c "
from cocoa_jax.data import parse_task
envs = {}
for t in '$TASKS'.split(','):
    p = parse_task(t); kinds = envs.setdefault(p.env.name, [])
    kinds += [k for k in (['medium', 'expert'] if p.kind == 'medium-expert' else []) + [p.kind] if k not in kinds]
for env, kinds in envs.items():
    print(env, ','.join(kinds), ','.join(t for t in '$TASKS'.split(',') if parse_task(t).env.name == env))
") || { [ -n "$PLAN" ] || { echo "sweep_slot: bad --tasks=$TASKS"; exit 1; }; }
ready() { [ -f runs/ds/.done_$1 ]; }
gen() {  # env kinds collectors: each kind in turn (make_datasets skips a file it already has)
  ready $1 && return 0
  for k in ${2//,/ }; do
    JAX_PLATFORMS=cpu python3 -m experiments.make_datasets --envs=$1 --kinds=$k --check=false \
      ${SIZE:+--size=$SIZE} --collect_workers=$3 --out=runs/ds >> "$LOGS/ds_$1.txt" 2>&1 \
      || { echo "sweep_slot: generating $1 $k failed (see logs/ds_$1.txt)"; return 1; }
  done
  touch runs/ds/.done_$1 && echo "sweep_slot: $1's files ready at $(( $(date +%s) - T0 )) s"
}
# restore what this machine lacks: finished cells, then each unfinished group from its pieces
[ -f runs_carry/results.tgz ] && tar xzf runs_carry/results.tgz -C runs/study --skip-old-files
for name in $(ls $STAGE/*.tgz.part* runs_carry/*.tgz.part* 2>/dev/null | sed 's#.*/##; s/\.tgz\.part.*//' | sort -u); do
  [ -d runs/study/runs/$name ] && continue
  PARTS=$(ls $STAGE/$name.tgz.part* runs_carry/$name.tgz.part* 2>/dev/null | awk -F/ '{print $NF "\t" $0}' \
    | sort -u -k1,1 | cut -f2)
  N=$(echo "$PARTS" | wc -l); LAST=$(echo "$PARTS" | tail -1); LAST=${LAST##*part}
  [ $((10#$LAST + 1)) -ne "$N" ] && { echo "sweep_slot: $name: pieces missing ($N of $((10#$LAST + 1)))"; exit 1; }
  mkdir -p runs/study/runs && cat $PARTS | tar xz -C runs/study/runs && echo "sweep_slot: restored $name"
done
FIRST=1; NCPU=$(nproc); NENV=$(echo "$PLAN" | wc -l)
while read -r env kinds tasks; do
  if [ $FIRST = 1 ]; then gen $env $kinds $NCPU || exit 1; FIRST=0
  else gen $env $kinds $(( (NCPU - 2) / (NENV - 1) > 1 ? (NCPU - 2) / (NENV - 1) : 1 )) & fi
done <<< "$PLAN"
while read -r env kinds tasks; do
  while ! ready $env && [ $(( $(date +%s) - T0 )) -lt $(( SECONDS_TOTAL - MARGIN - 60 )) ]; do sleep 5; done
  ready $env || break
  LEFT=$(( SECONDS_TOTAL - ($(date +%s) - T0) - MARGIN ))
  if [ -n "${SWEEP_BUDGET:-}" ]; then LEFT=$SWEEP_BUDGET; elif [ $LEFT -lt 60 ]; then break; fi
  echo "sweep_slot: $env's cells, budget $LEFT s"
  ARGS=(); for a in "$@"; do [[ $a == --tasks=* ]] || ARGS+=("$a"); done
  # The budget stops a sweep at an epoch boundary; the hard limit is for one that overruns it (a first epoch,
  # which compiles, after a fit that used the budget up), so that the slot still ships what was saved.
  HARD=$(( SECONDS_TOTAL - ($(date +%s) - T0) - PACK ))
  [ $HARD -ge 5 ] || { echo "sweep_slot: no time left for $env's cells"; break; }  # (timeout 0: no limit)
  timeout --signal=TERM $HARD python3 -m experiments.sweep "${ARGS[@]}" --tasks=$tasks --workdir=runs/study \
    --time_budget_s=$LEFT > "$LOGS/sweep_$env.txt" 2>&1
  rc=$?
  grep -E "^(done now|stopped|  left)" "$LOGS/sweep_$env.txt"
  if [ $rc -eq 124 ]; then
    echo "sweep_slot: $env's sweep killed at the hard limit of $HARD s; shipping what it saved"; break
  fi
done <<< "$PLAN"
kill $(jobs -p) 2>/dev/null  # a generation still running: make_datasets writes atomically, the next slot redoes it
[ -d runs/study/results ] && tar czf "$OUT/results.tgz" -C runs/study results
for d in runs/study/runs/*/; do
  name=$(basename $d)
  [ -d $d/checkpoints/steps ] || continue
  # a finished run stays once the sweep has written its cells' results; one killed before that ships too
  [ -f $d/summary.json ] && grep -qs "\"run\": \"runs/$name\"" runs/study/results/*/summary.json && continue
  STEPS=$(ls $d/checkpoints/steps | grep -E '^[0-9]+$' | sort -n); LAST=$(echo "$STEPS" | tail -1)
  [ -z "$LAST" ] && continue
  EXCLUDE=(); for s in $STEPS; do [ $s != $LAST ] && EXCLUDE+=(--exclude=$name/checkpoints/steps/$s); done
  tar czf - -C runs/study/runs "${EXCLUDE[@]}" --exclude='*.orbax-checkpoint-tmp*' $name \
    | split -b 15M -d - "$OUT/$name.tgz.part"
done
tar czf "$OUT/logs.tgz" -C "$OUT" logs && rm -r "$LOGS"
ls -la "$OUT"; echo "sweep_slot: done at $(( $(date +%s) - T0 )) s"
