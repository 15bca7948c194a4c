#!/usr/bin/env bash
# MOPO and MOBILE, alone and +COCOA: throughput rows, a profile of MOBILE+COCOA (the slowest), and
# MOBILE+COCOA with bf16 trunks. One experiments.bench_train process per row, hopper-medium-v2's settings.
#
#   bash experiments/bench_model_based.sh OUT_DIR [ROW ...]
#
# ROW (default: all): rows (the 8 algorithm × variant × {1, 4} seed rows, TF32), prof_mobilec (MOBILE+COCOA,
# 4 seeds, traced with --profile_dir), mobilec_bf16 (4 seeds, --compute_dtype=bfloat16).
set -u
OUT=${1:?usage: bench_model_based.sh OUT_DIR [ROW ...]}; shift
ALL="rows prof_mobilec mobilec_bf16"
ROWS=${*:-$ALL}
mkdir -p "$OUT"
B="--task=hopper-medium-v2 --updates=2000 --repeats=2"
for row in $ROWS; do
  echo "=== $row $(date +%T)"
  case $row in
    rows) python3 -m experiments.bench_train --algos=mopo,mobile --variants=cocoa,alone --seeds=4,1 $B \
      --precision=tensorfloat32 --out="$OUT/rows.json" ;;
    prof_mobilec) python3 -m experiments.bench_train --algos=mobile --variants=cocoa --seeds=4 $B \
      --precision=tensorfloat32 --profile_dir=/tmp/prof --out="$OUT/prof_mobilec.json" ;;
    mobilec_bf16) python3 -m experiments.bench_train --algos=mobile --variants=cocoa --seeds=4 $B \
      --precision=bfloat16 --compute_dtype=bfloat16 --out="$OUT/mobilec_bf16.json" ;;
    *) echo "unknown row '$row': expected one of $ALL"; exit 2 ;;
  esac
done
echo "=== done $(date +%T)"
