"""Folds a block-stacking DP that observes the cubes' quaternions into one that observes only
their centres, without changing what it does for upright cubes.

The DP's conditioning enters every residual block as ``Linear(Mish(cond))``; ``cond`` is the
diffusion-step embedding followed by each observation step's normalised inputs. Fixing the
quaternion inputs at their upright value (1, 0, 0, 0) makes their share of each Linear a
constant, which is added to its bias; their rows of the kernel are dropped. The folded policy
gives, for upright cubes, the outputs the original gives (checked below, to float rounding), and
can then be fine-tuned on data that leaves the quaternions out
(:func:`envs.block_stacking.demos.training_arrays`).

    python scripts/fold_block_stacking_inputs.py SRC DST
"""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

import itps_jax
from envs.block_stacking.scene import CUBE_CENTRE_DIMS, ENV_KEY, NUM_BLOCKS
from itps_jax.policies.conv_ops import mish


def fold(policy):
    c = policy.config
    keys = list(c.input_keys)
    dims = [int(c.input_shapes[k][0]) for k in keys]
    if dict(zip(keys, dims))[ENV_KEY] != 7 * NUM_BLOCKS:
        raise ValueError(f"expects a policy observing centres and quaternions ({7 * NUM_BLOCKS}), got {dict(zip(keys, dims))}")
    upright = np.zeros((1, 1, 7 * NUM_BLOCKS), np.float32)
    upright[..., CUBE_CENTRE_DIMS::4] = 1.0
    norm = np.asarray(policy.normalize_obs({k: (upright if k == ENV_KEY else np.zeros((1, 1, d), np.float32))
                                            for k, d in zip(keys, dims)})[ENV_KEY])[0, 0]
    # cond = [step embedding, then per observation step the inputs in key order].
    emb = c.diffusion_step_embed_dim
    keep, const_idx, const_val = list(range(emb)), [], []
    pos = emb
    for _ in range(c.n_obs_steps):
        for k, d in zip(keys, dims):
            for j in range(d):
                if k == ENV_KEY and j >= CUBE_CENTRE_DIMS:
                    const_idx.append(pos + j)
                    const_val.append(norm[j])
                else:
                    keep.append(pos + j)
            pos += d
    const_idx, keep = np.array(const_idx), np.array(keep)
    m = np.asarray(mish(jnp.asarray(np.array(const_val, np.float32))))

    def visit(tree):
        if isinstance(tree, dict) and "kernel" in tree and "bias" in tree and tree["kernel"].shape[0] == pos:
            k = np.asarray(tree["kernel"], np.float64)
            return {"kernel": jnp.asarray(k[keep], jnp.float32),
                    "bias": jnp.asarray(np.asarray(tree["bias"], np.float64) + m @ k[const_idx], jnp.float32)}
        if isinstance(tree, dict):
            return {name: visit(v) for name, v in tree.items()}
        return tree

    params = visit(jax.tree.map(np.asarray, policy.params))
    shapes = dict(c.input_shapes)
    shapes[ENV_KEY] = (CUBE_CENTRE_DIMS,)
    cfg = dataclasses.replace(c, input_shapes=shapes)
    stats = {k: dict(v) for k, v in policy.stats.items()}
    stats[ENV_KEY] = {s: jnp.asarray(np.asarray(v)[:CUBE_CENTRE_DIMS]) for s, v in stats[ENV_KEY].items()}
    return itps_jax.DiffusionPolicy(params=params, stats=stats, config=cfg)


def main(src: str, dst: str) -> None:
    old = itps_jax.load_pretrained(src)
    new = fold(old)
    rng = np.random.default_rng(0)
    upright = np.tile(np.r_[1.0, 0.0, 0.0, 0.0], NUM_BLOCKS).astype(np.float32)
    centres = rng.uniform(-0.15, 0.15, (2, CUBE_CENTRE_DIMS)).astype(np.float32)
    state = np.array([[0.0, 0.0, 0.25, 0.0]] * 2, np.float32)
    obs_old = {"observation.state": state, ENV_KEY: np.concatenate([centres, np.tile(upright, (2, 1))], -1)}
    obs_new = {"observation.state": state, ENV_KEY: centres}
    noise = jax.random.normal(jax.random.key(1), (10, 4, old.horizon, 4))
    kw = dict(method="rs", key=jax.random.key(0), batch_size=4, num_inference_steps=10)
    a = np.asarray(itps_jax.steer(old, None, obs=obs_old, **kw).actions)
    b = np.asarray(itps_jax.steer(new, None, obs=obs_new, **kw).actions)
    err = float(np.abs(a - b).max())
    print(f"folded {src} -> {dst}: cond {old.config.global_cond_dim} -> {new.config.global_cond_dim}; "
          f"max |Δ action| for upright cubes {err:.2e} m")
    if err > 1e-4:
        sys.exit("the folded policy does not reproduce the original")
    itps_jax.save_pretrained(new, Path(dst), dtype=np.float16)


if __name__ == "__main__":
    if len(sys.argv) != 3:
        sys.exit(__doc__)
    main(sys.argv[1], sys.argv[2])
