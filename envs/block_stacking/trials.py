"""Block-stacking steering trials and the synthetic user who draws their 3-D sketches.

The paper's users sketched in VR after watching the policy's unconditional rollouts (§IV-B);
those trials are not public. :func:`synthesize_trials` stands in for the user:

1. **The scene.** A state the demonstrations visit: the scripted planner
   (:func:`envs.block_stacking.plan_episodes`) runs 0-3 random moves from a random layout, so
   trials see single cubes and partial towers; the gripper is where the last move left it (above
   the workspace centre before the first), open, holding nothing.
2. **What the user wants.** A *clear* cube (nothing on it) to pick next. With ``samples_fn``
   (the policy's unconditional samples from that state) the user first watches them, as the
   paper's users watched the rollouts before sketching, and asks for the clear cube that batch
   goes for least (:func:`choose_cube`, rule ``"least_visited"``: one it never goes for, where
   there is one); the benchmark then ranks a fresh batch, as a person's next call would.
   ``trials.jsonl`` used the earlier rule ``"miss_share"`` (any clear cube at most
   :data:`MISS_SHARE` of the batch goes for). Without a policy the cube is uniform among the clear
   ones, and the trial says so (``choice = "uniform_clear"``).
3. **The stroke.** From near the gripper to near the cube's centre (the grasp point), drawn
   the way a hand draws: a quadratic curve whose middle is lifted by 0-8 cm and bowed sideways
   by ~4 cm, start and end off by ~1 cm (the end a little high, ~1 cm), uneven pen speed
   (minimum-jerk timing with jitter), and a 2 mm tremor. With probability ``p_cut`` the stroke
   is drawn low through another cube (its middle passes that cube's centre), as a hurried user
   does: 0 in the paper's protocol, 1 in the cutting stress set, :data:`P_CUT` in
   ``trials.jsonl``; ``cuts`` records whether any point of the stroke lies inside another cube,
   whichever the cause.

Trials are JSON lines, one object each: ``qpos`` (31,) the scene configuration
(:mod:`envs.block_stacking.scene`), ``grip`` the gripper's last command, ``sketch`` (L, 3),
``intended_block`` (0-3, :data:`envs.block_stacking.BLOCK_NAMES`), ``target`` (3,) its grasp
point, ``placement`` (3,) or ``null`` where the cube should go (``null``: a pick trial),
``choice`` and ``cuts``. Trials drawn without a policy (the intended cube uniform among the
clear ones)::

    python -m envs.block_stacking.trials --n 100 --seed 0 --out trials_uniform.jsonl

and the shipped trial sets, whose user first watches the shipped DP's 32 unconditional samples
(100 DDPM steps, seed 0): the paper's protocol (``paper_trials.jsonl``), its cutting stress set
(``cutting_trials.jsonl``: every stroke drawn through another cube) and the earlier set
(``trials.jsonl``: rule ``miss_share``, 10 DDIM steps, ``p_cut`` 0.3)::

    python -m envs.block_stacking.trials --n 100 --seed 0 --policy block_stacking_dp --out envs/block_stacking/data/paper_trials.jsonl
    python -m envs.block_stacking.trials --n 100 --seed 0 --policy block_stacking_dp --p-cut 1 --out envs/block_stacking/data/cutting_trials.jsonl
    python -m envs.block_stacking.trials --n 100 --seed 0 --policy block_stacking_dp --rule miss_share --p-cut 0.3 --steps 10 --scheduler DDIM --out envs/block_stacking/data/trials.jsonl

``--place`` draws place trials instead (:func:`synthesize_place_trials`: the gripper holds a cube,
the user wants it put on another; ``envs/block_stacking/data/place_trials.jsonl`` holds 100, drawn
by the paper's protocol: ``--n 100 --seed 0 --policy block_stacking_dp --place``).

The scene states are in the planner style of the shipped policy's demonstrations
(:data:`envs.block_stacking.planner.DEMO_STYLE`, ``--planner``): the layouts are the same in every
style, the gripper's height where the last move left it is not.

Example:
    >>> trials = synthesize_trials(4, seed=0)
    >>> trials[0].sketch.shape[1], trials[0].choice
    (3, 'uniform_clear')
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path
from typing import Callable, Optional, Sequence

import numpy as np

from envs.block_stacking.metrics import targeted_block
from envs.block_stacking.planner import DEMO_STYLE, STYLES
from envs.block_stacking.scene import (ACTION_BOUNDS, BLOCK_NAMES, CUBE_HALF, NUM_BLOCKS, WORKSPACE, observation_vector,
                                       policy_env_dim, policy_inputs)
from envs.storage import json_array
from envs.tabletop.gripper import TIP_CLEARANCE, WORKSPACE_HALF, Z_RANGE
from itps_jax.checkpoints import atomic_write_bytes
from itps_jax.schedules import SCHEDULERS

__all__ = ["CUTTING_PATH", "DEFAULT_PATH", "MISS_SHARE", "MIXED_PATH", "P_CUT", "RULES", "choose_cube", "clear_blocks", "cube_under",
           "draw_reach_stroke", "draw_stroke", "lift_as_reach", "lift_linear", "load_trials",
           "observation_now", "pinned_stroke", "place_states", "policy_samples_fn", "reach_stacks",
           "reach_stroke", "save_trials", "sketch_cuts", "straight_stroke", "synthesize_place_trials",
           "synthesize_trials", "Trial", "trial_observation", "trial_states"]

#: The shipped pick trials of the paper's protocol (the pick task's default).
DEFAULT_PATH = Path(__file__).parent / "data" / "paper_trials.jsonl"
#: Its stress set: the same states and user (94 of the 100 asks the same), every stroke drawn
#: through another cube.
CUTTING_PATH = DEFAULT_PATH.parent / "cutting_trials.jsonl"
#: The earlier pick trials: rule ``"miss_share"``, 30% of the strokes drawn through another cube.
MIXED_PATH = DEFAULT_PATH.parent / "trials.jsonl"
#: A cube at most this share of the unconditional samples go for counts as "mostly missed".
MISS_SHARE = 0.25
#: Probability that the stroke is drawn through another cube, in ``trials.jsonl`` and
#: ``place_trials.jsonl`` (the paper's protocol draws none on purpose: ``p_cut=0``).
P_CUT = 0.3
#: How the synthetic user chooses the cube to ask for (:func:`choose_cube`).
RULES = ("least_visited", "miss_share")
# Margin (m) around a cube inside which a sketch point counts as cutting through it.
_CUT_MARGIN = 0.005
# A probe height above any tower: the target rule then picks the top cube under the probe.
_ABOVE = 10.0


@dataclasses.dataclass(frozen=True)
class Trial:
    """One steering trial (metres, the scene's frame).

    Attributes:
      qpos: ``(31,)`` gripper xyz, then each cube's centre and quaternion ``(w, x, y, z)``.
      grip: the gripper's last command (0 open).
      sketch: ``(L, 3)`` the user's stroke, in drawing order.
      intended_block: the cube the user wants picked; in a place trial, the cube the user wants
        the held cube put on.
      target: ``(3,)`` that cube's grasp point (its centre); in a place trial, the place point.
      placement: ``(3,)`` where the user wants the held cube put (a place trial: the gripper
        starts closed on it, :attr:`held`), or ``None`` for a pick trial.
      choice: how the cube was chosen: ``"uniform_clear"`` or ``"missed_by_samples"`` (or
        ``"person"``, a trial recorded in the app).
      cuts: whether the stroke passes through another cube.
    """

    qpos: np.ndarray
    grip: float
    sketch: np.ndarray
    intended_block: int
    target: np.ndarray
    placement: Optional[np.ndarray]
    choice: str
    cuts: bool

    @property
    def gripper_pos(self) -> np.ndarray:
        """``(3,)`` the gripper's position."""
        return self.qpos[0:3]

    @property
    def block_pos(self) -> np.ndarray:
        """``(4, 3)`` the cubes' centres."""
        return self.qpos[3:3 + 7 * NUM_BLOCKS].reshape(NUM_BLOCKS, 7)[:, 0:3]

    @property
    def block_quat(self) -> np.ndarray:
        """``(4, 4)`` the cubes' orientations."""
        return self.qpos[3:3 + 7 * NUM_BLOCKS].reshape(NUM_BLOCKS, 7)[:, 3:7]

    @property
    def held(self) -> int:
        """The cube the gripper holds at the start (a place trial's), -1 for none: with the grip
        closed, the cube whose centre is at the grasp point (within 1 mm)."""
        if self.grip <= 0.5:
            return -1
        d = np.linalg.norm(self.block_pos - self.gripper_pos, axis=-1)
        return int(d.argmin()) if d.min() < 1e-3 else -1


def clear_blocks(block_pos: np.ndarray) -> np.ndarray:
    """Which cubes have nothing on top, ``(K, 3) -> (K,)`` bool."""
    p = np.asarray(block_pos)
    dxy = np.linalg.norm(p[:, None, :2] - p[None, :, :2], axis=-1)
    above = (dxy < 2 * CUBE_HALF) & (p[None, :, 2] > p[:, None, 2] + CUBE_HALF)   # [k, j]: j on k
    return ~above.any(axis=1)


def sketch_cuts(sketch: np.ndarray, block_pos: np.ndarray, intended: int) -> bool:
    """Whether a stroke passes through a cube other than ``intended`` (upright cubes, 5 mm margin)."""
    s = np.asarray(sketch)[:, None, :]
    inside = (np.abs(s - np.asarray(block_pos)[None]) <= CUBE_HALF + _CUT_MARGIN).all(-1)   # (L, K)
    inside[:, intended] = False
    return bool(inside.any())


def draw_stroke(rng: np.random.Generator, start: np.ndarray, goal: np.ndarray,
                through: Optional[np.ndarray] = None) -> np.ndarray:
    """A hand-drawn 3-D stroke from near ``start`` to near ``goal`` (see the module docstring).

    Args:
        rng: numpy generator.
        start: ``(3,)`` where the hand starts (the gripper).
        goal: ``(3,)`` what it aims at (a grasp point).
        through: optional ``(3,)`` point the stroke's middle passes (a cube it cuts through).

    Returns:
        ``(L, 3)`` points, ``L`` in 16-40.
    """
    a = np.asarray(start, np.float64) + rng.normal(0.0, 0.01, 3)
    b = np.asarray(goal, np.float64) + np.concatenate([rng.normal(0.0, 0.008, 2), [rng.uniform(0.0, 0.02)]])
    if through is None:
        mid = (a + b) / 2
        d = (b - a)[:2]
        side = np.array([-d[1], d[0]]) / max(np.linalg.norm(d), 1e-6)
        mid[:2] += side * rng.normal(0.0, 0.04)
        mid[2] += rng.uniform(0.0, 0.08)
        ctrl = 2 * mid - (a + b) / 2       # the curve's middle (s = 1/2) lands on ``mid``
    else:
        ctrl = 2 * np.asarray(through, np.float64) - (a + b) / 2
    tau = _pen_times(rng)
    s = (tau ** 3 * (10 - 15 * tau + 6 * tau ** 2))[:, None]
    pts = (1 - s) ** 2 * a + 2 * s * (1 - s) * ctrl + s ** 2 * b
    return (pts + _tremor(rng, len(tau))).astype(np.float32)


def _pen_times(rng: np.random.Generator) -> np.ndarray:
    """A hand's uneven pen: ``L`` in 16-40 sorted times in [0, 1], evenly spaced plus jitter."""
    n = int(rng.integers(16, 41))
    return np.sort(np.clip(np.linspace(0, 1, n) + rng.normal(0, 0.3 / n, n), 0, 1))


def _tremor(rng: np.random.Generator, n: int) -> np.ndarray:
    """A hand's 2 mm tremor, ``(n, 3)``, smoothed over three points."""
    tremor = rng.normal(0.0, 0.002, (n, 3))
    return np.apply_along_axis(lambda c: np.convolve(c, np.ones(3) / 3, mode="same"), 0, tremor)


def draw_reach_stroke(rng: np.random.Generator, start: np.ndarray, goal: np.ndarray,
                      block_pos: np.ndarray, style: str = DEMO_STYLE) -> np.ndarray:
    """A hand-drawn trace of the demonstrated reach: :func:`reach_stroke` (of the planner style
    ``style``) from ``start``, drawn with :func:`draw_stroke`'s imprecision -- ends off by ~1 cm
    (the end a little high), the transfer bowed sideways by ~4 cm and lifted by 0-3 cm at its
    middle, uneven pen speed, tremor.

    The stroke of a user who draws the motion the policy's samples showed them, by hand.

    Returns:
        ``(L, 3)`` points, ``L`` in 16-40.
    """
    path = np.concatenate([np.asarray(start, np.float64)[None],
                           reach_stroke(start, goal, block_pos, style).astype(np.float64)])      # (23, 3)
    w = np.linspace(0.0, 1.0, len(path))[:, None]
    a_off = rng.normal(0.0, 0.01, 3)
    b_off = np.concatenate([rng.normal(0.0, 0.008, 2), [rng.uniform(0.0, 0.02)]])
    d = (np.asarray(goal, np.float64) - np.asarray(start, np.float64))[:2]
    side = np.array([-d[1], d[0]]) / max(np.linalg.norm(d), 1e-6)
    bump = np.sin(np.pi * w)
    path = path + (1 - w) * a_off + w * b_off
    path[:, :2] += bump * side * rng.normal(0.0, 0.04)
    path[:, 2:] += bump * rng.uniform(0.0, 0.03)
    tau = _pen_times(rng)
    u = np.linspace(0.0, 1.0, len(path))
    pts = np.stack([np.interp(tau, u, path[:, k]) for k in range(3)], axis=-1)
    return (pts + _tremor(rng, len(tau))).astype(np.float32)


def pinned_stroke(sketch: np.ndarray, start: np.ndarray, goal: np.ndarray) -> np.ndarray:
    """The stroke with its ends moved exactly onto ``start`` and ``goal``: each point shifted by
    the ends' offsets, blended linearly along the points (the curve's bow and tremor kept).

    Args:
        sketch: ``(L, 3)`` a stroke (L >= 2).
        start, goal: ``(3,)`` where its first and last points go.
    """
    s = np.asarray(sketch, np.float64)
    w = np.linspace(0.0, 1.0, len(s))[:, None]
    s = s + (1 - w) * (np.asarray(start, np.float64) - s[0]) + w * (np.asarray(goal, np.float64) - s[-1])
    return s.astype(np.float32)


def straight_stroke(start: np.ndarray, goal: np.ndarray, n: int = 30) -> np.ndarray:
    """A straight ``(n, 3)`` stroke from ``start`` to ``goal`` at minimum-jerk pace (both ends on them)."""
    tau = np.linspace(0.0, 1.0, n)[:, None]
    s = tau ** 3 * (10 - 15 * tau + 6 * tau ** 2)
    a, b = np.asarray(start, np.float64), np.asarray(goal, np.float64)
    return (a + (b - a) * s).astype(np.float32)


def reach_stacks(block_pos: np.ndarray, held: int, goal: np.ndarray) -> np.ndarray:
    """The cubes a reach to ``goal`` must travel over, for :func:`reach_stroke`'s travel height:
    those standing (the held cube, ``held`` >= 0, left out), and the goal itself (a place puts the
    held cube there, so the stack it tops grows by one)."""
    p = np.asarray(block_pos, np.float64)
    standing = np.delete(p, held, axis=0) if held >= 0 else p
    return np.vstack([standing, np.asarray(goal, np.float64)[None]])


def _travel_over(block_pos: np.ndarray) -> float:
    """The planner's travel height over the tallest of these cubes' stacks (their centres, (K, 3))."""
    from envs.block_stacking.planner import travel_height

    return float(travel_height(float(np.max(np.asarray(block_pos)[:, 2])) + CUBE_HALF))


def reach_stroke(start: np.ndarray, goal: np.ndarray, block_pos: np.ndarray, style: str = DEMO_STYLE) -> np.ndarray:
    """The demonstrated reach as a stroke: the scripted planner's first three segments of a move
    (:data:`envs.block_stacking.planner.MOVE_SEGMENTS`: over to above ``goal``, straight down,
    settle), one point per control step.

    This is the stroke of a user who traces the motion the demonstrations make, point for point
    (:data:`envs.block_stacking.metrics.SKETCH_STEPS` points). ``style`` is the planner's
    (:data:`envs.block_stacking.planner.STYLES`): "over" goes over at the travel height of the
    tallest stack now (a move that stacks the cube on the tallest stack travels one cube higher;
    the stroke, drawn before the destination is known, does not); "direct" goes near-straight to
    ``APPROACH`` above ``goal``, rising only over the stacks in the way.

    Args:
        start: ``(3,)`` the gripper.
        goal: ``(3,)`` the grasp point (the cube's centre).
        block_pos: ``(K, 3)`` the cubes' centres (the stacks).
        style: the planner style of the policy's demonstrations.
    """
    import jax.numpy as jnp

    from envs.block_stacking.planner import APPROACH, MOVE_SEGMENTS, minimum_jerk, pass_bump, transfer_path

    a, b = np.asarray(start, np.float64), np.asarray(goal, np.float64)
    above = b.copy()
    (_, n_over, _), (_, n_down, _), (_, n_settle, _) = MOVE_SEGMENTS[0:3]
    if style == "direct":
        above[2] += APPROACH
        # A cube at the goal itself (a place's goal, where reach_stacks puts the held cube) is
        # where the reach ends, not a stack in its way.
        in_way = ~np.all(np.abs(np.asarray(block_pos, np.float64) - b) < 1e-6, axis=1)
        bump = float(pass_bump(jnp.asarray(a, jnp.float32), jnp.asarray(above, jnp.float32),
                               jnp.asarray(_tops(block_pos)), jnp.asarray(in_way), _TIPS_LOW))
        over = np.asarray(transfer_path(jnp.asarray(a), jnp.asarray(above), n_over, bump), np.float64)
    elif style == "over":
        above[2] = _travel_over(block_pos)
        over = a + (above - a) * np.asarray(minimum_jerk(n_over), np.float64)[:, None]
    else:
        raise ValueError(f"style must be one of {STYLES}, got {style!r}")
    down = above + (b - above) * np.asarray(minimum_jerk(n_down), np.float64)[:, None]
    return np.concatenate([over, down, np.broadcast_to(b, (n_settle, 3))]).astype(np.float32)


def _tops(block_pos: np.ndarray) -> np.ndarray:
    """The centres of the cubes' top faces, ``(K, 3)`` float32."""
    return (np.asarray(block_pos, np.float64) + [0.0, 0.0, CUBE_HALF]).astype(np.float32)


#: How far an empty gripper's finger tips are below its centre (:func:`envs.block_stacking.planner.least_bump`'s ``low``).
_TIPS_LOW = CUBE_HALF - TIP_CLEARANCE


def cube_under(xy: np.ndarray, block_pos: np.ndarray) -> int:
    """The top cube under ``xy`` (2,) seen from above, or -1.

    The benchmark's target rule (:func:`envs.block_stacking.metrics.targeted_block`) for a gripper
    closing high above ``xy``: among the cubes within its radius in ``x, y``, the highest.

    Example:
      >>> cube_under(np.zeros(2), np.array([[0.0, 0, 0.025], [0, 0, 0.075], [0.2, 0, 0.025], [0, 0.2, 0.025]]))
      1
    """
    probe = np.array([[[float(xy[0]), float(xy[1]), _ABOVE, 1.0]]])
    return int(targeted_block(probe, np.asarray(block_pos, np.float64))[0])


def _grasp_height(xy: np.ndarray, block_pos: np.ndarray) -> float:
    """The centre height of the cube under ``xy``, or of a cube on the table where none is."""
    k = cube_under(xy, block_pos)
    return float(np.asarray(block_pos)[k, 2]) if k >= 0 else CUBE_HALF


def _arc_fraction(p: np.ndarray) -> np.ndarray:
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=-1))])
    return arc / arc[-1] if arc[-1] > 0 else np.linspace(0.0, 1.0, len(p))


def lift_linear(points: np.ndarray, gripper_z: float, block_pos: np.ndarray) -> np.ndarray:
    """A stroke drawn from above, ``(L, 2)``, lifted to ``(L, 3)`` by falling linearly in arc
    length from ``gripper_z`` at its first point to the grasp height at its last (the centre of
    the cube under it, :func:`cube_under`, or of a cube on the table where none is).

    Example:
      >>> blocks = np.array([[0.1, 0, 0.025], [0.1, 0, 0.075], [-0.1, 0, 0.025], [0, 0.1, 0.025]])
      >>> lift_linear(np.array([[0.0, 0.0], [0.05, 0.0], [0.1, 0.0]]), 0.2, blocks)[:, 2].round(3).tolist()
      [0.2, 0.138, 0.075]
    """
    p = np.asarray(points, np.float64)
    z_end = _grasp_height(p[-1], block_pos)
    return np.concatenate([p, (gripper_z + _arc_fraction(p) * (z_end - gripper_z))[:, None]], axis=-1)


def lift_as_reach(points: np.ndarray, gripper_z: float, block_pos: np.ndarray, style: str = DEMO_STYLE,
                  holding: bool = False) -> np.ndarray:
    """A stroke drawn from above, ``(L, 2)``, lifted to the demonstrated reach's height and pace,
    ``(SKETCH_STEPS, 3)``: the drawn path is travelled as :func:`reach_stroke` travels its
    straight one -- at minimum-jerk pace in arc length over the transfer's control steps, rising
    (or falling) from ``gripper_z`` to the height the reach of ``style`` comes down from (over
    the tallest stack; or, "direct", ``APPROACH`` above the grasp, raised by the least bump over
    the stacks the drawn path passes) -- then the gripper goes straight down onto the grasp
    height at the path's end (the centre of the cube under it, :func:`cube_under`, or of a cube
    on the table) and settles.

    A straight path from the gripper to a cube gives :func:`reach_stroke` exactly.

    ``holding``: the gripper holds a cube (left out of ``block_pos``), so the stroke is a place's:
    it ends where the held cube's centre goes, one cube above the centre of the cube under the
    path's end (on the table: a cube's centre height), and the held cube's bottom face is what
    must clear the stacks it passes.
    """
    import jax.numpy as jnp

    from envs.block_stacking.planner import APPROACH, MOVE_SEGMENTS, least_bump, minimum_jerk

    p = np.asarray(points, np.float64)
    (_, n_over, _), (_, n_down, _), (_, n_settle, _) = MOVE_SEGMENTS[0:3]
    z_end = _grasp_height(p[-1], block_pos)
    if holding and cube_under(p[-1], block_pos) >= 0:
        z_end += 2 * CUBE_HALF
    if style == "direct":
        high = z_end + APPROACH
    elif style == "over":
        high = _travel_over(block_pos)
    else:
        raise ValueError(f"style must be one of {STYLES}, got {style!r}")
    s = _arc_fraction(p)
    along = lambda u: np.stack([np.interp(u, s, p[:, 0]), np.interp(u, s, p[:, 1]),   # noqa: E731
                                gripper_z + (high - gripper_z) * u], -1)
    u = np.asarray(minimum_jerk(n_over), np.float64)
    over = along(u)
    if style == "direct":
        fine = np.arange(1, 64) / 64.0
        bump = float(least_bump(jnp.asarray(along(fine), jnp.float32), jnp.asarray(fine, jnp.float32),
                                jnp.asarray(_tops(block_pos)), jnp.ones(len(block_pos), bool),
                                CUBE_HALF if holding else _TIPS_LOW))
        over[:, 2] += 4.0 * bump * u * (1.0 - u)
    d = np.asarray(minimum_jerk(n_down), np.float64)
    down = np.concatenate([np.broadcast_to(p[-1], (n_down, 2)), (high + (z_end - high) * d)[:, None]], -1)
    settle = np.broadcast_to(np.append(p[-1], z_end), (n_settle, 3))
    return np.concatenate([over, down, settle])


def trial_states(n: int, seed: int = 0, style: str = DEMO_STYLE) -> tuple[np.ndarray, np.ndarray]:
    """``n`` scene states the demonstrations visit: ``(qpos (n, 31), grip (n,))``.

    Each is a random layout after 0-3 of the scripted planner's moves (uniformly), the gripper
    where that move's retreat ended, open. ``style`` is the planner's
    (:data:`envs.block_stacking.planner.STYLES`), the one the policy's demonstrations were made in:
    the layouts are the same in both, the gripper's height is not.
    """
    import jax

    from envs.block_stacking.planner import MOVE_STEPS, plan_episodes

    plan = plan_episodes(jax.random.key(seed), n, 3, style=style)
    moves = np.random.default_rng(seed).integers(0, 4, n)
    pos = np.asarray(plan["block_pos"])[np.arange(n), moves]                       # (n, 4, 3)
    acts = np.asarray(plan["actions"])
    last = np.maximum(moves * MOVE_STEPS - 1, 0)
    grip_xyz = np.where((moves > 0)[:, None], acts[np.arange(n), last, :3], np.asarray(plan["gripper_pos"]))
    quat = np.broadcast_to(np.array([1.0, 0.0, 0.0, 0.0]), (n, NUM_BLOCKS, 4))
    qpos = np.concatenate([grip_xyz, np.concatenate([pos, quat], -1).reshape(n, -1)], axis=1)
    return qpos.astype(np.float32), np.zeros(n, np.float32)


def place_states(n: int, seed: int = 0, style: str = DEMO_STYLE) -> tuple[np.ndarray, np.ndarray]:
    """``n`` scene states of a place, ``(qpos (n, 31), held (n,))``: a random layout after 0-2 of
    the scripted planner's moves, then the next move's pick up to the end of its lift -- the
    gripper where the lift ends (``style`` "over": at the travel height; "direct": ``APPROACH``
    above) over where the cube was, closed on it (the cube's centre at the grasp point, level),
    the other cubes where they are.
    """
    import jax

    from envs.block_stacking.planner import MOVE_SEGMENTS, MOVE_STEPS, plan_episodes

    plan = plan_episodes(jax.random.key(seed), n, 3, style=style)
    moves = np.random.default_rng([seed, 3]).integers(0, 3, n)
    idx = np.arange(n)
    pos = np.asarray(plan["block_pos"])[idx, moves].copy()                     # (n, 4, 3) before the move
    held = np.asarray(plan["src"])[idx, moves]
    lift_end = sum(k for _, k, _ in MOVE_SEGMENTS[0:5]) - 1                    # last step of "lift"
    grip_xyz = np.asarray(plan["actions"])[idx, moves * MOVE_STEPS + lift_end, :3]
    pos[idx, held] = grip_xyz
    quat = np.broadcast_to(np.array([1.0, 0.0, 0.0, 0.0]), (n, NUM_BLOCKS, 4))
    qpos = np.concatenate([grip_xyz, np.concatenate([pos, quat], -1).reshape(n, -1)], axis=1)
    return qpos.astype(np.float32), held.astype(np.int64)


def synthesize_place_trials(n: int, seed: int = 0, samples_fn: Optional[Callable] = None,
                            rule: str = "least_visited", p_cut: float = 0.0, style: str = DEMO_STYLE) -> list[Trial]:
    """``n`` place trials from the synthetic user: the gripper holds a cube (:func:`place_states`)
    and the user wants it put on top of another clear cube.

    As :func:`synthesize_trials`, with the release in place of the grasp: with ``samples_fn``
    the user chooses by ``rule`` (:func:`choose_cube`) from the cubes the unconditional samples put
    the held cube on (:func:`envs.block_stacking.metrics.placed_on`), and draws a hand's stroke
    (:func:`draw_stroke`, through another cube with probability ``p_cut``) from the gripper
    to the place point, one cube height above that cube's centre. ``style``: the planner style
    of the states (:func:`place_states`).
    """
    from envs.block_stacking.metrics import placed_on

    qpos, held = place_states(n, seed, style)
    rng = np.random.default_rng([seed, 4])
    out = []
    for q, h in zip(qpos, held):
        blocks = q[3:3 + 7 * NUM_BLOCKS].reshape(NUM_BLOCKS, 7)[:, :3]
        # Clear with the held cube where it is, over the cube it came off: that one is not offered.
        clear = np.array([k for k in np.flatnonzero(clear_blocks(blocks)) if k != h])
        watched = None if samples_fn is None else placed_on(np.asarray(samples_fn(q, 1.0)), blocks, h)
        dest, choice = choose_cube(rng, clear, watched, rule)
        goal = blocks[dest] + np.array([0.0, 0.0, 2 * CUBE_HALF], np.float32)
        through = None
        if rng.uniform() < p_cut:
            mid = (q[0:3] + goal) / 2
            others = [k for k in range(NUM_BLOCKS) if k not in (h, dest)]
            through = blocks[min(others, key=lambda k: np.linalg.norm(blocks[k] - mid))]
        sketch = draw_stroke(rng, q[0:3], goal, through)
        cut_blocks = blocks.copy()
        cut_blocks[h] = np.inf                                                    # the held cube moves with the stroke
        out.append(Trial(qpos=q, grip=1.0, sketch=sketch, intended_block=dest, target=goal.astype(np.float32),
                         placement=goal.astype(np.float32), choice=choice,
                         cuts=sketch_cuts(sketch, cut_blocks, dest)))
    return out


def choose_cube(rng: np.random.Generator, candidates: np.ndarray, goes_for: Optional[np.ndarray],
                rule: str = "least_visited") -> tuple[int, str]:
    """The cube the synthetic user asks for, among ``candidates`` (the clear cubes), and how it
    was chosen (the trial's ``choice``).

    Args:
        rng: the user's generator.
        candidates: ``(C,)`` cube numbers the user may ask for.
        goes_for: ``(B,)`` the cube each watched unconditional sample goes for (-1 none), or
            ``None`` when the user watched nothing: uniform among the candidates.
        rule: ``"least_visited"`` (the paper's, §IV-B: the user watches the rollouts, then asks
            for what the policy would not do): the candidate the watched batch goes for least,
            uniform among ties -- so one it never goes for, where there is one;
            ``"miss_share"``: uniform among those at most :data:`MISS_SHARE` of the batch goes
            for, the least-covered where every one is popular (the rule of ``trials.jsonl``).

    Example:
      >>> choose_cube(np.random.default_rng(0), np.array([0, 1, 2]), np.array([0, 0, 0, 1]))
      (2, 'least_visited')
    """
    candidates = np.asarray(candidates)
    if goes_for is None:
        return int(rng.choice(candidates)), "uniform_clear"
    share = np.array([(np.asarray(goes_for) == k).mean() for k in candidates])
    if rule == "least_visited":
        return int(rng.choice(candidates[share == share.min()])), "least_visited"
    if rule == "miss_share":
        missed = candidates[share <= MISS_SHARE]
        pool = missed if missed.size else candidates[share == share.min()]
        return int(rng.choice(pool)), "missed_by_samples"
    raise ValueError(f"rule must be one of {list(RULES)}, got {rule!r}")


def synthesize_trials(n: int, seed: int = 0, samples_fn: Optional[Callable] = None,
                      rule: str = "least_visited", p_cut: float = 0.0, style: str = DEMO_STYLE) -> list[Trial]:
    """``n`` pick trials from the synthetic user (see the module docstring).

    Args:
        n: trials.
        seed: seeds the states and the user.
        samples_fn: optional ``(qpos (31,), grip) -> (B, T, 4)`` unconditional samples of the
            policy from that state, which the user watches before asking (:func:`choose_cube`).
        rule: how the user chooses from what they watched (:func:`choose_cube`).
        p_cut: probability that the stroke is drawn through another cube on purpose (0 for the
            paper's protocol, 1 for the cutting stress set, :data:`P_CUT` in ``trials.jsonl``).
        style: the planner style of the states (:func:`trial_states`): the one the policy's
            demonstrations were made in.
    """
    qpos, grips = trial_states(n, seed, style)
    rng = np.random.default_rng([seed, 1])
    out = []
    for q, g in zip(qpos, grips):
        blocks = q[3:3 + 7 * NUM_BLOCKS].reshape(NUM_BLOCKS, 7)[:, :3]
        clear = np.flatnonzero(clear_blocks(blocks))
        watched = None if samples_fn is None else targeted_block(np.asarray(samples_fn(q, g)), blocks)
        intended, choice = choose_cube(rng, clear, watched, rule)
        through = None
        others = [k for k in range(NUM_BLOCKS) if k != intended]
        if rng.uniform() < p_cut:
            mid = (q[0:3] + blocks[intended]) / 2
            through = blocks[min(others, key=lambda k: np.linalg.norm(blocks[k] - mid))]
        sketch = draw_stroke(rng, q[0:3], blocks[intended], through)
        out.append(Trial(qpos=q, grip=float(g), sketch=sketch, intended_block=intended,
                         target=blocks[intended].astype(np.float32), placement=None, choice=choice,
                         cuts=sketch_cuts(sketch, blocks, intended)))
    return out


def _to_json(t: Trial) -> dict:
    r = lambda a: np.round(np.asarray(a, np.float64), 6).tolist()  # noqa: E731
    return {"qpos": r(t.qpos), "grip": float(t.grip), "sketch": r(t.sketch),
            "intended_block": int(t.intended_block), "target": r(t.target),
            "placement": None if t.placement is None else r(t.placement),
            "choice": t.choice, "cuts": bool(t.cuts)}


def save_trials(path, trials: Sequence[Trial]) -> None:
    """Writes trials as JSON lines, atomically."""
    text = "".join(json.dumps(_to_json(t)) + "\n" for t in trials)
    atomic_write_bytes(Path(path), text.encode())


def load_trials(path=DEFAULT_PATH) -> list[Trial]:
    """Reads a :func:`save_trials` file, refusing trials the scene cannot be in.

    Each line must be a trial of the scene (:class:`Trial`): every number finite; the gripper
    within its joints' range (:data:`envs.tabletop.gripper.WORKSPACE_HALF`,
    :data:`~envs.tabletop.gripper.Z_RANGE`); each cube's centre in the workspace
    (:data:`envs.block_stacking.scene.WORKSPACE`), not under the table, with a unit quaternion;
    ``grip`` in the action's grip range; ``intended_block`` one of the cubes; the sketch (at least
    one point), ``target`` and ``placement`` within the gripper's reach, give or take half a cube
    (a hand's stroke overshoots); a place trial's gripper closed on a cube other than the intended
    one; ``choice`` a string and ``cuts`` a boolean.

    Raises:
      ValueError: ``path:line: not a block-stacking trial (field ...)``, naming the line and the
        field that is missing or malformed.
    """
    try:
        text = Path(path).read_text()
    except UnicodeDecodeError:
        raise ValueError(f"{path}: not a text file of JSON lines") from None
    trials = []
    for i, line in enumerate(text.splitlines(), 1):
        if not line.strip():
            continue
        try:
            trials.append(_trial_from_json(json.loads(line)))
        except (TypeError, ValueError, RecursionError) as e:      # json.JSONDecodeError is a ValueError
            raise ValueError(f"{path}:{i}: not a block-stacking trial ({e})") from None
    return trials


_FIELDS = ("qpos", "grip", "sketch", "intended_block", "target", "placement", "choice", "cuts")
# Largest departure of a cube's quaternion norm from 1 (MuJoCo normalises it; files round to 1e-6).
_QUAT_TOL = 1e-3
# How far (m) a cube's bottom face may sink into the table top.
_SINK = 1e-3
# The box (m) a sketch point, a target or a placement lies in: the gripper's joint range, with
# half a cube of slack on every side for a hand's imprecision (the shipped strokes dip 5 mm under
# the table top).
_POINT_LOW = np.array([-WORKSPACE_HALF - CUBE_HALF, -WORKSPACE_HALF - CUBE_HALF, Z_RANGE[0] - CUBE_HALF])
_POINT_HIGH = np.array([WORKSPACE_HALF + CUBE_HALF, WORKSPACE_HALF + CUBE_HALF, Z_RANGE[1] + CUBE_HALF])


def _m(a) -> list:
    """Metres for a message: the float32 values as the file wrote them (six decimals)."""
    return np.round(np.asarray(a, np.float64), 6).tolist()


def _in_box(points: np.ndarray, low, high) -> np.ndarray:
    return ((points >= low) & (points <= high)).all(-1)


def _points(d: dict, field: str, shape) -> np.ndarray:
    p = json_array(d[field], field, shape, np.float32)
    out = ~_in_box(p.reshape(-1, 3), _POINT_LOW, _POINT_HIGH)
    if out.any():
        raise ValueError(f"{field} point {_m(p.reshape(-1, 3)[out.argmax()])} is beyond the gripper's reach "
                         f"({_POINT_LOW.round(3).tolist()} to {_POINT_HIGH.round(3).tolist()} m)")
    return p


def _check_qpos(qpos: np.ndarray) -> None:
    grip_low = np.array([-WORKSPACE_HALF, -WORKSPACE_HALF, Z_RANGE[0]])
    grip_high = np.array([WORKSPACE_HALF, WORKSPACE_HALF, Z_RANGE[1]])
    if not _in_box(qpos[0:3], grip_low, grip_high):
        raise ValueError(f"qpos: the gripper at {_m(qpos[0:3])} is beyond its joints' range "
                         f"({grip_low.round(3).tolist()} to {grip_high.round(3).tolist()} m)")
    free = qpos[3:3 + 7 * NUM_BLOCKS].reshape(NUM_BLOCKS, 7)
    for k, (name, c) in enumerate(zip(BLOCK_NAMES, free)):
        pos, quat = c[0:3], c[3:7]
        if not (abs(pos[0]) <= WORKSPACE and abs(pos[1]) <= WORKSPACE):
            raise ValueError(f"qpos: cube {k} ({name}) at {_m(pos)} is outside the workspace "
                             f"(|x|, |y| <= {WORKSPACE:g} m)")
        if not CUBE_HALF - _SINK <= pos[2] <= Z_RANGE[1]:
            raise ValueError(f"qpos: cube {k} ({name})'s centre at height {_m(pos[2]):g} m is "
                             + ("under the table top (a cube on it has its centre at "
                                f"{CUBE_HALF:g} m)" if pos[2] < CUBE_HALF else
                                f"above the gripper's reach ({Z_RANGE[1]:g} m)"))
        norm = float(np.linalg.norm(quat.astype(np.float64)))
        if abs(norm - 1.0) > _QUAT_TOL:
            raise ValueError(f"qpos: cube {k} ({name})'s quaternion {_m(quat)} has norm {norm:g}, not 1")


def _trial_from_json(d) -> Trial:
    """One trial from its JSON object, checked (see :func:`load_trials`)."""
    if not isinstance(d, dict):
        raise ValueError(f"a line must be a JSON object, got {type(d).__name__}")
    missing = [k for k in _FIELDS if k not in d]
    if missing:
        raise ValueError(f"{missing[0]} missing (a trial has {list(_FIELDS)})")
    qpos = json_array(d["qpos"], "qpos", (3 + 7 * NUM_BLOCKS,), np.float32)
    _check_qpos(qpos)
    grip, (lo, hi) = d["grip"], (float(ACTION_BOUNDS[0][3]), float(ACTION_BOUNDS[1][3]))
    if not (isinstance(grip, (int, float)) and not isinstance(grip, bool) and lo <= grip <= hi):
        raise ValueError(f"grip must be a number in [{lo:g}, {hi:g}] (0 open, 1 closed), got {grip!r}")
    sketch = _points(d, "sketch", (None, 3))
    intended = d["intended_block"]
    if type(intended) is not int or not 0 <= intended < NUM_BLOCKS:
        raise ValueError(f"intended_block must be a cube's number, an integer 0-{NUM_BLOCKS - 1}, got {intended!r}")
    target = _points(d, "target", (3,))
    placement = None if d["placement"] is None else _points(d, "placement", (3,))
    if not isinstance(d["choice"], str):
        raise ValueError(f"choice must be a string, got {d['choice']!r}")
    if not isinstance(d["cuts"], bool):
        raise ValueError(f"cuts must be true or false, got {d['cuts']!r}")
    trial = Trial(qpos=qpos, grip=float(grip), sketch=sketch, intended_block=intended, target=target,
                  placement=placement, choice=d["choice"], cuts=d["cuts"])
    if placement is not None:
        if trial.held < 0:
            raise ValueError("placement given, but the gripper holds no cube: a place trial starts closed "
                             "(grip > 0.5) on a cube whose centre is at the grasp point (within 1 mm)")
        if intended == trial.held:
            raise ValueError(f"intended_block {intended} is the cube the gripper holds; a place trial puts it "
                             "on another")
    return trial


def observation_now(trial: Trial, env_dim: int) -> dict:
    """One observation step of a trial's state, ``{key: (dim,)}`` float32
    (:func:`envs.block_stacking.scene.policy_inputs`: ``env_dim`` 12 or 28)."""
    return policy_inputs(observation_vector(np.asarray(trial.qpos, np.float32), np.float32(trial.grip), np), env_dim)


def trial_observation(trial: Trial, policy) -> dict:
    """A policy's observation of the trial's state, held for n_obs_steps (the scene is at rest):
    ``{key: (n_obs_steps, dim)}`` float32."""
    now = observation_now(trial, policy_env_dim(policy))
    return {k: np.repeat(now[k][None], policy.config.n_obs_steps, axis=0) for k in policy.config.input_keys}


def policy_samples_fn(policy, batch_size: int = 32, seed: int = 0, num_inference_steps: int = 10,
                      scheduler: Optional[str] = None) -> Callable:
    """The synthetic user's view of a policy: ``(qpos, grip) -> (B, T, 4)`` unconditional samples
    (RS) from that state, for :func:`synthesize_trials` and :func:`synthesize_place_trials`.

    Every state is watched with the key ``key(seed)``; the benchmark's batches use
    ``split(key(seed), N)``, so the batch a method ranks is a fresh one. ``scheduler``
    (``"DDIM"`` or ``"DDPM"``) replaces a diffusion policy's reverse step; ``None`` keeps its own.
    """
    import jax

    import itps_jax

    key = jax.random.key(seed)
    diffusion = isinstance(policy, itps_jax.DiffusionPolicy)
    steps = num_inference_steps if diffusion else None
    if diffusion and scheduler is not None:
        policy = policy.with_scheduler(scheduler)

    def fn(qpos, grip):
        t = Trial(np.asarray(qpos, np.float32), float(grip), np.zeros((2, 3), np.float32), -1,
                  np.zeros(3, np.float32), None, "", False)
        out = itps_jax.steer(policy, None, method="rs", obs=trial_observation(t, policy), key=key,
                             batch_size=batch_size, num_inference_steps=steps)
        return np.asarray(out.actions)

    return fn


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(prog="python -m envs.block_stacking.trials",
                                 description="Synthetic block-stacking pick (or place) trials.")
    ap.add_argument("--n", type=int, default=100)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=DEFAULT_PATH)
    ap.add_argument("--policy", default=None,
                    help="shipped name or folder of a policy whose unconditional samples the user sees first "
                         "(default: none, the intended cube is uniform among the clear ones)")
    ap.add_argument("--batch", type=int, default=32, help="unconditional samples the user sees")
    ap.add_argument("--steps", type=int, default=100, help="denoising steps of the watched samples")
    ap.add_argument("--scheduler", choices=SCHEDULERS, default="DDPM",
                    help="the watched samples' reverse step (default DDPM, the paper's sampler)")
    ap.add_argument("--rule", choices=RULES, default="least_visited",
                    help="how the user chooses from the watched samples (default: the cube they go for least)")
    ap.add_argument("--p-cut", type=float, default=0.0,
                    help="probability a stroke is drawn through another cube on purpose (default 0; 1: the "
                         "cutting stress set; trials.jsonl: 0.3)")
    ap.add_argument("--planner", choices=STYLES, default=DEMO_STYLE,
                    help="the planner style of the scene states, the one the policy's demonstrations were made in "
                         f"(default {DEMO_STYLE}, the shipped policy's)")
    ap.add_argument("--place", action="store_true",
                    help="place trials (the gripper holds a cube; the user wants it put on another) instead of picks")
    args = ap.parse_args(argv)
    if not 0.0 <= args.p_cut <= 1.0:
        ap.error(f"--p-cut must be a probability in [0, 1], got {args.p_cut:g}")
    samples_fn = None
    if args.policy is not None:
        import itps_jax

        samples_fn = policy_samples_fn(itps_jax.load_pretrained(args.policy), args.batch, args.seed, args.steps,
                                       args.scheduler)
    trials = (synthesize_place_trials if args.place else synthesize_trials)(args.n, args.seed, samples_fn,
                                                                            args.rule, args.p_cut, args.planner)
    save_trials(args.out, trials)
    print(f"{len(trials)} trials -> {args.out} ({sum(t.cuts for t in trials)} strokes cut through a cube)")


if __name__ == "__main__":
    main()
