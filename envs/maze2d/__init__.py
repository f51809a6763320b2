"""Maze2D (D4RL maze2d-large) world: scene, collision checks, demonstrations.

Example:
    >>> from envs.maze2d import MAZE2D_LARGE, put_model, grid_collision
    >>> mx = put_model()
    >>> grid_collision(jnp.zeros((4, 2)))[1]
    Array(True, dtype=bool)
"""

import contextlib
import io

# MJX prints a notice at import when its optional Warp backend is missing; this package only
# uses MJX's JAX backend, so the notice is noise (imported here, before any submodule needs it).
with contextlib.redirect_stdout(io.StringIO()):
    from mujoco import mjx
del mjx

from envs.maze2d.collision import grid_collision, grid_rule, mjx_collision
from envs.maze2d.scene import (AGENT_RADIUS, MAX_SPEED, MAZE2D_LARGE,
                               agent_geom_id, free_cells, is_wall_cell,
                               make_model, maze2d_mjcf, put_model, reset_data,
                               step, wall_cells)

__all__ = [
    "AGENT_RADIUS",
    "SCENE",
    "MAX_SPEED",
    "MAZE2D_LARGE",
    "agent_geom_id",
    "free_cells",
    "generate_demos",
    "grid_collision",
    "grid_rule",
    "is_wall_cell",
    "load_demos",
    "make_model",
    "maze2d_mjcf",
    "mjx_collision",
    "put_model",
    "reset_data",
    "save_demos",
    "step",
    "wall_cells",
]

_DEMOS = ("generate_demos", "load_demos", "save_demos")
_LAZY = {"SCENE": "maze"}


def __getattr__(name):
    # Lazy so that ``python -m envs.maze2d.demos`` does not import the module
    # twice (runpy warns when the package already imported it).
    if name in _DEMOS:
        from envs.maze2d import demos
        return getattr(demos, name)
    if name in _LAZY:  # the scene imports itps_jax; plain physics users need not
        from envs.maze2d import maze
        return getattr(maze, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
