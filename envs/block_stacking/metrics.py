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
cube is within ``DISTURB_TOL`` of where it started and upright
(:func:`envs.block_stacking.success.upright`, the one rule the tower and place checks use too).

A **place trial** (the gripper starts holding a cube; the user sketches to where it should go,
on top of another cube) reads the same way with the release in place of the grasp: a sample
goes for the cube it puts the held one on (:func:`placed_on`: under the point where it first
commands an open, the cube whose top is nearest in ``z``; ``-1``, the table, when no cube is
under it), and succeeds (:func:`place_success`) when, after execution, the gripper holds
nothing, the cube it held rests where the sample put it (on top of that cube,
:func:`envs.block_stacking.success.on_top`, or upright on the table,
:func:`~envs.block_stacking.success.on_table`: the demonstrations put cubes on both), and every
other cube is undisturbed and upright.
The metric functions are pure numpy over executed outcomes, so they are tested on hand-made
arrays.

Example:
    >>> outcome_rates(np.array([True, True, False, False]), np.array([True, False, True, False]))["as"]
    0.25
"""

from __future__ import annotations

import numpy as np

from envs.block_stacking.planner import MOVE_SEGMENTS
from envs.block_stacking.scene import CUBE_HALF
from envs.block_stacking.success import on_table, on_top, upright
from itps_jax.objectives import mean_l2, sketch_targets

__all__ = [
    "DISTURB_TOL",
    "OUTCOMES",
    "SKETCH_STEPS",
    "SPANS",
    "TARGET_RADIUS",
    "aligned",
    "batch_holds",
    "close_point",
    "closest_sample",
    "executed_sample",
    "collision_rate",
    "outcome_rates",
    "outcomes",
    "pick_success",
    "place_success",
    "placed_on",
    "release_point",
    "sample_l2",
    "stroke_steps",
    "targeted_block",
]

#: How far (m, in x and y) a cube's centre may be from the close point to count as targeted.
TARGET_RADIUS = 0.03
#: Largest displacement (m) of a cube that was not picked for the pick to count as clean.
DISTURB_TOL = 0.015
#: The four outcome keys, in the paper's order.
OUTCOMES = ("as", "af", "ms", "mf")
#: Executed steps a user's stroke spans: a demonstrated move's reach from rest to the grasp
#: pose (transfer above the cube, descend, settle), which is as long as its reach from the lift
#: to the release pose (transfer, lower, settle). What follows (close and lift, or open and
#: retreat) is left to the policy, as the stroke ends at the cube.
SKETCH_STEPS = sum(n for _, n, _ in MOVE_SEGMENTS[0:3])


#: What a stroke is matched against: ``"reach"``, the first :data:`SKETCH_STEPS` executed steps
#: (the reach to the grasp, where the stroke ends); ``"plan"``, every executed step, the stroke
#: resampled over the whole plan as the paper's Eq. 2 does.
SPANS = ("reach", "plan")


def stroke_steps(n_action_steps: int, span: str = "reach") -> int:
    """Executed steps a stroke spans: the ``steps`` of the scene's :class:`itps_jax.Sketch` and of
    :func:`sample_l2`. ``span`` (:data:`SPANS`): ``"reach"``, :data:`SKETCH_STEPS` (at most the
    plan's ``n_action_steps``); ``"plan"``, all ``n_action_steps``."""
    if span == "plan":
        return int(n_action_steps)
    if span != "reach":
        raise ValueError(f"span must be one of {SPANS}, got {span!r}")
    return min(SKETCH_STEPS, int(n_action_steps))


def sample_l2(samples: np.ndarray, sketch: np.ndarray, span: str = "reach") -> np.ndarray:
    """Mean L2 (m) of each sample's xyz to the stroke over the steps it spans: ``(..., B)``.

    The stroke, resampled to :func:`stroke_steps` points (``span``), is compared with the first
    that many actions (:func:`itps_jax.objectives.sketch_targets`), as ``itps_jax.steer`` ranks
    samples for the scene's Sketch.

    Args:
        samples: ``(..., B, T, D >= 3)`` actions; only ``[..., :3]`` is compared.
        sketch: ``(L, 3)`` points.
        span: see :data:`SPANS`.
    """
    samples = np.asarray(samples, np.float64)[..., :3]
    t_len = samples.shape[-2]
    target, mask = sketch_targets(np.asarray(sketch, np.float64), t_len, stroke_steps(t_len, span))
    return np.asarray(mean_l2(samples, target, mask, xp=np))


def closest_sample(l2: np.ndarray) -> np.ndarray:
    """Index of the least-L2 sample per trial, ``(N, B) -> (N,)``; a non-finite L2 never wins."""
    l2 = np.where(np.isfinite(l2), l2, np.inf)
    return np.argmin(l2, axis=-1)


def executed_sample(l2: np.ndarray, ranked: bool) -> np.ndarray:
    """Which sample of each batch is executed, ``(N, B) -> (N,)``.

    A method that reads the interaction executes the sample closest to it (the paper's "the
    conditional sample with the smallest L2 distance to the sketch", :func:`closest_sample`).
    One that does not (RS: "a trajectory sampled directly from the pre-trained model")
    executes an unranked sample: the first finite one of its batch (the batch is i.i.d., so
    the first is a random draw; a diverged one is drawn again), the first when none is finite.
    """
    l2 = np.asarray(l2)
    if ranked:
        return closest_sample(l2)
    finite = np.isfinite(l2)
    return np.where(finite.any(-1), finite.argmax(-1), 0)


def _first_point(samples: np.ndarray, closed: bool) -> np.ndarray:
    samples = np.asarray(samples, np.float64)
    hit = (samples[..., 3] > 0.5) == closed
    first = np.where(hit.any(-1), hit.argmax(-1), samples.shape[-2] - 1)
    return np.take_along_axis(samples[..., :3], first[..., None, None], axis=-2)[..., 0, :]


def close_point(samples: np.ndarray) -> np.ndarray:
    """Where each sample first closes the gripper (its last point if it never does): ``(..., 3)``.

    Args:
        samples: ``(..., T, 4)`` actions (xyz target, grip > 0.5 closes).
    """
    return _first_point(samples, True)


def release_point(samples: np.ndarray) -> np.ndarray:
    """Where each sample first opens the gripper (its last point if it never does): ``(..., 3)``."""
    return _first_point(samples, False)


def placed_on(samples: np.ndarray, block_pos: np.ndarray, held: np.ndarray) -> np.ndarray:
    """The cube each sample puts the held cube on (see the module docstring): ``(..., B)`` int, -1 for none.

    Args:
        samples: ``(..., B, T, 4)`` actions.
        block_pos: ``(..., K, 3)`` cube centres (one layout per leading index).
        held: ``(...)`` int, the held cube (never a destination).
    """
    return _cube_at(release_point(samples), block_pos, 2 * CUBE_HALF, held)


def _cube_at(point: np.ndarray, block_pos: np.ndarray, z_offset: float = 0.0, exclude=None) -> np.ndarray:
    """The cube "at" each point ``(..., B, 3)``: among the cubes (but ``exclude``, ``(...)`` int)
    whose centre lies within TARGET_RADIUS of it in ``x, y``, the one whose centre raised by
    ``z_offset`` is nearest in ``z``; -1 for none. ``(..., B)`` int."""
    blocks = np.asarray(block_pos, np.float64)[..., None, :, :]            # (..., 1, K, 3)
    dxy = np.linalg.norm(point[..., None, :2] - blocks[..., :2], axis=-1)   # (..., B, K)
    dz = np.abs(point[..., None, 2] - (blocks[..., 2] + z_offset))
    near = dxy <= TARGET_RADIUS
    if exclude is not None:
        near &= np.arange(blocks.shape[-2]) != np.asarray(exclude)[..., None, None]
    score = np.where(near, dz, np.inf)
    return np.where(np.isfinite(score).any(-1), score.argmin(-1), -1)


def targeted_block(samples: np.ndarray, block_pos: np.ndarray) -> np.ndarray:
    """The cube each sample goes for (see the module docstring): ``(..., B)`` int, -1 for none.

    Args:
        samples: ``(..., B, T, 4)`` actions (xyz target, grip > 0.5 closes).
        block_pos: ``(..., K, 3)`` cube centres (one layout per leading index).
    """
    return _cube_at(close_point(samples), block_pos)


def aligned(chosen_target: np.ndarray, intended: np.ndarray) -> np.ndarray:
    """TA per trial: the executed sample goes for the intended cube, ``(N,)`` bool."""
    chosen_target, intended = np.asarray(chosen_target), np.asarray(intended)
    return (chosen_target == intended) & (intended >= 0)


def batch_holds(targets: np.ndarray, intended: np.ndarray) -> np.ndarray:
    """Whether each trial's batch holds a sample that goes for the intended cube, ``(N,)`` bool.

    Args:
        targets: ``(N, B)`` the cube each sample goes for (:func:`targeted_block`, or
            :func:`placed_on` in a place trial), -1 for none.
        intended: ``(N,)`` the cube the user asked for.

    Example:
      >>> batch_holds(np.array([[0, 1, -1], [2, 2, 2]]), np.array([1, 0])).tolist()
      [True, False]
    """
    targets, intended = np.asarray(targets), np.asarray(intended)
    return ((targets == intended[:, None]) & (intended[:, None] >= 0)).any(-1)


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
    start, end = _free(start_qpos, num_blocks), _free(end_qpos, num_blocks)
    held, target = np.asarray(held), np.asarray(target)
    others = np.arange(num_blocks)[None] != held[:, None]
    return (held >= 0) & (held == target) & ~_disturbed(start, end, others)


def _disturbed(start: np.ndarray, end: np.ndarray, others: np.ndarray) -> np.ndarray:
    """Whether any cube of ``others`` ``(N, K)`` moved beyond DISTURB_TOL or tipped: ``(N,)``."""
    moved = np.linalg.norm(end[..., :3] - start[..., :3], axis=-1) > DISTURB_TOL
    tipped = ~np.asarray(upright(end[..., 3:7]), bool)
    return ((moved | tipped) & others).any(-1)


def _free(qpos: np.ndarray, num_blocks: int) -> np.ndarray:
    return np.asarray(qpos, np.float64)[:, 3:3 + 7 * num_blocks].reshape(-1, num_blocks, 7)


def place_success(start_qpos: np.ndarray, end_qpos: np.ndarray, held_end: np.ndarray, moved: np.ndarray,
                  onto: np.ndarray, num_blocks: int = 4) -> np.ndarray:
    """Whether each executed place succeeded by the physics' account, ``(N,)`` bool.

    Args:
        start_qpos, end_qpos: ``(N, nq)`` before and after execution.
        held_end: ``(N,)`` the cube held at the end, -1 for none.
        moved: ``(N,)`` the cube held at the start (the one being placed).
        onto: ``(N,)`` the cube the executed sample put it on (:func:`placed_on`; -1: the table).
        num_blocks: cubes in the scene.

    A place onto a cube succeeds when the placed cube ends on top of it; a place onto the table
    (``onto == -1``), when it ends upright on the table. Either way the gripper must have let go
    and every other cube must be undisturbed and upright.
    """
    start, end = _free(start_qpos, num_blocks), _free(end_qpos, num_blocks)
    moved, onto, held_end = np.asarray(moved), np.asarray(onto), np.asarray(held_end)
    idx = np.arange(len(end))
    top, below = end[idx, moved], end[idx, np.maximum(onto, 0)]
    stacked = np.asarray(on_top(top[:, :3], top[:, 3:], below[:, :3], below[:, 3:]), bool)
    tabled = np.asarray(on_table(top[:, :3], top[:, 3:]), bool)
    rests = np.where(onto >= 0, (onto != moved) & stacked, tabled)
    others = np.arange(num_blocks)[None] != moved[:, None]
    return (held_end < 0) & rests & ~_disturbed(start, end, others)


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
