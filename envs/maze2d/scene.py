"""Maze2D-large scene: grid, MJCF for D4RL's point mass, and the MJX step.

Coordinates follow the ITPS reference: ``x`` is the grid row index and ``y``
the column index, and wall cell ``(i, j)`` occupies the square
``[i - 0.5, i + 0.5] x [j - 0.5, j + 0.5]``. Unlike D4RL (whose particle body
sits at ``(1.2, 1.2)`` and walls at ``(i + 1, j + 1)``, so qpos and the
grid disagree by 0.2) the agent body here sits at the origin, so
``qpos == (x, y)`` exactly and the grid rule and the physics agree.

Example:
    >>> model = make_model()
    >>> mx = put_model(model)
    >>> dx = reset_data(mx, jnp.array([1.0, 1.0]))
    >>> dx = step(mx, dx, jnp.array([1.0, 0.0]))
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

#: maze2d-large, 9 rows x 12 columns, 1 = wall (D4RL's ``LARGE_MAZE``).
MAZE2D_LARGE = np.array(
    [[int(c) for c in row] for row in (
        "111111111111",
        "100001000001",
        "101101010101",
        "100000010001",
        "101111011101",
        "100101000001",
        "110101010111",
        "100100010001",
        "111111111111",
    )],
    dtype=np.int8,
)
MAZE2D_LARGE.setflags(write=False)

#: Name of the agent's sphere geom in the MJCF.
AGENT_GEOM = "agent"
#: D4RL clips the joint velocity to this magnitude every step.
MAX_SPEED = 5.0
#: D4RL point-mass radius.
AGENT_RADIUS = 0.1
#: Wall boxes are 0.4 tall; only their footprint matters for a planar agent.
_WALL_HALF_HEIGHT = 0.2

# MJX culls sphere-wall pairs to the k nearest walls (by centre distance)
# before running the narrow phase and the constraint solver. For a sphere of
# radius r < 1 - sqrt(2)/2 ~= 0.29 every wall it can touch has its centre
# within distance < 1, and at most 4 lattice points are that close to any
# point, so k = 4 is exact while cutting ~60 contact rows to 4.
_MAX_GEOM_PAIRS = 4
#: Agent radius below which the default pair cull (:data:`_MAX_GEOM_PAIRS` walls) is exact.
CULL_RADIUS_LIMIT = 1.0 - np.sqrt(0.5)


def free_cells(grid: np.ndarray = MAZE2D_LARGE) -> np.ndarray:
    """Free (non-wall) cells in row-major order.

    Args:
        grid: (rows, cols) array, 1 = wall.

    Returns:
        (F, 2) int32 array of ``(row, col)`` indices.

    Example:
        >>> free_cells(MAZE2D_LARGE)[:2]
        array([[1, 1],
               [1, 2]], dtype=int32)
    """
    return np.argwhere(np.asarray(grid) == 0).astype(np.int32)


def wall_cells(grid: np.ndarray = MAZE2D_LARGE) -> np.ndarray:
    """Wall cells in row-major order as a (W, 2) int32 array."""
    return np.argwhere(np.asarray(grid) != 0).astype(np.int32)


def is_wall_cell(i: int, j: int, grid: np.ndarray = MAZE2D_LARGE) -> bool:
    """Whether cell ``(i, j)`` is a wall; cells outside the grid count as walls.

    Example:
        >>> is_wall_cell(0, 0), is_wall_cell(1, 1), is_wall_cell(-1, 3)
        (True, False, True)
    """
    grid = np.asarray(grid)
    if not (0 <= i < grid.shape[0] and 0 <= j < grid.shape[1]):
        return True
    return bool(grid[i, j] != 0)


def maze2d_mjcf(
    grid: np.ndarray = MAZE2D_LARGE,
    agent_radius: float = AGENT_RADIUS,
    *,
    max_geom_pairs: int | None = _MAX_GEOM_PAIRS,
) -> str:
    """MJCF for D4RL's maze2d point mass in ``grid``.

    Mirrors D4RL's ``point_maze``: sphere on slide joints ``x``/``y`` with
    damping 1, motors with gear 100 and ctrlrange +-1, dt 0.01, Euler, no
    gravity, condim 1 (frictionless) contacts. Contact margin is 0 instead
    of D4RL's 0.002 so that MJX and C MuJoCo agree (see the MJCF comment).

    Args:
        grid: (rows, cols) array, 1 = wall. One box geom per wall cell.
        agent_radius: sphere radius.
        max_geom_pairs: MJX broad-phase cull (a ``<numeric>`` that C MuJoCo
            ignores); ``None`` keeps every agent-wall pair. The default 4 is
            exact only for ``agent_radius < 0.29``.

    Returns:
        The MJCF XML string.

    Example:
        >>> xml = maze2d_mjcf(MAZE2D_LARGE, agent_radius=0.1)
        >>> model = mujoco.MjModel.from_xml_string(xml)
    """
    grid = np.asarray(grid)
    if max_geom_pairs is not None and agent_radius >= CULL_RADIUS_LIMIT:
        raise ValueError(
            f"max_geom_pairs culling is only exact for agent_radius < "
            f"{CULL_RADIUS_LIMIT:.3f}; pass max_geom_pairs=None")
    rows, cols = grid.shape
    walls = "\n".join(
        f'    <geom name="wall_{i}_{j}" class="wall" pos="{i} {j} 0"/>'
        for i, j in wall_cells(grid))
    custom = ("" if max_geom_pairs is None else
              f'  <custom><numeric name="max_geom_pairs" '
              f'data="{int(max_geom_pairs)}"/></custom>\n')
    return f"""<mujoco model="maze2d">
  <compiler inertiafromgeom="true" angle="radian"/>
  <option timestep="0.01" gravity="0 0 0" iterations="20" integrator="Euler"/>
{custom}  <default>
    <joint damping="1" limited="false"/>
    <!-- D4RL: agent contype 1 / walls contype 2, all conaffinity 1, so the
         ball hits walls while static walls never test against each other.
         D4RL's margin 0.002 is dropped: MJX's sphere-box collider reports
         dist = 1 for any pair separated along a box face, so a margin zone
         switches the contact off and on and MJX drifts from C MuJoCo. -->
    <geom friction=".5 .1 .1" density="1000" margin="0" condim="1"
          contype="2" conaffinity="1"/>
    <default class="wall">
      <geom type="box" size="0.5 0.5 {_WALL_HALF_HEIGHT}" rgba=".7 .5 .3 1"/>
    </default>
  </default>
  <worldbody>
    <light pos="{(rows - 1) / 2} {(cols - 1) / 2} 15" dir="0 0 -1"/>
    <!-- Visual only: D4RL's ground touches the ball but cannot push it. -->
    <geom name="ground" type="plane" pos="{(rows - 1) / 2} {(cols - 1) / 2} -0.1"
          size="{rows} {cols} 0.25" rgba=".2 .3 .4 1" contype="0" conaffinity="0"/>
    <body name="particle" pos="0 0 0">
      <joint name="ball_x" type="slide" axis="1 0 0"/>
      <joint name="ball_y" type="slide" axis="0 1 0"/>
      <geom name="{AGENT_GEOM}" type="sphere" size="{agent_radius}"
            rgba="0 0 1 1" contype="1" conaffinity="1"/>
    </body>
{walls}
  </worldbody>
  <actuator>
    <motor joint="ball_x" gear="100" ctrlrange="-1 1" ctrllimited="true"/>
    <motor joint="ball_y" gear="100" ctrlrange="-1 1" ctrllimited="true"/>
  </actuator>
</mujoco>
"""


def make_model(
    grid: np.ndarray = MAZE2D_LARGE,
    agent_radius: float = AGENT_RADIUS,
    *,
    max_geom_pairs: int | None = _MAX_GEOM_PAIRS,
) -> mujoco.MjModel:
    """Compiles :func:`maze2d_mjcf` into a C MuJoCo model.

    Example:
        >>> model = make_model()
        >>> model.nq, model.nu
        (2, 2)
    """
    return mujoco.MjModel.from_xml_string(
        maze2d_mjcf(grid, agent_radius, max_geom_pairs=max_geom_pairs))


def put_model(model: mujoco.MjModel | None = None) -> mjx.Model:
    """Puts ``model`` (default :func:`make_model`) on the JAX device once.

    Example:
        >>> mx = put_model()
    """
    return mjx.put_model(make_model() if model is None else model)


def agent_geom_id(m: mujoco.MjModel | mjx.Model) -> int:
    """Geom id of the agent sphere (a Python int, usable under jit)."""
    gid = mjx.name2id(m, mujoco.mjtObj.mjOBJ_GEOM, AGENT_GEOM)
    if gid < 0:
        raise ValueError(f"model has no geom named {AGENT_GEOM!r}")
    return int(gid)


def reset_data(mx: mjx.Model, pos: jax.Array,
               vel: jax.Array | None = None) -> mjx.Data:
    """Fresh ``mjx.Data`` with the agent at ``pos`` (2,) moving at ``vel``."""
    dx = mjx.make_data(mx)
    vel = jnp.zeros(2) if vel is None else vel
    return dx.replace(qpos=jnp.asarray(pos, dx.qpos.dtype),
                      qvel=jnp.asarray(vel, dx.qvel.dtype))


def step(mx: mjx.Model, dx: mjx.Data, action: jax.Array) -> mjx.Data:
    """One 0.01 s physics step with ``action`` (2,) as ctrl.

    D4RL clips the velocity to +-5 around every step; clipping after the step
    keeps every recorded velocity inside that box as well. Matches C
    ``mujoco.mj_step`` plus the same clip to ~1e-5 in position, wall contacts
    included.

    Example:
        >>> dx = jax.jit(step)(mx, dx, jnp.array([0.5, -0.5]))
    """
    dx = mjx.step(mx, dx.replace(ctrl=action))
    return dx.replace(qvel=jnp.clip(dx.qvel, -MAX_SPEED, MAX_SPEED))
