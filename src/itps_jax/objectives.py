"""Alignment objectives ξ(τ, z) (paper §II-A) as small factories returning cost functions.

Each factory takes an interaction already in the space the trajectories live in (the samplers
work in the policy's normalised action space) and returns ``cost(tau) -> (...,)`` over
trajectories ``tau`` of shape ``(..., T, D)``, D = 2 or 3. Costs compose by addition
(:func:`combine`), and their gradient with respect to ``tau`` is the alignment gradient δ of
Algorithm 1, line 5.

Interactions of any length are resampled to the horizon on the host (:func:`resample_sketch`) so
the compiled sampler sees fixed shapes: a new sketch never recompiles.
"""

from __future__ import annotations

from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

__all__ = [
    "Objective",
    "mean_l2",
    "point",
    "sketch",
    "correction",
    "avoid",
    "combine",
    "resample_sketch",
    "sketch_targets",
    "apply_correction",
    "safe_norm",
]

Objective = Callable[[jax.Array], jax.Array]


def safe_norm(x: jax.Array, axis: int = -1) -> jax.Array:
    """Euclidean norm whose gradient at 0 is 0 (torch's choice) instead of NaN."""
    sq = jnp.sum(x * x, axis=axis)
    pos = sq > 0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, sq, 1.0)), 0.0)


def mean_l2(traj, target, mask=None, dims=None, xp=jnp):
    """The alignment distance: mean over the masked steps of ‖traj_t − target_t‖₂.

    This is the one definition of the distance every objective, the returned ``cost`` of
    :func:`itps_jax.steer` and the benchmarks' L2 metrics use.

    Args:
      traj: ``(..., T, D)`` trajectories.
      target: ``(T, D)`` (or broadcastable) targets.
      mask: ``(T,)`` booleans, the steps that count (default: all).
      dims: ``(D,)`` booleans, the action dimensions the distance sees (default: all), e.g. the
        xyz of an xyz + grip action.
      xp: the array namespace: ``jax.numpy`` (default, differentiable; the gradient at 0 is 0)
        or ``numpy`` (host metrics, in the input's dtype).

    Returns:
      ``(...,)`` distances.

    Example:
      >>> float(mean_l2(jnp.ones((4, 2)), jnp.zeros((4, 2))))  # doctest: +ELLIPSIS
      1.414...
    """
    diff = traj - target
    if dims is not None:
        diff = diff * xp.asarray(dims).astype(diff.dtype)
    norm = safe_norm(diff) if xp is jnp else xp.sqrt(xp.sum(diff * diff, axis=-1))
    if mask is None:
        return xp.mean(norm, axis=-1)
    w = xp.asarray(mask).astype(norm.dtype)
    return xp.sum(norm * w, axis=-1) / xp.maximum(xp.sum(w), 1.0)


def point(target: jax.Array) -> Objective:
    """ξ_point: mean over the horizon of ‖s_t − z‖₂ (paper Eq. 1).

    Args:
      target: the point ``(D,)``.

    Example:
      >>> cost = point(jnp.zeros(2))
      >>> float(cost(jnp.ones((4, 2))))  # doctest: +ELLIPSIS
      1.414...
    """
    target = jnp.asarray(target)
    return lambda tau: mean_l2(tau, target)


def sketch(path: jax.Array) -> Objective:
    """ξ_sketch: mean over the horizon of ‖s_t − z_t‖₂ to a sketch resampled to the horizon.

    The paper's Eq. 2 writes a sum; the published code takes the mean, which only rescales β.

    Args:
      path: the sketch resampled to the trajectory length, ``(T, D)`` (see
        :func:`resample_sketch`).
    """
    path = jnp.asarray(path)
    return lambda tau: mean_l2(tau, path)


def correction(states: jax.Array, mask: jax.Array | None = None, dims: jax.Array | None = None) -> Objective:
    """A smooth surrogate of ξ_nudge (paper Eq. 3): mean ‖s_t − z_t‖₂ over the corrected steps.

    Eq. 3 is 0 on trajectories whose first k states equal the correction and ∞ elsewhere; its
    exact minimiser is :func:`apply_correction`. This surrogate has the same zero set and a
    usable gradient, so a correction can also guide GD or SS. With a mask it is also the
    masked form of :func:`point` and :func:`sketch` (``steer`` builds all three this way).

    Args:
      states: the correction padded to the horizon, ``(T, D)``.
      mask: ``(T,)`` booleans, True on the k corrected steps (default: all).
      dims: ``(D,)`` booleans, the dimensions it constrains (default: all).
    """
    states = jnp.asarray(states)
    mask = jnp.ones(states.shape[:-1], bool) if mask is None else jnp.asarray(mask, bool)
    return lambda tau: mean_l2(tau, states, mask, dims)


def avoid(path: jax.Array, radius: float, dims: jax.Array | None = None) -> Objective:
    """ξ_avoid, "not this way" (a negative goal, as DynaGuide steers away from one): the mean over
    the horizon of how near each state runs to the avoided path, ``exp(−d_t² / 2r²)`` with ``d_t``
    the distance from ``s_t`` to the path's nearest point -- 1 on the path, about 0 beyond a few
    radii. Not matched step by step: a plan is penalised wherever it passes near the path.

    Compose it with what the user does want through :func:`combine` (the weight sets how hard
    "not this way" counts against "this way") and pass the sum to ``itps_jax.steer(objective=...)``.

    Args:
      path: ``(L, D)`` the states to keep away from (one point, ``(1, D)``, avoids a region).
      radius: ``r`` > 0, how near counts, in the trajectories' (normalised) units.
      dims: ``(D,)`` booleans, the dimensions it measures (default: all).

    Raises:
      ValueError: a radius that is not a positive finite number, or an empty path.

    Example:
      >>> cost = avoid(jnp.zeros((1, 2)), radius=0.1)
      >>> [round(float(cost(jnp.full((4, 2), v))), 3) for v in (0.0, 0.1, 1.0)]
      [1.0, 0.368, 0.0]
    """
    if not (isinstance(radius, (int, float)) and np.isfinite(radius) and radius > 0):
        raise ValueError(f"radius must be a positive finite number, got {radius!r}")
    path = jnp.asarray(path)
    if path.ndim != 2 or path.shape[0] < 1:
        raise ValueError(f"path must be (L, D) with L >= 1, got shape {tuple(path.shape)}")
    w = None if dims is None else jnp.asarray(dims).astype(path.dtype)

    def cost(tau):
        diff = tau[..., :, None, :] - path                                  # (..., T, L, D)
        if w is not None:
            diff = diff * w
        d2 = jnp.min(jnp.sum(diff * diff, axis=-1), axis=-1)                # (..., T)
        return jnp.mean(jnp.exp(-d2 / (2.0 * radius**2)), axis=-1)

    return cost


def combine(*objectives: Objective, weights=None) -> Objective:
    """The weighted sum of objectives (an EBM product q₁q₂ in the sampler's view)."""
    weights = (1.0,) * len(objectives) if weights is None else tuple(weights)
    if len(weights) != len(objectives):
        raise ValueError(f"Got {len(weights)} weights for {len(objectives)} objectives.")

    def cost(tau):
        return sum(w * o(tau) for w, o in zip(weights, objectives))

    return cost


def resample_sketch(path, length: int) -> np.ndarray:
    """Uniformly resamples a sketch ``(L, D)`` to ``(length, D)`` by integer indices.

    As the published code: indices ``floor(linspace(0, L − 1, length))`` into the sketch, so the
    first and last points are kept and no new points are interpolated.

    Example:
      >>> resample_sketch(np.arange(5.0)[:, None], 3)[:, 0].tolist()
      [0.0, 2.0, 4.0]
    """
    path = np.asarray(path)
    idx = np.linspace(0, path.shape[0] - 1, length).astype(np.int64)
    return path[idx]


def sketch_targets(path, length: int, steps=None, offset: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Per-step targets and mask of a sketch over a window of ``length`` steps.

    ``steps=None`` (the published rule): the sketch spans the whole window, resampled to
    ``length`` (:func:`resample_sketch`), every step counting; ``offset`` is ignored. Otherwise it
    spans ``steps`` executed steps: resampled to ``steps``, it fills window steps ``offset`` to
    ``offset + steps`` (clipped to the window), and only those count -- a stroke to a grasp
    constrains the reach and leaves what follows the grasp free. A DP's plan window has the
    executed steps from ``n_obs_steps - 1`` on (``offset``), the executed actions from 0.

    Args:
      path: ``(L, D)`` sketch points.
      length: steps of the window (the horizon for a plan, T for executed actions).
      steps: executed steps the sketch spans (≥ 1), or None.
      offset: the window step of the first executed step.

    Returns:
      ``(target (length, D), mask (length,) bool)``; unmasked targets are zeros.

    Example:
      >>> t, m = sketch_targets(np.arange(3.0)[:, None], 4, steps=2, offset=1)
      >>> t[:, 0].tolist(), m.tolist()
      ([0.0, 0.0, 2.0, 0.0], [False, True, True, False])
    """
    path = np.asarray(path)
    if steps is None:
        return resample_sketch(path, length), np.ones(length, bool)
    steps = int(steps)
    if steps < 1:
        raise ValueError(f"a sketch spans at least one step, got steps={steps}")
    span = resample_sketch(path, steps)
    target = np.zeros((length,) + path.shape[1:], path.dtype)
    mask = np.zeros(length, bool)
    n = max(0, min(steps, length - offset))
    target[offset:offset + n], mask[offset:offset + n] = span[:n], True
    return target, mask


def apply_correction(tau: jax.Array, states: jax.Array, k) -> jax.Array:
    """Overwrites the first ``k`` steps of ``tau (…, T, D)`` with ``states (T, D)`` (Eq. 4)."""
    t = jnp.arange(tau.shape[-2])
    return jnp.where((t < k)[:, None], states, tau)
