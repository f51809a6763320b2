"""Executing actions in a tabletop scene: one control step, open-loop tracking, and receding-
horizon closed-loop execution, each one compiled program over a batch of scenes.

An action is ``(x, y, z, grip)``: the gripper's position target, tracked by the scene's
position actuators (:mod:`envs.tabletop.gripper`), and the grip command, turned into a grasp or
a release by the attachment rule (:mod:`envs.tabletop.grasp`) at the start of the control step.
One control step is ``substeps`` physics steps with that target held.

:func:`execute` is the loop a diffusion policy runs in (Diffusion Policy's receding horizon): at
each replanning point the scene's observation is handed to a pure ``plan_fn(obs, key[,
context]) -> (H, 4)`` actions, the first ``n_action_steps`` of them are executed, then it
replans. ``plan_fn`` is vmapped over the batch, so it is written for one scene.

On a CPU, see :mod:`envs.tabletop` for the XLA flag these loops need.

Example:
    >>> data = jax.vmap(reset)(keys)                          # batch of mjx.Data
    >>> traj = rollout_actions(mx, data, actions, spec=spec)  # actions (B, T, 4)
    >>> traj["qpos"].shape                                    # (B, T + 1, nq)
"""

from __future__ import annotations

import functools
from typing import Any, Callable

import jax
import jax.numpy as jnp
from mujoco import mjx

from envs.tabletop.grasp import GraspSpec, apply_grip, held_object

__all__ = ["control_step", "execute", "rollout_actions"]


def control_step(mx: mjx.Model, dx: mjx.Data, action: jax.Array, spec: GraspSpec,
                 substeps: int) -> mjx.Data:
    """One control step of one scene: the grip rule, then ``substeps`` physics steps.

    Args:
        mx: the scene's MJX model.
        dx: one scene's data.
        action: (4,) xyz target (clipped to the actuators' ctrl range by MuJoCo) and grip.
        spec: where the grasp rule reads and writes (static).
        substeps: physics steps per control step (static).
    """
    dx = apply_grip(spec, dx, action[3])
    dx = dx.replace(ctrl=dx.ctrl.at[0:3].set(action[0:3].astype(dx.ctrl.dtype)))
    return jax.lax.fori_loop(0, substeps, lambda _, d: mjx.step(mx, d), dx)


def _record(spec: GraspSpec, dx: mjx.Data) -> dict[str, jax.Array]:
    return {"qpos": dx.qpos, "grip": dx.userdata[spec.grip_userdata],
            "held": held_object(spec, dx)}


def _stack(first: dict, rest: dict) -> dict:
    # (B, ...) initial record and (T, B, ...) scanned records -> (B, T + 1, ...).
    return jax.tree.map(lambda a, b: jnp.concatenate([a[:, None], jnp.moveaxis(b, 0, 1)], 1),
                        first, rest)


@functools.partial(jax.jit, static_argnames=("spec", "substeps"))
def rollout_actions(mx: mjx.Model, data: mjx.Data, actions: jax.Array, *, spec: GraspSpec,
                    substeps: int = 10) -> dict[str, Any]:
    """Tracks a batch of fixed action sequences (open loop) through the physics.

    Args:
        mx: MJX model (shared by the batch).
        data: batch of ``B`` scenes (``mjx.Data`` with a leading batch axis).
        actions: (B, T, 4) actions.
        spec: the scene's :class:`GraspSpec`.
        substeps: physics steps per action.

    Returns:
        Dict with ``qpos`` (B, T + 1, nq), ``grip`` (B, T + 1) and ``held`` (B, T + 1) int32
        (held object or -1), entry ``t`` being the state before action ``t`` (``T`` the final
        state), and ``data``: the final batch of ``mjx.Data``.
    """
    vstep = jax.vmap(control_step, in_axes=(None, 0, 0, None, None))
    vrec = jax.vmap(functools.partial(_record, spec))

    def body(d, a):
        d = vstep(mx, d, a, spec, substeps)
        return d, vrec(d)

    final, rec = jax.lax.scan(body, data, jnp.moveaxis(actions, 0, 1))
    out = _stack(vrec(data), rec)
    out["data"] = final
    return out


@functools.partial(jax.jit, static_argnames=(
    "plan_fn", "obs_fn", "spec", "num_replans", "n_action_steps", "substeps"))
def execute(mx: mjx.Model, data: mjx.Data, key: jax.Array, context: Any = None, *,
            plan_fn: Callable, obs_fn: Callable, spec: GraspSpec, num_replans: int,
            n_action_steps: int, substeps: int = 10) -> dict[str, Any]:
    """Receding-horizon closed-loop execution of a batch of scenes, one compiled program.

    Args:
        mx: MJX model (shared by the batch).
        data: batch of ``B`` scenes.
        key: PRNG key; each scene and replanning point gets its own split.
        context: optional per-scene pytree (leading axis ``B``), passed to ``plan_fn`` as a third
            argument (a scripted planner's task, say); ``None`` calls ``plan_fn(obs, key)``.
        plan_fn: pure ``(obs, key[, context]) -> (H, 4)`` plan for one scene, ``H >=
            n_action_steps`` (static: a new function recompiles).
        obs_fn: ``mjx.Data -> obs`` for one scene (static).
        spec: the scene's :class:`GraspSpec` (static).
        num_replans: replanning points ``R``; ``R * n_action_steps`` control steps in all.
        n_action_steps: actions executed from each plan.
        substeps: physics steps per action.

    Returns:
        Dict with ``qpos`` (B, S + 1, nq), ``grip`` (B, S + 1), ``held`` (B, S + 1) as in
        :func:`rollout_actions` (``S = R * n_action_steps``), ``actions`` (B, S, 4) executed,
        ``plans`` (B, R, H, 4) every plan, ``obs`` (pytree, leaves (B, R, ...)) the observation
        each plan saw, and ``data``: the final batch.
    """
    batch = data.qpos.shape[0]
    vstep = jax.vmap(control_step, in_axes=(None, 0, 0, None, None))
    vrec = jax.vmap(functools.partial(_record, spec))
    vobs = jax.vmap(obs_fn)
    if context is None:
        vplan = jax.vmap(lambda o, k, c: plan_fn(o, k), in_axes=(0, 0, None))
    else:
        vplan = jax.vmap(plan_fn)

    def act(d, a):
        d = vstep(mx, d, a, spec, substeps)
        return d, (a, vrec(d))

    def replan(d, k):
        obs = vobs(d)
        plan = vplan(obs, jax.random.split(k, batch), context)
        if plan.shape[1] < n_action_steps:
            raise ValueError(f"plan_fn gave {plan.shape[1]} steps, need {n_action_steps}")
        d, (acts, rec) = jax.lax.scan(act, d, jnp.moveaxis(plan[:, :n_action_steps], 0, 1))
        return d, (obs, plan, acts, rec)

    final, (obs, plans, acts, rec) = jax.lax.scan(replan, data,
                                                  jax.random.split(key, num_replans))
    # (R, n, B, ...) -> (n * R, B, ...) in time order.
    flat = lambda x: x.reshape((-1,) + x.shape[2:])
    out = _stack(vrec(data), jax.tree.map(flat, rec))
    out["actions"] = jnp.moveaxis(flat(acts), 0, 1)
    out["plans"] = jnp.moveaxis(plans, 0, 1)
    out["obs"] = jax.tree.map(lambda x: jnp.moveaxis(x, 0, 1), obs)
    out["data"] = final
    return out
