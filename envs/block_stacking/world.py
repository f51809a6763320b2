"""Block stacking's world behind the scene contract (:class:`itps_jax.scenes.World`): a table,
four cubes and the tabletop gripper; the collision rule on plans and configurations; the
execution of plans in C MuJoCo.

Two rules live here once:

* **Checking a batch.** Plans (or configurations) are checked in compiled chunks whose row
  count is a power of two from :data:`MIN_ROWS` to :data:`CHUNK_ROWS` (:func:`padded_rows`), so
  a few programs serve every batch size; a non-finite plan is moved far outside the scene first
  (:func:`envs.block_stacking.collision.finite_plans`), where it counts as colliding.
* **Executing a diverged plan.** A plan with a non-finite action is replaced by holding the
  gripper where it is with its grip unchanged (:func:`hold_non_finite`): it cannot succeed, and
  nothing else moves.

Example:
    >>> world = BlockStackingWorld()
    >>> padded_rows(5), padded_rows(40), padded_rows(1000)
    (32, 64, 256)
"""

from __future__ import annotations

import functools
import os
from typing import Optional

import jax
import jax.numpy as jnp
import numpy as np

from envs.block_stacking.collision import configuration_collides, finite_plans, plan_collision
from envs.block_stacking.scene import ACTION_BOUNDS, ACTION_DIM, block_grasp_spec, make_model, put_model
from envs.tabletop import rollout_actions_c

__all__ = ["BlockStackingWorld", "CHUNK_ROWS", "MIN_ROWS", "hold_non_finite", "padded_rows"]

#: Rows per compiled collision call at most, and at least (a page's default batch).
CHUNK_ROWS, MIN_ROWS = 256, 32


def padded_rows(n: int) -> int:
    """Rows of the compiled chunk that checks ``n`` rows: a power of two in [MIN_ROWS, CHUNK_ROWS]."""
    return min(CHUNK_ROWS, max(MIN_ROWS, 1 << max(int(n) - 1, 0).bit_length()))


def hold_non_finite(plans: np.ndarray, at: np.ndarray) -> np.ndarray:
    """``plans (N, T, 4)`` (float64, a copy) with each plan holding a non-finite action replaced
    by holding ``at (N, 4)``: the gripper's xyz and grip where it is."""
    plans = np.array(plans, np.float64)
    at = np.asarray(at, np.float64)
    bad = ~np.isfinite(plans).all(axis=(1, 2))
    plans[bad] = at[bad, None, :]
    return plans


def _chunked(fn, *columns: np.ndarray) -> np.ndarray:
    """``fn`` over the rows of ``columns`` in padded chunks (:func:`padded_rows`); its rows back."""
    n = len(columns[0])
    out = []
    for i in range(0, n, CHUNK_ROWS):
        part = [c[i:i + CHUNK_ROWS] for c in columns]
        k = len(part[0])
        pad = padded_rows(k) - k
        part = [np.concatenate([p, np.repeat(p[-1:], pad, 0)]) if pad else p for p in part]
        out.append(np.asarray(fn(*(jnp.asarray(p) for p in part)))[:k])
    return np.concatenate(out) if out else np.zeros((0,), bool)


class BlockStackingWorld:
    """The block-stacking table; see :class:`itps_jax.scenes.World` for what each member means."""

    action_dim = ACTION_DIM
    bounds = ACTION_BOUNDS

    @functools.cached_property
    def _mx(self):
        return put_model()

    @functools.cached_property
    def c_model(self):
        """The C MuJoCo model and its grasp rule, ``(MjModel, GraspSpec)``, built once."""
        model = make_model()
        return model, block_grasp_spec(model)

    def mjx_model(self):
        return self._mx

    def collision(self, mx, state, plan, held=-1):
        """:func:`envs.block_stacking.plan_collision` of one plan ``(T, 4)`` in a trial's state.

        A block-stacking plan only collides relative to where the cubes are: ``state`` is the
        trial's ``qpos`` (31,) (and ``held`` the held cube); vmap with ``in_axes=(None, 0, 0)``
        over states and plans.

        Raises:
          ValueError: without ``state``.
        """
        if state is None:
            raise ValueError("block stacking checks a plan against the cubes of a trial's state: "
                             "pass state=trial.qpos (31,)")
        per_step = plan_collision(mx, state, plan, held)[0]
        return per_step, per_step.any(-1)

    @functools.cached_property
    def _steps_fn(self):
        mx = self._mx
        return jax.jit(jax.vmap(lambda state, plan, held: plan_collision(mx, state, plan, held)[0]))

    @functools.cached_property
    def _contact_fn(self):
        mx = self._mx
        return jax.jit(jax.vmap(lambda q, h: configuration_collides(mx, q, h)))

    def collision_steps(self, plans: np.ndarray, states: np.ndarray, held: Optional[np.ndarray] = None) -> np.ndarray:
        """Per-step collision flags of plans ``(K, T, D)`` in states ``(K, 31)`` (``held (K,)``:
        the cube each gripper holds, default none): ``(K, T)`` bool (module docstring)."""
        plans = finite_plans(plans)
        k = len(plans)
        states = np.asarray(states, np.float32)
        held = np.full(k, -1, np.int32) if held is None else np.asarray(held, np.int32)
        if states.shape != (k, states.shape[-1]) or held.shape != (k,):
            raise ValueError(f"need one state and one held cube per plan: plans {plans.shape}, "
                             f"states {states.shape}, held {held.shape}")
        return _chunked(self._steps_fn, states, plans, held).reshape(plans.shape[:2])

    def collided(self, samples: np.ndarray, states: np.ndarray, held: Optional[np.ndarray] = None) -> np.ndarray:
        """Whether each sample collides: ``samples (N, B, T, D)``, ``states (N, 31)`` -> ``(N, B)``;
        ``held (N,)`` the cube each trial's gripper holds at the start, carried along (default none)."""
        n, b = samples.shape[:2]
        hd = np.full(n, -1, np.int32) if held is None else np.asarray(held, np.int32)
        steps = self.collision_steps(np.asarray(samples).reshape(n * b, *samples.shape[2:]),
                                     np.repeat(np.asarray(states, np.float32), b, axis=0), np.repeat(hd, b))
        return steps.any(-1).reshape(n, b)

    def contacts(self, qpos: np.ndarray, held: np.ndarray) -> np.ndarray:
        """The collision rule's contact test on configurations ``(K, 31)`` with ``held (K,)``: ``(K,)`` bool."""
        return _chunked(self._contact_fn, np.asarray(qpos, np.float32), np.asarray(held, np.int32))

    def execute(self, plans: np.ndarray, states: np.ndarray, grips: Optional[np.ndarray] = None) -> dict:
        """Runs one plan per trial, ``(N, T, 4)`` from ``states (N, 31)``, in C MuJoCo.

        ``grips (N,)`` is each gripper's grip before the plan (default open): a plan with a
        non-finite action holds the gripper there instead (:func:`hold_non_finite`).
        Returns :func:`envs.tabletop.rollout_actions_c`'s ``qpos``, ``grip`` and ``held``.
        """
        model, spec = self.c_model
        states = np.asarray(states, np.float64)
        grips = np.zeros(len(states)) if grips is None else np.asarray(grips, np.float64)
        plans = hold_non_finite(plans, np.concatenate([states[:, :3], grips[:, None]], -1))
        return rollout_actions_c(model, states, plans, spec=spec, nthread=min(os.cpu_count() or 1, 8))
