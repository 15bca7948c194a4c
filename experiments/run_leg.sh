#!/usr/bin/env bash
# One time-limited slot of a long training run (e.g. a GPU machine lent for ~10 minutes) that does
# not keep its disk between slots. Run from the repository root, with the project on PYTHONPATH:
#
#   OUT=<folder to ship back> bash experiments/run_leg.sh NAME SECONDS [experiments.train flags...]
#
# 1. Generates the task's dataset (TASK, default hopper-medium-v2) into /tmp/ds unless DS names a file.
#    Generation is deterministic, so every slot trains on the same bytes (the run checks their sha256).
# 2. Restores /tmp/runs/NAME from runs_carry/NAME.tgz.part* when this machine does not have it, and
#    unpacks any runs_carry/*.tgz (e.g. another run's COCOA models, for --cocoa_models_from).
# 3. Trains with --time_budget_s so that the slot ends SECONDS after this script started, with a margin
#    for the final evaluation, the save and the packing; a training that overruns anyway is killed 15 s
#    before the end, and what it saved is packed. MARGIN (default 150 s) less those 15 s must cover
#    scoring the pending learning-curve group, which the budget stop does before its last save, the save
#    and the exit. With a 120 s margin, CQL on hopper (12 snapshots at 4 seeds, the evaluator still to
#    compile, an H100) saved but was killed exiting, 107 s after its stop. A run killed
#    before that save ships the group's snapshots too (CQL at epoch 250: 70 MB packed, more than one 64 MiB
#    transfer can carry).
# 4. Ships the run to $OUT: if complete, NAME_small.tgz (logs, summary, plot; no checkpoints) and
#    NAME_models.tgz (its fitted COCOA models, if any); otherwise NAME.tgz.partNN, 15 MiB pieces of
#    the run with only its newest step checkpoint. Copy those into runs_carry/ for the next slot. A run
#    larger than the 64 MiB a slot ships leaves over several calls (below).
#    MOPO and MOBILE get --model_buffer_checkpoint=replay unless the flags choose (BUILD.md gives sizes).
#    A run too large for one call beside the working tree and the wheels (a 4-seed MOPO or MOBILE run: ~35
#    MiB) travels over two calls to the same warm machine: the first carries some pieces and runs
#    `bash experiments/run_leg.sh --stage`, which copies runs_carry/* to /tmp/runs_carry (the machine's
#    disk, kept while it is held); the slot, in the next call, carries the rest and reads both folders.
#
# A run larger than one call ships but at most SHIP_MAX_MIB (default 1024; CQL+COCOA at one seed: ~200 MiB)
# is packed into /tmp/ship/NAME, and its pieces leave over several calls to the same warm machine: four
# with the slot's own call, four with each `bash experiments/run_leg.sh --ship NAME` (it says how many are
# left). A machine the pieces go to receives them in as many `--stage` calls as the 64 MiB limit needs.
# A call whose files did not come back: `mv /tmp/ship/NAME/sent/* /tmp/ship/NAME/`, then --ship again.
# Pieces can be re-cut to fit each call's room: `cat NAME.tgz.part* | split -b BYTES -d - runs_carry/NAME.tgz.part`.
# LEG_TMP (default /tmp) moves ds/, runs/, runs_carry/ and ship/; SHIP_LIMIT (bytes, default 64 MiB) and
# PIECE (default 15M) are the one-call limit and the piece size (tests).
set -u
SELF=$(readlink -f "$0")
TMPROOT=${LEG_TMP:-/tmp}
STAGE=$TMPROOT/runs_carry
SHIP=$TMPROOT/ship
SHIP_LIMIT=${SHIP_LIMIT:-$(( 64 * 1024 * 1024 ))}
PIECE=${PIECE:-15M}
if [ "${1:-}" = "--stage" ]; then
  mkdir -p $STAGE && cp -v runs_carry/* $STAGE/ && exit 0
  echo "run_leg --stage: nothing in runs_carry/ to stage"; exit 1
fi
if [ "${1:-}" = "--ship" ]; then  # the next four pieces of a packed run, into $OUT
  NAME=${2:?run_leg --ship NAME}; OUT=${OUT:?set OUT to the folder to ship back}
  mkdir -p "$SHIP/$NAME/sent" "$OUT"
  for p in $(ls $SHIP/$NAME/$NAME.tgz.part* 2>/dev/null | sort | head -4); do
    cp "$p" "$OUT/" && mv "$p" "$SHIP/$NAME/sent/"
  done
  LEFT=$(ls $SHIP/$NAME/$NAME.tgz.part* 2>/dev/null | wc -l)
  echo "run_leg --ship $NAME: $(ls "$OUT" | grep -c "^$NAME.tgz.part") pieces in \$OUT, $LEFT left"
  exit 0
fi
NAME=$1; SECONDS_TOTAL=$2; shift 2
# A model-based run's checkpoint would hold its model buffer's rows (hopper at 4 seeds: 0.5-2 GB), more than
# a slot can ship: it keeps the record of its last rollouts instead, unless the flags say otherwise.
if [[ " $* " =~ " --algo="(mopo|mobile)" " ]] && [[ "$*" != *--model_buffer_checkpoint* ]]; then
  set -- "$@" --model_buffer_checkpoint=replay
fi
T0=$(date +%s)
ROOT=$(pwd)
OUT=${OUT:?set OUT to the folder to ship back}
TASK=${TASK:-hopper-medium-v2}
MARGIN=${MARGIN:-150}
mkdir -p $TMPROOT/runs $TMPROOT/ds "$OUT"
LOG=$OUT/log_$NAME.txt
if [ -z "${DS:-}" ]; then
  # The task's env, kind and D4RL file name, as the library parses them (medium-replay -> medium_replay).
  read -r ENV KIND FILE < <(python3 -c "from cocoa_jax.data import parse_task; t = parse_task('$TASK'); \
print(t.env.name, t.kind, t.d4rl_filename)") || { echo "bad TASK=$TASK"; exit 1; }
  DS=$TMPROOT/ds/$FILE
  if [ ! -f "$DS" ]; then
    JAX_PLATFORMS=cpu python3 -m experiments.make_datasets --envs=$ENV --kinds=$KIND --check=false \
      --collect_workers=$(nproc) --out=$TMPROOT/ds > "$OUT/log_ds_$NAME.txt" 2>&1 \
      || { echo "dataset generation failed"; tail -20 "$OUT/log_ds_$NAME.txt"; exit 1; }
  fi
fi
sha256sum "$DS" | tee -a "$LOG"
for carried in $STAGE/*.tgz runs_carry/*.tgz; do
  [ -f "$carried" ] && tar xzf "$carried" -C $TMPROOT/runs
done
# The pieces in piece order, wherever each came (this call's runs_carry/ or an earlier call's stage).
PARTS=$(ls $STAGE/$NAME.tgz.part* runs_carry/$NAME.tgz.part* 2>/dev/null | awk -F/ '{print $NF "\t" $0}' \
  | sort -u -k1,1 | cut -f2)
if [ ! -d $TMPROOT/runs/$NAME ] && [ -n "$PARTS" ]; then
  N=$(echo "$PARTS" | wc -l); LASTPART=$(echo "$PARTS" | tail -1); LASTPART=${LASTPART##*part}
  [ $((10#$LASTPART + 1)) -ne "$N" ] && { echo "leg $NAME: pieces missing: $N of $((10#$LASTPART + 1))" \
    | tee -a "$LOG"; exit 1; }
  cat $PARTS | tar xz -C $TMPROOT/runs && echo "restored $NAME from $N pieces" | tee -a "$LOG"
fi
BUDGET=$(( SECONDS_TOTAL - ($(date +%s) - T0) - MARGIN ))
echo "leg $NAME: training budget ${BUDGET} s on $(nvidia-smi --query-gpu=name --format=csv,noheader 2>/dev/null || echo cpu)" | tee -a "$LOG"
if [ $BUDGET -gt 30 ]; then
  # The budget stops training cleanly; the hard limit is for a stage that overruns it (a COCOA ensemble
  # longer than the one before it), so that the slot still packs what was saved before the kill.
  HARD=$(( SECONDS_TOTAL - ($(date +%s) - T0) - 15 ))
  timeout --signal=TERM $HARD python3 -m experiments.train --task=$TASK --workdir=$TMPROOT/runs/$NAME \
    --dataset="$DS" --time_budget_s=$BUDGET "$@" >> "$LOG" 2>&1
  rc=$?
  [ $rc -eq 124 ] && echo "leg $NAME: training killed at the hard limit of ${HARD} s; packing what was saved" | tee -a "$LOG"
fi
tail -15 "$LOG"
cd $TMPROOT/runs
if [ -f $NAME/summary.json ]; then
  tar czf "$OUT/${NAME}_small.tgz" --exclude=$NAME/checkpoints $NAME
  if [ -d $NAME/checkpoints/cocoa_models ] && [[ "$*" != *cocoa_models_from* ]]; then
    tar czf "$OUT/${NAME}_models.tgz" $NAME/config.json $NAME/checkpoints/cocoa_models
  fi
else
  STEPS=$(ls $NAME/checkpoints/steps 2>/dev/null | grep -E '^[0-9]+$' | sort -n)
  LAST=$(echo "$STEPS" | tail -1)
  if [ -z "$LAST" ]; then
    echo "leg $NAME: nothing packed: the run saved no step checkpoint (see $LOG)" | tee -a "$LOG"
    ls -la "$OUT"
    exit 0
  fi
  EXCLUDE=()
  for s in $STEPS; do [ "$s" != "$LAST" ] && EXCLUDE+=(--exclude=$NAME/checkpoints/steps/$s); done
  # What comes back from a call is at most 64 MiB: a larger run is packed on this machine and leaves over
  # several calls (--ship); one larger than SHIP_MAX_MIB is not packed (that would only cost the slot
  # minutes): it stays here, where the same command resumes it while the machine is held.
  SIZE=$(du -sb "${EXCLUDE[@]}" --exclude="*.orbax-checkpoint-tmp*" $NAME 2>/dev/null | cut -f1)
  DEST=$OUT
  if [ "${SIZE:-0}" -gt "$SHIP_LIMIT" ]; then
    if [ "$SIZE" -gt $(( ${SHIP_MAX_MIB:-1024} * 1024 * 1024 )) ]; then
      echo "leg $NAME: not packed: the run is $((SIZE / 1048576)) MiB, more than SHIP_MAX_MIB" | tee -a "$LOG"
      ls -la "$OUT"
      exit 0
    fi
    DEST=$SHIP/$NAME && rm -rf "$DEST" && mkdir -p "$DEST"
  fi
  # (orbax writes into *.orbax-checkpoint-tmp* and renames when done: a killed save leaves only that)
  tar czf - "${EXCLUDE[@]}" --exclude='*.orbax-checkpoint-tmp*' $NAME | split -b $PIECE -d - "$DEST/$NAME.tgz.part"
  if [ "$DEST" != "$OUT" ]; then
    echo "leg $NAME: the run is $((SIZE / 1048576)) MiB, more than one call ships: packed into $DEST" | tee -a "$LOG"
    bash "$SELF" --ship $NAME | tee -a "$LOG"
    ls -la "$OUT"
    exit 0
  fi
  # The next slot receives the working tree, the wheels and these pieces: at most 64 MiB in all, counted
  # in the disk blocks the files take (a tree of 700 small files takes ~1 MiB more than its bytes).
  PACKED=$(du -c --block-size=1 "$OUT/$NAME.tgz.part"* | tail -1 | cut -f1)
  # What travels is the files git does not ignore, plus the carried wheels (.whl); a local .venv or runs/
  # does not. Without git (a copy of the tree), everything under the root but runs_carry is counted.
  if git -C "$ROOT" rev-parse --git-dir > /dev/null 2>&1; then
    BESIDE=$(cd "$ROOT" && { git ls-files -co --exclude-standard -z -- . ':!runs_carry'; \
      find .whl -type f -print0 2>/dev/null; } | du -c --block-size=1 --files0-from=- | tail -1 | cut -f1)
  else
    BESIDE=$(du -s --block-size=1 --exclude=runs_carry --exclude=__pycache__ --exclude=.git "$ROOT" | cut -f1)
  fi
  ROOM=$(( 64 * 1024 * 1024 - BESIDE ))
  WHEELS=$(du -s --block-size=1 "$ROOT/.whl" 2>/dev/null | cut -f1)
  [ "$PACKED" -gt "$ROOM" ] && echo "leg $NAME: packed run is $((PACKED / 1048576)) MiB, more than the \
$((ROOM / 1048576)) MiB that one call can carry beside the working tree and the wheels ($(( (ROOM + ${WHEELS:-0}) \
/ 1048576 )) MiB without the wheels): carry it over two calls (--stage, see this script's header)" | tee -a "$LOG"
fi
ls -la "$OUT"
