#!/usr/bin/env bash
# Stage 2 of the shipped maze2d_dp: the stage-1 weights (scripts/train_maze_policies.sh, stopped by
# its time budget at step 32k of a 60k-step cosine) fine-tuned alone on one GPU for up to 40k more
# steps with a fresh warm-up and a cosine from 5e-5 to 0, on the same demonstrations.
# Usage: bash scripts/finetune_maze_dp.sh OUT_DIR [INIT] [SECONDS] [STEPS]
set -euo pipefail
out=${1:-runs}; init=${2:-maze2d_dp}; secs=${3:-430}; steps=${4:-40000}
mkdir -p "$out"
[ -f "$out/maze2d_demos.npz" ] || \
  python -m envs.maze2d.demos --steps 4000000 --agents 1000 --seed 0 --out "$out/maze2d_demos.npz"
python -m itps_jax.train --policy dp --data "$out/maze2d_demos.npz" --out "$out/dp_ft" --init-from "$init" \
  --down-dims 64,128,256 --step-embed 128 --horizon 64 --n-obs-steps 2 --n-action-steps 63 \
  --batch 256 --steps "$steps" --lr 5e-5 --seed 1 --ckpt-every 5000 --log-every 200 \
  --max-seconds "$secs" --no-progress
