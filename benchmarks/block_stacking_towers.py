"""The full-tower run: a policy steered move by move to stack all four cubes in a chosen order.

The paper steers its pick-and-place DP "to achieve a specific stacking sequence, completing a
4-block tower" (§IV-B) but reports only single interactions and does not say how a whole tower
run goes. The protocol here is ours:

1. **The scene.** Each tower starts from a random layout of the four cubes on the table
   (:func:`envs.block_stacking.sample_layout`), upright and at rest, the gripper at its home
   above the workspace centre, open. The user's order is a seeded random permutation of the
   cubes, bottom first.
2. **Three moves**, for ``m = 0, 1, 2`` (cube ``order[m + 1]`` goes on ``order[m]``), each of two
   stages run for every tower in lockstep:

   a. **pick**: the synthetic user draws a stroke (:func:`envs.block_stacking.trials.draw_stroke`,
      the shipped trials' hand, without their deliberate cut-through strokes) from the gripper
      to the grasp point of cube ``order[m + 1]`` (its centre, where it is now). The method
      draws ``batch_size`` samples steered by that stroke; the one closest to it
      (:func:`envs.block_stacking.metrics.sample_l2`, :func:`~envs.block_stacking.metrics.closest_sample`:
      a non-finite sample never wins; RS, which reads no stroke, an unranked one,
      :func:`~envs.block_stacking.metrics.executed_sample`) is executed for the policy's ``n_action_steps``. Then the
      policy runs unconditionally (RS, one sample per replan) until the gripper holds a cube, at
      most ``replan_budget`` replans.
   b. **place**: a stroke from the gripper to where the held cube's centre must go, one cube
      height above the centre of cube ``order[m]`` (where it is now); the closest steered sample
      is executed, then unconditional replans until the gripper holds nothing (at most
      ``replan_budget``). Then the gripper holds still, its grip unchanged, for
      ``SETTLE_STEPS`` control steps so the cubes come to rest before the rules are read.

   The stages run whatever happened before (a missed pick still gets its place stroke), so a
   tower's record always has three moves. With ``stroke="reach_hand"`` the user instead traces
   the demonstrated motion by hand (:func:`envs.block_stacking.trials.draw_reach_stroke`, in the
   planner style of the policy's demonstrations, over the stacks other than the held cube, the
   goal's included, then down).
3. **Scoring**, per tower and move: the cube held after the pick stage (the intended one,
   another, or none), whether the cube placed was released onto ``order[m]``
   (:func:`envs.block_stacking.success.on_top`), and whether the tower so far stands in the
   chosen order (:func:`~envs.block_stacking.success.tower_standing` of ``order[:m + 2]``).
   A tower succeeds when all four stand in the chosen order at the end.

The physics is C MuJoCo (:func:`envs.tabletop.closed_loop`), the policy observes the real last
``n_obs_steps`` control steps, and every tower's steering call of a stage goes through one
``jit(vmap(build_steer(...)))`` program, compiled once per policy configuration and method
(β is traced: a new β or a new set of strokes reuses it).

CLI (writes ``OUT/tower_METHOD.json``)::

    python -m benchmarks.block_stacking_towers --policy block_stacking_dp --method ss --n 10 --out results/

Example:
    >>> out = run_towers(policy, "ss", guide_ratio=60.0, n_towers=2, seed=0)  # doctest: +SKIP
    >>> out["tower_standing"].shape, 0.0 <= out["rates"]["tower"] <= 1.0       # doctest: +SKIP
    ((2,), True)
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import time
from pathlib import Path
from typing import Callable, Optional, Sequence, Union

import envs.tabletop  # noqa: F401  (CPU XLA flag before JAX starts a backend)

import jax
import jax.numpy as jnp
import numpy as np

import itps_jax
from envs.block_stacking import metrics
from envs.block_stacking.planner import sample_layout
from envs.block_stacking.scene import (CUBE_HALF, GRIPPER_HOME, NUM_BLOCKS,
                                       observation_vector, policy_env_dim, policy_inputs)
from envs.block_stacking.stacking import SCENE
from envs.block_stacking.world import hold_non_finite
from envs.block_stacking.success import on_top, tower_standing
from envs.block_stacking.trials import draw_reach_stroke, draw_stroke, reach_stacks
from envs.tabletop import closed_loop, loop_start
from itps_jax.checkpoints import atomic_write_bytes
from itps_jax.program import actions_output, cached_program, stack_trials
from itps_jax.steering import METHOD_TABLE

#: The task a tower's moves are steered in (its β, OP's observation; its world executes them).
PICK = SCENE.tasks["pick"]

__all__ = ["MOVES", "PICK_OUTCOMES", "REPLAN_BUDGET", "SETTLE_STEPS", "STROKES", "pick_goal", "place_goal",
           "run_towers", "tower_protocol", "tower_starts"]

#: Moves of a four-cube tower.
MOVES = NUM_BLOCKS - 1
#: Unconditional replans after each stage's steered sample, at most.
REPLAN_BUDGET = 2
#: Control steps the gripper holds still after a place stage before the cubes are scored.
SETTLE_STEPS = 5
#: What the gripper holds after a pick stage, as recorded in ``pick_outcome``.
PICK_OUTCOMES = ("intended", "other", "none")
#: How the synthetic user draws: the shipped trials' hand, or a hand tracing the demonstrated motion.
STROKES = ("hand", "reach_hand")
#: Longest stroke :func:`envs.block_stacking.trials.draw_stroke` draws (records are padded to it).
_MAX_STROKE = 40


def tower_starts(n_towers: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """The towers' start states and chosen orders: ``qpos (N, 31)`` and ``order (N, 4)`` int.

    Tower ``i`` depends on ``(seed, i)`` only, so the first towers of a longer run are the same.
    """
    base = jax.random.key(seed)
    xy = np.asarray(jax.vmap(lambda i: sample_layout(jax.random.fold_in(base, i)))(jnp.arange(n_towers)))
    cubes = np.concatenate([xy, np.full((n_towers, NUM_BLOCKS, 1), CUBE_HALF),
                            np.tile([1.0, 0.0, 0.0, 0.0], (n_towers, NUM_BLOCKS, 1))], -1)
    qpos = np.concatenate([np.tile(GRIPPER_HOME, (n_towers, 1)), cubes.reshape(n_towers, -1)], 1)
    order = np.stack([np.random.default_rng([seed, i, 0]).permutation(NUM_BLOCKS)
                      for i in range(n_towers)]).astype(np.int64)
    return qpos.astype(np.float64), order


def _cubes(qpos: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    free = np.asarray(qpos)[..., 3:3 + 7 * NUM_BLOCKS].reshape(np.shape(qpos)[:-1] + (NUM_BLOCKS, 7))
    return free[..., :3], free[..., 3:]


def pick_goal(block_pos: np.ndarray, order: np.ndarray, move: int) -> np.ndarray:
    """The pick stroke's goal: the grasp point (centre) of cube ``order[move + 1]``, ``(..., 3)``.

    Args:
        block_pos: ``(..., 4, 3)`` cube centres now.
        order: ``(..., 4)`` the chosen order, bottom first.
        move: 0, 1 or 2.
    """
    return np.take_along_axis(block_pos, order[..., move + 1, None, None], axis=-2)[..., 0, :]


def place_goal(block_pos: np.ndarray, order: np.ndarray, move: int) -> np.ndarray:
    """The place stroke's goal: one cube height above the centre of cube ``order[move]``."""
    below = np.take_along_axis(block_pos, order[..., move, None, None], axis=-2)[..., 0, :]
    return below + np.array([0.0, 0.0, 2 * CUBE_HALF])


def _program(policy, method: str, batch_size: int, steps: Optional[int]):
    """The library's compiled program over towers (:func:`itps_jax.program.cached_program`: one per
    policy configuration and setting; OP's observation function is built per call, so OP compiles
    once per run)."""
    return cached_program(policy, method, batch_size=batch_size, num_inference_steps=steps, output=actions_output,
                          obs_fn=PICK.op_obs_fn(policy) if method == "op" else None)


def _policy_obs(obs: np.ndarray, policy) -> dict:
    """The policy's inputs from the loop's observation history ``(N, n_obs, 32)``."""
    obs = np.asarray(obs, np.float32)
    if obs.shape[1] != policy.config.n_obs_steps:
        raise ValueError(f"history of {obs.shape[1]} steps, the policy observes {policy.config.n_obs_steps}")
    inputs = policy_inputs(obs, policy_env_dim(policy))
    return {k: jnp.asarray(v) for k, v in inputs.items()}


def _hold(obs: np.ndarray, length: int) -> np.ndarray:
    """Plans (N, length, 4) that keep each gripper where it is, its grip unchanged (from the
    observation history ``(N, n_obs, 32)``, whose last step starts with gripper xyz and grip)."""
    return np.repeat(np.asarray(obs, np.float64)[:, -1:, :4], length, axis=1)


def _tower_keys(key: jax.Array, n: int) -> jax.Array:
    return jax.vmap(lambda i: jax.random.fold_in(key, i))(jnp.arange(n))


def _padded(strokes: Sequence[np.ndarray]) -> np.ndarray:
    out = np.full((len(strokes), _MAX_STROKE, 3), np.nan, np.float32)
    for i, s in enumerate(strokes):
        out[i, :len(s)] = s
    return out


def tower_protocol(steered_fn: Callable, unconditional_fn: Callable, *, n_action_steps: int,
                   n_obs_steps: int = 2, n_towers: int = 10, seed: int = 0,
                   replan_budget: int = REPLAN_BUDGET, nthread: Optional[int] = None,
                   stroke: str = "hand", ranked: bool = True) -> dict:
    """The full-tower protocol (module docstring) around any sampler of the block scene's actions.

    :func:`run_towers` passes a policy's compiled steering programs; a scripted sampler tests
    the protocol itself.

    Args:
        steered_fn: ``(obs (N, n_obs_steps, 32), strokes, key) -> (N, B, T, 4)`` samples per
            tower, steered by ``strokes`` (N arrays ``(L_i, 3)``); ``obs`` is the
            :func:`envs.block_stacking.scene.observation_vector` of the last control steps.
        unconditional_fn: ``(obs, key) -> (N, T, 4)``, one unconditional sample per tower.
        n_action_steps: actions executed from each sample (``T >= n_action_steps``).
        n_obs_steps: control steps the samplers observe.
        n_towers: towers ``N``.
        seed: seeds the layouts, the orders, the user's strokes and the samplers' keys.
        replan_budget: unconditional replans after each steered sample, at most.
        nthread: C MuJoCo rollout threads (default: the CPU count).
        stroke: how the user draws, one of :data:`STROKES`.
        ranked: whether the sample closest to the stroke is executed, or an unranked one (a
            method that reads no stroke: RS; :func:`envs.block_stacking.metrics.executed_sample`).

    Returns:
        The per-tower and per-move records and ``rates`` of :func:`run_towers`.
    """
    if stroke not in STROKES:
        raise ValueError(f"stroke must be one of {STROKES}, got {stroke!r}")
    if n_towers < 1:
        raise ValueError(f"n_towers must be >= 1, got {n_towers}")
    if replan_budget < 0:
        raise ValueError(f"replan_budget must be >= 0, got {replan_budget}")
    model, spec = PICK.world.c_model
    obs_fn = lambda q, g: observation_vector(q, g, np)  # noqa: E731
    loop = dict(spec=spec, obs_fn=obs_fn, nthread=nthread or os.cpu_count() or 1)
    qpos0, order = tower_starts(n_towers, seed)
    rngs = [np.random.default_rng([seed, i, 1]) for i in range(n_towers)]
    state = loop_start(model, qpos0, n_obs_steps)
    base = jax.random.key(seed)
    idx = np.arange(n_towers)

    def draw(state, i, rng, goal):
        start = state.now["qpos"][i, :3]
        if stroke == "hand":
            return draw_stroke(rng, start, goal)
        stacks = reach_stacks(_cubes(state.now["qpos"][i])[0], int(state.now["held"][i]), goal)
        return draw_reach_stroke(rng, start, goal, stacks)

    def steered_stage(state, goal, key):
        strokes = [draw(state, i, rng, goal[i]) for i, rng in enumerate(rngs)]
        obs = obs_fn(state.qpos, state.grip)
        samples = np.asarray(steered_fn(obs, strokes, key), np.float64)        # (N, B, T, 4)
        l2 = np.stack([metrics.sample_l2(samples[i], strokes[i]) for i in idx])
        chosen = metrics.executed_sample(l2, ranked)
        plan = hold_non_finite(samples[idx, chosen], np.asarray(obs)[:, -1, :4])
        state, _ = closed_loop(model, state, lambda o, k: plan, num_replans=1,
                               n_action_steps=n_action_steps, **loop)
        return state, _padded(strokes), l2[idx, chosen]

    def unconditional(obs, key):
        return hold_non_finite(unconditional_fn(obs, key), np.asarray(obs)[:, -1, :4])

    def replans(state, done_fn, key):
        state, rec = closed_loop(model, state, unconditional, num_replans=replan_budget,
                                 n_action_steps=n_action_steps, key=key, done_fn=done_fn, **loop)
        return state, rec["ran"].sum(1)

    rec = {k: [] for k in ("pick_goal", "place_goal", "pick_stroke", "place_stroke", "pick_l2",
                           "place_l2", "pick_replans", "place_replans", "held_after_pick",
                           "released", "placed_on_top", "standing_after")}

    def put(**values):
        for k, v in values.items():
            rec[k].append(v)

    for m in range(MOVES):
        k_pick, k_pick_rs, k_place, k_place_rs = (jax.random.fold_in(base, 4 * m + j) for j in range(4))
        goal = pick_goal(_cubes(state.now["qpos"])[0], order, m)
        state, drawn, l2 = steered_stage(state, goal, k_pick)
        state, n_rs = replans(state, lambda now: now["held"] >= 0, k_pick_rs)
        held = state.now["held"].copy()
        put(pick_goal=goal, pick_stroke=drawn, pick_l2=l2, pick_replans=n_rs, held_after_pick=held)

        goal = place_goal(_cubes(state.now["qpos"])[0], order, m)
        state, drawn, l2 = steered_stage(state, goal, k_place)
        state, n_rs = replans(state, lambda now: now["held"] < 0, k_place_rs)
        state, _ = closed_loop(model, state, lambda o, k: _hold(o, SETTLE_STEPS), num_replans=1,
                               n_action_steps=SETTLE_STEPS, **loop)
        pos, quat = _cubes(state.now["qpos"])
        released = state.now["held"] < 0
        placed = np.maximum(held, 0)
        top = np.asarray(on_top(jnp.asarray(pos[idx, placed]), jnp.asarray(quat[idx, placed]),
                                jnp.asarray(pos[idx, order[:, m]]), jnp.asarray(quat[idx, order[:, m]])))
        standing = np.asarray(jax.vmap(tower_standing)(jnp.asarray(pos), jnp.asarray(quat),
                                                       jnp.asarray(order[:, :m + 2])), bool)
        put(place_goal=goal, place_stroke=drawn, place_l2=l2, place_replans=n_rs, released=released,
            placed_on_top=top & released & (held >= 0) & (held != order[:, m]), standing_after=standing)

    out = {k: np.stack(v, axis=1) for k, v in rec.items()}
    held = out["held_after_pick"]
    intended = order[:, 1:]
    out["pick_outcome"] = np.where(held == intended, PICK_OUTCOMES[0],
                                   np.where(held >= 0, PICK_OUTCOMES[1], PICK_OUTCOMES[2]))
    out["order"], out["start_qpos"], out["final_qpos"] = order, qpos0, state.now["qpos"].copy()
    out["tower_standing"] = out["standing_after"][:, -1].copy()
    out["rates"] = {
        "tower": float(out["tower_standing"].mean()),
        **{f"pick_{o}": float((out["pick_outcome"] == o).mean()) for o in PICK_OUTCOMES},
        "placed_on_top": float(out["placed_on_top"].mean()),
        "standing_after_move": [float(x) for x in out["standing_after"].mean(0)],
    }
    return out


def run_towers(policy, method: str, guide_ratio: Union[float, Sequence[float], None] = None,
               n_towers: int = 10, seed: int = 0, batch_size: int = 32,
               num_inference_steps: Optional[int] = 10, replan_budget: int = REPLAN_BUDGET,
               nthread: Optional[int] = None, stroke: str = "hand") -> dict:
    """Runs the full-tower protocol (module docstring) for ``n_towers`` towers with a policy.

    Args:
        policy: a block-stacking :class:`itps_jax.DiffusionPolicy` (or ACT for RS, PR, OP).
        method: the steering method of the steered samples (``itps_jax.METHODS``).
        guide_ratio: β, a scalar or one value per visited denoising step; default the scene's
            (``PICK.guide_ratio``, as the benchmark runs it; 0 for methods that do not guide).
        n_towers: towers ``N``.
        seed: seeds the layouts, the orders, the user's strokes and the samplers.
        batch_size: steered samples ``B`` per stroke.
        num_inference_steps: DDIM steps (ignored for ACT).
        replan_budget: unconditional replans after each steered sample, at most.
        nthread: C MuJoCo rollout threads (default: the CPU count).
        stroke: how the synthetic user draws (:data:`STROKES`).

    Returns:
        Dict of numpy arrays, per tower ``(N, ...)`` and per move ``(N, 3, ...)``: ``order``
        (N, 4); ``start_qpos`` / ``final_qpos`` (N, 31); ``pick_goal`` / ``place_goal``
        (N, 3, 3); ``pick_stroke`` / ``place_stroke`` (N, 3, 40, 3), NaN-padded; ``pick_l2`` /
        ``place_l2`` (N, 3) the executed sample's mean L2 to its stroke (m); ``pick_replans`` /
        ``place_replans`` (N, 3) unconditional replans run; ``held_after_pick`` (N, 3) cube
        index or -1; ``pick_outcome`` (N, 3) one of :data:`PICK_OUTCOMES`; ``released`` (N, 3)
        the gripper held nothing after the place stage; ``placed_on_top`` (N, 3) the picked
        cube was released onto ``order[m]``; ``standing_after`` (N, 3) ``order[:m + 2]``
        stands; ``tower_standing`` (N,); plus ``rates`` (dict of floats: ``tower``,
        ``pick_intended``, ``pick_other``, ``pick_none``, ``placed_on_top`` over all moves, and
        ``standing_after_move`` a list of 3) and ``traces`` (compiles of the steered and the
        unconditional program during this call).
    """
    steps = num_inference_steps if isinstance(policy, itps_jax.DiffusionPolicy) else None
    steered, uncond = _program(policy, method, batch_size, steps), _program(policy, "rs", 1, steps)
    traces0 = (steered.traces, uncond.traces)
    beta = steered.guide_ratios(guide_ratio, PICK.guide_ratio)
    beta_off = uncond.guide_ratios(0.0)
    none_inter = itps_jax.prepare_interaction(policy, None)
    none_inter = jax.tree.map(lambda a: jnp.broadcast_to(a, (n_towers,) + a.shape), none_inter)

    def steered_fn(obs, strokes, key):
        span = metrics.stroke_steps(policy.config.n_action_steps)
        inters = [itps_jax.prepare_interaction(policy, itps_jax.Sketch(s, steps=span)) for s in strokes]
        return steered(policy, stack_trials(inters), _policy_obs(obs, policy), _tower_keys(key, n_towers), beta)

    def unconditional_fn(obs, key):
        out = uncond(policy, none_inter, _policy_obs(obs, policy), _tower_keys(key, n_towers), beta_off)
        return np.asarray(out)[:, 0]

    out = tower_protocol(steered_fn, unconditional_fn, n_action_steps=policy.config.n_action_steps,
                         ranked=METHOD_TABLE[method].needs_z,
                         n_obs_steps=policy.config.n_obs_steps, n_towers=n_towers, seed=seed,
                         replan_budget=replan_budget, nthread=nthread, stroke=stroke)
    out["traces"] = {"steered": steered.traces - traces0[0], "unconditional": uncond.traces - traces0[1]}
    return out


def _beta_arg(text: str):
    vals = [float(v) for v in text.split(",")]
    return vals[0] if len(vals) == 1 else vals


def _json_ready(out: dict) -> dict:
    """Per-tower records as lists (strokes without their NaN padding), rates and traces as is."""
    per = {}
    for k, v in out.items():
        if k in ("rates", "traces"):
            continue
        if k.endswith("_stroke"):
            per[k] = [[s[np.isfinite(s).all(-1)].round(6).tolist() for s in tower] for tower in v]
        elif v.dtype.kind == "f":
            per[k] = np.round(v, 6).tolist()
        else:
            per[k] = v.tolist()
    return per


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(
        prog="python -m benchmarks.block_stacking_towers",
        description="Full-tower runs: a block-stacking policy steered move by move, by a synthetic "
                    "user's strokes, to stack the four cubes in a random chosen order (protocol: the "
                    "module docstring). Writes OUT/tower_METHOD.json.")
    ap.add_argument("--policy", required=True, help="shipped policy name or checkpoint folder")
    ap.add_argument("--method", default="ss", choices=itps_jax.METHODS)
    ap.add_argument("--guide-ratio", type=_beta_arg, default=None,
                    help="β: one number, or one per visited denoising step, comma-separated "
                         "(default: the method's)")
    ap.add_argument("--n", type=int, default=10, help="towers")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--batch", type=int, default=32, help="steered samples per stroke")
    ap.add_argument("--steps", type=int, default=10, help="DDIM steps (num_inference_steps)")
    ap.add_argument("--replan-budget", type=int, default=REPLAN_BUDGET)
    ap.add_argument("--stroke", default="hand", choices=STROKES, help="how the synthetic user draws")
    ap.add_argument("--out", type=Path, default=Path("results"))
    args = ap.parse_args(argv)

    policy = itps_jax.load_pretrained(args.policy)
    t0 = time.perf_counter()
    out = run_towers(policy, args.method, args.guide_ratio, n_towers=args.n, seed=args.seed,
                     batch_size=args.batch, num_inference_steps=args.steps,
                     replan_budget=args.replan_budget, stroke=args.stroke)
    wall = time.perf_counter() - t0
    dev = jax.devices()[0]
    summary = {
        "policy": str(args.policy), "method": args.method,
        "guide_ratio": args.guide_ratio, "n_towers": args.n, "seed": args.seed,
        "batch_size": args.batch, "num_inference_steps": args.steps,
        "replan_budget": args.replan_budget, "settle_steps": SETTLE_STEPS, "stroke": args.stroke,
        "rates": out["rates"], "traces": out["traces"], "wall_s": round(wall, 2),
        "device": {"kind": dev.device_kind, "platform": dev.platform, "host_cpus": os.cpu_count(),
                   "jax": jax.__version__,
                   "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")},
        "towers": _json_ready(out),
    }
    name = f"tower_{args.method}.json" if args.stroke == "hand" else f"tower_{args.method}_{args.stroke}.json"
    path = Path(args.out) / name
    atomic_write_bytes(path, (json.dumps(summary, indent=1) + "\n").encode())
    r = out["rates"]
    print(f"{args.method}: {int(out['tower_standing'].sum())} of {args.n} towers stand in order "
          f"(picks: {r['pick_intended']:.2f} intended, {r['pick_other']:.2f} other, "
          f"{r['pick_none']:.2f} none; "
          f"placed on top {r['placed_on_top']:.2f}; {wall:.1f} s) -> {path}")


if __name__ == "__main__":
    main()
