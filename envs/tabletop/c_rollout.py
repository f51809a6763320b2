"""Open-loop execution with C MuJoCo's multi-threaded batched rollout (``mujoco.rollout``).

Same MJCF, same control step and same grasp rule as :func:`envs.tabletop.rollout_actions`, on
the CPU without XLA: each control step runs ``substeps`` physics steps of every scene in one
``mujoco.rollout`` call (threads over scenes), and the grasp rule of :mod:`envs.tabletop.grasp`
is applied between calls to the whole batch of states; its welds and grip memory enter each
call as user inputs (``eq_active`` and ``userdata`` in the rollout's control vector). On a 2-core CPU this is the faster engine
for executing a few hundred episodes; MJX stays the engine for GPUs and for batched collision
checks. One difference: the constraint solver's warm start is not carried across control steps
(``mujoco.rollout`` does not return it), which changes results only within solver tolerance.

An episode can be executed in pieces: the result's ``"state"`` is the continuation state of
every scene after its last action (:func:`rest_state` describes it), and ``start=`` continues
from one, so executing actions in two calls chained through ``"state"`` gives what one call
gives (:mod:`envs.tabletop.closed_loop` replans this way).

Example:
    >>> out = rollout_actions_c(model, qpos0, actions, spec=spec)   # actions (B, T, 4)
    >>> out["qpos"].shape                                           # (B, T + 1, nq)
    >>> more = rollout_actions_c(model, None, actions2, spec=spec, start=out["state"])
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import rollout

from envs.tabletop.grasp import GraspSpec, graspable

__all__ = ["rest_state", "rollout_actions_c", "state_slices"]

_FULL = mujoco.mjtState.mjSTATE_FULLPHYSICS.value
_CONTROL = (mujoco.mjtState.mjSTATE_CTRL.value | mujoco.mjtState.mjSTATE_EQ_ACTIVE.value
            | mujoco.mjtState.mjSTATE_USERDATA.value)


def state_slices(model: mujoco.MjModel) -> dict[int, slice]:
    """Where each ``mjtState`` component lies in a full-physics state vector (bit -> slice)."""
    out, start = {}, 0
    for bit in range(_FULL.bit_length()):
        flag = 1 << bit
        if _FULL & flag:
            size = mujoco.mj_stateSize(model, flag)
            out[flag] = slice(start, start + size)
            start += size
    return out


_graspable_batch = jax.jit(jax.vmap(graspable))


def _apply_grip(spec: GraspSpec, qpos: np.ndarray, eq: np.ndarray, userdata: np.ndarray,
                grip: np.ndarray) -> None:
    """:func:`envs.tabletop.apply_grip` for a batch, in place on numpy arrays."""
    closed = grip > 0.5
    was_closed = userdata[:, spec.grip_userdata] > 0.5
    welds = np.array(spec.weld_ids)
    g = spec.gripper_qpos
    gripper = qpos[:, g:g + 3]
    free = np.stack([qpos[:, a:a + 7] for a in spec.object_qpos], axis=1)
    # Padded to a power of two: a caller stepping changing subsets of its scenes (a closed loop
    # whose scenes finish at different times) then compiles the rule for a few batch sizes only.
    n = len(gripper)
    pad = (1 << max(n - 1, 0).bit_length()) - n
    grow = lambda a: jnp.asarray(np.concatenate([a, np.repeat(a[-1:], pad, axis=0)]))  # noqa: E731
    ok = np.asarray(_graspable_batch(grow(gripper), grow(free[..., :3]), grow(free[..., 3:])))[:n]
    dist = np.where(ok, np.linalg.norm(free[..., :3] - gripper[:, None], axis=-1), np.inf)
    new = ok.any(1, keepdims=True) & (np.arange(len(welds)) == dist.argmin(1)[:, None])
    active = eq[:, welds] > 0.5
    rising = (closed & ~was_closed)[:, None]
    active = np.where(rising, new, np.where(closed[:, None], active, False))
    eq[:, welds] = active
    userdata[:, spec.grip_userdata] = closed


def rest_state(model: mujoco.MjModel, qpos: np.ndarray) -> dict[str, np.ndarray]:
    """The continuation state of scenes at ``qpos`` (B, nq): at rest, open, holding nothing.

    A continuation state is what :func:`rollout_actions_c` needs to go on from a mid-episode
    state, as a dict of numpy float64 arrays with a leading batch axis: ``physics`` (B, nstate)
    MuJoCo's full physics state (``mjSTATE_FULLPHYSICS``: time, qpos, qvel, actuator state),
    ``eq_active`` (B, neq) which equalities (the grasp welds) are on, and ``userdata`` (B,
    nuserdata), where the grasp rule keeps the last grip command. The actuators' targets are
    not part of it: every action sets them.
    """
    qpos = np.asarray(qpos, np.float64)
    batch = qpos.shape[0]
    scratch = mujoco.MjData(model)
    physics = np.empty((batch, mujoco.mj_stateSize(model, _FULL)))
    for b in range(batch):
        mujoco.mj_resetData(model, scratch)
        scratch.qpos[:] = qpos[b]
        mujoco.mj_getState(model, scratch, physics[b], _FULL)
    return {"physics": physics, "eq_active": np.tile(model.eq_active0.astype(np.float64), (batch, 1)),
            "userdata": np.zeros((batch, model.nuserdata))}


def _checked_start(model: mujoco.MjModel, start: dict, batch: int) -> dict[str, np.ndarray]:
    sizes = {"physics": mujoco.mj_stateSize(model, _FULL), "eq_active": model.neq,
             "userdata": model.nuserdata}
    missing = sorted(set(sizes) - set(start))
    if missing:
        raise ValueError(f"start lacks {missing}; a continuation state has {sorted(sizes)} (see rest_state)")
    out = {}
    for k, size in sizes.items():
        a = np.array(start[k], np.float64)      # a copy: the rollout writes into it
        if a.shape != (batch, size):
            raise ValueError(f"start[{k!r}] has shape {a.shape}, expected {(batch, size)}")
        out[k] = a
    return out


def rollout_actions_c(model: mujoco.MjModel, qpos: np.ndarray | None, actions: np.ndarray, *,
                      spec: GraspSpec, substeps: int = 10, nthread: int = 2,
                      start: dict | None = None) -> dict:
    """Tracks a batch of action sequences through C MuJoCo.

    Scenes start at rest, open and holding nothing at ``qpos``, or, with ``start``, where a
    previous call left them.

    Args:
        model: the scene's C model.
        qpos: (B, nq) initial configurations (the gripper's actuators start at its position),
            or None with ``start``.
        actions: (B, T, 4) xyz targets and grip.
        spec: the scene's :class:`envs.tabletop.GraspSpec`.
        substeps: physics steps per action.
        nthread: rollout threads.
        start: optional continuation state (:func:`rest_state`; a previous result's
            ``"state"``) to go on from instead of ``qpos``.

    Returns:
        Dict of numpy arrays like :func:`envs.tabletop.rollout_actions`: ``qpos`` (B, T + 1,
        nq), ``grip`` (B, T + 1), ``held`` (B, T + 1) int32 (-1: nothing held); and ``state``,
        the continuation state after the last action.

    Raises:
        ValueError: both or neither of ``qpos`` and ``start``, or a malformed ``start``.
    """
    if (qpos is None) == (start is None):
        raise ValueError("pass exactly one of qpos (scenes at rest) and start= (a continuation state)")
    actions = np.asarray(actions, np.float64)
    batch, steps = actions.shape[:2]
    sl = state_slices(model)
    if start is None:
        start = rest_state(model, qpos)
    cont = _checked_start(model, start, batch)
    state = cont["physics"]
    q_sl = sl[mujoco.mjtState.mjSTATE_QPOS.value]
    # The grasp welds and the grip memory are user inputs of the rollout, not part of its state.
    eq, userdata = cont["eq_active"], cont["userdata"]
    welds = np.array(spec.weld_ids)

    def record():
        on = eq[:, welds] > 0.5
        return (state[:, q_sl].copy(), userdata[:, spec.grip_userdata].copy(),
                np.where(on.any(1), on.argmax(1), -1).astype(np.int32))

    recs = [record()]
    datas = [mujoco.MjData(model) for _ in range(nthread)]
    with rollout.Rollout(nthread=nthread) as runner:
        for t in range(steps):
            _apply_grip(spec, state[:, q_sl], eq, userdata, actions[:, t, 3])
            control = np.concatenate([actions[:, t, :3], eq, userdata], axis=1)
            control = np.repeat(control[:, None], substeps, axis=1)
            out, _ = runner.rollout(model, datas, state, control, control_spec=_CONTROL,
                                    nstep=substeps)
            state = out[:, -1].copy()
            recs.append(record())
    q, grip, held = (np.stack(x, axis=1) for x in zip(*recs))
    return {"qpos": q, "grip": grip, "held": held,
            "state": {"physics": state, "eq_active": eq, "userdata": userdata}}
