"""Maze2D steering metrics, as the reference evaluation computes them (paper Table "Maze2D Results").

For a trial with sketch ``z`` (L points) and a batch of B predicted trajectories ``a`` (T steps):

* the sketch is resampled to T by integer indices ``floor(linspace(0, L - 1, T))``;
* a sample's L2 is the mean over t of ``||a_t - z_t||_2`` (maze units);
* Min L2 is the batch minimum, except for RS, whose output is unranked: the reference reads one
  sample of it, i.e. a random sample (seeded here); Avg L2 is the batch mean;
* a sample collides when any state's rounded cell is a wall (positions clipped to the grid
  first); a trial's collision rate is the share of colliding samples.

Each number is averaged over trials; L2 is reported in the paper's units, maze units / 9
(:data:`PAPER_SCALE`). OP re-plans from a sketch state before the sketch's first collision
(:func:`op_start_index`, :func:`op_nudge`).

All functions are pure numpy on host arrays (pass ``np.asarray(device_array)``).
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

from itps_jax.objectives import mean_l2, resample_sketch
from itps_jax.steering import DEFAULTS
from envs.maze2d.collision import grid_rule
from envs.maze2d.scene import MAZE2D_LARGE

__all__ = [
    "PAPER_SCALE", "OP_CAP", "per_sample_l2", "collision_steps", "collides",
    "min_l2", "trial_metrics", "summarize", "first_collision", "op_start_index", "op_nudge",
]

#: L2 in the paper's table is in maze units divided by this (the maze is 9 cells tall).
PAPER_SCALE = 9.0
#: OP looks at most this many sketch points ahead for its restart state (steer's ``op_steps``).
OP_CAP = DEFAULTS["op_steps"]


def per_sample_l2(actions, target) -> np.ndarray:
    """Mean over steps of the Euclidean distance, ``(..., B, T, D)`` vs ``(..., T, D)`` -> ``(..., B)``.

    :func:`itps_jax.objectives.mean_l2` on host float64 arrays.

    Example:
      >>> per_sample_l2(np.ones((1, 2, 2)), np.zeros((2, 2))).round(4).tolist()
      [1.4142]
    """
    a, z = np.asarray(actions, np.float64), np.asarray(target, np.float64)
    return mean_l2(a, z[..., None, :, :], xp=np)


def collision_steps(traj, grid: np.ndarray = MAZE2D_LARGE) -> np.ndarray:
    """Per-state grid rule ``(..., T, 2)`` -> ``(..., T)`` bool (:func:`envs.maze2d.collision.grid_rule`).

    Host numpy: per-trial sketches of varying length would recompile a jitted rule each time.
    """
    return grid_rule(np.asarray(traj, np.float64), grid, np)


def collides(traj, grid: np.ndarray = MAZE2D_LARGE) -> np.ndarray:
    """Whether each trajectory ``(..., T, 2)`` has any colliding state, ``(...,)`` bool."""
    return collision_steps(traj, grid).any(-1)


def min_l2(l2, method: str, seed: int = 0) -> np.ndarray:
    """Per-trial "Min L2" from per-sample L2 ``(N, B)``.

    The batch minimum, except for ``"rs"``: the reference reads one sample of the unranked batch,
    so RS gets the L2 of a uniformly random sample, drawn from ``default_rng(seed)``.

    Example:
      >>> l2 = np.array([[3.0, 1.0, 2.0]])
      >>> min_l2(l2, "pr").tolist()
      [1.0]
    """
    l2 = np.asarray(l2)
    if method == "rs":
        idx = np.random.default_rng(seed).integers(l2.shape[-1], size=l2.shape[0])
        return l2[np.arange(l2.shape[0]), idx]
    return l2.min(-1)


def trial_metrics(actions, sketches: Sequence[np.ndarray], method: str, seed: int = 0,
                  grid: np.ndarray = MAZE2D_LARGE) -> dict:
    """Per-trial metrics in maze units.

    Args:
      actions: ``(N, B, T, 2)`` predictions in maze units.
      sketches: N sketches ``(L_i, 2)``.
      method: the steering method (``"rs"`` changes the Min rule).
      seed: seed of RS's random sample.
      grid: the maze.

    Returns:
      ``{"l2": (N, B), "min_l2": (N,), "avg_l2": (N,), "collided": (N, B) bool,
      "collision": (N,)}``.
    """
    a = np.asarray(actions)
    if a.ndim != 4 or a.shape[0] != len(sketches):
        raise ValueError(f"actions must be (N={len(sketches)}, B, T, 2), got {a.shape}.")
    target = np.stack([resample_sketch(s, a.shape[2]) for s in sketches])
    l2 = per_sample_l2(a, target)
    hit = collides(a, grid)
    return {"l2": l2, "min_l2": min_l2(l2, method, seed), "avg_l2": l2.mean(-1),
            "collided": hit, "collision": hit.mean(-1)}


def summarize(per_trial: dict) -> dict:
    """Trial means as the paper reports them: L2 in paper units (maze / 9), collision in [0, 1]."""
    return {"min_l2": float(np.mean(per_trial["min_l2"]) / PAPER_SCALE),
            "avg_l2": float(np.mean(per_trial["avg_l2"]) / PAPER_SCALE),
            "collision": float(np.mean(per_trial["collision"]))}


def first_collision(sketch, grid: np.ndarray = MAZE2D_LARGE) -> int:
    """Index of the sketch's first colliding point, or -1 if it never collides."""
    hit = collision_steps(np.asarray(sketch), grid)
    return int(np.argmax(hit)) if hit.any() else -1


def op_start_index(sketch, cap: int = OP_CAP, grid: np.ndarray = MAZE2D_LARGE) -> int:
    """The sketch index OP restarts from (the reference's rule).

    ``min(first collision, cap) - 1`` (the state before the first collision, at most ``cap``
    points in), or ``cap`` when the sketch never collides; clamped to ``[0, L - 1]`` (a sketch
    that starts in a wall restarts from its first point; a short one from its last).

    The reference cannot tell "no collision" from "collides at index 0" (``argmax`` is 0 for
    both) and restarts from point 20 in both cases; here a sketch colliding at 0 gives 0.

    Example:
      >>> op_start_index(np.ones((40, 2)))  # (1, 1) is free: never collides
      20
    """
    first = first_collision(sketch, grid)
    idx = cap if first < 0 else min(first, cap) - 1
    return int(np.clip(idx, 0, len(sketch) - 1))


def op_nudge(sketch, cap: int = OP_CAP, grid: np.ndarray = MAZE2D_LARGE, max_len: int | None = None):
    """OP's correction: ``Nudge(sketch[:idx + 1])``, so the policy re-plans from ``sketch[idx]``.

    Args:
      sketch: ``(L, 2)`` in maze units.
      cap: see :func:`op_start_index`.
      grid: the maze.
      max_len: keep only the last ``max_len`` states of the correction. ``steer`` truncates a
        Nudge to the policy's T actions from the front, which would move the restart state
        back; pass T so the restart state stays ``sketch[idx]``.
    """
    from itps_jax import Nudge

    s = np.asarray(sketch, np.float32)
    corr = s[:op_start_index(s, cap, grid) + 1]
    return Nudge(corr[-max_len:] if max_len else corr)
