"""Maze2D's world behind the scene contract (:class:`itps_jax.scenes.World`): the walls, the
point mass, the paper's collision rule and the execution of a plan.

A plan is executed by tracking its waypoints with a PD force on D4RL's point mass (gear 100,
~4.2 kg): kp = 2 gives a stiffness of 200 N per maze unit and kd = 0.57 about critical damping
with the joint damping of 1; each waypoint is held for 10 physics steps of 0.01 s, with a
feed-forward on the waypoints' velocity so that a plan moving at constant speed is tracked
without lag.

Example:
    >>> world = Maze2DWorld()
    >>> world.execute(np.array([[[1.0, 1.2], [1.0, 1.4]]]), np.array([[1.0, 1.0]]))["qpos"].shape
    (1, 3, 2)
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from envs.maze2d.collision import grid_rule
from envs.maze2d.scene import MAZE2D_LARGE, put_model, reset_data, step

__all__ = ["Maze2DWorld", "KP", "KD", "SUBSTEPS"]

#: The plan tracker's PD gains and physics steps per waypoint (module docstring).
KP, KD, SUBSTEPS = 2.0, 0.57, 10


class Maze2DWorld:
    """D4RL's maze2d-large; see :class:`itps_jax.scenes.World` for what each member means.

    Args:
      grid: the maze, 1 = wall (the paper's maze2d-large by default).
    """

    action_dim = 2
    bounds = (np.array([0.5, 0.5], np.float32), np.array([7.5, 10.5], np.float32))

    def __init__(self, grid: np.ndarray = MAZE2D_LARGE):
        self.grid = np.asarray(grid)

    @functools.cached_property
    def _mx(self):
        return put_model()

    def mjx_model(self):
        return self._mx

    def collision(self, mx, state, plan):
        """The paper's grid rule on one plan ``(T, 2)``; the walls never move, so ``state`` is
        not read (pass None), nor is the MJX model (:func:`envs.maze2d.mjx_collision` is the
        physical sphere-vs-wall check)."""
        per_step = grid_rule(plan, jnp.asarray(self.grid), jnp)
        return per_step, per_step.any(-1)

    @functools.cached_property
    def _track(self):
        def track(mx, start, plan):
            prev = jnp.concatenate([start[None], plan[:-1]])
            vel = (plan - prev) / (SUBSTEPS * mx.opt.timestep)

            def substep(d, target):
                pos, v = target
                u = jnp.clip(KP * (pos - d.qpos) + KD * (v - d.qvel), -1.0, 1.0)
                return step(mx, d, u), None

            def waypoint(d, target):
                d, _ = jax.lax.scan(lambda dd, _: substep(dd, target), d, None, length=SUBSTEPS)
                return d, d.qpos

            _, path = jax.lax.scan(waypoint, reset_data(mx, start), (plan, vel))
            return jnp.concatenate([start[None], path])

        return jax.jit(jax.vmap(track, in_axes=(None, 0, 0)))

    def execute(self, plans: np.ndarray, states: np.ndarray) -> dict:
        """Tracks one plan ``(N, T, 2)`` per start ``states (N, 2)`` in MJX (module docstring).

        Returns ``{"qpos": (N, T + 1, 2)}``: the start, then the agent's position after each waypoint.

        Raises:
          ValueError: for shapes that do not pair a plan with each start, or a non-finite input.
        """
        plans, states = np.asarray(plans, np.float32), np.asarray(states, np.float32)
        if plans.ndim != 3 or plans.shape[-1] != 2 or states.shape != (len(plans), 2):
            raise ValueError(f"need plans (N, T, 2) and states (N, 2), got {plans.shape} and {states.shape}")
        if not (np.isfinite(plans).all() and np.isfinite(states).all()):
            raise ValueError("plans and starts must be finite")
        qpos = self._track(self._mx, jnp.asarray(states), jnp.asarray(plans))
        return {"qpos": np.asarray(qpos, np.float64)}
