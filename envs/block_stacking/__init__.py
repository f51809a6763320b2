"""Block stacking: scene, collision checks, success rules, scripted planner, demonstrations."""

import envs.tabletop  # noqa: F401  (sets the CPU XLA flag before JAX starts a backend)
from envs.block_stacking.scene import (ACTION_DIM, BLOCK_COLORS, BLOCK_NAMES, CUBE_HALF,
                                       NUM_BLOCKS, OBS_DIM, SUBSTEPS, TIMESTEP, WORKSPACE,
                                       block_geom_ids, block_grasp_spec, block_qpos,
                                       block_stacking_mjcf, flat_observation, gripper_geom_ids,
                                       make_model, observation, put_model, reset_data)

__all__ = [
    "ACTION_DIM",
    "BLOCK_COLORS",
    "BLOCK_NAMES",
    "CUBE_HALF",
    "NUM_BLOCKS",
    "OBS_DIM",
    "SUBSTEPS",
    "TIMESTEP",
    "WORKSPACE",
    "block_geom_ids",
    "block_grasp_spec",
    "block_qpos",
    "block_stacking_mjcf",
    "flat_observation",
    "gripper_geom_ids",
    "make_model",
    "observation",
    "put_model",
    "reset_data",
]
