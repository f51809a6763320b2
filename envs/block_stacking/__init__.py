"""Block stacking: scene, collision checks, success rules, scripted planner, demonstrations.

Example:
    >>> from envs.block_stacking import put_model, reset_data, plan_episodes, plan_collision
    >>> mx = put_model()
    >>> plan = plan_episodes(jax.random.key(0), num_scenes=8, num_moves=4)
"""

import envs.tabletop  # noqa: F401  (sets the CPU XLA flag before JAX starts a backend)
from envs.block_stacking.collision import (COLLISION_TOL, configuration_collides, contact_depths, finite_plans,
                                          plan_collision)
from envs.block_stacking.draw import cube_faces, draw
from envs.block_stacking.planner import (MIN_SEPARATION, MOVE_SEGMENTS, MOVE_STEPS,
                                         TRAVEL_CLEARANCE, minimum_jerk, plan_episodes,
                                         sample_layout, scripted_plan_fn)
from envs.block_stacking.scene import (ACTION_DIM, BLOCK_COLORS, BLOCK_NAMES, CUBE_HALF,
                                       NUM_BLOCKS, OBS_DIM, SUBSTEPS, TIMESTEP, WORKSPACE,
                                       block_geom_ids, block_grasp_spec, block_qpos,
                                       block_stacking_mjcf, gripper_geom_ids,
                                       make_model, observation, put_model, reset_data)
from envs.block_stacking.success import (ON_TOL_XY, ON_TOL_Z, UPRIGHT_TOL, on_table, on_top,
                                         on_top_matrix, tower_standing, upright)

__all__ = [
    "ACTION_DIM",
    "BLOCK_COLORS",
    "BLOCK_NAMES",
    "COLLISION_TOL",
    "CUBE_HALF",
    "MIN_SEPARATION",
    "MOVE_SEGMENTS",
    "MOVE_STEPS",
    "NUM_BLOCKS",
    "OBS_DIM",
    "ON_TOL_XY",
    "ON_TOL_Z",
    "SCENE",
    "SUBSTEPS",
    "TIMESTEP",
    "TRAVEL_CLEARANCE",
    "UPRIGHT_TOL",
    "WORKSPACE",
    "block_geom_ids",
    "block_grasp_spec",
    "block_qpos",
    "block_stacking_mjcf",
    "check_episodes",
    "contact_depths",
    "configuration_collides",
    "finite_plans",
    "cube_faces",
    "draw",
    "execute_plans",
    "generate_demos",
    "gripper_geom_ids",
    "load_demos",
    "make_model",
    "minimum_jerk",
    "observation",
    "on_table",
    "on_top",
    "on_top_matrix",
    "plan_collision",
    "plan_episodes",
    "put_model",
    "reset_data",
    "sample_layout",
    "save_demos",
    "scripted_plan_fn",
    "tower_standing",
    "upright",
]

_DEMOS = ("check_episodes", "execute_plans", "generate_demos", "load_demos", "save_demos")


def __getattr__(name):
    # Lazy so that ``python -m envs.block_stacking.demos`` does not import the module twice
    # (runpy warns when the package already imported it).
    if name in _DEMOS:
        from envs.block_stacking import demos
        return getattr(demos, name)
    if name == "SCENE":  # the scene contract's object (imports itps_jax, so only when asked)
        from envs.block_stacking.stacking import SCENE
        return SCENE
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
