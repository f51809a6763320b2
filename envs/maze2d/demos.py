"""Maze2D demonstrations from D4RL's waypoint controller, vectorised in MJX.

Every agent runs a continuous random walk: it heads for a random free target
cell along the shortest 4-connected grid path, whose waypoints are the cell
centres minus a uniform [0, 0.2) jitter per coordinate (D4RL subtracts it; the
final target is not jittered), tracked by the PD law
``clip(10 * (waypoint - pos) - vel, -1, 1)``. A waypoint is passed once the
agent is within 0.1 of it and, on reaching the target, a new target (another
cell) is drawn. The D4RL position-change test (< 0.1 per step) is omitted: the
+-5 velocity clip makes it always true.

The whole fleet is one ``jax.vmap`` over agents inside a ``lax.scan`` over
time; the controller state lives in the scan carry and the grid planner is a
host-precomputed next-hop table, so the jitted controller only indexes it.

Example:
    >>> data = generate_demos(jax.random.key(0), num_agents=8,
    ...                       steps_per_agent=300, progress=False)
    >>> data["observations"].shape, data["episode_ends"][-1]
    ((2400, 2), 2400)

CLI::

    python -m envs.maze2d.demos --steps 4000000 --agents 1000 --seed 0 \\
        --out data/maze2d_demos.npz
"""

from __future__ import annotations

import argparse
import collections
import functools
import os
import time
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from mujoco import mjx
from tqdm import tqdm

from envs.maze2d.collision import grid_collision
from envs.storage import load_npz, save_npz
from envs.maze2d.scene import (MAZE2D_LARGE, free_cells, make_model,
                               reset_data, step)

#: D4RL ``WaypointController`` defaults.
P_GAIN = 10.0
D_GAIN = -1.0
SOLVE_THRESH = 0.1
WAYPOINT_JITTER = 0.2
#: D4RL reset noise: position U(-0.1, 0.1), velocity N(0, 0.1^2).
_START_POS_NOISE = 0.1
_START_VEL_STD = 0.1

def next_hop_table(grid: np.ndarray = MAZE2D_LARGE) -> np.ndarray:
    """All-pairs next hop on shortest 4-connected paths between free cells.

    Args:
        grid: (rows, cols) array, 1 = wall; free cells must be connected.

    Returns:
        (F, F) int32 ``next_cell[a, b]``: the free-cell index (in
        :func:`free_cells` order) after ``a`` on a shortest path to ``b``;
        ``next_cell[b, b] == b``. Ties break in a fixed neighbour order, so
        following the table from ``a`` traces one consistent path.

    Example:
        >>> nxt = next_hop_table()
        >>> cells = free_cells()
        >>> cells[nxt[0, 1]]            # (1, 1) -> (1, 2) is one step
        array([1, 2], dtype=int32)
    """
    grid = np.asarray(grid)
    cells = free_cells(grid)
    index = {tuple(c): k for k, c in enumerate(cells)}
    neighbours = [
        [index[n] for n in ((i - 1, j), (i + 1, j), (i, j - 1), (i, j + 1))
         if n in index]
        for i, j in cells
    ]
    num = len(cells)
    table = np.empty((num, num), np.int32)
    for target in range(num):
        # BFS from the target gives every cell's distance to it; the next hop
        # is any neighbour one step closer.
        dist = np.full(num, -1)
        dist[target] = 0
        queue = collections.deque([target])
        while queue:
            a = queue.popleft()
            for b in neighbours[a]:
                if dist[b] < 0:
                    dist[b] = dist[a] + 1
                    queue.append(b)
        if (dist < 0).any():
            raise ValueError("free cells of the grid are not connected")
        table[target, target] = target
        for a in range(num):
            if a != target:
                table[a, target] = next(
                    b for b in neighbours[a] if dist[b] == dist[a] - 1)
    return table


class _Tables(NamedTuple):
    centres: jax.Array    # (F, 2) float32 free-cell centres
    next_hop: jax.Array   # (F, F) int32


class _Agent(NamedTuple):
    data: mjx.Data
    target: jax.Array     # () int32 free-cell index
    wp_cell: jax.Array    # () int32 free-cell index of the current waypoint
    waypoint: jax.Array   # (2,) jittered position being tracked


def _draw_other(u: jax.Array, exclude: jax.Array, num: int) -> jax.Array:
    """Uniform free-cell index != ``exclude`` from a U[0, 1) sample."""
    k = jnp.minimum((u * (num - 1)).astype(jnp.int32), num - 2)
    return k + (k >= exclude)


def _waypoint(tables: _Tables, cell: jax.Array, target: jax.Array,
              u: jax.Array) -> jax.Array:
    centre = tables.centres[cell]
    return jnp.where(cell == target, centre, centre - WAYPOINT_JITTER * u)


def _agent_step(mx: mjx.Model, tables: _Tables, agent: _Agent,
                u: jax.Array) -> tuple[_Agent, jax.Array]:
    """One controller + physics step; ``u`` is (3,) U[0, 1) noise."""
    num = tables.centres.shape[0]
    pos, vel = agent.data.qpos, agent.data.qvel
    at_target = (jnp.linalg.norm(pos - tables.centres[agent.target])
                 < SOLVE_THRESH)
    passed = jnp.linalg.norm(pos - agent.waypoint) < SOLVE_THRESH
    # D4RL re-plans from the (gridified) position once the target is solved,
    # which is the target cell itself; otherwise the path continues from the
    # waypoint just passed.
    target = jnp.where(at_target, _draw_other(u[0], agent.target, num),
                       agent.target)
    src = jnp.where(at_target, agent.target, agent.wp_cell)
    hop = tables.next_hop[src, target]
    advance = at_target | passed
    wp_cell = jnp.where(advance, hop, agent.wp_cell)
    waypoint = jnp.where(advance, _waypoint(tables, hop, target, u[1:]),
                         agent.waypoint)

    action = jnp.clip(P_GAIN * (waypoint - pos) + D_GAIN * vel, -1.0, 1.0)
    data = step(mx, agent.data, action)
    record = jnp.concatenate([pos, vel, action])
    return _Agent(data, target, wp_cell, waypoint), record


def _init_agent(mx: mjx.Model, tables: _Tables, key: jax.Array) -> _Agent:
    num = tables.centres.shape[0]
    k_cell, k_pos, k_vel, k_tgt, k_wp = jax.random.split(key, 5)
    start = jax.random.randint(k_cell, (), 0, num)
    pos = tables.centres[start] + jax.random.uniform(
        k_pos, (2,), minval=-_START_POS_NOISE, maxval=_START_POS_NOISE)
    vel = _START_VEL_STD * jax.random.normal(k_vel, (2,))
    target = _draw_other(jax.random.uniform(k_tgt), start, num)
    hop = tables.next_hop[start, target]
    waypoint = _waypoint(tables, hop, target, jax.random.uniform(k_wp, (2,)))
    return _Agent(reset_data(mx, pos, vel), target, hop, waypoint)


@functools.partial(jax.jit, static_argnames=("num_agents",))
def _init_fleet(mx, tables, key, num_agents):
    keys = jax.random.split(key, num_agents)
    return jax.vmap(_init_agent, in_axes=(None, None, 0))(mx, tables, keys)


@functools.partial(jax.jit, static_argnames=("length",))
def _rollout(mx, tables, fleet, key, t0, length):
    """``length`` steps of the whole fleet -> (fleet, (length, A, 6) record)."""
    num_agents = fleet.target.shape[0]
    vstep = jax.vmap(_agent_step, in_axes=(None, None, 0, 0))
    # Noise keyed on the global step index keeps results independent of the
    # chunking. Drawing it outside the scan body halves the compile time
    # (threefry inside the loop body costs XLA as much as the MJX step).
    noise = jax.vmap(lambda t: jax.random.uniform(
        jax.random.fold_in(key, t), (num_agents, 3)))(t0 + jnp.arange(length))

    def body(fleet, u):
        return vstep(mx, tables, fleet, u)

    return jax.lax.scan(body, fleet, noise)


def _collision_free_segments(bad: np.ndarray,
                             min_len: int) -> list[tuple[int, int]]:
    """Maximal [start, end) runs of ``~bad`` with length >= ``min_len``."""
    edges = np.flatnonzero(np.diff(np.concatenate([[1], bad, [1]]).astype(
        np.int8)))
    runs = edges.reshape(-1, 2)    # alternating good-start / good-end
    return [(s, e) for s, e in runs if e - s >= min_len]


@functools.lru_cache(maxsize=4)
def _scene(grid_bytes: bytes, shape: tuple[int, int]):
    grid = np.frombuffer(grid_bytes, np.int8).reshape(shape)
    mx = mjx.put_model(make_model(grid))
    tables = _Tables(jnp.asarray(free_cells(grid), jnp.float32),
                     jnp.asarray(next_hop_table(grid)))
    return mx, tables


def generate_demos(
    key: jax.Array,
    num_agents: int,
    steps_per_agent: int,
    grid: np.ndarray = MAZE2D_LARGE,
    *,
    chunk: int = 250,
    min_segment_len: int = 1,
    progress: bool = True,
) -> dict[str, np.ndarray]:
    """Rolls out the waypoint controller for ``num_agents`` agents in MJX.

    States that collide by the grid rule (none are expected: the physics keeps
    the ball outside the walls) split their agent's episode; the collision-free
    pieces of at least ``min_segment_len`` steps are kept as episodes.

    Args:
        key: JAX PRNG key; the same key gives identical arrays.
        num_agents: parallel agents, one episode each before splitting.
        steps_per_agent: control steps (0.01 s) per agent.
        grid: (rows, cols) maze, 1 = wall.
        chunk: scan steps per jitted call (progress-bar granularity only; the
            result does not depend on it).
        min_segment_len: shortest collision-free piece kept as an episode.
        progress: show a tqdm bar.

    Returns:
        Dict of numpy arrays, agents' episodes concatenated:
        ``observations`` (N, 2) float32 positions, ``velocities`` (N, 2),
        ``actions`` (N, 2) in [-1, 1], ``episode_ends`` (E,) int64 cumulative
        exclusive ends, ``num_dropped`` () int64 states dropped by the check.

    Example:
        >>> data = generate_demos(jax.random.key(1), 4, 100, progress=False)
        >>> data["actions"].shape
        (400, 2)
    """
    grid = np.ascontiguousarray(grid, np.int8)
    mx, tables = _scene(grid.tobytes(), grid.shape)
    k_init, k_steps = jax.random.split(key)
    fleet = _init_fleet(mx, tables, k_init, num_agents)
    chunk = max(1, min(chunk, steps_per_agent))
    num_chunks = -(-steps_per_agent // chunk)
    record = np.empty((steps_per_agent, num_agents, 6), np.float32)
    with tqdm(total=num_agents * steps_per_agent, disable=not progress,
              unit="step", unit_scale=True, desc="maze2d demos") as bar:
        for c in range(num_chunks):
            # Every call has the same static length (one compile); the tail of
            # the last chunk is discarded.
            fleet, rec = _rollout(mx, tables, fleet, k_steps,
                                  jnp.int32(c * chunk), chunk)
            t0, t1 = c * chunk, min((c + 1) * chunk, steps_per_agent)
            record[t0:t1] = np.asarray(rec)[: t1 - t0]
            bar.update((t1 - t0) * num_agents)

    record = record.transpose(1, 0, 2)                      # (A, T, 6)
    bad = np.asarray(grid_collision(record[..., :2], grid)[0])
    pieces, ends, total = [], [], 0
    for a in range(num_agents):
        for s, e in _collision_free_segments(bad[a], min_segment_len):
            pieces.append(record[a, s:e])
            total += e - s
            ends.append(total)
    flat = (np.concatenate(pieces) if pieces
            else np.zeros((0, 6), np.float32))
    return {
        "observations": np.ascontiguousarray(flat[:, 0:2]),
        "velocities": np.ascontiguousarray(flat[:, 2:4]),
        "actions": np.ascontiguousarray(flat[:, 4:6]),
        "episode_ends": np.asarray(ends, np.int64),
        "num_dropped": np.asarray(num_agents * steps_per_agent - total,
                                  np.int64),
    }


def save_demos(path: str | os.PathLike, data: dict[str, np.ndarray]) -> None:
    """Atomically writes the demonstrations as a compressed npz (:func:`envs.storage.save_npz`)."""
    save_npz(path, data)


def load_demos(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """Loads a :func:`save_demos` archive (no pickles)."""
    return load_npz(path)


def training_arrays(data: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """The trainer's dataset (:mod:`itps_jax.train.data`) from maze demonstrations.

    As in the ITPS maze setup, the policy learns the demonstrated trajectory
    itself: the position is the robot state, the environment state and the
    action (the policy outputs future positions, not the controller's forces).

    Args:
        data: :func:`generate_demos` / :func:`load_demos` output; only
            ``observations`` (N, 2) and ``episode_ends`` are read.

    Returns:
        ``observation.state``, ``observation.environment_state`` and ``action``
        (each the (N, 2) float32 positions) and ``episode_ends`` (E,) int64.

    Example:
        >>> arrays = training_arrays(load_demos("data/maze2d_demos.npz"))
        >>> sorted(arrays)
        ['action', 'episode_ends', 'observation.environment_state', 'observation.state']
    """
    for key in ("observations", "episode_ends"):
        if key not in data:
            raise KeyError(f"Maze demonstrations lack {key!r} (have {sorted(data)}).")
    pos = np.asarray(data["observations"], np.float32)
    if pos.ndim != 2 or pos.shape[1] != 2:
        raise ValueError(f"observations must be (N, 2) positions, got {pos.shape}.")
    return {"observation.state": pos, "observation.environment_state": pos,
            "action": pos, "episode_ends": np.asarray(data["episode_ends"])}


def mean_distance_per_window(data: dict[str, np.ndarray],
                             window: int = 64) -> tuple[float, float]:
    """Mean (path length, net displacement) over ``window``-step windows.

    Windows never straddle episodes; used to check that a policy horizon of 64
    steps spans a few cells.
    """
    obs, ends = data["observations"], data["episode_ends"]
    starts = np.concatenate([[0], ends[:-1]])
    paths, disps = [], []
    for s, e in zip(starts, ends):
        ep = obs[s:e]
        if len(ep) <= window:
            continue
        seg = np.linalg.norm(np.diff(ep, axis=0), axis=-1)
        cum = np.concatenate([[0.0], np.cumsum(seg)])
        paths.append(cum[window:] - cum[:-window])
        disps.append(np.linalg.norm(ep[window:] - ep[:-window], axis=-1))
    if not paths:
        return float("nan"), float("nan")
    return (float(np.concatenate(paths).mean()),
            float(np.concatenate(disps).mean()))


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=4_000_000,
                        help="total steps over all agents (paper: 4M)")
    parser.add_argument("--agents", type=int, default=1000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--chunk", type=int, default=250)
    parser.add_argument("--out", default="data/maze2d_demos.npz")
    args = parser.parse_args(argv)

    steps_per_agent = -(-args.steps // args.agents)
    start = time.perf_counter()
    data = generate_demos(jax.random.key(args.seed), args.agents,
                          steps_per_agent, chunk=args.chunk)
    wall = time.perf_counter() - start
    save_demos(args.out, data)

    kept, dropped = len(data["observations"]), int(data["num_dropped"])
    path64, disp64 = mean_distance_per_window(data, 64)
    print(f"maze2d demos -> {args.out}")
    print(f"  agents x steps   : {args.agents} x {steps_per_agent} "
          f"= {args.agents * steps_per_agent}")
    print(f"  steps kept       : {kept}")
    print(f"  steps dropped    : {dropped} (grid-rule collisions)")
    print(f"  episodes         : {len(data['episode_ends'])}")
    print(f"  wall time        : {wall:.1f} s "
          f"({args.agents * steps_per_agent / wall:,.0f} steps/s incl. compile)")
    print(f"  per 64 steps     : path {path64:.2f}, displacement {disp64:.2f} "
          f"(cells)")


if __name__ == "__main__":
    main()
