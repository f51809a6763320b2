"""Tests for the Maze2D world (envs/maze2d): grid rule, MJX collisions, demos."""

import os

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from envs.maze2d import (MAX_SPEED, MAZE2D_LARGE, agent_geom_id, free_cells,
                         generate_demos, grid_collision, is_wall_cell,
                         load_demos, make_model, mjx_collision, put_model,
                         save_demos, wall_cells)
from envs.maze2d import demos as demos_lib
from envs.maze2d.collision import _min_wall_distance
from envs.maze2d.demos import mean_distance_per_window, next_hop_table

# One (B, T) shape for every MJX collision call so it compiles once.
_B, _T = 4, 64
_N = _B * _T
_GRID_LO = np.array([-0.5, -0.5])
_GRID_HI = np.array(MAZE2D_LARGE.shape) - 0.5


def c_min_wall_distance(model: mujoco.MjModel, states: np.ndarray) -> np.ndarray:
    """C MuJoCo reference: min agent-wall contact distance per state.

    C MuJoCo only reports contacts closer than the geoms' margin (0 here), so
    ``inf`` means "not touching".
    """
    data = mujoco.MjData(model)
    agent = agent_geom_id(model)
    out = np.full(len(states), np.inf)
    for k, xy in enumerate(states):
        data.qpos[:] = xy
        data.qvel[:] = 0.0
        mujoco.mj_forward(model, data)
        mine = (data.contact.geom == agent).any(axis=1)
        if mine.any():
            out[k] = data.contact.dist[mine].min()
    return out


def _states_near_walls(rng: np.random.Generator, n: int) -> np.ndarray:
    """A third uniform over the grid, a third near wall faces, a third near
    corners (contact starts at offset 0.4 = 0.5 - radius from a cell centre)."""
    k = n // 3
    uniform = rng.uniform(_GRID_LO, _GRID_HI, size=(k, 2))
    cells = free_cells()[rng.integers(len(free_cells()), size=n - k)]
    off = rng.uniform(-0.5, 0.5, size=(n - k, 2))
    band = rng.uniform(0.3, 0.5, size=(n - k, 2)) * rng.choice([-1, 1],
                                                              size=(n - k, 2))
    face = np.arange(n - k) < (n - k) // 2
    axis = rng.integers(2, size=n - k)
    off[face, axis[face]] = band[face, axis[face]]
    off[~face] = band[~face]
    return np.concatenate([uniform, cells + off])


# --------------------------------------------------------------------------- #
# Scene
# --------------------------------------------------------------------------- #

def test_grid_and_model_match_d4rl_point_mass():
    assert MAZE2D_LARGE.shape == (9, 12) and MAZE2D_LARGE.dtype == np.int8
    assert len(free_cells()) == 46 and len(wall_cells()) == 62
    assert is_wall_cell(0, 0) and not is_wall_cell(1, 1)
    assert is_wall_cell(-1, 3) and is_wall_cell(4, 12)

    m = make_model()
    assert m.opt.timestep == pytest.approx(0.01)
    assert m.opt.integrator == mujoco.mjtIntegrator.mjINT_EULER
    np.testing.assert_array_equal(m.opt.gravity, 0.0)
    assert (m.nq, m.nv, m.nu) == (2, 2, 2)
    np.testing.assert_allclose(m.dof_damping, 1.0)
    np.testing.assert_allclose(m.actuator_gear[:, 0], 100.0)
    np.testing.assert_allclose(m.actuator_ctrlrange, [[-1, 1], [-1, 1]])
    assert m.actuator_ctrllimited.all()
    agent = agent_geom_id(m)
    assert m.geom_size[agent, 0] == pytest.approx(0.1)
    walls = [g for g in range(m.ngeom)
             if m.geom_type[g] == mujoco.mjtGeom.mjGEOM_BOX]
    np.testing.assert_allclose(
        sorted(map(tuple, m.geom_pos[walls, :2])), wall_cells())
    np.testing.assert_allclose(m.geom_size[walls, :2], 0.5)


def test_next_hop_table_traces_shortest_grid_paths():
    cells, nxt = free_cells(), next_hop_table()
    a, b = 0, len(cells) - 1          # (1, 1) -> (7, 10): opposite corners
    path = [a]
    while path[-1] != b:
        path.append(int(nxt[path[-1], b]))
        assert np.abs(cells[path[-1]] - cells[path[-2]]).sum() == 1
        assert len(path) <= len(cells)
    assert (np.diag(nxt) == np.arange(len(cells))).all()
    # Every hop is a 4-neighbour free cell.
    steps = np.abs(cells[nxt] - cells[:, None, :]).sum(-1)
    off_diag = ~np.eye(len(cells), dtype=bool)
    assert (steps[off_diag] == 1).all()


# --------------------------------------------------------------------------- #
# Collisions
# --------------------------------------------------------------------------- #

def test_grid_rule_hand_cases():
    traj = jnp.array([
        [0.0, 0.0],      # wall centre
        [1.0, 1.0],      # free-cell centre
        [-1.0, 3.0],     # above the grid
        [20.0, 20.0],    # far outside
        [1.0, 0.49],     # rounds into wall (1, 0)
        [1.0, 0.51],     # rounds into free (1, 1)
        [3.0, 7.0],      # interior wall
        [jnp.nan, 1.0],  # invalid
    ])
    per_step, per_traj = grid_collision(traj)
    np.testing.assert_array_equal(
        per_step, [True, False, True, True, True, False, True, True])
    assert bool(per_traj)
    per_step, per_traj = grid_collision(jnp.ones((3, 5, 2)))
    assert per_step.shape == (3, 5) and per_traj.shape == (3,)
    assert not per_traj.any()


@pytest.fixture(scope="module")
def mx():
    return put_model()


@pytest.mark.parametrize("radius", [0.1, 0.05])
def test_mjx_collision_matches_c_mujoco(mx, radius):
    rng = np.random.default_rng(int(radius * 1000))
    states = _states_near_walls(rng, _N)
    ref = c_min_wall_distance(make_model(agent_radius=radius,
                                         max_geom_pairs=None), states)
    dist = np.asarray(_min_wall_distance(
        mx, jnp.asarray(states.reshape(_B, _T, 2), jnp.float32),
        jnp.float32(radius))).ravel()
    per_step, per_traj = mjx_collision(mx, states.reshape(_B, _T, 2), radius)
    per_step = np.asarray(per_step).ravel()

    # Both outcomes must be well represented for the comparison to mean much.
    assert 20 < (ref < 0).sum() < _N - 20
    assert (np.abs(ref) < 0.05).sum() > 20          # grazing contacts
    clear = np.abs(ref) > 1e-4                      # float32 vs float64
    np.testing.assert_array_equal(per_step[clear], (ref < 0)[clear])
    np.testing.assert_array_equal(np.asarray(per_traj),
                                  per_step.reshape(_B, _T).any(-1))
    # Penetration depths agree too (separated pairs only in sign: MJX's
    # sphere-box collider reports dist = 1.0 once a box face separates them).
    pen = ref < 0
    np.testing.assert_allclose(dist[pen], ref[pen], atol=1e-4)


def test_mjx_tiny_radius_matches_grid_rule(mx):
    rng = np.random.default_rng(1)
    states = rng.uniform(_GRID_LO, _GRID_HI, size=(_B, _T, 2))
    frac = states - np.floor(states)
    away = (np.abs(frac - 0.5) > 0.05).all(-1)
    mjx_hit, _ = mjx_collision(mx, states, radius=1e-3)
    grid_hit, _ = grid_collision(states)
    assert away.sum() > 150
    np.testing.assert_array_equal(np.asarray(mjx_hit)[away],
                                  np.asarray(grid_hit)[away])


def test_mjx_collision_rejects_radius_beyond_cull(mx):
    with pytest.raises(ValueError):
        mjx_collision(mx, np.zeros((1, 1, 2)), radius=0.3)


# --------------------------------------------------------------------------- #
# Demonstrations
# --------------------------------------------------------------------------- #

_AGENTS, _STEPS = 8, 300


@pytest.fixture(scope="module")
def demos():
    return generate_demos(jax.random.key(0), _AGENTS, _STEPS, progress=False)


def test_demos_shapes_and_bounds(demos):
    n = _AGENTS * _STEPS
    assert demos["observations"].shape == (n, 2)
    assert demos["velocities"].shape == (n, 2)
    assert demos["actions"].shape == (n, 2)
    np.testing.assert_array_equal(demos["episode_ends"],
                                  np.arange(1, _AGENTS + 1) * _STEPS)
    assert int(demos["num_dropped"]) == 0
    assert np.abs(demos["actions"]).max() <= 1.0
    assert np.abs(demos["velocities"]).max() <= MAX_SPEED
    assert np.isfinite(demos["observations"]).all()


def test_demos_collision_free_by_grid_rule(demos):
    per_step, _ = grid_collision(demos["observations"])
    assert not np.asarray(per_step).any()


def test_demos_move_between_cells(demos):
    obs = demos["observations"].reshape(_AGENTS, _STEPS, 2)
    for ep in obs:
        assert len(np.unique(np.round(ep).astype(int), axis=0)) >= 3
    # Consecutive positions follow the recorded velocities (semi-implicit
    # Euler, dt 0.01) except where the +-5 clip changed the velocity.
    vel = demos["velocities"].reshape(_AGENTS, _STEPS, 2)[:, 1:]
    unclipped = np.abs(vel) < MAX_SPEED - 1e-3
    np.testing.assert_allclose((obs[:, 1:] - obs[:, :-1])[unclipped],
                               0.01 * vel[unclipped], atol=1e-5)
    path64, _ = mean_distance_per_window(demos, 64)
    assert 1.0 < path64 < 3.5


def test_demos_deterministic_per_seed(demos):
    again = generate_demos(jax.random.key(0), _AGENTS, _STEPS, progress=False)
    other = generate_demos(jax.random.key(1), _AGENTS, _STEPS, progress=False)
    for k in demos:
        np.testing.assert_array_equal(demos[k], again[k])
    assert not np.array_equal(demos["observations"], other["observations"])


def test_mjx_step_matches_c_mujoco_with_wall_contacts(demos):
    """Replays MJX actions in C MuJoCo while agents are pinned against walls.

    Demos never touch walls, so the fleet's waypoints are moved inside the
    nearest wall box; the PD law then drives each agent into and along it.
    This reuses the demo fixture's compiled rollout (same shapes) instead of
    compiling another MJX step, which would cost ~15 s on a 2-core CPU.
    """
    grid = np.ascontiguousarray(MAZE2D_LARGE)
    mx, tables = demos_lib._scene(grid.tobytes(), grid.shape)
    fleet = demos_lib._init_fleet(mx, tables, jax.random.key(5), _AGENTS)
    pos0 = np.asarray(fleet.data.qpos)
    walls = wall_cells().astype(np.float64)
    nearest = walls[np.linalg.norm(walls[None] - pos0[:, None], axis=-1)
                    .argmin(1)]
    inside = nearest + np.random.default_rng(0).uniform(-0.4, 0.4,
                                                        nearest.shape)
    # Committed like the fixture's arrays: committed-ness is part of jit's
    # cache key, and a mismatch would recompile the whole rollout.
    fleet = fleet._replace(waypoint=jax.device_put(
        inside.astype(np.float32), fleet.waypoint.sharding))
    _, rec = demos_lib._rollout(mx, tables, fleet, jax.random.key(6),
                                jnp.int32(0), 250)
    rec = np.asarray(rec)                    # (T, A, pos 2 | vel 2 | act 2)

    m = make_model()
    d = mujoco.MjData(m)
    touching = 0
    for a in range(_AGENTS):
        d.qpos[:], d.qvel[:] = rec[0, a, :2], rec[0, a, 2:4]
        want = []
        for t in range(len(rec) - 1):
            d.ctrl[:] = rec[t, a, 4:]
            mujoco.mj_step(m, d)
            d.qvel[:] = np.clip(d.qvel, -MAX_SPEED, MAX_SPEED)
            want.append(d.qpos.copy())
            touching += d.ncon > 0
        np.testing.assert_allclose(rec[1:, a, :2], want, atol=1e-3)
        assert np.median(np.abs(rec[1:, a, :2] - want)) < 1e-4
    assert touching > 0.5 * _AGENTS * (len(rec) - 1)


def test_collision_free_segments_split_episodes():
    bad = np.array([0, 0, 1, 0, 1, 1, 0, 0, 0], bool)
    split = demos_lib._collision_free_segments
    assert split(bad, 1) == [(0, 2), (3, 4), (6, 9)]
    assert split(bad, 2) == [(0, 2), (6, 9)]
    assert split(np.ones(4, bool), 1) == []
    assert split(np.zeros(4, bool), 1) == [(0, 4)]


def test_save_load_round_trip(demos, tmp_path):
    path = tmp_path / "sub" / "demos.npz"
    save_demos(path, demos)
    loaded = load_demos(path)
    assert set(loaded) == set(demos)
    for k in demos:
        assert loaded[k].dtype == demos[k].dtype
        np.testing.assert_array_equal(loaded[k], demos[k])
    assert os.listdir(path.parent) == ["demos.npz"]      # no temp leftovers
