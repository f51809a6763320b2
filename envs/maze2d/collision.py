"""Collision checks for Maze2D trajectories.

Two rules are provided:

* :func:`grid_collision` is the ITPS reference rule (a state collides when
  its rounded cell is a wall) and is what paper-comparable metrics use.
* :func:`mjx_collision` asks MJX's narrow phase whether the agent sphere
  penetrates a wall box, for a physically meaningful check at any radius.

Example:
    >>> traj = jnp.array([[[1.0, 1.0], [1.0, 5.0]]])      # (B=1, T=2, 2)
    >>> grid_collision(traj)[0]
    Array([[False,  True]], dtype=bool)
    >>> mx = put_model()
    >>> mjx_collision(mx, traj)[0]
    Array([[False,  True]], dtype=bool)
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from envs.maze2d.scene import (AGENT_RADIUS, MAZE2D_LARGE, CULL_RADIUS_LIMIT,
                               agent_geom_id)


def grid_rule(traj, grid=MAZE2D_LARGE, xp=np):
    """The ITPS grid rule, per state: ``(..., T, 2)`` -> ``(..., T)`` bool.

    A state collides when its rounded cell (half to even) is a wall, lies outside the grid, or
    is not finite (a diverged sample is not a valid one). The one definition of the rule, for
    host numpy (``xp=numpy``, the metrics) and traced JAX (``xp=jax.numpy``).
    """
    grid = xp.asarray(grid)
    t = xp.asarray(traj)
    finite = xp.isfinite(t).all(-1)
    cell = xp.round(xp.where(xp.isfinite(t), t, 0.0))
    hi = xp.asarray(grid.shape, cell.dtype) - 1
    inside = ((cell >= 0) & (cell <= hi)).all(-1)
    idx = xp.clip(cell, 0, hi).astype(xp.int32)
    return (grid[idx[..., 0], idx[..., 1]] != 0) | ~inside | ~finite


@jax.jit
def _grid_collision(traj: jax.Array, grid: jax.Array) -> jax.Array:
    return grid_rule(traj, grid, jnp)


def grid_collision(
    traj: jax.Array, grid: np.ndarray = MAZE2D_LARGE
) -> tuple[jax.Array, jax.Array]:
    """ITPS grid rule: a state collides when ``round(x), round(y)`` is a wall.

    Cells outside the grid count as walls.

    Args:
        traj: (..., T, 2) positions.
        grid: (rows, cols) array, 1 = wall.

    Returns:
        ``(per_step, per_traj)``: (..., T) and (...,) bool arrays.

    Example:
        >>> grid_collision(jnp.array([[0.0, 0.0], [1.0, 1.0]]))
        (Array([ True, False], dtype=bool), Array(True, dtype=bool))
    """
    per_step = _grid_collision(jnp.asarray(traj, jnp.float32),
                               jnp.asarray(grid, jnp.int8))
    return per_step, per_step.any(-1)


def _max_geom_pairs(mx: mjx.Model) -> int:
    gid = mjx.name2id(mx, mujoco.mjtObj.mjOBJ_NUMERIC, "max_geom_pairs")
    return int(mx.numeric_data[gid]) if gid >= 0 else -1


@jax.jit
def _min_wall_distance(mx: mjx.Model, traj: jax.Array,
                       radius: jax.Array) -> jax.Array:
    """Min agent-wall contact distance (B, T).

    Exact when penetrating (< 0). When apart it is only guaranteed positive:
    MJX's sphere-box collider reports 1.0 once a box face separates the pair.
    """
    agent = agent_geom_id(mx)
    # geom_size drives the narrow phase, geom_rbound the max_geom_pairs cull;
    # margins only affect constraint activation, not the reported distance.
    mx = mx.replace(
        geom_size=mx.geom_size.at[agent].set(jnp.stack([radius, 0.0, 0.0])),
        geom_rbound=mx.geom_rbound.at[agent].set(radius))
    d0 = mjx.make_data(mx)

    def per_state(xy):
        d = mjx.kinematics(mx, d0.replace(qpos=xy.astype(d0.qpos.dtype)))
        d = mjx.collision(mx, d)
        # Data.contact is deprecated in MJX 3.x; contacts live in _impl.
        c = d._impl.contact
        mine = (c.geom1 == agent) | (c.geom2 == agent)
        return jnp.min(jnp.where(mine, c.dist, jnp.inf), initial=jnp.inf)

    return jax.vmap(jax.vmap(per_state))(traj)


def mjx_collision(
    mx: mjx.Model, traj: jax.Array, radius: float = AGENT_RADIUS
) -> tuple[jax.Array, jax.Array]:
    """MJX rule: a state collides when the agent sphere penetrates a wall.

    Each state is placed in ``qpos``, MJX kinematics and collision run, and the
    state collides when any agent-wall contact has distance < 0. The agent
    radius is swapped into the model's ``geom_size`` (and ``geom_rbound``), so
    one ``mjx.Model`` serves every radius.

    Args:
        mx: model from :func:`envs.maze2d.put_model`, put on device once.
        traj: (B, T, 2) positions.
        radius: agent radius. With the default MJX pair cull (4 nearest walls)
            it must be below ``1 - sqrt(2)/2 ~= 0.29``.

    Returns:
        ``(per_step, per_traj)``: (B, T) and (B,) bool arrays.

    Example:
        >>> mx = put_model()
        >>> per_step, per_traj = mjx_collision(mx, traj, radius=1e-3)
    """
    if _max_geom_pairs(mx) > -1 and not radius < CULL_RADIUS_LIMIT:
        raise ValueError(
            f"radius {radius} is too large for the model's max_geom_pairs cull; "
            "build it with make_model(max_geom_pairs=None)")
    traj = jnp.asarray(traj, jnp.float32)
    if traj.ndim != 3 or traj.shape[-1] != 2:
        raise ValueError(f"traj must be (B, T, 2), got {traj.shape}")
    per_step = _min_wall_distance(mx, traj, jnp.float32(radius)) < 0
    return per_step, per_step.any(-1)
