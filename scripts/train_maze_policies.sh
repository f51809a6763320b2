#!/usr/bin/env bash
# The exact recipe behind the shipped maze2d_dp and maze2d_act weights (run on one GPU):
# 4 M demonstration steps from the waypoint controller, then DP and ACT trained side by side.
# Usage: bash scripts/train_maze_policies.sh OUT_DIR [DP_SECONDS] [ACT_SECONDS]
set -euo pipefail
out=${1:-runs}; dp_s=${2:-400}; act_s=${3:-400}
mkdir -p "$out"
python -m envs.maze2d.demos --steps 4000000 --agents 1000 --seed 0 --out "$out/maze2d_demos.npz"
# Two processes share the GPU: small models leave most of an H100 idle when run alone.
export XLA_PYTHON_CLIENT_MEM_FRACTION=0.45
python -m itps_jax.train --policy dp --data "$out/maze2d_demos.npz" --out "$out/dp" \
  --down-dims 64,128,256 --step-embed 128 --horizon 64 --n-obs-steps 2 --n-action-steps 63 \
  --batch 256 --steps 60000 --lr 1e-4 --seed 0 --ckpt-every 5000 --log-every 200 \
  --max-seconds "$dp_s" --no-progress > "$out/dp_stdout.log" 2>&1 &
dp_pid=$!
python -m itps_jax.train --policy act --data "$out/maze2d_demos.npz" --out "$out/act" \
  --dim-model 256 --n-heads 8 --ff 1024 --enc-layers 2 --dec-layers 1 --vae-layers 2 --latent-dim 32 --chunk 100 \
  --kl-weight 10 --dropout 0.1 --batch 256 --steps 60000 --lr 1e-4 --seed 0 --ckpt-every 5000 \
  --log-every 200 --max-seconds "$act_s" --no-progress > "$out/act_stdout.log" 2>&1 &
act_pid=$!
wait $dp_pid; wait $act_pid
