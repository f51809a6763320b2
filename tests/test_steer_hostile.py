"""``steer`` under inputs that used to give a silently wrong result: OP with an interaction of
fewer dimensions than the action, objectives of the wrong shape or dtype, non-finite objectives."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import itps_jax as it

STATE, ENV = "observation.state", "observation.environment_state"
MAZE_KEYS = (STATE, ENV)
XYZ = np.stack([np.linspace(0.1, 0.5, 5), np.linspace(-0.2, 0.2, 5), np.full(5, 0.3)], -1).astype(np.float32)
GRIP = 1.0  # closed: holding a cube


def xyz_grip_policy(state_dim: int = 4, seed: int = 0):
    """A random DP acting in xyz + grip (4-D) and observing a ``state_dim``-D state, in [-1, 1]."""
    cfg = it.DiffusionConfig(horizon=8, n_action_steps=7, down_dims=(8, 16), kernel_size=3, n_groups=4,
                             diffusion_step_embed_dim=8, noise_scheduler_type="DDIM", num_inference_steps=2,
                             input_shapes={STATE: (state_dim,)}, input_normalization_modes={STATE: "min_max"},
                             output_shapes={"action": (4,)})
    shell = it.DiffusionPolicy(params=None, stats=None, config=cfg)
    shapes = jax.eval_shape(shell.unet.init, jax.random.key(seed), jnp.zeros((1, 8, 4)),
                            jnp.zeros((1,), jnp.int32), jnp.zeros((1, cfg.global_cond_dim)))
    rng = np.random.default_rng(seed)
    # Random weights without running the initialisers (which compile op by op on a CPU).
    params = jax.tree.map(lambda s: jnp.asarray(rng.normal(0.0, 0.3, s.shape), s.dtype), shapes)
    box = lambda n: {"min": -jnp.ones(n), "max": jnp.ones(n)}  # noqa: E731
    return it.DiffusionPolicy(params=params, stats={STATE: box(state_dim), "action": box(4)}, config=cfg)


@pytest.fixture(scope="module")
def grip_policy():
    return xyz_grip_policy()


def _policy_actions(policy, plan):
    return np.asarray(policy.unnormalize_action(policy.action_slice(jnp.asarray(plan))))


def _closest(rows, candidates) -> float:
    """The largest over ``rows`` of the distance to the nearest of ``candidates``."""
    return max(min(float(np.abs(r - c).max()) for c in candidates) for r in rows)


# ------------------------------------------------------------------ OP keeps the dimensions z does not give


def test_op_keeps_the_grip_a_3d_nudge_does_not_give(grip_policy):
    # A 3-D nudge of a robot that holds a cube: the corrected steps must keep the grip closed (the
    # last observed grip), and the policy restarts observing the grip closed. They used to command
    # grip 0.0 (the correction's zero padding) and observe it: the held cube falls.
    obs = {STATE: np.tile(np.r_[0.0, 0.0, 0.3, GRIP], (2, 1)).astype(np.float32)}
    kw = dict(key=jax.random.key(1), batch_size=3)
    op = it.steer(grip_policy, it.Nudge(XYZ), "op", obs=obs, **kw)
    acts = np.asarray(op.actions)
    np.testing.assert_array_equal(acts[:, :5, :3], np.broadcast_to(XYZ, (3, 5, 3)))
    np.testing.assert_array_equal(acts[:, :5, 3], GRIP)
    # After the correction: the policy's own samples from (last xyz, grip held).
    np.testing.assert_allclose(acts[:, 5:], _policy_actions(grip_policy, op.plan)[:, :2], rtol=1e-6, atol=1e-6)
    held = it.steer(grip_policy, None, "rs", obs={STATE: np.tile(np.r_[XYZ[-1], GRIP], (2, 1))}, **kw)
    dropped = it.steer(grip_policy, None, "rs", obs={STATE: np.tile(np.r_[XYZ[-1], 0.0], (2, 1))}, **kw)
    assert _closest(np.asarray(op.plan), np.asarray(held.plan)) < 1e-5
    assert _closest(np.asarray(op.plan), np.asarray(dropped.plan)) > 1e-3


@pytest.mark.parametrize("fixture", ["dp_policy", "act_policy"])
def test_op_keeps_the_maze_y_a_1d_nudge_does_not_give(request, fixture):
    # A 1-D nudge moves x only: y stays where the observation has it (6), in the corrected steps
    # and in the state the policy restarts from. The agent used to jump to y = 0.
    policy = request.getfixturevalue(fixture)
    n_obs = policy.config.n_obs_steps
    xs = np.array([[2.0], [3.0], [4.0]], np.float32)
    kw = dict(key=jax.random.key(2), batch_size=2)
    op = it.steer(policy, it.Nudge(xs), "op", obs={k: np.tile([1.0, 6.0], (n_obs, 1)) for k in MAZE_KEYS}, **kw)
    np.testing.assert_array_equal(np.asarray(op.actions)[:, :3], np.broadcast_to([[2, 6], [3, 6], [4, 6]], (2, 3, 2)))
    at_4_6 = it.steer(policy, None, "rs", obs={k: np.tile([4.0, 6.0], (n_obs, 1)) for k in MAZE_KEYS}, **kw)
    assert _closest(np.asarray(op.plan), np.asarray(at_4_6.plan)) < 1e-5


def test_op_holds_each_rows_own_observation(grip_policy):
    # A batch of observations: each row keeps the grip it observed (one holds a cube, one does not).
    obs = {STATE: np.stack([np.tile(np.r_[0.0, 0.0, 0.3, g], (2, 1)) for g in (GRIP, -1.0)]).astype(np.float32)}
    op = it.steer(grip_policy, it.Point(XYZ[0]), "op", obs=obs, key=jax.random.key(3), batch_size=2)
    # OP sorts by cost, which ignores the grip: find each row by its grip.
    grips = sorted(np.asarray(op.actions)[:, 0, 3].tolist())
    assert grips == [-1.0, GRIP]


def test_op_without_an_observed_grip_takes_the_policys_and_never_zero():
    # The policy observes 5-D states, not the action's 4-D: no input says what the grip was. The
    # corrected steps take the grip the policy samples from the restart state; the scene's obs_fn
    # gets NaN for the grip (not a made-up 0), so one that reads it fails loudly.
    policy = xyz_grip_policy(state_dim=5)
    obs = {STATE: np.tile(np.r_[0.0, 0.0, 0.3, GRIP, 0.5], (2, 1)).astype(np.float32)}

    def moves_xyz(states, obs):  # the gripper moves to the correction's xyz, the rest as observed
        s = obs[STATE][-1].at[0:3].set(states[-1, 0:3])
        return {STATE: jnp.broadcast_to(s, obs[STATE].shape)}

    kw = dict(obs=obs, key=jax.random.key(4), batch_size=2)
    op = it.steer(policy, it.Nudge(XYZ), "op", obs_fn=moves_xyz, **kw)
    acts, own = np.asarray(op.actions), _policy_actions(policy, op.plan)
    np.testing.assert_array_equal(acts[:, :5, :3], np.broadcast_to(XYZ, (2, 5, 3)))
    np.testing.assert_allclose(acts[:, :5, 3], np.broadcast_to(own[:, :1, 3], (2, 5)), rtol=1e-6, atol=1e-6)
    assert np.all(acts[:, :5, 3] != 0.0)

    def reads_the_grip(states, obs):
        s = obs[STATE][-1].at[0:4].set(states[-1])
        return {STATE: jnp.broadcast_to(s, obs[STATE].shape)}

    with pytest.raises(FloatingPointError, match="obs_fn"):
        it.steer(policy, it.Nudge(XYZ), "op", obs_fn=reads_the_grip, **kw)


@pytest.mark.parametrize("fixture", ["dp_policy", "act_policy"])
@pytest.mark.parametrize("z", [it.Sketch(np.stack([np.linspace(1, 3, 30), np.linspace(1, 5, 30)], -1)),
                               it.Nudge(np.array([[1.5, 1.0], [2.0, 1.5], [2.5, 2.0]])),
                               it.Point(np.array([2.0, 3.0]))], ids=["sketch", "nudge", "point"])
def test_full_dimensional_op_is_the_published_splice_exactly(request, fixture, z):
    # An interaction of every action dimension (every maze benchmark) keeps the published OP: the
    # correction's states in front, bit for bit, then the policy's samples from its last state.
    policy = request.getfixturevalue(fixture)
    n_obs = policy.config.n_obs_steps
    inter = it.prepare_interaction(policy, z)
    assert np.asarray(inter.dims).all()
    op = it.steer(policy, z, "op", obs={k: np.ones((n_obs, 2)) for k in MAZE_KEYS}, key=jax.random.key(5),
                  batch_size=2)
    k, corr = int(inter.correction_len), np.asarray(inter.correction)
    t = np.arange(op.actions.shape[1])
    own = _policy_actions(policy, op.plan)
    want = np.where((t < k)[None, :, None], corr[None], own[:, np.clip(t - k, 0, None)])
    np.testing.assert_array_equal(np.asarray(op.actions)[:, :k], want[:, :k])
    # (the unnormalisation rounds a last bit differently in and out of the compiled program)
    np.testing.assert_allclose(np.asarray(op.actions), want, rtol=1e-6, atol=1e-6)
    held = np.tile(corr[k - 1], (n_obs, 1))
    rs = it.steer(policy, z, "rs", obs={kk: held for kk in MAZE_KEYS}, key=jax.random.key(5), batch_size=2)
    assert _closest(np.asarray(op.plan), np.asarray(rs.plan)) < 1e-5


# ------------------------------------------------------------------ objectives of the wrong shape


def _mean_abs(plan):
    return jnp.mean(jnp.abs(plan), axis=(-2, -1))


WRONG = [
    ("scalar", lambda plan: jnp.mean(jnp.abs(plan)), ValueError, r"shape \(\).*\(2,\)"),
    ("B x 1", lambda plan: _mean_abs(plan)[:, None], ValueError, r"shape \(2, 1\).*\(2,\)"),
    ("B x H", lambda plan: jnp.mean(jnp.abs(plan), axis=-1), ValueError, r"shape \(2, 64\).*\(2,\)"),
    ("complex", lambda plan: _mean_abs(plan) + 0j, TypeError, "complex"),
    ("int", lambda plan: (_mean_abs(plan) > 0.5).astype(jnp.int32), TypeError, "int32"),
    ("bool", lambda plan: _mean_abs(plan) > 0.5, TypeError, "bool"),
]


@pytest.mark.parametrize("method", ["pr", "gd"])
@pytest.mark.parametrize("name,fn,exc,msg", WRONG, ids=[w[0] for w in WRONG])
def test_an_objective_of_the_wrong_shape_or_dtype_is_refused(dp_policy, method, name, fn, exc, msg):
    # A scalar made every cost equal (PR ranked nothing, guidance was scaled by 1/B); (B, 1) or
    # (B, H) broadcast PR into actions (B, B, T, D) and costs (B, B, B).
    def objective(plan):  # a fresh function per case: the compile cache is keyed on it
        return fn(plan)

    with pytest.raises(exc, match=msg) as err:
        it.steer(dp_policy, None, method, obs={k: np.ones((2, 2)) for k in MAZE_KEYS}, key=jax.random.key(0),
                 batch_size=2, objective=objective)
    assert "objective" in str(err.value)


def test_an_objective_of_the_right_shape_still_runs_under_vmap(dp_policy):
    # The check reads the shapes a trial sees: build_steer vmapped over trials is not refused.
    run = it.build_steer(dp_policy, "pr", batch_size=2, objective=_mean_abs)
    inter = jax.tree.map(lambda a: jnp.stack([a, a]), it.prepare_interaction(dp_policy, None))
    obs = {k: jnp.ones((2, 2, 2, 2)) for k in MAZE_KEYS}
    out = jax.jit(jax.vmap(run, in_axes=(None, 0, 0, 0, None)))(
        dp_policy, inter, obs, jax.random.split(jax.random.key(0), 2), jnp.zeros(10))
    assert out.cost.shape == (2, 2) and out.actions.shape == (2, 2, 63, 2)


# ------------------------------------------------------------------ a NaN objective is named


def test_a_nan_objective_is_blamed_not_the_policy(dp_policy):
    kw = dict(obs={k: np.ones((2, 2)) for k in MAZE_KEYS}, key=jax.random.key(0), batch_size=2)

    def nan_cost(plan):
        return _mean_abs(plan) * jnp.nan

    with pytest.raises(FloatingPointError, match="objective") as err:
        it.steer(dp_policy, None, "pr", objective=nan_cost, **kw)
    assert "finite plan but a NaN or inf cost: the objective" in str(err.value)
    assert "weights" not in str(err.value)

    def nan_for_the_first(plan):
        return jnp.where(jnp.arange(plan.shape[0]) == 0, jnp.nan, _mean_abs(plan))

    with pytest.warns(RuntimeWarning, match="1 of 2.*objective"):
        out = it.steer(dp_policy, None, "pr", objective=nan_for_the_first, **kw)
    assert np.all(np.isfinite(out.plan)) and np.isinf(out.cost[-1])


def test_non_finite_plans_are_still_blamed_on_the_sampler(dp_policy):
    with pytest.raises(FloatingPointError, match="weights, the observation or") as err:
        it.steer(dp_policy, None, "pr", obs={k: np.full((2, 2), 1e38, np.float32) for k in MAZE_KEYS},
                 key=jax.random.key(0), batch_size=2, objective=_mean_abs)
    assert "finite plan" not in str(err.value)
