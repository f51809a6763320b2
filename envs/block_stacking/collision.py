"""Collision check of a gripper plan against the cubes and the table, with MJX's narrow phase.

:func:`plan_collision` checks one plan in one scene state; the caller vmaps it over plans
(``jax.vmap(plan_collision, in_axes=(None, None, 0))``) or over scenes. For every step the
gripper is placed at the plan's xyz, the cubes where ``state`` has them (a held cube moves with
the gripper, keeping its offset), and MJX's collision pipeline runs; the step collides when

* a gripper geom (palm, finger) penetrates a cube by more than ``COLLISION_TOL``;
* the held cube penetrates another cube or the table by more than ``COLLISION_TOL`` (resting
  contact, where a cube is put down, has zero depth and is allowed);
* the finger tips go below the table top.

Cubes that are not held never move during the check (the check is geometric: it asks whether
the plan sweeps the gripper through the scene as it stands, not what the physics would do).

Example:
    >>> mx = put_model()
    >>> per_step, hit = plan_collision(mx, dx.qpos, plan)          # plan (T, 4)
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from envs.block_stacking.scene import block_geom_ids, gripper_geom_ids
from envs.tabletop.gripper import CUBE_HALF, TIP_CLEARANCE

__all__ = ["COLLISION_TOL", "contact_depths", "configuration_collides", "finite_plans", "plan_collision"]

#: Penetration (m) beyond which a contact is a collision.
COLLISION_TOL = 1e-3


def _table_id(m) -> int:
    return int(mjx.name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "table"))


def contact_depths(mx: mjx.Model, qpos: jax.Array, held: jax.Array) -> jax.Array:
    """Least signed distance of the checked pairs at one configuration ``qpos`` (nq,): () float.

    Checked pairs: gripper geom vs cube, held cube vs other cube, held cube vs table (``held``
    is () int, -1 for none). Negative means penetration; ``inf`` when no pair is near.
    """
    blocks = jnp.array(block_geom_ids(mx))
    gripper = jnp.array(gripper_geom_ids(mx))
    table = _table_id(mx)
    held_geom = jnp.where(held >= 0, blocks[jnp.maximum(held, 0)], -2)
    d = mjx.make_data(mx).replace(qpos=qpos)
    d = mjx.collision(mx, mjx.kinematics(mx, d))
    c = d._impl.contact            # Data.contact is deprecated in MJX 4; contacts live in _impl.
    g1, g2 = c.geom1, c.geom2

    def member(g, ids):
        return jnp.any(g[:, None] == ids[None], axis=1)

    is_block1, is_block2 = member(g1, blocks), member(g2, blocks)
    grip_block = ((member(g1, gripper) & is_block2) | (member(g2, gripper) & is_block1))
    held1, held2 = g1 == held_geom, g2 == held_geom
    held_other = ((held1 & (is_block2 | (g2 == table))) | (held2 & (is_block1 | (g1 == table))))
    mine = grip_block | held_other
    return jnp.min(jnp.where(mine, c.dist, jnp.inf), initial=jnp.inf)


def configuration_collides(mx: mjx.Model, qpos: jax.Array, held: jax.Array | int = -1) -> jax.Array:
    """The contact rule on one configuration ``qpos`` (31,): () bool, a gripper geom in a cube or
    the held cube in another cube or the table by more than :data:`COLLISION_TOL`."""
    return contact_depths(mx, qpos, held) < -COLLISION_TOL


def finite_plans(plans) -> np.ndarray:
    """``plans`` as float32 with every non-finite target moved far outside the scene (1 km), where
    the collision check, like the benchmark, counts it: a diverged sample is never collision-free
    by accident."""
    return np.nan_to_num(np.asarray(plans, np.float32), nan=1e3, posinf=1e3, neginf=-1e3)


def plan_collision(mx: mjx.Model, state: jax.Array, plan: jax.Array,
                   held: jax.Array | int = -1) -> tuple[jax.Array, jax.Array]:
    """Which steps of a gripper plan collide with the scene.

    Args:
        mx: model from :func:`envs.block_stacking.put_model`.
        state: scene ``qpos`` (nq,) = (31,): the cubes' poses are read from it (its gripper part
            is only used for the held cube's offset).
        plan: (T, D) with the gripper xyz in ``plan[:, :3]`` (D = 4 for actions; extra columns,
            such as grip, are ignored).
        held: index of the held cube, -1 for none (an int or a traced () int).

    Returns:
        ``(per_step, any)``: (T,) and () bool.
    """
    held = jnp.asarray(held, jnp.int32)
    state = jnp.asarray(state)
    plan = jnp.asarray(plan)
    adr = 3 + 7 * jnp.maximum(held, 0)
    offset = jax.lax.dynamic_slice(state, (adr,), (3,)) - state[0:3]

    def per_state(xyz):
        q = state.at[0:3].set(xyz)
        moved = jax.lax.dynamic_update_slice(q, xyz + offset, (adr,))
        q = jnp.where(held >= 0, moved, q)
        return configuration_collides(mx, q, held)

    hit = jax.vmap(per_state)(plan[:, 0:3].astype(state.dtype))
    below = plan[:, 2] - (CUBE_HALF - TIP_CLEARANCE) < 0.0
    per_step = hit | below
    return per_step, per_step.any()
