# Sourced by the block-stacking training scripts: the step timer, the device line and the
# demonstrations step (EPISODES, GEN_BATCH, ENGINE and PLANNER from the caller's environment).
#
#   make_demos OUT SEED    # -> OUT/demos.npz

start=$(date +%s)
stamp() { echo "[$(( $(date +%s) - start )) s] $*"; }
stamp "device: $(python -c 'import jax; d = jax.devices()[0]; print(d.device_kind, d.platform)')"

make_demos() {
  stamp "1/3 demonstrations: $EPISODES episodes x 4 moves, batch $GEN_BATCH, planner ${PLANNER:-default}, engine $ENGINE, seed $2"
  timeout 240 python -m envs.block_stacking.demos --episodes "$EPISODES" --moves 4 --batch "$GEN_BATCH" \
    --seed "$2" ${PLANNER:+--planner "$PLANNER"} --engine "$ENGINE" --out "$1/demos.npz"
}
