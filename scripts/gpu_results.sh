#!/usr/bin/env bash
# The commands behind the README's GPU tables (docs/results/*_h100.json), in one run on one GPU:
# maze sweep and policy report on the shipped weights, steering latency (float32 and bf16; the
# reference vs pallas U-Net), and the kernel profiles.
# Usage: bash scripts/gpu_results.sh OUT_DIR
set -uo pipefail
out=${1:-results/gpu}; mkdir -p "$out"
run() { local name=$1; shift; echo "== $name: $*"; "$@" > "$out/$name.log" 2>&1 || echo "   $name failed (rc $?), see $out/$name.log"; }
run sweep python -m benchmarks.maze_sweep --out "$out/sweep"
run policies python -m experiments.maze_policies --out "$out/policies"
run latency python -m benchmarks.latency --dtypes float32,bfloat16 --out "$out/latency"
run profile_ss python -m experiments.profile_steer --method ss --runs 3 --out "$out/profile_ss"
run profile_rs python -m experiments.profile_steer --method rs --runs 3 --out "$out/profile_rs"
run profile_ss3200 python -m experiments.profile_steer --method ss --trials 100 --dtype bfloat16 --runs 3 --out "$out/profile_ss3200"
XLA_FLAGS=--xla_gpu_enable_command_buffer= run profile_ss_nocb python -m experiments.profile_steer --method ss --runs 3 --out "$out/profile_ss_nocb"
# The U-Net implementations (unet_impl): reference vs pallas, float32 and bf16; shipped DP; SS at B=3200; profiles.
run latency_impls python -m benchmarks.latency --dp none --policies paper_dp --batches 1 --runs 10 \
  --impls reference,pallas --dtypes float32,bfloat16 --out "$out/latency_impls"
run latency_impls_shipped python -m benchmarks.latency --policies shipped_dp --methods ss --batches 1 --runs 10 \
  --impls reference,pallas --dtypes float32,bfloat16 --out "$out/latency_impls_shipped"
run latency_impls_3200 python -m benchmarks.latency --dp none --policies paper_dp --methods ss --batches 100 --runs 5 \
  --impls reference,pallas --dtypes bfloat16 --out "$out/latency_impls_3200"
for d in float32 bfloat16; do
  run profile_ss_pallas_$d python -m experiments.profile_steer --method ss --runs 3 --impl pallas --dtype $d \
    --out "$out/profile_ss_pallas_$d"
done
