"""Block-stacking demonstrations: scripted plans executed in MJX, failures dropped and counted.

Each episode is planned by :func:`envs.block_stacking.planner.plan_episodes` and executed, in
batches of ``batch`` scenes (one compiled program per batch shape), by
:func:`envs.tabletop.rollout_actions` through the physics. The recorded observations are the
physics' own (not the plan's), and every episode is checked: after each move every cube must
be within ``CHECK_TOL`` of where the planner put it and upright, otherwise the episode is
dropped (and counted). So every demonstration kept is one the physics carried out.

Arrays saved (``N`` control steps, ``E`` kept episodes, ``M`` moves per episode):
``observations`` (N, 32) float32, :func:`envs.block_stacking.scene.observation_vector` before each
action; ``actions`` (N, 4) float32, xyz target and grip; ``episode_ends`` (E,) int64
cumulative exclusive ends; ``src`` / ``dst_block`` (E, M) int8, each move's cube and the cube it
went on (-1: the table); ``num_episodes`` () int64 episodes executed; ``num_dropped`` () int64
episodes that failed the check; ``planner_style`` () int64, the planner's style as its index in
:data:`envs.block_stacking.planner.STYLES`.

CLI (the multi-million-step set on a GPU: 20,480 episodes of 4 moves, 248 control steps each,
5.08 M control steps = 50.8 M physics steps, in 5 batches of 4,096 scenes, one compile)::

    python -m envs.block_stacking.demos --episodes 20480 --moves 4 --batch 4096 \\
        --seed 0 --out data/block_stacking_demos.npz

and the CPU-sized set shipped as ``envs/block_stacking/data/demos_small.npz`` (MJX on a 2-core
CPU; ``--engine c`` runs the same episodes through C MuJoCo, several times faster there)::

    python -m envs.block_stacking.demos --episodes 32 --moves 4 --batch 16 --seed 0 \\
        --out envs/block_stacking/data/demos_small.npz

Example:
    >>> data = generate_demos(jax.random.key(0), num_episodes=4, num_moves=2, batch=4,
    ...                       progress=False)
    >>> data["observations"].shape[1], data["actions"].shape[1]
    (32, 4)
"""

from __future__ import annotations

import argparse
import functools
import os
import time

import envs.tabletop  # noqa: F401  (CPU XLA flag first)

import jax
import jax.numpy as jnp
import numpy as np
from tqdm import tqdm

from envs.block_stacking.planner import DEMO_STYLE, MOVE_STEPS, STYLES, decision_phases, plan_episodes
from envs.storage import load_npz, save_npz
from envs.block_stacking.scene import (CUBE_CENTRE_DIMS, NUM_BLOCKS, OBS_DIM, SUBSTEPS, block_grasp_spec,
                                       make_model, observation_vector, policy_inputs, put_model, reset_data)
from envs.block_stacking.success import upright
from envs.tabletop import rollout_actions, rollout_actions_c

__all__ = ["CHECK_TOL", "DECISION_WEIGHT", "check_episodes", "decision_frames", "execute_plans", "generate_demos", "load_demos",
           "save_demos", "training_arrays"]

#: Largest distance (m) of a cube from its planned centre after a move.
CHECK_TOL = 0.015
#: How many times a training window that starts at a decision frame (:func:`decision_frames`)
#: is counted, against once for any other.
DECISION_WEIGHT = 3


@functools.lru_cache(maxsize=1)
def _scene():
    model = make_model()
    return put_model(model), block_grasp_spec(model)


def execute_plans(plan: dict, substeps: int = SUBSTEPS, engine: str = "mjx") -> dict:
    """Executes planned episodes (a :func:`plan_episodes` dict) in the physics.

    Args:
        plan: planned episodes.
        substeps: physics steps per action.
        engine: ``"mjx"`` (:func:`envs.tabletop.rollout_actions`, any JAX device) or ``"c"``
            (:func:`envs.tabletop.rollout_actions_c`, C MuJoCo's threaded rollout on the CPU).

    Returns:
        ``qpos``, ``grip`` and ``held`` records as numpy arrays.
    """
    mx, spec = _scene()
    if engine == "c":
        model = make_model()
        data = jax.vmap(reset_data, in_axes=(None, 0, 0))(mx, plan["block_xy"],
                                                          plan["gripper_pos"])
        return rollout_actions_c(model, np.asarray(data.qpos), np.asarray(plan["actions"]),
                                 spec=spec, substeps=substeps, nthread=os.cpu_count() or 1)
    if engine != "mjx":
        raise ValueError(f"engine must be 'mjx' or 'c', got {engine!r}")
    data = jax.vmap(reset_data, in_axes=(None, 0, 0))(mx, plan["block_xy"], plan["gripper_pos"])
    out = rollout_actions(mx, data, plan["actions"], spec=spec, substeps=substeps)
    return {k: np.asarray(v) for k, v in out.items() if k != "data"}


def check_episodes(plan: dict, qpos: np.ndarray) -> np.ndarray:
    """Whether each executed episode did what was planned: (B,) bool.

    Args:
        plan: :func:`plan_episodes` output (``block_pos`` (B, M + 1, 4, 3)).
        qpos: (B, M * MOVE_STEPS + 1, 31) executed states.
    """
    planned = np.asarray(plan["block_pos"])
    num_moves = planned.shape[1] - 1
    ends = qpos[:, ::MOVE_STEPS][:, : num_moves + 1]              # before, then after each move
    free = ends[..., 3:3 + 7 * NUM_BLOCKS].reshape(ends.shape[:2] + (NUM_BLOCKS, 7))
    close = np.linalg.norm(free[..., :3] - planned, axis=-1) <= CHECK_TOL
    stand = np.asarray(upright(jnp.asarray(free[..., 3:])))
    return (close & stand).all(axis=(1, 2))


def generate_demos(key: jax.Array, num_episodes: int, num_moves: int = 4, *, batch: int = 16,
                   p_stack: float = 0.7, engine: str = "mjx", style: str = DEMO_STYLE,
                   progress: bool = True) -> dict[str, np.ndarray]:
    """Plans, executes and checks ``num_episodes`` episodes; keeps those that pass.

    Args:
        key: PRNG key; the same key and ``batch`` give the same arrays.
        num_episodes: episodes executed (rounded up to a multiple of ``batch``; the extra
            ones are discarded before anything is counted).
        num_moves: moves per episode (``num_moves * 62`` control steps of 0.1 s).
        batch: scenes per compiled rollout.
        p_stack: see :func:`plan_episodes`.
        engine: physics engine, see :func:`execute_plans` (``"c"`` is the faster one on a CPU).
        style: the planner's style (:data:`envs.block_stacking.planner.STYLES`): ``"over"``
            travels at a height over the tallest stack, ``"direct"`` moves as a motion planner's
            minimal, near-straight plans do.
        progress: tqdm bar over control steps.

    Returns:
        The arrays described in the module docstring.
    """
    obs, acts, srcs, dsts = [], [], [], []
    dropped = 0
    steps = num_moves * MOVE_STEPS
    with tqdm(total=num_episodes * steps, disable=not progress, unit="step", unit_scale=True,
              desc="block stacking demos") as bar:
        for b, k in enumerate(jax.random.split(key, -(-num_episodes // batch))):
            plan = plan_episodes(k, batch, num_moves, p_stack, style)
            rec = execute_plans(plan, engine=engine)
            take = min(batch, num_episodes - b * batch)
            ok = check_episodes(plan, rec["qpos"])[:take]
            dropped += int(take - ok.sum())
            obs.append(observation_vector(rec["qpos"][:, :-1], rec["grip"][:, :-1], np)[:take][ok])
            acts.append(np.asarray(plan["actions"])[:take][ok])
            srcs.append(np.asarray(plan["src"])[:take][ok])
            dsts.append(np.asarray(plan["dst_block"])[:take][ok])
            bar.update(take * steps)
    obs = np.concatenate(obs).astype(np.float32)
    kept = len(obs)
    return {
        "observations": obs.reshape(-1, OBS_DIM),
        "actions": np.concatenate(acts).astype(np.float32).reshape(-1, 4),
        "episode_ends": (np.arange(1, kept + 1) * steps).astype(np.int64),
        "src": np.concatenate(srcs).astype(np.int8),
        "dst_block": np.concatenate(dsts).astype(np.int8),
        "num_episodes": np.asarray(num_episodes, np.int64),
        "num_dropped": np.asarray(dropped, np.int64),
        "planner_style": np.asarray(STYLES.index(style), np.int64),
    }


def save_demos(path: str | os.PathLike, data: dict[str, np.ndarray]) -> None:
    """Atomically writes the demonstrations as a compressed npz (:func:`envs.storage.save_npz`)."""
    save_npz(path, data)


def load_demos(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """Loads a :func:`save_demos` archive (no pickles)."""
    return load_npz(path)


def decision_frames(episode_ends: np.ndarray) -> np.ndarray:
    """``(N,)`` bool: the frames at which the demonstrator has chosen its next cube or spot but
    its motion does not show it yet (:func:`envs.block_stacking.planner.decision_phases`).

    These are the frames a policy can only get right by reading the cubes: elsewhere the
    gripper's own recent motion tells where it is going. They are 24 of a move's 62 steps.

    Raises:
      ValueError: an episode that is not a whole number of moves.
    """
    ends = np.asarray(episode_ends, np.int64)
    lengths = np.diff(np.concatenate([[0], ends]))
    if np.any(lengths % MOVE_STEPS):
        raise ValueError(f"block-stacking episodes are whole moves of {MOVE_STEPS} steps; got lengths "
                         f"{sorted(set(lengths.tolist()))[:5]}")
    begins = np.repeat(ends - lengths, lengths)                 # each frame's episode start
    return decision_phases()[(np.arange(ends[-1]) - begins) % MOVE_STEPS]


def training_arrays(data: dict[str, np.ndarray], env_dim: int = CUBE_CENTRE_DIMS,
                    decision_weight: int = DECISION_WEIGHT) -> dict[str, np.ndarray]:
    """The trainer's dataset (:mod:`itps_jax.train.data`) from saved block-stacking demonstrations.

    The robot state is the gripper (xyz and its last grip command), the environment state the
    cubes (:func:`envs.block_stacking.scene.policy_inputs`: their centres by default), the action
    the commanded xyz target and grip: the policy predicts where the gripper is sent, as the
    planner sends it.

    Windows that start at a decision frame (:func:`decision_frames`) are drawn
    ``decision_weight`` times as often as the others (the dataset's ``sample_weight``). Drawn
    uniformly, a policy is rewarded mostly for continuing its own motion, and the first shipped
    DP, trained so, went for no cube from 90% of its demonstrations' starting states. The
    weighting spends more of each batch on the choice; on its own it did not teach the choice in
    a short CPU fine-tune (``docs/block_stacking.md``).

    Args:
        data: :func:`generate_demos` / :func:`load_demos` output; ``observations`` (N, 32),
            ``actions`` (N, 4) and ``episode_ends`` are read.
        env_dim: 12 (the cubes' centres) or 28 (centres, then quaternions: the first shipped DP's).
        decision_weight: a positive integer; 1 draws every window equally (no ``sample_weight``).

    Returns:
        ``observation.state`` (N, 4), ``observation.environment_state`` (N, env_dim) and
        ``action`` (N, 4) float32, ``episode_ends`` (E,) int64, and ``sample_weight`` (N,)
        int64 unless ``decision_weight`` is 1.

    Raises:
        KeyError: a needed array is missing. ValueError: shapes that are not the saved layout's,
            episodes that are not whole moves, or a ``decision_weight`` that is not a positive
            integer.

    Example:
        >>> arrays = training_arrays(load_demos("envs/block_stacking/data/demos_small.npz"))
        >>> arrays["observation.environment_state"].shape[1]
        12
    """
    for key in ("observations", "actions", "episode_ends"):
        if key not in data:
            raise KeyError(f"block-stacking demonstrations lack {key!r} (have {sorted(data)}).")
    obs = np.asarray(data["observations"], np.float32)
    act = np.asarray(data["actions"], np.float32)
    if obs.ndim != 2 or obs.shape[1] != OBS_DIM or act.shape != (len(obs), 4):
        raise ValueError(f"observations must be (N, {OBS_DIM}) and actions (N, 4), got {obs.shape} and {act.shape}.")
    if int(decision_weight) != decision_weight or decision_weight < 1:
        raise ValueError(f"decision_weight must be a positive integer, got {decision_weight!r}.")
    ends = np.asarray(data["episode_ends"], np.int64)
    out = {**policy_inputs(obs, env_dim), "action": act, "episode_ends": ends}
    if decision_weight > 1:
        out["sample_weight"] = np.where(decision_frames(ends), int(decision_weight), 1).astype(np.int64)
    return out


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(
        prog="python -m envs.block_stacking.demos", description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=32, help="episodes executed")
    parser.add_argument("--moves", type=int, default=4, help="moves per episode")
    parser.add_argument("--batch", type=int, default=16, help="scenes per compiled rollout")
    parser.add_argument("--p-stack", type=float, default=0.7)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--planner", choices=STYLES, default=DEMO_STYLE,
                        help="the planner's style: over (at a travel height) or direct (near-straight, "
                             f"rising only over stacks in the way, as CuRobo's plans); default {DEMO_STYLE}, "
                             "the shipped policy's")
    parser.add_argument("--engine", choices=("mjx", "c"), default="mjx",
                        help="mjx (GPU or CPU) or c (C MuJoCo's threaded rollout, CPU)")
    parser.add_argument("--out", default="data/block_stacking_demos.npz")
    args = parser.parse_args(argv)

    start = time.perf_counter()
    data = generate_demos(jax.random.key(args.seed), args.episodes, args.moves,
                          batch=args.batch, p_stack=args.p_stack, engine=args.engine,
                          style=args.planner)
    wall = time.perf_counter() - start
    save_demos(args.out, data)
    steps = args.episodes * args.moves * MOVE_STEPS
    device = "CPU (C MuJoCo)" if args.engine == "c" else jax.devices()[0].device_kind
    print(f"block stacking demos -> {args.out}  (planner {args.planner}, engine {args.engine}, device: {device})")
    print(f"  episodes executed : {args.episodes} ({steps} control steps, "
          f"{steps * SUBSTEPS} physics steps)")
    print(f"  episodes dropped  : {int(data['num_dropped'])} (failed the physics check)")
    print(f"  steps kept        : {len(data['observations'])}")
    print(f"  wall time         : {wall:.1f} s ({steps * SUBSTEPS / wall:,.0f} physics "
          "steps/s incl. compile)")


if __name__ == "__main__":
    main()
