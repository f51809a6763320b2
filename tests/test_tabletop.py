"""Tests for envs/tabletop: the grasp rule (pure and in the physics), batched open-loop rollout
(a batch-64 scan, which hung on a 2-core CPU without the XLA flag), and closed-loop execute."""

import envs.tabletop  # noqa: F401  (sets the CPU XLA flag before JAX starts)

import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs.block_stacking import (block_grasp_spec, make_model, observation, put_model,
                                 reset_data)
from envs.block_stacking.planner import minimum_jerk, scripted_plan_fn
from envs.block_stacking.success import tower_standing
from envs.tabletop import (GRASP_TOL_XY, GRASP_TOL_Z, execute, graspable, quat_to_mat,
                           rollout_actions)

_UP = jnp.array([1.0, 0.0, 0.0, 0.0])
_FAR = [[-0.15, 0.15], [-0.15, -0.15], [0.15, -0.15]]       # the other three cubes


def _yaw(deg):
    a = np.deg2rad(deg) / 2
    return jnp.array([np.cos(a), 0.0, 0.0, np.sin(a)])


def test_xla_cpu_flag_is_set():
    assert "xla_cpu_enable_concurrency_optimized_scheduler=false" in os.environ["XLA_FLAGS"]


def test_quat_to_mat_matches_rotation():
    r = np.asarray(quat_to_mat(_yaw(90.0)))
    np.testing.assert_allclose(r @ np.array([1.0, 0, 0]), [0, 1, 0], atol=1e-6)


@pytest.mark.parametrize("offset, quat, expected", [
    ((0.0, 0.0, 0.0), _UP, True),
    ((0.9 * GRASP_TOL_XY, -0.9 * GRASP_TOL_XY, 0.9 * GRASP_TOL_Z), _UP, True),
    ((1.2 * GRASP_TOL_XY, 0.0, 0.0), _UP, False),
    ((0.0, 1.2 * GRASP_TOL_XY, 0.0), _UP, False),
    ((0.0, 0.0, -1.2 * GRASP_TOL_Z), _UP, False),
    ((0.0, 0.0, 0.0), _yaw(10.0), True),
    ((0.0, 0.0, 0.0), _yaw(30.0), False),
    ((0.0, 0.0, 0.0), _yaw(90.0), True),      # a cube turned a quarter is the same cube
])
def test_graspable_tolerances(offset, quat, expected):
    g = jnp.array([0.1, 0.0, 0.05])
    ok = graspable(g, (g + jnp.array(offset))[None], quat[None])
    assert bool(ok[0]) is expected


# Hand-made grasp cases, each an offset of the grasp point from the red cube's centre and a grip
# schedule. The cube (at the origin) must be held after the close exactly when `held` says.
_CASES = [  # (dx, dy, dz, grip while descending, grip at the cube, held?)
    (0.0, 0.0, 0.0, 0.0, 1.0, True),       # centred close: grasped
    (0.008, 0.0, 0.0, 0.0, 1.0, True),     # off-centre within tolerance: grasped
    (0.0, 0.02, 0.0, 0.0, 1.0, False),     # 2 cm off-centre: not picked
    (0.0, 0.0, 0.02, 0.0, 1.0, False),     # 2 cm too high: not picked
    (0.0, 0.0, 0.0, 0.0, 0.0, False),      # stays open: not picked
    (0.0, 0.0, 0.0, 1.0, 1.0, False),      # closed before reaching the cube: nothing to hold
]
_B = 64
_DOWN, _CLOSE, _LIFT, _DROP = 6, 2, 6, 6


def _grasp_batch():
    cases = [_CASES[i % len(_CASES)] for i in range(_B)]
    acts = []
    for dx, dy, dz, g_pre, g_at, _ in cases:
        at = np.array([dx, dy, 0.025 + dz])
        top = at + np.array([0.0, 0.0, 0.12])
        down = top + (at - top) * np.asarray(minimum_jerk(_DOWN))[:, None]
        up = at + (top - at) * np.asarray(minimum_jerk(_LIFT))[:, None]
        acts.append(np.concatenate([
            np.c_[down, np.full(_DOWN, g_pre)],
            np.c_[np.tile(at, (_CLOSE, 1)), np.full(_CLOSE, g_at)],
            np.c_[up, np.full(_LIFT, g_at)],
            np.c_[np.tile(top, (_DROP, 1)), np.zeros(_DROP)]]))
    starts = np.array([np.array([dx, dy, 0.025 + dz + 0.12]) for dx, dy, dz, *_ in cases])
    return cases, jnp.asarray(np.stack(acts), jnp.float32), jnp.asarray(starts, jnp.float32)


@pytest.fixture(scope="module")
def grasp_rollout():
    model = make_model()
    mx, spec = put_model(model), block_grasp_spec(model)
    cases, acts, starts = _grasp_batch()
    xy = jnp.array([[0.0, 0.0]] + _FAR)
    data = jax.vmap(lambda g: reset_data(mx, xy, g))(starts)
    out = rollout_actions(mx, data, acts, spec=spec)
    return cases, jax.tree.map(np.asarray, {k: v for k, v in out.items() if k != "data"})


def test_batch64_rollout_finishes(grasp_rollout):
    _, out = grasp_rollout
    assert out["qpos"].shape == (_B, _DOWN + _CLOSE + _LIFT + _DROP + 1, 31)
    assert np.isfinite(out["qpos"]).all()


def test_grasp_rule_in_physics(grasp_rollout):
    cases, out = grasp_rollout
    t_lifted = _DOWN + _CLOSE + _LIFT            # state after the lift
    for b, (*_, held) in enumerate(cases):
        red_z = out["qpos"][b, t_lifted, 5]
        if held:
            assert out["held"][b, t_lifted] == 0, b
            assert red_z > 0.12, (b, red_z)                  # lifted with the gripper
            assert out["held"][b, -1] == -1                  # released by the open command
            assert out["qpos"][b, -1, 5] < 0.05, b           # and it fell to the table
        else:
            assert (out["held"][b] == -1).all(), b
            assert abs(red_z - 0.025) < 0.003, (b, red_z)    # left on the table
    # The other cubes never move.
    np.testing.assert_allclose(out["qpos"][:, -1, 10:12], np.tile(_FAR[0], (_B, 1)), atol=2e-3)


_TRACES = []


def _counted_plan(obs, key, task):
    _TRACES.append(1)                      # runs once per trace, never at run time
    return scripted_plan_fn(obs, key, task)


def test_execute_closed_loop_scripted_builds_a_tower():
    model = make_model()
    mx, spec = put_model(model), block_grasp_spec(model)
    xy = jnp.array([[0.1, 0.05], [-0.08, -0.05], [-0.15, 0.15], [0.15, -0.15]])
    data = jax.vmap(lambda s: reset_data(mx, xy + s))(jnp.array([[0.0, 0.0], [0.02, -0.03]]))
    # Put red (0) on green (1); the target is green's centre one cube up.
    target = jax.vmap(lambda d: observation(d)["block_pos"][1] + jnp.array([0, 0, 0.05]))(data)
    task = {"block": jnp.zeros(2, jnp.int32), "target": target}
    run = lambda task: execute(mx, data, jax.random.key(0), task, plan_fn=_counted_plan,
                               obs_fn=observation, spec=spec, num_replans=30, n_action_steps=2)
    out = run(task)
    assert out["plans"].shape == (2, 30, 8, 4)
    assert out["actions"].shape == (2, 60, 4)
    # The executed actions are the first steps of each plan.
    np.testing.assert_array_equal(out["actions"][:, 0:2], out["plans"][:, 0, 0:2])
    obs = jax.vmap(observation)(out["data"])
    for b in range(2):
        assert (np.asarray(out["held"][b]) == 0).any()                 # it did pick red up
        assert bool(tower_standing(obs["block_pos"][b], obs["block_quat"][b],
                                   jnp.array([1, 0])))
    # A new task is traced data: no retrace, and it changes what happens (red goes elsewhere).
    elsewhere = {"block": task["block"], "target": target.at[:, 0].add(0.1).at[:, 2].set(0.025)}
    moved = run(elsewhere)
    assert len(_TRACES) == 1
    red = jax.vmap(observation)(moved["data"])["block_pos"][:, 0]
    np.testing.assert_allclose(red, elsewhere["target"], atol=0.01)
