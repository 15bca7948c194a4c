#!/usr/bin/env bash
# CQL+COCOA's update by precision and head, one process per row, the same random data and keys in every
# row (experiments.bench_train), so that the rows' mean metrics over the first --updates updates compare.
#
#   bash experiments/bench_cql_cocoa.sh OUT_DIR [ROW ...]
#
# ROW (default: all, in this order): f32, tf32, bf16, bf16_fused, tf32_fused, bf16_remat, bf16_pallas,
# tf32_pallas (one seed, 2,000 updates; *_pallas: the fused head's Mosaic GPU kernels), bf16_s4,
# bf16_fused_s4, bf16_pallas_s4 (four seeds, 500 updates), prof_bf16, prof_bf16_fused (one seed,
# 1,000 updates, traced with --profile_dir), prof_bf16_pallas, bf16_xla_ws, bf16_xla_cudnn_ln (bf16 with one
# XLA:GPU flag on: Triton warp specialisation, cuDNN LayerNorm), bf16_pallas_cublas (the Mosaic GPU head with
# XLA's Triton GEMM fusions off, so that the backward's GEMMs from the kernel's cotangent run in cuBLAS, as the
# jnp head's do). Each writes OUT_DIR/<row>.json; with HLO=1 the profiled rows also dump XLA's optimised HLO (to
# name the fusions in the trace), packed into OUT_DIR/<row>_hlo.tgz.
set -u
OUT=${1:?usage: bench_cql_cocoa.sh OUT_DIR [ROW ...]}; shift
ALL="f32 tf32 bf16 bf16_fused tf32_fused bf16_remat bf16_pallas tf32_pallas bf16_s4 bf16_fused_s4 bf16_pallas_s4
  prof_bf16 prof_bf16_fused prof_bf16_pallas bf16_xla_ws bf16_xla_cudnn_ln bf16_pallas_cublas"
ROWS=${*:-$ALL}
mkdir -p "$OUT"
BF16="--precision=bfloat16 --compute_dtype=bfloat16"
PALLAS="--fused_head_impl=pallas"
one() {
  local row=$1; shift
  echo "=== $row $(date +%T)"
  python3 -m experiments.bench_train --algos=cql --variants=cocoa "$@" --out="$OUT/$row.json"
}
prof() {
  local row=$1; shift
  local dump=/tmp/hlo_$row
  if [ "${HLO:-0}" = 1 ]; then
    XLA_FLAGS="--xla_dump_to=$dump --xla_dump_hlo_as_text" one "$row" "$@"
    tar -czf "$OUT/${row}_hlo.tgz" -C "$dump" . 2>/dev/null
  else
    one "$row" "$@"
  fi
}
for row in $ROWS; do
  case $row in
    f32) one f32 --seeds=1 --updates=2000 --repeats=1 --precision=float32 ;;
    tf32) one tf32 --seeds=1 --updates=2000 --repeats=1 --precision=tensorfloat32 ;;
    bf16) one bf16 --seeds=1 --updates=2000 --repeats=1 $BF16 ;;
    bf16_fused) one bf16_fused --seeds=1 --updates=2000 --repeats=1 $BF16 --fused_head ;;
    tf32_fused) one tf32_fused --seeds=1 --updates=2000 --repeats=1 --precision=tensorfloat32 --fused_head ;;
    bf16_remat) one bf16_remat --seeds=1 --updates=2000 --repeats=1 $BF16 --remat_head ;;
    bf16_pallas) one bf16_pallas --seeds=1 --updates=2000 --repeats=1 $BF16 --fused_head $PALLAS ;;
    tf32_pallas) one tf32_pallas --seeds=1 --updates=2000 --repeats=1 --precision=tensorfloat32 --fused_head $PALLAS ;;
    bf16_s4) one bf16_s4 --seeds=4 --updates=500 --repeats=1 $BF16 ;;
    bf16_fused_s4) one bf16_fused_s4 --seeds=4 --updates=500 --repeats=1 $BF16 --fused_head ;;
    bf16_pallas_s4) one bf16_pallas_s4 --seeds=4 --updates=500 --repeats=1 $BF16 --fused_head $PALLAS ;;
    prof_bf16) prof prof_bf16 --seeds=1 --updates=1000 --repeats=1 $BF16 --profile_dir=/tmp/prof ;;
    prof_bf16_fused) prof prof_bf16_fused --seeds=1 --updates=1000 --repeats=1 $BF16 --fused_head --profile_dir=/tmp/prof ;;
    prof_bf16_pallas) prof prof_bf16_pallas --seeds=1 --updates=1000 --repeats=1 $BF16 --fused_head $PALLAS \
      --profile_dir=/tmp/prof ;;
    bf16_xla_ws) XLA_FLAGS=--xla_gpu_experimental_enable_triton_warp_specialization=true \
      one bf16_xla_ws --seeds=1 --updates=2000 --repeats=1 $BF16 ;;
    bf16_xla_cudnn_ln) XLA_FLAGS=--xla_gpu_enable_cudnn_layer_norm=true \
      one bf16_xla_cudnn_ln --seeds=1 --updates=2000 --repeats=1 $BF16 ;;
    bf16_pallas_cublas) XLA_FLAGS=--xla_gpu_enable_triton_gemm=false \
      one bf16_pallas_cublas --seeds=1 --updates=2000 --repeats=1 $BF16 --fused_head $PALLAS ;;
    *) echo "unknown row '$row': expected one of $ALL"; exit 2 ;;
  esac
done
echo "=== done $(date +%T)"
