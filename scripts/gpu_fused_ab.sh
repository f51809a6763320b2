#!/usr/bin/env bash
# The one open GPU question, in the order it matters, sized for one 10-minute command: is the
# "fused" U-Net (one kernel per conv block) faster than "pallas" (GEMM + taps kernel) for SS at
# B = 32 in bf16 on this GPU? A/B twice on the same machine, the second run in the reverse order
# (so a warm-up or clock effect on whichever runs second shows as a swap), then the fused kernel
# against XLA on the GPU itself (at highest matmul precision), the per-layer settings
# (benchmarks.conv_kernels) and SS at B = 3200. Every step has its own timeout, so one that
# hangs cannot use up the command's 10 minutes, and whatever finishes is kept.
# Usage: bash scripts/gpu_fused_ab.sh OUT_DIR   (logs and JSON: at most 8 files in OUT_DIR)
set -uo pipefail
out=${1:-results/gpu_fused_ab}; mkdir -p "$out"
tmp=$(mktemp -d)
export PYTHONUNBUFFERED=1
nvidia-smi --query-gpu=name --format=csv,noheader; date -u +%T
ss="-m benchmarks.latency --dp none --policies paper_dp --methods ss --runs 10 --dtypes bfloat16"
for r in 1 2; do
  order=$([ $r = 1 ] && echo pallas,fused || echo fused,pallas)
  echo "== SS B=32, $order ($r) $(date -u +%T)"
  timeout 170 python3 $ss --batches 1 --impls $order --out "$tmp/ab$r" > "$tmp/ab$r.log" 2>&1
  grep -E "\||rror" "$tmp/ab$r.log" | tail -6; cp "$tmp/ab$r/latency.json" "$out/latency_ab$r.json" 2>/dev/null
done
echo "== fused kernel vs XLA on this GPU $(date -u +%T)"
JAX_DEFAULT_MATMUL_PRECISION=highest timeout 120 python3 -m pytest -q -x -p no:cacheprovider tests/test_fused.py \
  -k "conv_kernel_and_spec or conv_kernel_gradient" > "$out/tests.log" 2>&1; tail -4 "$out/tests.log"
echo "== per-layer settings $(date -u +%T)"
timeout 200 python3 -m benchmarks.conv_kernels --dtype bfloat16 --runs 10 --repeat 8 --out "$tmp/ck" \
  > "$out/conv_kernels.log" 2>&1; tail -24 "$out/conv_kernels.log"; cp "$tmp/ck/conv_kernels.json" "$out/" 2>/dev/null
echo "== SS B=3200 $(date -u +%T)"
timeout 150 python3 $ss --batches 100 --runs 3 --impls pallas,fused --out "$tmp/b3200" > "$tmp/b3200.log" 2>&1
grep -E "\||rror" "$tmp/b3200.log" | tail -6; cp "$tmp/b3200/latency.json" "$out/latency_3200.json" 2>/dev/null
date -u +%T
