"""A scripted pick-and-place planner (the role CuRobo plays in the paper), vectorised over scenes.

An episode is ``num_moves`` moves. Each move picks a random *clear* cube (nothing on top of it)
and puts it either on another clear cube (probability ``p_stack``) or on a random free spot of
the table, so towers are built, taken apart and rebuilt elsewhere. A move is a fixed sequence of
minimum-jerk segments (``MOVE_SEGMENTS``; ``MOVE_STEPS`` = 62 control steps of 0.1 s):

    transfer above the cube -> descend -> settle -> close -> lift -> transfer above the
    destination -> descend -> settle -> open -> retreat

Two styles (``STYLES``) shape the transfers; the move, its segments and their timing are the same:

* ``"over"``: transfers run at a travel height 4 cm above the top of the tallest stack (held
  cube's bottom face; the finger tips are higher), and descents and lifts are vertical, from and
  to that height.
* ``"direct"`` (shaped as a motion planner's such as CuRobo's: smooth, collision-free, minimal):
  the gripper goes near-straight to a pre-grasp point ``APPROACH`` above the grasp, straight down
  onto it, up by ``APPROACH`` with the cube, near-straight to ``APPROACH`` above the place point,
  down, and back up. A transfer is the straight line between its ends raised by a parabolic bump
  (zero at both ends) only as high as the stacks it passes within ``PASS_RADIUS`` of require: its
  lowest point (the held cube's bottom face, or the finger tips) ``PASS_CLEARANCE`` over their
  tops (:func:`least_bump`). With nothing in the way the transfer is a straight line.

Free table spots keep ``MIN_SEPARATION`` from every other stack, which the fingers need to reach in. The planner plans
kinematically from its own record of where the cubes are; executing its actions in the physics
(:func:`envs.block_stacking.demos.generate_demos`) decides whether the plan worked.

All of it is ``jax.vmap`` over scenes of a ``lax.scan`` over moves.

:func:`scripted_plan_fn` is a reactive variant for closed-loop execution: from one observation
and a task (which cube, where to), it returns the next ``H`` actions, so that
:func:`envs.tabletop.execute` can replan it at every step as it would a diffusion policy.

Example:
    >>> plan = plan_episodes(jax.random.key(0), num_scenes=4, num_moves=2)
    >>> plan["actions"].shape, plan["block_pos"].shape
    ((4, 124, 4), (4, 3, 4, 3))
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from envs.block_stacking.scene import CUBE_HALF, GRIPPER_HOME, NUM_BLOCKS, WORKSPACE
from envs.tabletop.gripper import TIP_CLEARANCE

__all__ = [
    "APPROACH",
    "DECISION_LEAD",
    "DEMO_STYLE",
    "MIN_SEPARATION",
    "MOVE_SEGMENTS",
    "MOVE_STEPS",
    "PASS_CLEARANCE",
    "PASS_RADIUS",
    "STYLES",
    "TRAVEL_CLEARANCE",
    "decision_phases",
    "least_bump",
    "minimum_jerk",
    "pass_bump",
    "plan_episodes",
    "sample_layout",
    "scripted_plan_fn",
    "transfer_path",
    "travel_height",
]

CUBE = 2 * CUBE_HALF
#: Least distance between the centres of two stacks on the table (fingers reach 4.7 cm out).
MIN_SEPARATION = 0.11
#: Gap between the held cube's bottom face and the top of the tallest stack while moving over.
TRAVEL_CLEARANCE = 0.04
#: The planner's styles: ``"over"`` (at a travel height, the first demonstrations') and ``"direct"``.
STYLES = ("over", "direct")
#: The style the shipped policy's demonstrations were made in: the default of everything that
#: makes or traces demonstrated motion (the demonstrations, trial states, traced and lifted strokes).
DEMO_STYLE = "direct"
#: ``direct``: height of the pre-grasp and pre-place points above the grasp and place points.
APPROACH = 0.06
#: ``direct``: least gap between a transfer's lowest point and the top of a stack it passes over.
PASS_CLEARANCE = 0.02
#: ``direct``: a stack is passed over while the gripper's centre is this close to its axis in
#: ``x, y`` (the palm's half-length 5 cm, a cube's half-diagonal 3.5 cm, 0.5 cm to spare).
PASS_RADIUS = 0.09
#: Points along a transfer at which :func:`pass_bump` checks the clearance.
_PASS_SAMPLES = 64
#: (name, control steps, grip) of each segment of a move.
MOVE_SEGMENTS = (
    ("to_source", 12, 0.0), ("descend", 8, 0.0), ("settle", 2, 0.0), ("close", 2, 1.0),
    ("lift", 8, 1.0), ("to_target", 12, 1.0), ("lower", 8, 1.0), ("settle_held", 2, 1.0),
    ("open", 2, 0.0), ("retreat", 6, 0.0),
)
MOVE_STEPS = sum(n for _, n, _ in MOVE_SEGMENTS)
#: Table spots are drawn this far inside the workspace edge, from this many candidates.
_EDGE = CUBE_HALF
_CANDIDATES = 32
#: Random offset (m, per axis) of a cube put on another, so towers are not perfectly straight.
_STACK_JITTER = 0.003


#: Control steps into a transfer after which its direction has told where it goes.
DECISION_LEAD = 3


def decision_phases() -> np.ndarray:
    """``(MOVE_STEPS,)`` bool: the steps of a move at which the planner has chosen where to go
    next but its motion does not yet show it.

    The cube to pick is chosen when the previous cube is released: from ``open`` through the
    vertical ``retreat`` and the first :data:`DECISION_LEAD` steps of ``to_source`` (or from
    rest, at an episode's start). Where to put it is chosen at the grasp: from ``close`` through
    the vertical ``lift`` and the first :data:`DECISION_LEAD` steps of ``to_target``. Anywhere
    else, where the gripper is and how it moves already say where it is going.
    """
    starts = np.cumsum([0] + [n for _, n, _ in MOVE_SEGMENTS])
    at = {name: (int(starts[i]), int(starts[i + 1])) for i, (name, _, _) in enumerate(MOVE_SEGMENTS)}
    mask = np.zeros(MOVE_STEPS, bool)
    for first, last, transfer in (("open", "retreat", "to_source"), ("close", "lift", "to_target")):
        mask[at[first][0]:at[last][1]] = True
        mask[at[transfer][0]:at[transfer][0] + DECISION_LEAD] = True
    return mask


def travel_height(stack_top):
    """The gripper's height while a move travels over the table: :data:`TRAVEL_CLEARANCE` between
    the held cube's bottom face and ``stack_top``, the top of the tallest stack (m)."""
    return stack_top + TRAVEL_CLEARANCE + CUBE_HALF


def minimum_jerk(n: int) -> jax.Array:
    """Progress (n,) of a minimum-jerk move sampled at the ends of ``n`` equal steps.

    Example:
        >>> minimum_jerk(4)[-1]
        Array(1., dtype=float32)
    """
    tau = jnp.arange(1, n + 1, dtype=jnp.float32) / n
    return tau ** 3 * (10 - 15 * tau + 6 * tau ** 2)


def transfer_path(a: jax.Array, b: jax.Array, n: int, bump=0.0) -> jax.Array:
    """``(n, 3)`` the planner's motion from ``a`` to ``b`` over ``n`` control steps: the straight
    line at minimum-jerk pace, raised by the parabolic bump ``4 bump s (1 - s)`` (:func:`least_bump`)."""
    s = minimum_jerk(n)[:, None]
    return a + (b - a) * s + jnp.array([0.0, 0.0, 1.0]) * (4.0 * bump * s * (1.0 - s))


def _segment(a: jax.Array, b: jax.Array, n: int, grip: float, bump=0.0) -> jax.Array:
    return jnp.concatenate([transfer_path(a, b, n, bump), jnp.full((n, 1), grip)], axis=-1)


def least_bump(path: jax.Array, s: jax.Array, tops: jax.Array, mask: jax.Array, low: float) -> jax.Array:
    """Height (m, >= 0) of the least parabolic bump ``4 h s (1 - s)`` that lifts ``path`` just
    clear of the stacks in the way.

    Args:
        path: ``(S, 3)`` the gripper's centre along a transfer, unlifted, at progress ``s``.
        s: ``(S,)`` progress of each point, strictly inside (0, 1) (the ends are the planner's own
            pre-grasp and pre-place points, clear by construction, and are not lifted).
        tops: ``(K, 3)`` the centres of the stacks' top faces; stack ``k`` counts where ``mask[k]``.
        mask: ``(K,)`` bool.
        low: how far the transfer's lowest point (the held cube's bottom face, or the finger
            tips) is below the gripper's centre.

    Stack ``k`` is in the way where the gripper's centre passes within :data:`PASS_RADIUS` of it in
    ``x, y``; there the lowest point must be :data:`PASS_CLEARANCE` above its top.
    """
    near = jnp.linalg.norm(path[:, None, :2] - tops[None, :, :2], axis=-1) < PASS_RADIUS
    need = jnp.where(near & mask[None], tops[None, :, 2] + PASS_CLEARANCE + low, -jnp.inf)
    lack = jnp.max(need, axis=1) - path[:, 2]                                     # (S,)
    return jnp.maximum(jnp.max(lack / (4.0 * s * (1.0 - s))), 0.0)


def pass_bump(a: jax.Array, b: jax.Array, tops: jax.Array, mask: jax.Array, low: float) -> jax.Array:
    """:func:`least_bump` of the straight transfer from ``a`` to ``b`` (3,), checked at
    ``_PASS_SAMPLES - 1`` interior points.

    Example:
        >>> tops = jnp.array([[0.0, 0.0, 0.1]])
        >>> a, b = jnp.array([-0.2, 0.0, 0.1]), jnp.array([0.2, 0.0, 0.1])
        >>> float(pass_bump(a, b, tops, jnp.array([True]), 0.025)) > 0.04
        True
    """
    s = jnp.arange(1, _PASS_SAMPLES, dtype=jnp.float32) / _PASS_SAMPLES
    return least_bump(a + (b - a) * s[:, None], s, tops, mask, low)


def _free_spot(key: jax.Array, occupied: jax.Array, mask: jax.Array):
    """First of ``_CANDIDATES`` uniform table spots at least MIN_SEPARATION from every
    ``occupied`` (K, 2) xy with ``mask`` (K,); returns (xy (2,), found ())."""
    lim = WORKSPACE - _EDGE
    cand = jax.random.uniform(key, (_CANDIDATES, 2), minval=-lim, maxval=lim)
    dist = jnp.linalg.norm(cand[:, None] - occupied[None], axis=-1)
    ok = jnp.all((dist >= MIN_SEPARATION) | ~mask[None], axis=-1)
    return cand[jnp.argmax(ok)], ok.any()


def sample_layout(key: jax.Array) -> jax.Array:
    """Random free table positions (4, 2) of the cubes, pairwise >= MIN_SEPARATION apart.

    Drawn one cube at a time; if no free candidate is found (rare) a fixed square layout is used.
    """
    xy = jnp.zeros((NUM_BLOCKS, 2))
    found = jnp.bool_(True)
    for k, sub in enumerate(jax.random.split(key, NUM_BLOCKS)):
        spot, ok = _free_spot(sub, xy, jnp.arange(NUM_BLOCKS) < k)
        xy, found = xy.at[k].set(spot), found & ok
    square = 0.1 * jnp.array([[1.0, 1.0], [-1.0, 1.0], [-1.0, -1.0], [1.0, -1.0]])
    return jnp.where(found, xy, square)


def _stack_height(support: jax.Array) -> jax.Array:
    """Level (4,) of each cube (0 = on the table) from ``support`` (-1 = table)."""
    level = jnp.zeros(NUM_BLOCKS, jnp.int32)
    for _ in range(NUM_BLOCKS - 1):
        level = jnp.where(support < 0, 0, level[jnp.maximum(support, 0)] + 1)
    return level


def _choose(key: jax.Array, mask: jax.Array) -> jax.Array:
    """A uniform index among ``mask`` (at least one True)."""
    g = jax.random.gumbel(key, mask.shape)
    return jnp.argmax(jnp.where(mask, g, -jnp.inf))


def _move(carry, key, p_stack, style):
    pos, support, grip_pos = carry
    k_src, k_dst, k_kind, k_spot, k_jit = jax.random.split(key, 5)
    idx = jnp.arange(NUM_BLOCKS)
    clear = ~jnp.any(support[None, :] == idx[:, None], axis=1)
    src = _choose(k_src, clear)
    targets = clear & (idx != src)
    dst_blk = _choose(k_dst, targets)
    others = idx != src
    spot, spot_ok = _free_spot(k_spot, pos[:, :2], others & (support < 0))
    stack = (targets.any() & (jax.random.uniform(k_kind) < p_stack)) | ~spot_ok
    jitter = jax.random.uniform(k_jit, (2,), minval=-_STACK_JITTER, maxval=_STACK_JITTER)
    dst_xy = jnp.where(stack, pos[dst_blk, :2] + jitter, spot)
    dst_z = jnp.where(stack, pos[dst_blk, 2] + CUBE, CUBE_HALF)
    dst = jnp.concatenate([dst_xy, dst_z[None]])
    new_support = support.at[src].set(jnp.where(stack, dst_blk, -1))
    new_pos = pos.at[src].set(dst)

    src_pos = pos[src]
    bumps = {}
    if style == "over":
        top = lambda lv: (jnp.max(lv) + 1) * CUBE
        travel = travel_height(jnp.maximum(top(_stack_height(support)), top(_stack_height(new_support))))
        above_src = src_pos.at[2].set(travel)
        above_dst = dst.at[2].set(travel)
    else:
        above_src = src_pos.at[2].add(APPROACH)
        above_dst = dst.at[2].add(APPROACH)
        tops = pos.at[:, 2].add(CUBE_HALF)                        # every cube's top face
        # Empty, the finger tips are lowest and every cube is in the way (the one to pick too);
        # holding, the cube's bottom face is, and the held cube is not.
        bumps["to_source"] = pass_bump(grip_pos, above_src, tops, idx >= 0, CUBE_HALF - TIP_CLEARANCE)
        bumps["to_target"] = pass_bump(above_src, above_dst, tops, others, CUBE_HALF)
    ends = {"to_source": (grip_pos, above_src), "descend": (above_src, src_pos),
            "settle": (src_pos, src_pos), "close": (src_pos, src_pos),
            "lift": (src_pos, above_src), "to_target": (above_src, above_dst),
            "lower": (above_dst, dst), "settle_held": (dst, dst), "open": (dst, dst),
            "retreat": (dst, above_dst)}
    actions = jnp.concatenate([_segment(*ends[name], n, g, bumps.get(name, 0.0))
                               for name, n, g in MOVE_SEGMENTS])
    info = {"src": src.astype(jnp.int32),
            "dst_block": jnp.where(stack, dst_blk, -1).astype(jnp.int32),
            "block_pos": new_pos}
    return (new_pos, new_support, above_dst), (actions, info)


def plan_episodes(key: jax.Array, num_scenes: int, num_moves: int,
                  p_stack: float = 0.7, style: str = DEMO_STYLE) -> dict[str, jax.Array]:
    """Plans ``num_moves`` random moves in each of ``num_scenes`` random scenes.

    The same key gives the same scenes and moves in both styles; only the transfers differ.

    Args:
        key: PRNG key.
        num_scenes: scenes ``B``.
        num_moves: moves ``M`` per scene.
        p_stack: probability that a move stacks (when another clear cube exists) rather than
            putting the cube on the table.
        style: one of :data:`STYLES` (see the module docstring).

    Returns:
        Dict of arrays: ``block_xy`` (B, 4, 2) initial cube positions on the table;
        ``gripper_pos`` (B, 3) start (above the workspace centre); ``actions``
        (B, M * MOVE_STEPS, 4); ``src`` (B, M) cube moved; ``dst_block`` (B, M) cube it is put
        on, -1 for the table; ``block_pos`` (B, M + 1, 4, 3) planned cube centres before the
        first move and after each move.
    """
    if style not in STYLES:
        raise ValueError(f"planner style must be one of {STYLES}, got {style!r}")
    return _plan_episodes(key, num_scenes, num_moves, p_stack, style)


@functools.partial(jax.jit, static_argnames=("num_scenes", "num_moves", "style"))
def _plan_episodes(key, num_scenes, num_moves, p_stack, style):
    def one(k):
        k_layout, k_moves = jax.random.split(k)
        xy = sample_layout(k_layout)
        pos = jnp.concatenate([xy, jnp.full((NUM_BLOCKS, 1), CUBE_HALF)], axis=-1)
        home = jnp.asarray(GRIPPER_HOME, jnp.float32)
        carry = (pos, jnp.full(NUM_BLOCKS, -1, jnp.int32), home)
        _, (acts, info) = jax.lax.scan(functools.partial(_move, p_stack=p_stack, style=style), carry,
                                       jax.random.split(k_moves, num_moves))
        return {"block_xy": xy, "gripper_pos": home,
                "actions": acts.reshape(-1, 4), "src": info["src"],
                "dst_block": info["dst_block"],
                "block_pos": jnp.concatenate([pos[None], info["block_pos"]])}

    return jax.vmap(one)(jax.random.split(key, num_scenes))


#: Speed (m per control step) and tolerances of :func:`scripted_plan_fn`.
_REACT_STEP = 0.03
_REACT_ALIGN = 0.004
_REACT_TRAVEL = travel_height(4 * CUBE)


def scripted_plan_fn(obs: dict, key: jax.Array, task: dict, horizon: int = 8) -> jax.Array:
    """Reactive scripted plan for closed-loop execution: the next ``horizon`` actions (H, 4).

    Moves cube ``task["block"]`` (int) to ``task["target"]`` (3,) (its centre when placed): if it
    is not held, go up to a safe height, over the cube, down around it, and close; once held, go
    up, over the target, down, and open; when the cube sits at the target, go up, open. Every
    call decides from the observation alone (``key`` is unused), so the replanning loop of
    :func:`envs.tabletop.execute` corrects any slip. The safe height clears a four-cube tower.

    Args:
        obs: one scene's :func:`envs.block_stacking.observation`.
        key: unused (the plan is deterministic); part of the ``plan_fn`` signature.
        task: ``{"block": () int, "target": (3,) float}``.
        horizon: actions returned.
    """
    del key
    g = obs["gripper_pos"]
    closed = obs["grip"][0] > 0.5
    cube = obs["block_pos"][task["block"]]
    target = task["target"]
    held = closed & (jnp.linalg.norm(cube - g) < 0.015)
    placed = jnp.linalg.norm(cube - target) < 0.01
    goal = jnp.where(held, target, cube)
    aligned = jnp.linalg.norm((goal - g)[:2]) < _REACT_ALIGN
    high = g[2] > _REACT_TRAVEL - 0.01
    at_goal = aligned & (jnp.abs(goal[2] - g[2]) < 0.004)
    # Where to go next: straight down once over the goal, else up first, then across.
    way = jnp.where(aligned, goal,
                    jnp.where(high, goal.at[2].set(_REACT_TRAVEL), g.at[2].set(_REACT_TRAVEL)))
    grip = jnp.where(held, jnp.where(at_goal, 0.0, 1.0), jnp.where(at_goal & ~placed, 1.0, 0.0))
    # An empty closed gripper reopens before anything else (a failed or finished grasp).
    reopen = closed & ~held
    way = jnp.where(placed & ~held, target.at[2].set(_REACT_TRAVEL), way)
    grip = jnp.where(reopen | (placed & ~held), 0.0, grip)
    steps = jnp.arange(1, horizon + 1, dtype=jnp.float32)[:, None]
    delta = way - g
    dist = jnp.linalg.norm(delta)
    frac = jnp.minimum(steps * _REACT_STEP / jnp.maximum(dist, 1e-6), 1.0)
    xyz = jnp.where(reopen, jnp.broadcast_to(g, (horizon, 3)), g + frac * delta)
    return jnp.concatenate([xyz, jnp.full((horizon, 1), grip)], axis=-1)
