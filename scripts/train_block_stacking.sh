#!/usr/bin/env bash
# Block stacking on one GPU, end to end: demonstrations, a diffusion policy, its export.
#
#   bash scripts/train_block_stacking.sh OUT
#
# 1. Generates the demonstrations with the scripted planner, executed and checked in MJX
#    (python -m envs.block_stacking.demos): EPISODES episodes of 4 moves = EPISODES * 248
#    control steps (default 4096: 1.02 M control steps, 10.2 M physics steps), failures dropped;
#    PLANNER=over|direct picks the planner's style (default: DEMO_STYLE, the shipped policy's).
# 2. Trains a DP (U-Net down dims 32,64,128, step embedding 64, horizon 32, 2 observation steps,
#    30 action steps: a plan from a move's start reaches the grasp at step 24; 1.22 M parameters,
#    2.45 MB in float16) for TRAIN_SECONDS of wall clock (python -m itps_jax.train --max-seconds),
#    observing the gripper and the cubes' centres (envs.block_stacking.scene.policy_inputs; the
#    shipped DP, trained before that rule, also observes their quaternions), with windows that
#    start at a decision frame drawn 3 times as often (envs.block_stacking.demos.training_arrays)
#    and a peak learning rate LR (default 1e-3: trained to reach one observed cube from home on
#    the 2-core CPU, this U-Net's plans ended 10.6 cm from it after 1.5 k steps x 64 at 1e-4,
#    and 7 mm from it after 3 k steps at 1e-3; loss at step 1.5 k 0.053 and 0.012).
# 3. Exports it to OUT/block_stacking_dp (config.json + model.safetensors, float16), copies the
#    loss log to OUT/loss.jsonl and checks the weights' size.
#
# Sized for one NVIDIA H100 with a 10-minute limit: every step runs under its own `timeout`,
# 240 s + (TRAIN_SECONDS + 150) s + a few seconds in all (about 8.5 minutes at the default 300 s).
# PREDICTION=sample trains the U-Net to predict the clean plan instead of the noise;
# OBJECT_TOKENS=4 lets it attend to the four cubes as tokens (DiffusionConfig.object_tokens); DEMOS=FILE
# reuses demonstrations made already with the same EPISODES and SEED (several runs on one GPU).
# Every size is an environment variable, so the same script runs a CPU smoke test, e.g.
#
#   EPISODES=8 GEN_BATCH=8 ENGINE=c STEPS=3 TRAIN_SECONDS=60 BATCH=8 DOWN_DIMS=8,16 HORIZON=16 \
#     N_ACTION_STEPS=8 STEP_EMBED=8 N_GROUPS=4 EXTRA="--fast-compile" bash scripts/train_block_stacking.sh /tmp/bs
set -euo pipefail

if [ $# -ne 1 ]; then
  echo "usage: $0 OUT" >&2
  exit 2
fi
OUT=$1
cd "$(dirname "$0")/.."
export PYTHONPATH="$PWD/src:$PWD${PYTHONPATH:+:$PYTHONPATH}"

EPISODES=${EPISODES:-4096}
GEN_BATCH=${GEN_BATCH:-4096}
ENGINE=${ENGINE:-mjx}
SEED=${SEED:-0}
TRAIN_SECONDS=${TRAIN_SECONDS:-300}
STEPS=${STEPS:-200000}
BATCH=${BATCH:-256}
LR=${LR:-1e-3}
DOWN_DIMS=${DOWN_DIMS:-32,64,128}
STEP_EMBED=${STEP_EMBED:-64}
N_GROUPS=${N_GROUPS:-8}
HORIZON=${HORIZON:-32}
N_ACTION_STEPS=${N_ACTION_STEPS:-30}
MAX_BYTES=${MAX_BYTES:-2500000}
PREDICTION=${PREDICTION:-epsilon}
OBJECT_TOKENS=${OBJECT_TOKENS:-0}
DEMOS=${DEMOS:-}
EXTRA=${EXTRA:-}

mkdir -p "$OUT"
# shellcheck source=scripts/block_stacking_common.sh
source scripts/block_stacking_common.sh
if [ -n "$DEMOS" ]; then  # the same EPISODES and SEED made already (several runs share one file)
  stamp "1/3 demonstrations: reusing $DEMOS"
  cp "$DEMOS" "$OUT/demos.npz"
else
  make_demos "$OUT" "$SEED"
fi

stamp "2/3 training: DP $DOWN_DIMS, horizon $HORIZON, for at most $TRAIN_SECONDS s / $STEPS steps"
# shellcheck disable=SC2086  # EXTRA holds extra flags, split on purpose
timeout $(( TRAIN_SECONDS + 150 )) python -m itps_jax.train --policy dp --scene block_stacking \
  --data "$OUT/demos.npz" --out "$OUT/run" --overwrite --seed "$SEED" \
  --steps "$STEPS" --batch "$BATCH" --lr "$LR" --max-seconds "$TRAIN_SECONDS" --log-every 100 --ckpt-every 5000 \
  --down-dims "$DOWN_DIMS" --step-embed "$STEP_EMBED" --kernel 5 --n-groups "$N_GROUPS" \
  --horizon "$HORIZON" --n-obs-steps 2 --n-action-steps "$N_ACTION_STEPS" --num-inference-steps 10 \
  --prediction-type "$PREDICTION" --object-tokens "$OBJECT_TOKENS" --no-progress $EXTRA

stamp "3/3 export to $OUT/block_stacking_dp"
rm -rf "$OUT/block_stacking_dp.tmp"
cp -r "$OUT/run/pretrained_model" "$OUT/block_stacking_dp.tmp"
rm -rf "$OUT/block_stacking_dp"
mv "$OUT/block_stacking_dp.tmp" "$OUT/block_stacking_dp"
cp "$OUT/run/log.jsonl" "$OUT/loss.jsonl"
timeout 60 python - "$OUT" "$MAX_BYTES" <<'EOF'
import json, sys
from pathlib import Path

import itps_jax

out, max_bytes = Path(sys.argv[1]), int(sys.argv[2])
weights = out / "block_stacking_dp" / "model.safetensors"
size = weights.stat().st_size
policy = itps_jax.load_pretrained(out / "block_stacking_dp")
log = [json.loads(line) for line in (out / "loss.jsonl").read_text().splitlines()]
print(f"exported {weights} ({size:,} bytes; inputs {dict(policy.config.input_shapes)}, "
      f"horizon {policy.horizon}); {len(log)} loss records, first {log[0]['loss']:.4f} "
      f"at step {log[0].get('step')}, last {log[-1]['loss']:.4f} at step {log[-1].get('step')}")
if size > max_bytes:
    sys.exit(f"weights are {size:,} bytes, over the {max_bytes:,} allowed")
EOF
stamp "done"
