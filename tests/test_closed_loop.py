"""Tests for envs/tabletop/closed_loop.py and the C rollout's continuation state: executing in
pieces equals executing at once (across a grasp), the planner's own tower plan fed in chunks
builds a tower that stands, the observation history is the real last control steps, and a done
scene is not stepped."""

import envs.tabletop  # noqa: F401  (sets the CPU XLA flag before JAX starts)

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs.block_stacking import block_grasp_spec, make_model, plan_episodes
from envs.block_stacking.scene import CUBE_HALF, GRIPPER_HOME, NUM_BLOCKS, observation_vector
from envs.block_stacking.success import tower_standing
from envs.tabletop import closed_loop, loop_start, rest_state, rollout_actions_c

_OBS = lambda q, g: observation_vector(q, g, np)  # noqa: E731


def _start_qpos(block_xy):
    n = len(block_xy)
    cubes = np.concatenate([block_xy, np.full((n, NUM_BLOCKS, 1), CUBE_HALF),
                            np.tile([1.0, 0.0, 0.0, 0.0], (n, NUM_BLOCKS, 1))], -1)
    return np.concatenate([np.tile(GRIPPER_HOME, (n, 1)), cubes.reshape(n, -1)], 1)


@pytest.fixture(scope="module")
def scene():
    model = make_model()
    return model, block_grasp_spec(model)


@pytest.fixture(scope="module")
def towers():
    """Scripted 3-move episodes whose plan ends in one 4-cube tower (bottom-first order)."""
    plan = jax.tree.map(np.asarray, plan_episodes(jax.random.key(0), 16, 3, p_stack=1.0))
    z = np.sort(plan["block_pos"][:, -1, :, 2], -1)
    levels = (2 * np.arange(NUM_BLOCKS) + 1) * CUBE_HALF
    pick = np.flatnonzero((np.abs(z - levels) < 0.005).all(-1))[:2]
    assert len(pick) == 2, "seed 0 gives fewer than two planned towers"
    order = np.argsort(plan["block_pos"][pick, -1, :, 2], -1)
    return _start_qpos(plan["block_xy"][pick]), plan["actions"][pick], order


def test_rollout_chained_through_state_equals_one_call(scene, towers):
    model, spec = scene
    qpos, actions, _ = towers
    acts = actions[:, :45]                       # the first move's grasp closes at steps 22-23
    one = rollout_actions_c(model, qpos, acts, spec=spec)
    first = rollout_actions_c(model, qpos, acts[:, :30], spec=spec)
    assert (first["held"][:, -1] >= 0).all()     # split while the grasp weld is on
    second = rollout_actions_c(model, None, acts[:, 30:], spec=spec, start=first["state"])
    for k in ("qpos", "grip", "held"):
        chained = np.concatenate([first[k], second[k][:, 1:]], axis=1)
        np.testing.assert_allclose(chained, one[k], rtol=0, atol=1e-12)
    for k in one["state"]:
        np.testing.assert_allclose(second["state"][k], one["state"][k], rtol=0, atol=1e-12)
    # A fresh start equals the rest state made explicit; the caller's start is not written to.
    rest = rest_state(model, qpos)
    kept = {k: v.copy() for k, v in rest.items()}
    again = rollout_actions_c(model, None, acts[:, :30], spec=spec, start=rest)
    np.testing.assert_array_equal(again["qpos"], first["qpos"])
    for k in rest:
        np.testing.assert_array_equal(rest[k], kept[k])


def test_rollout_start_is_checked(scene, towers):
    model, spec = scene
    qpos, actions, _ = towers
    with pytest.raises(ValueError, match="exactly one"):
        rollout_actions_c(model, None, actions[:, :2], spec=spec)
    with pytest.raises(ValueError, match="exactly one"):
        rollout_actions_c(model, qpos, actions[:, :2], spec=spec, start=rest_state(model, qpos))
    bad = rest_state(model, qpos[:1])
    with pytest.raises(ValueError, match="shape"):
        rollout_actions_c(model, None, actions[:, :2], spec=spec, start=bad)


def test_planner_tower_fed_in_chunks_stands(scene, towers):
    """The planner's plan for a 3-move tower, handed out 30 steps per replan, builds the tower;
    every plan sees the last two recorded control steps, and the chunks equal one open-loop call."""
    model, spec = scene
    qpos, actions, order = towers
    n, replans = 30, -(-actions.shape[1] // 30)
    padded = np.concatenate([actions, np.repeat(actions[:, -1:], replans * n + 2 - actions.shape[1], 1)], 1)
    seen = []

    def plan_fn(obs, key):
        seen.append(obs)
        r = len(seen) - 1
        return padded[:, r * n:(r + 1) * n + 2]     # a longer plan: only its first n run

    state, rec = closed_loop(model, loop_start(model, qpos), plan_fn, spec=spec, obs_fn=_OBS,
                             num_replans=replans, n_action_steps=n, key=jax.random.key(1))
    assert rec["qpos"].shape == (2, replans * n + 1, model.nq) and rec["ran"].all()
    np.testing.assert_array_equal(rec["actions"], padded[:, :replans * n])
    final = rec["qpos"][:, -1, 3:].reshape(2, NUM_BLOCKS, 7)
    for b in range(2):
        assert bool(tower_standing(jnp.asarray(final[b, :, :3]), jnp.asarray(final[b, :, 3:]),
                                   jnp.asarray(order[b])))
    # The history: at the start the resting state twice, then the two steps before the replan.
    np.testing.assert_array_equal(seen[0][:, 0], seen[0][:, 1])
    for r in range(1, replans):
        t = r * n
        want = _OBS(rec["qpos"][:, t - 1:t + 1], rec["grip"][:, t - 1:t + 1])
        np.testing.assert_array_equal(seen[r], want)
        assert np.abs(seen[r][:, 1] - seen[r][:, 0]).max() > 0      # not a held copy
    np.testing.assert_array_equal(state.qpos[:, -1], rec["qpos"][:, -1])
    one = rollout_actions_c(model, qpos, padded[:, :replans * n], spec=spec)
    np.testing.assert_allclose(rec["qpos"], one["qpos"], rtol=0, atol=1e-12)
    np.testing.assert_array_equal(rec["held"], one["held"])


def test_done_scene_is_not_stepped(scene, towers):
    model, spec = scene
    qpos, actions, _ = towers
    n = 8
    chunks = lambda obs, key: actions[:, : 6 * n].reshape(2, 6, n, 4)[:, len(calls)]  # noqa: E731
    calls = []

    def plan_fn(obs, key):
        out = chunks(obs, key)
        calls.append(1)
        return out

    done = lambda now: now["held"] >= 0  # noqa: E731
    state, rec = closed_loop(model, loop_start(model, qpos), plan_fn, spec=spec, obs_fn=_OBS,
                             num_replans=6, n_action_steps=n, done_fn=done)
    # The grasp closes at step 22: three chunks of 8 run, the rest are skipped for both scenes.
    assert rec["ran"].tolist() == [[True] * 3 + [False] * 3] * 2
    assert len(calls) == 3
    assert (rec["held"][:, 3 * n] >= 0).all()
    frozen = rec["qpos"][:, 3 * n:]
    np.testing.assert_array_equal(frozen, np.repeat(frozen[:, :1], frozen.shape[1], 1))
    assert np.isnan(rec["actions"][:, 3 * n:]).all() and np.isnan(rec["plans"][:, 3:]).all()
    # A later stage goes on from the returned state as if never interrupted.
    _, more = closed_loop(model, state, lambda o, k: actions[:, 3 * n:4 * n], spec=spec, obs_fn=_OBS,
                          num_replans=1, n_action_steps=n)
    one = rollout_actions_c(model, qpos, actions[:, :4 * n], spec=spec)
    np.testing.assert_allclose(more["qpos"][:, -1], one["qpos"][:, -1], rtol=0, atol=1e-12)
