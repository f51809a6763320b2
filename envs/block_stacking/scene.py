"""Block-stacking scene: a table, four 5 cm cubes and the free-floating gripper, in MJCF and MJX.

Coordinates: metres, ``z`` up, the table top is the plane ``z = 0`` and cubes stand in the
workspace ``|x|, |y| <= WORKSPACE`` around the origin. ``qpos`` is laid out as

* ``qpos[0:3]``: gripper position (the grasp point, :mod:`envs.tabletop.gripper`);
* ``qpos[3 + 7 k : 10 + 7 k]``: cube ``k``'s free joint, centre ``(x, y, z)`` then unit
  quaternion ``(w, x, y, z)``; ``k`` = 0 red, 1 green, 2 blue, 3 yellow.

``ctrl`` is the gripper's xyz target and ``userdata[0]`` the last grip command (1 closed,
0 open); ``eq_active[k]`` is whether the gripper holds cube ``k``.

Physics: ``timestep`` 10 ms, ``implicitfast``, 4 contacts per box-box pair (MJX supports box-box,
plane-box and welds; it has no cylinder-box collider, so the scene has only boxes and a plane).

Observation (:func:`observation`, per scene): a dict of

* ``gripper_pos`` (3,): gripper xyz;
* ``grip`` (1,): last grip command, 1 closed / 0 open;
* ``block_pos`` (4, 3): cube centres;
* ``block_quat`` (4, 4): cube orientations ``(w, x, y, z)``;

and :func:`observation_vector` concatenates them into one (32,) vector in that order. Action
(``ACTION_DIM`` = 4): gripper xyz target (metres) and grip (> 0.5 closes).

Example:
    >>> model = make_model()
    >>> mx = put_model(model)
    >>> dx = reset_data(mx, jnp.array([[0.1, 0.0], [-0.1, 0.0], [0.0, 0.1], [0.0, -0.1]]))
    >>> observation(dx)["block_pos"].shape
    (4, 3)
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from envs.tabletop.grasp import GraspSpec, grasp_spec
from envs.tabletop.gripper import (CUBE_HALF, GRIPPER_GEOMS, GRIPPER_JOINTS,
                                   gripper_actuators_mjcf, gripper_body_mjcf, weld_mjcf)

__all__ = ["ACTION_BOUNDS", 
    "ACTION_DIM",
    "BLOCK_COLORS",
    "BLOCK_NAMES",
    "CUBE_HALF",
    "NUM_BLOCKS",
    "OBS_DIM",
    "CUBE_CENTRE_DIMS",
    "ENV_KEY",
    "STATE_KEY",
    "SUBSTEPS",
    "TIMESTEP",
    "WORKSPACE",
    "block_geom_ids",
    "block_grasp_spec",
    "block_qpos",
    "block_stacking_mjcf",
    "observation_vector",
    "policy_env_dim",
    "policy_inputs",
    "gripper_geom_ids",
    "make_model",
    "observation",
    "put_model",
    "reset_data",
]

NUM_BLOCKS = 4
BLOCK_NAMES = ("red", "green", "blue", "yellow")
#: RGBA of each cube.
BLOCK_COLORS = ((0.85, 0.15, 0.15, 1.0), (0.2, 0.7, 0.25, 1.0), (0.15, 0.35, 0.9, 1.0),
                (0.95, 0.8, 0.1, 1.0))
#: Half-extent of the square workspace in which cubes are placed.
WORKSPACE = 0.2
#: The action space ``(low (4,), high (4,))``: the gripper's xyz target (m) and grip.
ACTION_BOUNDS = (np.array([-0.2, -0.2, 0.0, 0.0], np.float32), np.array([0.2, 0.2, 0.3, 1.0], np.float32))
#: Physics step (s) and physics steps per control step (one action every 0.1 s).
TIMESTEP = 0.01
SUBSTEPS = 10
ACTION_DIM = 4
OBS_DIM = 3 + 1 + 7 * NUM_BLOCKS
#: Policy input keys: the gripper (xyz, grip) and the cubes (:func:`policy_inputs`).
STATE_KEY = "observation.state"
ENV_KEY = "observation.environment_state"
#: What a policy observes of the cubes by default: their centres.
CUBE_CENTRE_DIMS = 3 * NUM_BLOCKS
#: Gripper start: above the workspace centre, open.
GRIPPER_HOME = (0.0, 0.0, 0.25)


def block_stacking_mjcf() -> str:
    """MJCF of the scene (table plane, four free cubes, gripper, inactive grasp welds).

    Collision bits: table ``contype`` 1, cubes 2, gripper 4; cubes touch everything, the gripper
    does not touch the table (its ``z`` range keeps the finger tips above it).

    Example:
        >>> model = mujoco.MjModel.from_xml_string(block_stacking_mjcf())
        >>> model.nq, model.nu, model.neq
        (31, 3, 4)
    """
    cubes = "".join(
        f"""    <body name="{name}" pos="{0.1 * k:.3f} 0.3 {CUBE_HALF}">
      <freejoint name="{name}"/>
      <geom name="{name}" type="box" size="{CUBE_HALF} {CUBE_HALF} {CUBE_HALF}" mass="0.125"
            rgba="{' '.join(f'{c:g}' for c in rgba)}" contype="2" conaffinity="7"/>
    </body>
""" for k, (name, rgba) in enumerate(zip(BLOCK_NAMES, BLOCK_COLORS)))
    return f"""<mujoco model="block_stacking">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{TIMESTEP}" integrator="implicitfast" iterations="20" ls_iterations="10"
          cone="pyramidal"/>
  <size nuserdata="1"/>
  <default>
    <geom friction="1 0.005 0.0001" condim="3" solref="0.01 1"/>
  </default>
  <worldbody>
    <light pos="0 0 1.5" dir="0 0 -1"/>
    <geom name="table" type="plane" size="0.5 0.5 0.05" rgba=".75 .65 .5 1" contype="1"
          conaffinity="2"/>
{gripper_body_mjcf()}{cubes}  </worldbody>
  <equality>
{weld_mjcf(BLOCK_NAMES)}  </equality>
  <actuator>
{gripper_actuators_mjcf()}  </actuator>
</mujoco>
"""


def make_model() -> mujoco.MjModel:
    """Compiles :func:`block_stacking_mjcf` into a C MuJoCo model."""
    return mujoco.MjModel.from_xml_string(block_stacking_mjcf())


def put_model(model: mujoco.MjModel | None = None) -> mjx.Model:
    """Puts ``model`` (default :func:`make_model`) on the JAX device once."""
    return mjx.put_model(make_model() if model is None else model)


def _ids(m, names) -> tuple[int, ...]:
    ids = tuple(int(mjx.name2id(m, mujoco.mjtObj.mjOBJ_GEOM, n)) for n in names)
    if min(ids) < 0:
        raise ValueError(f"model lacks one of the geoms {names}")
    return ids


def block_geom_ids(m: mujoco.MjModel | mjx.Model) -> tuple[int, ...]:
    """Geom ids of the cubes, in :data:`BLOCK_NAMES` order (Python ints)."""
    return _ids(m, BLOCK_NAMES)


def gripper_geom_ids(m: mujoco.MjModel | mjx.Model) -> tuple[int, ...]:
    """Geom ids of the palm and the two fingers (Python ints)."""
    return _ids(m, GRIPPER_GEOMS)


def block_qpos(block_pos: jax.Array, block_quat: jax.Array | None = None) -> jax.Array:
    """Free-joint coordinates (4 * 7,) of cubes at ``block_pos`` (4, 3), default upright."""
    if block_quat is None:
        block_quat = jnp.broadcast_to(jnp.array([1.0, 0.0, 0.0, 0.0]), (NUM_BLOCKS, 4))
    return jnp.concatenate([block_pos, block_quat], axis=-1).reshape(-1)


def reset_data(mx: mjx.Model, block_xy: jax.Array,
               gripper_pos: jax.Array | None = None) -> mjx.Data:
    """Fresh ``mjx.Data``: upright cubes resting on the table at ``block_xy`` (4, 2), gripper at
    ``gripper_pos`` (3,) (default above the centre), open, holding nothing, at rest."""
    dx = mjx.make_data(mx)
    gripper_pos = jnp.asarray(GRIPPER_HOME if gripper_pos is None else gripper_pos, jnp.float32)
    block_pos = jnp.concatenate(
        [jnp.asarray(block_xy, jnp.float32), jnp.full((NUM_BLOCKS, 1), CUBE_HALF)], axis=-1)
    qpos = jnp.concatenate([gripper_pos, block_qpos(block_pos)])
    return dx.replace(qpos=qpos.astype(dx.qpos.dtype), ctrl=gripper_pos.astype(dx.ctrl.dtype))


def observation(dx: mjx.Data) -> dict[str, jax.Array]:
    """The observation of one scene (see the module docstring for the arrays and shapes)."""
    free = dx.qpos[3:3 + 7 * NUM_BLOCKS].reshape(NUM_BLOCKS, 7)
    return {
        "gripper_pos": dx.qpos[0:3],
        "grip": dx.userdata[0:1],
        "block_pos": free[:, 0:3],
        "block_quat": free[:, 3:7],
    }


def observation_vector(qpos, grip, xp=jnp):
    """The (..., OBS_DIM) = (..., 32) observation layout from ``qpos (..., 31)`` and ``grip (...,)``:
    gripper xyz, grip, then each cube's centre, then each cube's quaternion. The one definition
    of the layout, for traced data (``xp=jax.numpy``) and recorded host arrays (``xp=numpy``)."""
    qpos = xp.asarray(qpos)
    free = qpos[..., 3:3 + 7 * NUM_BLOCKS].reshape(qpos.shape[:-1] + (NUM_BLOCKS, 7))
    lead = qpos.shape[:-1]
    return xp.concatenate([qpos[..., 0:3], xp.asarray(grip, qpos.dtype)[..., None],
                           free[..., 0:3].reshape(lead + (-1,)), free[..., 3:7].reshape(lead + (-1,))], axis=-1)


def policy_inputs(obs, env_dim: int = CUBE_CENTRE_DIMS) -> dict:
    """A policy's inputs from the :func:`observation_vector` layout ``(..., 32)``: the one rule.

    ``observation.state`` is the gripper xyz and grip (4); ``observation.environment_state``
    the cubes' centres (``env_dim = 12``, what policies are trained on) or the centres and then
    the quaternions (``28``, what the first shipped DP observed). The cubes stay upright in the
    demonstrations, so their quaternions hold only contact jitter (a few thousandths), which
    min-max normalisation would blow up to full-scale inputs.

    Raises:
      ValueError: for an ``env_dim`` other than 12 or 28.
    """
    if env_dim not in (CUBE_CENTRE_DIMS, 7 * NUM_BLOCKS):
        raise ValueError(f"a block-stacking policy observes the cubes' centres ({CUBE_CENTRE_DIMS}) or their "
                         f"centres and quaternions ({7 * NUM_BLOCKS}), not {env_dim} values")
    return {STATE_KEY: obs[..., 0:4], ENV_KEY: obs[..., 4:4 + env_dim]}


def policy_env_dim(policy) -> int:
    """How many values of the cubes ``policy`` observes (its config's environment-state size):
    the ``env_dim`` of :func:`policy_inputs` for that policy."""
    return int(policy.config.input_shapes[ENV_KEY][0])


def block_grasp_spec(model: mujoco.MjModel | None = None) -> GraspSpec:
    """The :class:`envs.tabletop.GraspSpec` of this scene (gripper, the four cubes, their welds)."""
    model = make_model() if model is None else model
    return grasp_spec(model, GRIPPER_JOINTS[0], BLOCK_NAMES,
                      tuple(f"grasp_{n}" for n in BLOCK_NAMES))
