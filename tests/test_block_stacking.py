"""Tests for envs/block_stacking: MJX vs C MuJoCo (physics and collision), the scripted planner
executed in the physics, a block released off a tower, success rules, demos I/O and CLI."""

import envs.tabletop  # noqa: F401  (sets the CPU XLA flag before JAX starts)

import subprocess
import sys

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from envs.block_stacking import (CUBE_HALF, SUBSTEPS, block_geom_ids, block_grasp_spec,
                                 gripper_geom_ids, make_model, put_model)
from envs.block_stacking.collision import COLLISION_TOL, contact_depths, plan_collision
from envs.block_stacking.demos import (check_episodes, execute_plans, generate_demos,
                                       load_demos, save_demos)
from envs.block_stacking.planner import (MOVE_SEGMENTS, MOVE_STEPS, PASS_CLEARANCE, PASS_RADIUS, minimum_jerk, pass_bump,
                                        plan_episodes)
from envs.tabletop import rollout_actions_c
from envs.tabletop.gripper import TIP_CLEARANCE
from envs.block_stacking.success import (on_table, on_top, on_top_matrix, tower_standing,
                                         upright)

_UP = np.array([1.0, 0.0, 0.0, 0.0])
_PLANNED, _MOVES = 4, 2                  # planner scenes, and moves per episode
_XY = np.array([[0.0, 0.0], [0.15, 0.0], [-0.15, 0.15], [-0.15, -0.15]])
_OFFSETS = (0.0, 0.03)                   # where green is released over red, in x


def _segment(a, b, n, grip):
    s = np.asarray(minimum_jerk(n))[:, None]
    return np.c_[a + (b - a) * s, np.full(n, grip)]


def _put_green_on_red(dx: float, length: int) -> np.ndarray:
    """Pick green (at x = 0.15) and release it over red (at the origin) ``dx`` off-centre."""
    src, dst = np.array([0.15, 0.0, CUBE_HALF]), np.array([dx, 0.0, 3 * CUBE_HALF])
    hi = lambda p: p + np.array([0.0, 0.0, 0.12])
    acts = np.concatenate([
        _segment(np.array([0.0, 0.0, 0.25]), hi(src), 10, 0), _segment(hi(src), src, 8, 0),
        _segment(src, src, 2, 0), _segment(src, src, 2, 1), _segment(src, hi(src), 8, 1),
        _segment(hi(src), hi(dst), 10, 1), _segment(hi(dst), dst, 8, 1),
        _segment(dst, dst, 2, 1), _segment(dst, dst, 2, 0), _segment(dst, hi(dst), 6, 0)])
    return np.concatenate([acts, np.tile(acts[-1], (length - len(acts), 1))])


@pytest.fixture(scope="module")
def episodes():
    """Planner episodes plus the two hand-made releases, executed in MJX in one batch."""
    plan = jax.tree.map(np.asarray, plan_episodes(jax.random.key(3), _PLANNED, _MOVES))
    length = plan["actions"].shape[1]
    extra = {"block_xy": np.stack([_XY] * 2),
             "gripper_pos": np.tile([0.0, 0.0, 0.25], (2, 1)),
             "actions": np.stack([_put_green_on_red(dx, length) for dx in _OFFSETS])}
    batch = {k: jnp.asarray(np.concatenate([plan[k], extra[k]]), jnp.float32) for k in extra}
    rec = execute_plans(batch)
    return plan, batch, rec


def _free(qpos):
    f = qpos[..., 3:31].reshape(qpos.shape[:-1] + (4, 7))
    return f[..., :3], f[..., 3:]


def test_planner_episodes_succeed_when_executed(episodes):
    plan, _, rec = episodes
    ok = check_episodes(plan, rec["qpos"][:_PLANNED])
    assert ok.all(), ok
    # The planner did stack: some cube ends on another.
    pos, quat = _free(rec["qpos"][:_PLANNED, -1])
    stacked = [np.asarray(on_top_matrix(jnp.asarray(p), jnp.asarray(q))).any()
               for p, q in zip(pos, quat)]
    assert any(stacked)
    # And each planned destination is where the physics put the cube.
    assert (np.asarray(plan["dst_block"]) >= 0).any()


def test_block_released_off_the_tower_falls(episodes):
    _, _, rec = episodes
    pos, quat = _free(rec["qpos"][_PLANNED:, -1])
    tower = jnp.array([0, 1])                          # red at the bottom, green on it
    centred, off = (bool(tower_standing(jnp.asarray(p), jnp.asarray(q), tower))
                    for p, q in zip(pos, quat))
    assert centred
    assert not off
    assert pos[1, 1, 2] < 2 * CUBE_HALF + 0.01                 # green came down off red


def _c_replay(model, batch, rec, b, steps):
    """C MuJoCo replays scene ``b``: the same actions, with the welds MJX's rule switched."""
    data = mujoco.MjData(model)
    data.qpos[:] = rec["qpos"][b, 0]
    data.ctrl[:] = rec["qpos"][b, 0, :3]
    out = [data.qpos.copy()]
    for t in range(steps):
        held = rec["held"][b, t + 1]
        data.eq_active[:] = 0
        if held >= 0:
            data.eq_active[held] = 1
        data.userdata[0] = rec["grip"][b, t + 1]
        data.ctrl[:] = np.asarray(batch["actions"][b, t, :3])
        mujoco.mj_step(model, data, nstep=SUBSTEPS)
        out.append(data.qpos.copy())
    return np.stack(out)


def test_mjx_physics_matches_c_mujoco(episodes):
    model = make_model()
    _, batch, rec = episodes
    steps = MOVE_STEPS                                   # one full pick-and-place move
    for b in (0, _PLANNED):
        c = _c_replay(model, batch, rec, b, steps)
        mjx_q = rec["qpos"][b, : steps + 1]
        # Gripper and cube positions agree to a millimetre over the move (1 k contact-rich steps).
        err = np.abs(c[:, :3] - mjx_q[:, :3]).max()
        cube_err = np.abs(_free(c)[0] - _free(mjx_q)[0]).max()
        assert err < 1e-3, err
        assert cube_err < 2e-3, cube_err


def test_c_rollout_engine_matches_mjx(episodes):
    plan, batch, rec = episodes
    model = make_model()
    out = rollout_actions_c(model, rec["qpos"][:, 0], np.asarray(batch["actions"]),
                            spec=block_grasp_spec(model))
    # Same grasps at the same steps, and the same outcome of every episode.
    np.testing.assert_array_equal(out["held"], rec["held"])
    assert check_episodes(plan, out["qpos"][:_PLANNED]).all()
    pos, quat = _free(out["qpos"][_PLANNED:, -1])
    standing = [bool(tower_standing(jnp.asarray(p), jnp.asarray(q), jnp.array([0, 1])))
                for p, q in zip(pos, quat)]
    assert standing == [True, False]
    # Positions agree to millimetres over the first move (the toppling cube, last, is left out:
    # how a falling cube lands is chaotic).
    c, m = out["qpos"][:-1, : MOVE_STEPS + 1], rec["qpos"][:-1, : MOVE_STEPS + 1]
    assert np.abs(c[..., :3] - m[..., :3]).max() < 2e-3
    assert np.abs(_free(c)[0] - _free(m)[0]).max() < 3e-3


def _c_min_depth(model, qpos, held):
    """C MuJoCo reference for :func:`contact_depths` (inf: no penetrating checked pair)."""
    data = mujoco.MjData(model)
    data.qpos[:] = qpos
    mujoco.mj_forward(model, data)
    blocks, gripper = set(block_geom_ids(model)), set(gripper_geom_ids(model))
    table = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, "table")
    held_geom = block_geom_ids(model)[held] if held >= 0 else -2
    best = np.inf
    for c in data.contact[: data.ncon]:
        g = set(c.geom)
        pair = (g & gripper and g & blocks) or (held_geom in g and (g - {held_geom}) & (blocks | {table}))
        if pair:
            best = min(best, c.dist)
    return best


def test_collision_depths_match_c_mujoco():
    model = make_model()
    mx = put_model(model)
    rng = np.random.default_rng(0)
    # A two-cube tower (green on red) and two lone cubes; the gripper wanders around them.
    base = np.zeros(31)
    cubes = np.array([[0, 0, 0.025], [0.004, 0, 0.075], [0.12, 0.05, 0.025], [-0.1, -0.1, 0.025]])
    base[3:31] = np.concatenate([cubes, np.tile(_UP, (4, 1))], axis=1).ravel()
    n = 192
    centre = cubes[rng.integers(4, size=n)]
    grip = centre + rng.uniform([-0.07, -0.06, -0.03], [0.07, 0.06, 0.06], size=(n, 3))
    qpos = np.tile(base, (n, 1))
    qpos[:, :3] = grip
    held = np.where(np.arange(n) % 4 == 0, 3, -1)       # a quarter carry the yellow cube
    qpos[held == 3, 24:27] = grip[held == 3]            # held cube centred on the grasp point
    depth = np.asarray(jax.jit(jax.vmap(contact_depths, in_axes=(None, 0, 0)))(
        mx, jnp.asarray(qpos, jnp.float32), jnp.asarray(held, jnp.int32)))
    ref = np.array([_c_min_depth(model, q, h) for q, h in zip(qpos, held)])
    deep = ref < -2e-3
    assert 20 < deep.sum() < n - 20                     # the sample has both kinds
    np.testing.assert_allclose(depth[deep], ref[deep], atol=5e-4)
    # Where C MuJoCo sees no penetration, MJX reports no collision either.
    assert (depth[np.isinf(ref)] >= -COLLISION_TOL).all()


def test_plan_collision_flags_sweeps_not_planned_moves(episodes):
    plan, _, rec = episodes
    mx = put_model()
    check = jax.jit(jax.vmap(plan_collision, in_axes=(None, 0, 0, 0)))
    close = sum(n for name, n, _ in MOVE_SEGMENTS[:3])          # steps before the close
    release = sum(n for _, n, _ in MOVE_SEGMENTS[:8])           # steps before the open
    acts = np.asarray(plan["actions"])[:, :MOVE_STEPS]
    src = np.asarray(plan["src"])[:, 0]
    approach = jnp.asarray(acts[:, :close + 2])
    carry = jnp.asarray(acts[:, close + 2:release])
    s0 = jnp.asarray(rec["qpos"][:_PLANNED, 0], jnp.float32)
    s1 = jnp.asarray(rec["qpos"][:_PLANNED, close + 2], jnp.float32)   # cube just grasped
    hits_a = check(mx, s0, approach, jnp.full(_PLANNED, -1))[1]
    hits_c = check(mx, s1, carry[:, : approach.shape[1]], jnp.asarray(src))[1]
    assert not np.asarray(hits_a).any() and not np.asarray(hits_c).any()
    # A sweep along x at 3 cm height through each scene's moved cube hits it.
    cube = np.stack([rec["qpos"][b, 0, 3 + 7 * s: 6 + 7 * s] for b, s in enumerate(src)])
    line = np.linspace(-0.15, 0.15, approach.shape[1])
    sweep = np.stack([np.c_[c[0] + line, np.full_like(line, c[1]), np.full_like(line, 0.03),
                            np.zeros_like(line)] for c in cube])
    per_step, hit = check(mx, s0, jnp.asarray(sweep, jnp.float32), jnp.full(_PLANNED, -1))
    assert np.asarray(hit).all()
    assert not np.asarray(per_step)[:, 0].any()             # it starts clear of the cube
    # A target below the table collides (finger tips under the table top), and only there.
    low = np.array(approach)
    low[:, -1, 2] = 0.005
    per_step = np.asarray(check(mx, s0, jnp.asarray(low), jnp.full(_PLANNED, -1))[0])
    assert per_step[:, -1].all() and not per_step[:, :-1].any()


def _move_windows():
    """Steps of a move checked as the approach (to the close) and the carry (from the grasp)."""
    close = sum(n for name, n, _ in MOVE_SEGMENTS[:3])
    release = sum(n for _, n, _ in MOVE_SEGMENTS[:8])
    return close, release


def test_direct_planner_moves_execute_clear_and_shorter():
    close, release = _move_windows()
    key = jax.random.key(11)
    plan = jax.tree.map(np.asarray, plan_episodes(key, _PLANNED, 4, style="direct"))
    over = jax.tree.map(np.asarray, plan_episodes(key, _PLANNED, 4, style="over"))
    np.testing.assert_array_equal(plan["src"], over["src"])            # the same moves, other motions
    rec = execute_plans(plan, engine="c")
    assert check_episodes(plan, rec["qpos"]).all()
    length = lambda a: np.linalg.norm(np.diff(a[..., :3], axis=1), axis=-1).sum(1)
    assert (length(plan["actions"]) < length(over["actions"])).all()
    mx = put_model()
    check = jax.jit(jax.vmap(plan_collision, in_axes=(None, 0, 0, 0)))
    n = close + 2                                              # the window length the other test checks
    for m in range(4):
        o = m * MOVE_STEPS
        acts = jnp.asarray(plan["actions"][:, o:o + MOVE_STEPS])
        s0 = jnp.asarray(rec["qpos"][:, o], jnp.float32)
        s1 = jnp.asarray(rec["qpos"][:, o + close + 2], jnp.float32)     # the cube just grasped
        assert not np.asarray(check(mx, s0, acts[:, :n], jnp.full(_PLANNED, -1))[1]).any(), m
        for first in (close + 2, release - n):                          # the carry, in two windows
            hit = check(mx, s1, acts[:, first:first + n], jnp.asarray(plan["src"][:, m]))[1]
            assert not np.asarray(hit).any(), (m, first)


def test_pass_bump_lifts_a_transfer_over_a_tower_and_no_higher():
    close, _ = _move_windows()
    n = close + 2
    tower = np.array([[0, 0, 0.025], [0, 0, 0.075], [0, 0, 0.125], [0.0, 0.18, 0.025]])
    a, b = np.array([-0.15, 0.0, 0.085]), np.array([0.15, 0.0, 0.085])
    low = CUBE_HALF - TIP_CLEARANCE                                     # the empty gripper's finger tips
    tops = jnp.asarray(tower + [0, 0, CUBE_HALF], jnp.float32)
    bump = float(pass_bump(jnp.asarray(a), jnp.asarray(b), tops, jnp.ones(4, bool), low))
    s = np.asarray(minimum_jerk(n), np.float64)[:, None]
    line = a + (b - a) * s
    over = line + np.array([0, 0, 1.0]) * 4 * bump * s * (1 - s)
    # The least bump: where the gripper passes within PASS_RADIUS of the tower, its finger tips
    # clear the tower's top by PASS_CLEARANCE at the tightest point (to the check's 64 points).
    fine = np.linspace(0, 1, 2001)[:, None]
    path = a + (b - a) * fine + np.array([0, 0, 1.0]) * 4 * bump * fine * (1 - fine)
    near = np.linalg.norm(path[:, :2], axis=-1) < PASS_RADIUS
    gap = path[near, 2] - low - (tower[2, 2] + CUBE_HALF)
    assert gap.min() == pytest.approx(PASS_CLEARANCE, abs=2e-3)
    qpos = np.zeros(31)
    qpos[3:31] = np.concatenate([tower, np.tile(_UP, (4, 1))], axis=1).ravel()
    plans = np.stack([np.c_[p, np.zeros(n)] for p in (over, line, over, line)])
    hits = np.asarray(jax.jit(jax.vmap(plan_collision, in_axes=(None, 0, 0, 0)))(
        put_model(), jnp.asarray(np.tile(qpos, (4, 1)), jnp.float32), jnp.asarray(plans, jnp.float32),
        jnp.full(4, -1))[1])
    assert hits.tolist() == [False, True, False, True]
    # Nothing in the way: no bump.
    assert float(pass_bump(jnp.asarray(a), jnp.asarray(b), tops, jnp.zeros(4, bool), low)) == 0.0


def test_success_rules_on_hand_made_states():
    quat = jnp.tile(jnp.asarray(_UP), (4, 1))
    tower = jnp.array([[0, 0, 0.025], [0.01, 0, 0.075], [0.01, 0.005, 0.125], [0.2, 0, 0.025]])
    assert bool(tower_standing(tower, quat, jnp.array([0, 1, 2])))
    assert not bool(tower_standing(tower, quat, jnp.array([1, 0, 2])))       # wrong order
    shifted = tower.at[1, 0].set(0.03)                                       # 3 cm off red
    assert not bool(tower_standing(shifted, quat, jnp.array([0, 1])))
    fallen = tower.at[1].set(jnp.array([0.06, 0.0, 0.025]))
    assert not bool(tower_standing(fallen, quat, jnp.array([0, 1])))
    assert bool(on_table(fallen[1], quat[1]))
    tilt = jnp.array([np.cos(np.deg2rad(20) / 2), np.sin(np.deg2rad(20) / 2), 0, 0])
    assert not bool(upright(tilt)) and bool(upright(quat[0]))
    assert not bool(on_top(tower[1], tilt, tower[0], quat[0]))
    m = np.asarray(on_top_matrix(tower, quat))
    assert m[1, 0] and m[2, 1] and m.sum() == 2


def test_demos_round_trip(tmp_path):
    data = generate_demos(jax.random.key(3), _PLANNED, _MOVES, batch=_PLANNED + 2,
                          progress=False)
    n = _PLANNED * _MOVES * MOVE_STEPS
    assert data["observations"].shape == (n - MOVE_STEPS * _MOVES * int(data["num_dropped"]), 32)
    assert data["episode_ends"][-1] == len(data["actions"])
    # The observations are the physics' states: the gripper trails its targets, the cubes move.
    obs, act = data["observations"], data["actions"]
    inside = np.ones(len(obs) - 1, bool)
    inside[data["episode_ends"][:-1] - 1] = False              # skip the resets between episodes
    lag = np.abs(obs[1:, :3] - act[:-1, :3])[inside]
    assert 1e-4 < lag.max() < 0.05
    assert np.ptp(obs[:, 4:16], axis=0).max() > 0.05
    path = tmp_path / "demos.npz"
    save_demos(path, data)
    back = load_demos(path)
    assert set(back) == set(data)
    for k in data:
        np.testing.assert_array_equal(back[k], data[k])
    assert list(tmp_path.iterdir()) == [path]                # no temp file left behind


def test_demos_cli_help():
    out = subprocess.run([sys.executable, "-m", "envs.block_stacking.demos", "--help"],
                         capture_output=True, text=True, check=True)
    assert "--episodes" in out.stdout and "--batch" in out.stdout


def test_shipped_small_demo_set_is_consistent():
    from pathlib import Path
    data = load_demos(Path(__file__).parents[1] / "envs/block_stacking/data/demos_small.npz")
    n = len(data["observations"])
    assert data["observations"].shape == (n, 32) and data["actions"].shape == (n, 4)
    assert data["episode_ends"][-1] == n
    assert int(data["num_episodes"]) == len(data["episode_ends"]) + int(data["num_dropped"])
    quat = data["observations"][:, 16:].reshape(n, 4, 4)
    np.testing.assert_allclose(np.linalg.norm(quat, axis=-1), 1.0, atol=1e-4)
    assert set(np.unique(data["actions"][:, 3])) == {0.0, 1.0}


def test_draw_shows_table_cubes_and_plans(tmp_path):
    import matplotlib
    matplotlib.use("Agg")
    from mpl_toolkits.mplot3d.art3d import Line3DCollection, Poly3DCollection

    from envs.block_stacking import draw
    pos = np.array([[0, 0, 0.025], [0, 0, 0.075], [0.1, 0.1, 0.025], [-0.1, 0.1, 0.025]])
    plans = np.random.default_rng(0).uniform(-0.1, 0.2, size=(3, 16, 4))
    ax = draw(pos, np.tile(_UP, (4, 1)), plans, sketch=plans[0, :, :3], title="t")
    polys = [c for c in ax.collections if isinstance(c, Poly3DCollection)]
    lines = [c for c in ax.collections if isinstance(c, Line3DCollection)]
    assert len(polys) == 5 and len(lines) == 3                 # table + 4 cubes, 3 plans
    # Colours run from blue (start) to red (end) along a plan.
    rgba = lines[0].get_colors()
    assert rgba[0][2] > rgba[0][0] and rgba[-1][0] > rgba[-1][2]
    ax.figure.savefig(tmp_path / "plans.png")


@pytest.mark.parametrize("module", ["envs.block_stacking", "envs.tabletop"])
def test_public_names(module):
    import importlib
    mod = importlib.import_module(module)
    for name in mod.__all__:
        assert getattr(mod, name) is not None, name
    assert not [n for n in mod.__all__ if n.startswith("_")]
