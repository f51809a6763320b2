"""The attachment rule: when a close command grasps an object, and when an open command drops it.

MJX's contacts hold a cube between rigid fingers only as well as friction cones allow, so the
grasp itself is a weld equality (one per graspable object, :func:`envs.tabletop.gripper.weld_mjcf`)
switched on and off through ``mjx.Data.eq_active``, a traced array, so the rule runs under
``jit`` and ``vmap``. The rule, applied once per control step before the physics substeps:

* **close** (``grip > 0.5``) after an open step (the rising edge only: a gripper closed on
  nothing stays empty until it opens again): the object ``k`` whose centre is nearest the grasp
  point is welded if its offset from the grasp point is within ``GRASP_TOL_XY`` in ``x`` and in
  ``y`` and within ``GRASP_TOL_Z`` in ``z``, and its axes are within ``GRASP_TOL_ANGLE`` of the
  gripper's (a cube is symmetric, so any of its axes may face up, and any may face ``x``).
  Otherwise nothing is grasped: a cube the fingers do not surround is not picked up.
* **still closed**: whatever is held stays held.
* **open** (``grip <= 0.5``): every weld is released; the object falls or rests where it is.

The weld snaps a grasped cube onto the grasp point (at most the tolerance, 1 cm, which is less
than the 1.2 cm finger clearance, so the snap never pushes a cube into a finger).

Example:
    >>> spec = grasp_spec(model, "gripper_x", ("red", "green"), ("grasp_red", "grasp_green"))
    >>> dx = apply_grip(spec, dx, jnp.float32(1.0))
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

__all__ = [
    "GRASP_TOL_ANGLE",
    "GRASP_TOL_XY",
    "GRASP_TOL_Z",
    "GraspSpec",
    "apply_grip",
    "at_grasp_point",
    "graspable",
    "grasp_spec",
    "held_object",
    "nearest_of",
    "quat_to_mat",
]

#: Largest offset (m) of the cube centre from the grasp point, per horizontal axis, and in z.
GRASP_TOL_XY = 0.01
GRASP_TOL_Z = 0.01
#: Largest angle (rad) between the cube's axes and the gripper's for a grasp (15 degrees).
GRASP_TOL_ANGLE = float(np.deg2rad(15.0))


class GraspSpec(NamedTuple):
    """Where the rule reads and writes, as Python ints (hashable: pass it as a static argument).

    Attributes:
        gripper_qpos: ``qpos`` address of the gripper's ``x`` slide (``y``, ``z`` follow).
        object_qpos: ``qpos`` address of each graspable object's free joint.
        weld_ids: equality id of each object's weld, same order.
        grip_userdata: ``userdata`` index holding the last grip command (1 closed, 0 open).
    """

    gripper_qpos: int
    object_qpos: tuple[int, ...]
    weld_ids: tuple[int, ...]
    grip_userdata: int = 0


def grasp_spec(model: mujoco.MjModel, gripper_joint: str, object_joints: tuple[str, ...],
               welds: tuple[str, ...], grip_userdata: int = 0) -> GraspSpec:
    """Builds a :class:`GraspSpec` from joint and equality names of a C MuJoCo model."""
    def jid(name):
        j = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, name)
        if j < 0:
            raise ValueError(f"model has no joint {name!r}")
        return int(model.jnt_qposadr[j])

    def eid(name):
        e = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_EQUALITY, name)
        if e < 0:
            raise ValueError(f"model has no equality {name!r}")
        return int(e)

    if len(object_joints) != len(welds):
        raise ValueError("one weld per object is needed")
    if model.nuserdata <= grip_userdata:
        raise ValueError(f"model needs nuserdata > {grip_userdata} to store the grip command")
    return GraspSpec(jid(gripper_joint), tuple(jid(j) for j in object_joints),
                     tuple(eid(w) for w in welds), grip_userdata)


def quat_to_mat(q: jax.Array) -> jax.Array:
    """Rotation matrix (..., 3, 3) of unit quaternions (..., 4) in MuJoCo's ``(w, x, y, z)``."""
    w, x, y, z = jnp.moveaxis(q / jnp.linalg.norm(q, axis=-1, keepdims=True), -1, 0)
    return jnp.stack([
        jnp.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        jnp.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        jnp.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
    ], -2)


def at_grasp_point(gripper_pos, obj_pos):
    """Which object centres ``(..., 3)`` lie at the grasp point ``(3,)``: within ``GRASP_TOL_XY``
    in ``x`` and in ``y`` and within ``GRASP_TOL_Z`` in ``z``. ``(...)`` bool, of the inputs'
    array kind (NumPy in, NumPy out; traced in, traced out)."""
    off = abs(obj_pos - gripper_pos)
    return (off[..., 0] <= GRASP_TOL_XY) & (off[..., 1] <= GRASP_TOL_XY) & (off[..., 2] <= GRASP_TOL_Z)


def nearest_of(gripper_pos: jax.Array, obj_pos: jax.Array, ok: jax.Array) -> jax.Array:
    """Of the objects ``ok`` ``(K,)`` marks, the one whose centre ``(K, 3)`` is nearest the grasp
    point: ``(K,)`` bool, one True at most (none when nothing is marked). Traced."""
    dist = jnp.where(ok, jnp.linalg.norm(obj_pos - gripper_pos, axis=-1), jnp.inf)
    return ok & (jnp.arange(ok.shape[0]) == jnp.argmin(dist))


def graspable(gripper_pos: jax.Array, obj_pos: jax.Array, obj_quat: jax.Array) -> jax.Array:
    """Which objects a close command at ``gripper_pos`` (3,) could grasp: (K,) bool.

    Args:
        gripper_pos: (3,) grasp point.
        obj_pos: (K, 3) object centres.
        obj_quat: (K, 4) object orientations ``(w, x, y, z)``.
    """
    near = at_grasp_point(gripper_pos, obj_pos)
    rot = quat_to_mat(obj_quat)                      # columns are the cube's axes in the world
    cos_tol = np.cos(GRASP_TOL_ANGLE)
    # World z and world x each need a cube axis (either sign) within the tolerance.
    up = jnp.max(jnp.abs(rot[:, 2, :]), axis=-1) >= cos_tol
    side = jnp.max(jnp.abs(rot[:, 0, :]), axis=-1) >= cos_tol
    return near & up & side


def _objects(spec: GraspSpec, qpos: jax.Array) -> tuple[jax.Array, jax.Array]:
    free = jnp.stack([qpos[a:a + 7] for a in spec.object_qpos])
    return free[:, 0:3], free[:, 3:7]


def held_object(spec: GraspSpec, dx: mjx.Data) -> jax.Array:
    """Index of the object the gripper holds, or -1: () int32."""
    active = dx.eq_active[jnp.array(spec.weld_ids)]
    return jnp.where(active.any(), jnp.argmax(active), -1).astype(jnp.int32)


def apply_grip(spec: GraspSpec, dx: mjx.Data, grip: jax.Array) -> mjx.Data:
    """Applies the attachment rule for one control step's grip command (a scalar).

    Returns ``dx`` with ``eq_active`` (the welds of ``spec``) and ``userdata[grip_userdata]``
    updated; nothing else changes.
    """
    closed = grip > 0.5
    was_closed = dx.userdata[spec.grip_userdata] > 0.5
    welds = jnp.array(spec.weld_ids)
    active = dx.eq_active[welds]
    g = spec.gripper_qpos
    gripper_pos = dx.qpos[g:g + 3]
    obj_pos, obj_quat = _objects(spec, dx.qpos)
    new = nearest_of(gripper_pos, obj_pos, graspable(gripper_pos, obj_pos, obj_quat))
    rising = closed & ~was_closed
    active = jnp.where(rising, new, jnp.where(closed, active, False))
    return dx.replace(
        eq_active=dx.eq_active.at[welds].set(active.astype(dx.eq_active.dtype)),
        userdata=dx.userdata.at[spec.grip_userdata].set(closed.astype(dx.userdata.dtype)))
