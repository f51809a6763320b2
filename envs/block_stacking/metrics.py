"""Block-stacking metrics as the paper defines them (§IV-B, Table "Block Stacking Results").

A trial is one interaction: the user sketches toward an intended cube, the method returns a
batch of samples, and the sample closest to the sketch (least L2 over the steps the stroke
spans, :func:`sample_l2`: the reach to the grasp, :data:`SKETCH_STEPS`) is the one executed.

* **TA** (task alignment): the executed sample goes for the intended cube (AS + AF).
* **CS** (constraint satisfaction): executing it succeeds, whatever cube it went for (AS + MS).
* **AS / AF / MS / MF**: aligned success, aligned failure, misaligned success, misaligned
  failure -- the four combinations; they sum to 1 over trials.
* **collision**: the share of a trial's samples whose gripper path collides with the scene
  (:func:`envs.block_stacking.plan_collision`), averaged over trials, as in the maze.

What a sample "goes for" (:func:`targeted_block`): the cube under the gripper where the sample
first commands a close (else at its last step): among the cubes whose centre lies within
``TARGET_RADIUS`` of that point in ``x, y``, the one nearest in ``z`` (a tower's top cube for a
gripper above it); ``-1`` when none is.

Success (:func:`pick_success`) is decided by physics: after the executed actions, the gripper
holds (the grasp weld, :mod:`envs.tabletop.grasp`) the cube the sample went for, and every other
cube is within ``DISTURB_TOL`` of where it started and upright. The metric functions are pure
numpy over executed outcomes, so they are tested on hand-made arrays.

Example:
    >>> outcome_rates(np.array([True, True, False, False]), np.array([True, False, True, False]))["as"]
    0.25
"""

from __future__ import annotations

import numpy as np

from envs.block_stacking.planner import MOVE_SEGMENTS
from itps_jax.objectives import mean_l2, sketch_targets

__all__ = [
    "DISTURB_TOL",
    "OUTCOMES",
    "SKETCH_STEPS",
    "TARGET_RADIUS",
    "UPRIGHT_COS",
    "aligned",
    "close_point",
    "closest_sample",
    "collision_rate",
    "outcome_rates",
    "outcomes",
    "pick_success",
    "sample_l2",
    "stroke_steps",
    "targeted_block",
]

#: How far (m, in x and y) a cube's centre may be from the close point to count as targeted.
TARGET_RADIUS = 0.03
#: Largest displacement (m) of a cube that was not picked for the pick to count as clean.
DISTURB_TOL = 0.015
#: Least cosine between a cube's z axis and the world's for it to be upright (about 15 degrees).
UPRIGHT_COS = float(np.cos(np.deg2rad(15.0)))
#: The four outcome keys, in the paper's order.
OUTCOMES = ("as", "af", "ms", "mf")
#: Executed steps a user's stroke spans: a demonstrated move's reach from rest to the grasp
#: pose (transfer above the cube, descend, settle), which is as long as its reach from the lift
#: to the release pose (transfer, lower, settle). What follows (close and lift, or open and
#: retreat) is left to the policy, as the stroke ends at the cube.
SKETCH_STEPS = sum(n for _, n, _ in MOVE_SEGMENTS[0:3])


def stroke_steps(n_action_steps: int) -> int:
    """Executed steps a stroke spans (:data:`SKETCH_STEPS`, at most the plan's ``n_action_steps``):
    the ``steps`` of the scene's :class:`itps_jax.Sketch` and of :func:`sample_l2`."""
    return min(SKETCH_STEPS, int(n_action_steps))


def sample_l2(samples: np.ndarray, sketch: np.ndarray) -> np.ndarray:
    """Mean L2 (m) of each sample's xyz to the stroke over the steps it spans: ``(..., B)``.

    The stroke, resampled to :func:`stroke_steps` points, is compared with the first that many
    actions (:func:`itps_jax.objectives.sketch_targets`), as ``itps_jax.steer`` ranks samples
    for the scene's Sketch.

    Args:
        samples: ``(..., B, T, D >= 3)`` actions; only ``[..., :3]`` is compared.
        sketch: ``(L, 3)`` points.
    """
    samples = np.asarray(samples, np.float64)[..., :3]
    t_len = samples.shape[-2]
    target, mask = sketch_targets(np.asarray(sketch, np.float64), t_len, stroke_steps(t_len))
    return np.asarray(mean_l2(samples, target, mask, xp=np))


def closest_sample(l2: np.ndarray) -> np.ndarray:
    """Index of the least-L2 sample per trial, ``(N, B) -> (N,)``; a non-finite L2 never wins."""
    l2 = np.where(np.isfinite(l2), l2, np.inf)
    return np.argmin(l2, axis=-1)


def close_point(samples: np.ndarray) -> np.ndarray:
    """Where each sample first closes the gripper (its last point if it never does): ``(..., 3)``.

    Args:
        samples: ``(..., T, 4)`` actions (xyz target, grip > 0.5 closes).
    """
    samples = np.asarray(samples, np.float64)
    closes = samples[..., 3] > 0.5
    first = np.where(closes.any(-1), closes.argmax(-1), samples.shape[-2] - 1)
    return np.take_along_axis(samples[..., :3], first[..., None, None], axis=-2)[..., 0, :]


def targeted_block(samples: np.ndarray, block_pos: np.ndarray) -> np.ndarray:
    """The cube each sample goes for (see the module docstring): ``(..., B)`` int, -1 for none.

    Args:
        samples: ``(..., B, T, 4)`` actions (xyz target, grip > 0.5 closes).
        block_pos: ``(..., K, 3)`` cube centres (one layout per leading index).
    """
    point = close_point(samples)
    blocks = np.asarray(block_pos, np.float64)[..., None, :, :]            # (..., 1, K, 3)
    dxy = np.linalg.norm(point[..., None, :2] - blocks[..., :2], axis=-1)   # (..., B, K)
    dz = np.abs(point[..., None, 2] - blocks[..., 2])
    score = np.where(dxy <= TARGET_RADIUS, dz, np.inf)
    return np.where(np.isfinite(score).any(-1), score.argmin(-1), -1)


def aligned(chosen_target: np.ndarray, intended: np.ndarray) -> np.ndarray:
    """TA per trial: the executed sample goes for the intended cube, ``(N,)`` bool."""
    chosen_target, intended = np.asarray(chosen_target), np.asarray(intended)
    return (chosen_target == intended) & (intended >= 0)


def pick_success(start_qpos: np.ndarray, end_qpos: np.ndarray, held: np.ndarray,
                 target: np.ndarray, num_blocks: int = 4) -> np.ndarray:
    """Whether each executed pick succeeded by the physics' account, ``(N,)`` bool.

    Args:
        start_qpos: ``(N, nq)`` scene configurations before execution (gripper xyz, then a
            free joint per cube, :mod:`envs.block_stacking.scene`).
        end_qpos: ``(N, nq)`` after execution.
        held: ``(N,)`` the cube the grasp weld holds at the end, -1 for none.
        target: ``(N,)`` the cube the executed sample went for (:func:`targeted_block`).
        num_blocks: cubes in the scene.
    """
    start = np.asarray(start_qpos, np.float64)[:, 3:3 + 7 * num_blocks].reshape(-1, num_blocks, 7)
    end = np.asarray(end_qpos, np.float64)[:, 3:3 + 7 * num_blocks].reshape(-1, num_blocks, 7)
    held, target = np.asarray(held), np.asarray(target)
    others = np.arange(num_blocks)[None] != held[:, None]
    moved = np.linalg.norm(end[..., :3] - start[..., :3], axis=-1) > DISTURB_TOL
    x, y = end[..., 4], end[..., 5]
    z_axis_up = 1.0 - 2.0 * (x * x + y * y)     # world z of the cube's z axis (unit quaternion)
    tipped = z_axis_up < UPRIGHT_COS
    disturbed = ((moved | tipped) & others).any(-1)
    return (held >= 0) & (held == target) & ~disturbed


def outcome_rates(is_aligned: np.ndarray, success: np.ndarray) -> dict[str, float]:
    """TA, CS, AS, AF, MS, MF as fractions of the trials (the paper's table rows).

    Args:
        is_aligned: ``(N,)`` bool, TA per trial.
        success: ``(N,)`` bool, CS per trial.
    """
    a, s = np.asarray(is_aligned, bool), np.asarray(success, bool)
    if a.shape != s.shape or a.ndim != 1 or a.size == 0:
        raise ValueError(f"need two non-empty (N,) arrays of one shape, got {a.shape} and {s.shape}")
    per = outcomes(a, s)
    return {"ta": float(a.mean()), "cs": float(s.mean()), **{k: float(v.mean()) for k, v in per.items()}}


def outcomes(is_aligned: np.ndarray, success: np.ndarray) -> dict[str, np.ndarray]:
    """The four per-trial outcome indicators ``{as, af, ms, mf: (N,) bool}`` (exactly one is true)."""
    a, s = np.asarray(is_aligned, bool), np.asarray(success, bool)
    return {"as": a & s, "af": a & ~s, "ms": ~a & s, "mf": ~a & ~s}


def collision_rate(collided: np.ndarray) -> float:
    """Mean over trials of the share of colliding samples, ``(N, B) -> ()``."""
    return float(np.mean(np.asarray(collided, bool)))
