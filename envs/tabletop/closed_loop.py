"""Receding-horizon closed-loop execution of a batch of tabletop scenes in C MuJoCo.

The host-side counterpart of :func:`envs.tabletop.execute` (MJX, one compiled program): here the
physics is C MuJoCo's batched rollout (:func:`envs.tabletop.rollout_actions_c`) and the planner
is any host function ``plan_fn(obs, key) -> (B, H, 4)`` (numpy in and out; it may call a jitted
steering program over the whole batch). At each replanning point the scenes still running are
shown their observation, the first ``n_action_steps`` actions of their plan are executed, and
the loop replans from where the physics left them, continuing the same episode (the rollout's
continuation state carries the full physics, the grasp welds and the grip memory across calls).

The observation a diffusion policy sees is a short history: the last ``n_obs_steps`` control
steps, oldest first, each ``obs_fn(qpos, grip)`` of the recorded state, as the demonstrations
record them (one observation per control step, before its action). At the start of an episode
the scenes are at rest and the history is that one state repeated.

A loop is a sequence of calls of :func:`closed_loop` on one :class:`LoopState`, so a caller can
switch planners between stages of a task (a steered plan, then unconditional replans) and stop
each scene on its own condition (``done_fn``); a scene that is done is not stepped at all (its
state stays exactly as it was), while ``plan_fn`` still sees the whole batch, so a compiled
planner keeps one shape.

Example:
    >>> state = loop_start(model, qpos0, n_obs_steps=2)
    >>> state, rec = closed_loop(model, state, plan_fn, spec=spec, obs_fn=obs_fn,
    ...                          num_replans=4, n_action_steps=8, key=jax.random.key(0))
    >>> rec["qpos"].shape                                        # (B, 4 * 8 + 1, nq)
"""

from __future__ import annotations

from typing import Callable, NamedTuple, Optional

import jax
import mujoco
import numpy as np

from envs.tabletop.c_rollout import rest_state, rollout_actions_c
from envs.tabletop.grasp import GraspSpec

__all__ = ["LoopState", "closed_loop", "loop_start", "take_scenes"]


class LoopState(NamedTuple):
    """Where a batch of ``B`` scenes stands between replanning points (numpy arrays).

    Attributes:
        sim: the C rollout's continuation state (:func:`envs.tabletop.rest_state`).
        qpos: (B, n_obs_steps, nq) the last control steps' configurations, oldest first.
        grip: (B, n_obs_steps) their grip memory (last grip command, 1 closed).
        held: (B, n_obs_steps) int32 the object held at each (-1: none).
    """

    sim: dict
    qpos: np.ndarray
    grip: np.ndarray
    held: np.ndarray

    @property
    def now(self) -> dict[str, np.ndarray]:
        """The current step's record: ``qpos`` (B, nq), ``grip`` (B,), ``held`` (B,)."""
        return {"qpos": self.qpos[:, -1], "grip": self.grip[:, -1], "held": self.held[:, -1]}


def loop_start(model: mujoco.MjModel, qpos: np.ndarray, n_obs_steps: int = 2) -> LoopState:
    """Scenes at ``qpos`` (B, nq), at rest, open, holding nothing; the history is that state."""
    if n_obs_steps < 1:
        raise ValueError(f"n_obs_steps must be >= 1, got {n_obs_steps}")
    qpos = np.asarray(qpos, np.float64)
    batch = qpos.shape[0]
    return LoopState(sim=rest_state(model, qpos),
                     qpos=np.repeat(qpos[:, None], n_obs_steps, axis=1),
                     grip=np.zeros((batch, n_obs_steps)),
                     held=np.full((batch, n_obs_steps), -1, np.int32))


def take_scenes(state: LoopState, idx: np.ndarray) -> LoopState:
    """The scenes ``idx`` (indices or a (B,) bool mask) of ``state``."""
    return LoopState(sim={k: v[idx] for k, v in state.sim.items()}, qpos=state.qpos[idx],
                     grip=state.grip[idx], held=state.held[idx])


def _put_scenes(state: LoopState, idx: np.ndarray, part: LoopState) -> LoopState:
    sim = {k: v.copy() for k, v in state.sim.items()}
    for k in sim:
        sim[k][idx] = part.sim[k]
    arrays = [a.copy() for a in (state.qpos, state.grip, state.held)]
    for a, p in zip(arrays, (part.qpos, part.grip, part.held)):
        a[idx] = p
    return LoopState(sim, *arrays)


def closed_loop(model: mujoco.MjModel, state: LoopState, plan_fn: Callable, *, spec: GraspSpec,
                obs_fn: Callable, num_replans: int, n_action_steps: int,
                key: Optional[jax.Array] = None, done_fn: Optional[Callable] = None,
                substeps: int = 10, nthread: int = 2) -> tuple[LoopState, dict]:
    """Replans and executes ``num_replans`` times (receding horizon), in C MuJoCo.

    Args:
        model: the scene's C model.
        state: where the scenes stand (:func:`loop_start`, or a previous call's).
        plan_fn: host function ``(obs (B, n_obs_steps, ...), key) -> (B, H, 4)`` actions,
            ``H >= n_action_steps``, the same ``H`` at every call; called with the whole batch
            at every replanning point (rows of scenes that are done are ignored).
        spec: the scene's :class:`envs.tabletop.GraspSpec`.
        obs_fn: ``(qpos (..., nq), grip (...)) -> (..., obs_dim)`` numpy, one control step's
            observation (the block scene's ``observation_vector(qpos, grip, np)``).
        num_replans: replanning points ``R`` at most.
        n_action_steps: actions executed from each plan.
        key: PRNG key; replanning point ``r`` passes ``fold_in(key, r)`` (default ``key(0)``).
        done_fn: optional ``(now: {qpos (B, nq), grip (B,), held (B,)}) -> (B,)`` bool, asked
            before each replanning point: a scene that is done is not planned for or stepped
            again in this call (once every scene is done, the remaining replanning points
            ask ``plan_fn`` nothing).
        substeps: physics steps per action.
        nthread: rollout threads.

    Returns:
        ``(state, record)``: the new :class:`LoopState` and a dict of numpy arrays with
        ``qpos`` (B, S + 1, nq), ``grip`` (B, S + 1), ``held`` (B, S + 1) (``S = R *
        n_action_steps``; entry 0 is the state before the first action; a scene that is not
        stepped repeats its state), ``actions`` (B, S, 4) executed (NaN where not stepped),
        ``plans`` (B, R, H, 4) every plan (NaN where none was asked), ``obs`` (B, R,
        n_obs_steps, ...) the observation each plan saw, and ``ran`` (B, R) bool.

    Raises:
        ValueError: a plan shorter than ``n_action_steps`` or of another batch size.
    """
    key = jax.random.key(0) if key is None else key
    batch = state.qpos.shape[0]
    recs = {"qpos": [state.qpos[:, -1]], "grip": [state.grip[:, -1]], "held": [state.held[:, -1]]}
    actions, plans, observations, ran = [], [], [], []
    for r in range(num_replans):
        active = np.ones(batch, bool) if done_fn is None else ~np.asarray(done_fn(state.now), bool)
        obs = obs_fn(state.qpos, state.grip)
        if active.any():
            plan = np.asarray(plan_fn(obs, jax.random.fold_in(key, r)), np.float64)
            if plan.ndim != 3 or plan.shape[0] != batch or plan.shape[1] < n_action_steps:
                raise ValueError(f"plan_fn gave plans of shape {plan.shape}; need ({batch}, H >= "
                                 f"{n_action_steps}, 4)")
        else:
            plan = None      # nobody asked: filled with NaN below, once the plan length is known
        chunk = np.full((batch, n_action_steps, 4), np.nan)
        steps = {k: np.repeat(v[:, None], n_action_steps, axis=1) for k, v in state.now.items()}
        if active.any():
            idx = np.flatnonzero(active)
            chunk[idx] = plan[idx, :n_action_steps]
            part = take_scenes(state, idx)
            out = rollout_actions_c(model, None, chunk[idx], spec=spec, substeps=substeps,
                                    nthread=nthread, start=part.sim)
            for k in steps:
                steps[k][idx] = out[k][:, 1:]
            n_obs = state.qpos.shape[1]
            hist = {k: np.concatenate([getattr(part, k), out[k][:, 1:]], axis=1)[:, -n_obs:]
                    for k in ("qpos", "grip", "held")}
            state = _put_scenes(state, idx, LoopState(sim=out["state"], **hist))
        for k in recs:
            recs[k].append(steps[k])
        actions.append(chunk)
        plans.append(plan)
        observations.append(obs)
        ran.append(active)
    horizon = max((p.shape[1] for p in plans if p is not None), default=n_action_steps)
    plans = [np.full((batch, horizon, 4), np.nan) if p is None else p for p in plans]
    record = {k: np.concatenate([v[0][:, None]] + v[1:], axis=1) for k, v in recs.items()}
    record["actions"] = np.concatenate(actions, axis=1) if actions else np.zeros((batch, 0, 4))
    record["plans"] = np.stack(plans, axis=1) if plans else np.zeros((batch, 0, horizon, 4))
    record["obs"] = np.stack(observations, axis=1) if observations else None
    record["ran"] = np.stack(ran, axis=1) if ran else np.zeros((batch, 0), bool)
    return state, record
