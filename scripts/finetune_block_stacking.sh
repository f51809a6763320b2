#!/usr/bin/env bash
# Fine-tunes the block-stacking DP on one GPU: regenerates the demonstrations (seed 0, as
# scripts/train_block_stacking.sh: EPISODES of them), then continues training from INIT's weights
# and statistics with a fresh warm-up and a cosine from LR to 0 over STEPS steps, and exports the
# result. The trainer reads the demonstrations through envs.block_stacking.demos.training_arrays:
# the cubes' centres, and decision windows drawn DECISION_WEIGHT times as often as the others.
#
#   bash scripts/finetune_block_stacking.sh OUT INIT
#
# INIT must observe what training_arrays gives (the cubes' centres: fold a DP that observes their
# quaternions first, scripts/fold_block_stacking_inputs.py). Sized for one NVIDIA H100 or H200
# within a 10-minute limit: about 40 s per 4096 episodes of demonstrations, then STEPS at
# ~290 steps/s. FT_SEED (default 1) seeds the fine-tune's batches and noise.
set -euo pipefail

if [ $# -ne 2 ]; then
  echo "usage: $0 OUT INIT" >&2
  exit 2
fi
OUT=$1
INIT=$2
cd "$(dirname "$0")/.."
export PYTHONPATH="$PWD/src:$PWD${PYTHONPATH:+:$PYTHONPATH}"

STEPS=${STEPS:-80000}
LR=${LR:-1e-4}
TRAIN_SECONDS=${TRAIN_SECONDS:-330}
BATCH=${BATCH:-256}
EPISODES=${EPISODES:-4096}
GEN_BATCH=${GEN_BATCH:-4096}
ENGINE=${ENGINE:-mjx}
FT_SEED=${FT_SEED:-1}
EXTRA=${EXTRA:-}

mkdir -p "$OUT"
# shellcheck source=scripts/block_stacking_common.sh
source scripts/block_stacking_common.sh
make_demos "$OUT" 0          # seed 0, as the first run

stamp "2/3 fine-tuning from $INIT: $STEPS steps x $BATCH, lr $LR cosine to 0, at most $TRAIN_SECONDS s"
# shellcheck disable=SC2086  # EXTRA holds extra flags, split on purpose
timeout $(( TRAIN_SECONDS + 150 )) python -m itps_jax.train --policy dp --scene block_stacking \
  --data "$OUT/demos.npz" --out "$OUT/run_ft" --overwrite --init-from "$INIT" --seed "$FT_SEED" \
  --steps "$STEPS" --batch "$BATCH" --lr "$LR" --max-seconds "$TRAIN_SECONDS" --log-every 100 \
  --ckpt-every 10000 --no-progress \
  --down-dims 32,64,128 --step-embed 64 --kernel 5 --n-groups 8 \
  --horizon 32 --n-obs-steps 2 --n-action-steps 30 --num-inference-steps 10 $EXTRA

stamp "3/3 export to $OUT/block_stacking_dp"
rm -rf "$OUT/block_stacking_dp.tmp"
cp -r "$OUT/run_ft/pretrained_model" "$OUT/block_stacking_dp.tmp"
rm -rf "$OUT/block_stacking_dp"
mv "$OUT/block_stacking_dp.tmp" "$OUT/block_stacking_dp"
cp "$OUT/run_ft/log.jsonl" "$OUT/loss_finetune.jsonl"
python -c "
import itps_jax, json, sys
p = itps_jax.load_pretrained('$OUT/block_stacking_dp')
log = [json.loads(l) for l in open('$OUT/loss_finetune.jsonl')]
print(f'exported: horizon {p.horizon}; {len(log)} loss records, last {log[-1][\"loss\"]:.4f} at step {log[-1][\"step\"]}, lr {log[-1][\"lr\"]:.2e}')
"
stamp "done"
