"""Success rules of block stacking as pure functions of cube poses.

A cube is **upright** when one of its axes is within ``UPRIGHT_TOL`` of vertical. Cube ``i`` is
**on** cube ``j`` when both are upright, ``i``'s centre is ``2 * CUBE_HALF`` (within
``ON_TOL_Z``) above ``j``'s and within ``ON_TOL_XY`` of it horizontally (a cube 3 cm off the
one below topples; 1.5 cm stands). A cube is **on the table** when upright with its centre at
``CUBE_HALF`` (within ``ON_TOL_Z``). A **tower** ``order`` (bottom first) stands when its
bottom cube is on the table and each next cube is on the one before. Evaluate them on a state
after the cubes have come to rest.

Example:
    >>> pos = jnp.array([[0.0, 0, 0.025], [0.004, 0, 0.075], [0.2, 0, 0.025], [0, 0.2, 0.025]])
    >>> quat = jnp.tile(jnp.array([1.0, 0, 0, 0]), (4, 1))
    >>> bool(tower_standing(pos, quat, jnp.array([0, 1])))
    True
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from envs.block_stacking.scene import CUBE_HALF
from envs.tabletop.grasp import quat_to_mat

__all__ = ["ON_TOL_XY", "ON_TOL_Z", "UPRIGHT_TOL", "on_table", "on_top", "on_top_matrix",
           "tower_standing", "upright"]

ON_TOL_XY = 0.015
ON_TOL_Z = 0.01
#: 10 degrees.
UPRIGHT_TOL = float(np.deg2rad(10.0))


def upright(quat: jax.Array) -> jax.Array:
    """Whether cubes with orientations ``quat`` (..., 4) stand on a face: (...,) bool."""
    rot = quat_to_mat(quat)
    return jnp.max(jnp.abs(rot[..., 2, :]), axis=-1) >= np.cos(UPRIGHT_TOL)


def on_table(pos: jax.Array, quat: jax.Array) -> jax.Array:
    """Whether cubes (pos (..., 3), quat (..., 4)) rest upright on the table: (...,) bool."""
    return upright(quat) & (jnp.abs(pos[..., 2] - CUBE_HALF) <= ON_TOL_Z)


def on_top(pos_top: jax.Array, quat_top: jax.Array, pos_bottom: jax.Array,
           quat_bottom: jax.Array) -> jax.Array:
    """Whether the cube at ``pos_top`` stands on the one at ``pos_bottom``: (...,) bool."""
    d = pos_top - pos_bottom
    return (upright(quat_top) & upright(quat_bottom)
            & (jnp.linalg.norm(d[..., :2], axis=-1) <= ON_TOL_XY)
            & (jnp.abs(d[..., 2] - 2 * CUBE_HALF) <= ON_TOL_Z))


def on_top_matrix(block_pos: jax.Array, block_quat: jax.Array) -> jax.Array:
    """(K, K) bool: entry ``[i, j]`` says cube ``i`` is on cube ``j`` (``block_pos`` (K, 3))."""
    m = on_top(block_pos[:, None], block_quat[:, None], block_pos[None], block_quat[None])
    return m & ~jnp.eye(block_pos.shape[0], dtype=bool)


def tower_standing(block_pos: jax.Array, block_quat: jax.Array, order: jax.Array) -> jax.Array:
    """Whether the tower ``order`` (L,) of cube indices, bottom first, stands: () bool."""
    order = jnp.asarray(order)
    pos, quat = block_pos[order], block_quat[order]
    return on_table(pos[0], quat[0]) & jnp.all(on_top(pos[1:], quat[1:], pos[:-1], quat[:-1]))
