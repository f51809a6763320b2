"""Reusable pieces of tabletop scenes: a free-floating gripper, its grasp rule, and execution.

Execution comes in three forms: open loop in MJX (:func:`rollout_actions`) or in C MuJoCo
(:func:`rollout_actions_c`, which can continue from a mid-episode state), and receding-horizon
closed loop, compiled whole in MJX (:func:`execute`, a pure planner) or on the host around C
MuJoCo (:func:`closed_loop`, any planner, e.g. a compiled steering program).

CPU note: a ``lax.scan`` over a vmapped contact-rich ``mjx.step`` hung on a 2-core CPU at batch
>= 32 under XLA's concurrency-optimised CPU scheduler. Importing this package therefore adds
``--xla_cpu_enable_concurrency_optimized_scheduler=false`` to ``XLA_FLAGS`` (the flag only
concerns XLA's CPU backend; GPU runs ignore it). XLA reads the flags when JAX first initialises a
backend, so import ``envs.tabletop`` (or a scene using it) before the first JAX computation; if a
backend is already up, a warning says the flag came too late.

Example:
    >>> from envs.tabletop import execute, rollout_actions, rollout_actions_c, closed_loop
"""

import contextlib
import io
import os
import warnings

_CPU_FLAG = "--xla_cpu_enable_concurrency_optimized_scheduler=false"


def _set_cpu_flag() -> None:
    flags = os.environ.get("XLA_FLAGS", "")
    if "xla_cpu_enable_concurrency_optimized_scheduler" in flags:
        return
    os.environ["XLA_FLAGS"] = (flags + " " + _CPU_FLAG).strip()
    try:
        # JAX has no public way to ask whether a backend is up; this is best effort only.
        from jax._src import xla_bridge
    except ImportError:
        return
    if getattr(xla_bridge, "_backends", None):
        warnings.warn("envs.tabletop was imported after JAX initialised its backend; "
                      f"set XLA_FLAGS={_CPU_FLAG} yourself for CPU rollouts", stacklevel=3)


_set_cpu_flag()

# MJX prints a notice at import when its optional Warp backend is missing; only MJX's JAX backend
# is used here, so the notice is noise.
with contextlib.redirect_stdout(io.StringIO()):
    from mujoco import mjx
del mjx

from envs.tabletop.c_rollout import rest_state, rollout_actions_c, state_slices  # noqa: E402
from envs.tabletop.closed_loop import LoopState, closed_loop, loop_start, take_scenes  # noqa: E402
from envs.tabletop.control import control_step, execute, rollout_actions  # noqa: E402
from envs.tabletop.grasp import (GRASP_TOL_ANGLE, GRASP_TOL_XY, GRASP_TOL_Z,  # noqa: E402
                                 GraspSpec, apply_grip, at_grasp_point, graspable, grasp_spec,
                                 held_object, nearest_of, quat_to_mat)
from envs.tabletop.gripper import (CUBE_HALF, GRIPPER_BODY, GRIPPER_GEOMS,  # noqa: E402
                                   GRIPPER_JOINTS, KP, KV, gripper_actuators_mjcf,
                                   gripper_body_mjcf, weld_mjcf)

__all__ = [
    "CUBE_HALF",
    "GRASP_TOL_ANGLE",
    "GRASP_TOL_XY",
    "GRASP_TOL_Z",
    "GRIPPER_BODY",
    "GRIPPER_GEOMS",
    "GRIPPER_JOINTS",
    "GraspSpec",
    "KP",
    "KV",
    "LoopState",
    "apply_grip",
    "at_grasp_point",
    "closed_loop",
    "control_step",
    "execute",
    "graspable",
    "grasp_spec",
    "gripper_actuators_mjcf",
    "gripper_body_mjcf",
    "held_object",
    "loop_start",
    "nearest_of",
    "quat_to_mat",
    "rest_state",
    "rollout_actions",
    "rollout_actions_c",
    "state_slices",
    "take_scenes",
    "weld_mjcf",
]
