#!/usr/bin/env bash
# Stage 2 of the shipped maze2d_dp: the stage-1 weights (scripts/train_maze_policies.sh, stopped by
# its time budget at step 32k of a 60k-step cosine) fine-tuned alone on one GPU for 30k more steps
# with a fresh warm-up and a cosine from 5e-5 to 0, on the same (regenerated, seed 0) demonstrations.
# The shipped weights are this script run on an H100 from the stage-1 weights (2026-12-14: 30k steps
# in 138 s after a 38 s compile, final eps-MSE 0.0038; docs/training/maze2d_dp_finetune_*).
# INIT defaults to stage 1's output in the same OUT_DIR (bash scripts/train_maze_policies.sh OUT_DIR
# first); the shipped name maze2d_dp now holds the stage-2 weights, so passing it fine-tunes again.
# Usage: bash scripts/finetune_maze_dp.sh OUT_DIR [INIT] [SECONDS] [STEPS]
set -euo pipefail
out=${1:-runs}; init=${2:-$out/dp/pretrained_model}; secs=${3:-330}; steps=${4:-30000}
mkdir -p "$out"
[ -f "$out/maze2d_demos.npz" ] || \
  python -m envs.maze2d.demos --steps 4000000 --agents 1000 --seed 0 --out "$out/maze2d_demos.npz"
python -m itps_jax.train --policy dp --data "$out/maze2d_demos.npz" --out "$out/dp_ft" --init-from "$init" \
  --down-dims 64,128,256 --step-embed 128 --horizon 64 --n-obs-steps 2 --n-action-steps 63 \
  --batch 256 --steps "$steps" --lr 5e-5 --seed 1 --ckpt-every 5000 --log-every 200 \
  --max-seconds "$secs" --no-progress
