"""The front door: every method, errors, one compiled program, vmap over trials."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import itps_jax as it
from itps_jax import steering as steer_mod

KEYS = ("observation.state", "observation.environment_state")
START = np.array([[1.0, 1.0], [1.0, 1.0]], np.float32)
OBS = {k: START for k in KEYS}
SKETCH = np.stack([np.linspace(1, 3, 30), np.linspace(1, 5, 30)], -1).astype(np.float32)


@pytest.mark.parametrize("method", it.METHODS)
def test_every_method_dp(dp_policy, method):
    z = None if method == "rs" else it.Sketch(SKETCH)
    out = it.steer(dp_policy, z, method, obs=OBS, key=jax.random.key(1), batch_size=2)
    assert out.actions.shape == (2, 63, 2) and out.cost.shape == (2,) and out.plan.shape == (2, 64, 2)
    assert np.all(np.isfinite(out.actions))
    if method in ("pr", "op"):
        assert np.all(np.diff(np.asarray(out.cost)) >= 0)  # best first
    if method == "op":
        np.testing.assert_allclose(out.actions[:, :20], np.broadcast_to(SKETCH[:20], (2, 20, 2)), atol=1e-6)


@pytest.mark.parametrize("method", ["rs", "pr", "op"])
def test_every_method_act(act_policy, method):
    z = None if method == "rs" else it.Sketch(SKETCH)
    out = it.steer(act_policy, z, method, obs={k: START[:1] for k in KEYS}, key=jax.random.key(0), batch_size=2)
    assert out.actions.shape == (2, 20, 2) and np.all(np.isfinite(out.actions))


def test_cost_is_env_unit_l2_to_resampled_sketch(dp_policy):
    out = it.steer(dp_policy, it.Sketch(SKETCH), "rs", obs=OBS, key=jax.random.key(2), batch_size=2)
    z = it.objectives.resample_sketch(SKETCH, 63)
    want = np.linalg.norm(np.asarray(out.actions) - z, axis=-1).mean(-1)
    np.testing.assert_allclose(out.cost, want, rtol=1e-5)


def test_a_sketch_over_its_steps_leaves_the_rest_free(dp_policy):
    # Sketch(points, steps=k): the first k executed steps follow the sketch resampled to k points;
    # the plan's targets are the same steps shifted by the observation history (offset 1 here).
    z = it.prepare_interaction(dp_policy, it.Sketch(SKETCH, steps=20))
    span = it.objectives.resample_sketch(SKETCH, 20)
    np.testing.assert_array_equal(np.asarray(z.action_mask), np.arange(63) < 20)
    np.testing.assert_array_equal(np.asarray(z.action_target)[:20], span)
    np.testing.assert_array_equal(np.asarray(z.plan_mask), (np.arange(64) >= 1) & (np.arange(64) < 21))
    np.testing.assert_array_equal(np.asarray(z.plan_target)[1:21], span)
    out = it.steer(dp_policy, it.Sketch(SKETCH, steps=20), "rs", obs=OBS, key=jax.random.key(2), batch_size=2)
    want = np.linalg.norm(np.asarray(out.actions)[:, :20] - span, axis=-1).mean(-1)
    np.testing.assert_allclose(out.cost, want, rtol=1e-5)
    # The default spans the whole plan, as the published code.
    full = it.prepare_interaction(dp_policy, it.Sketch(SKETCH))
    assert np.asarray(full.plan_mask).all() and np.asarray(full.action_mask).all()
    for bad in (0, 64):
        with pytest.raises(ValueError, match="Sketch.steps"):
            it.prepare_interaction(dp_policy, it.Sketch(SKETCH, steps=bad))


def test_pr_ranks_rs_batch(dp_policy):
    # Same key, same draws: PR is RS sorted by cost.
    rs = it.steer(dp_policy, it.Sketch(SKETCH), "rs", obs=OBS, key=jax.random.key(3), batch_size=2)
    pr = it.steer(dp_policy, it.Sketch(SKETCH), "pr", obs=OBS, key=jax.random.key(3), batch_size=2)
    order = np.argsort(np.asarray(rs.cost))
    np.testing.assert_allclose(pr.actions, np.asarray(rs.actions)[order], rtol=1e-6)


def test_guidance_reduces_cost(dp_policy):
    kw = dict(obs=OBS, key=jax.random.key(4), batch_size=2)
    rs = it.steer(dp_policy, it.Sketch(SKETCH), "rs", **kw)
    gd = it.steer(dp_policy, it.Sketch(SKETCH), "gd", **kw)
    ss = it.steer(dp_policy, it.Sketch(SKETCH), "ss", **kw)
    assert float(gd.cost.mean()) < float(rs.cost.mean())
    assert float(ss.cost.mean()) < float(rs.cost.mean())


def test_zero_guide_ratio_schedule_equals_rs(dp_policy):
    kw = dict(obs=OBS, key=jax.random.key(5), batch_size=2)
    rs = it.steer(dp_policy, it.Sketch(SKETCH), "rs", **kw)
    gd0 = it.steer(dp_policy, it.Sketch(SKETCH), "gd", guide_ratio=np.zeros(10), **kw)
    np.testing.assert_allclose(gd0.actions, rs.actions, rtol=1e-5, atol=1e-5)


def test_no_recompile_for_new_sketch_obs_beta(dp_policy):
    kw = dict(key=jax.random.key(0), batch_size=2)
    it.steer(dp_policy, it.Sketch(SKETCH), "gd", obs=OBS, **kw)
    fn = steer_mod._compiled("gd", 2, 1, 10, 50, 0.5, None, None)
    before = fn._cache_size()
    it.steer(dp_policy, it.Sketch(SKETCH[:7] + 0.5), "gd", obs={k: START + 1 for k in KEYS}, guide_ratio=3.0, **kw)
    it.steer(dp_policy, it.Point(np.array([2.0, 3.0])), "gd", obs=OBS, guide_ratio=np.linspace(0, 9, 10), **kw)
    it.steer(dp_policy, it.Nudge(SKETCH[:5]), "gd", obs=OBS, **kw)
    assert fn._cache_size() == before == 1


def test_vmap_over_trials_equals_loop(dp_policy):
    run = it.build_steer(dp_policy, "ss", batch_size=2, mcmc_steps=2)
    sketches = [SKETCH, SKETCH[::-1] + 0.3, SKETCH[:11]]
    inters = [it.prepare_interaction(dp_policy, it.Sketch(s)) for s in sketches]
    stacked = jax.tree.map(lambda *a: jnp.stack(a), *inters)
    obs = {k: jnp.stack([jnp.broadcast_to(START + i, (2, 2, 2)) for i in range(3)]) for k in KEYS}
    keys = jax.random.split(jax.random.key(7), 3)
    beta = jnp.full(10, 60.0)
    batched = jax.jit(jax.vmap(run, in_axes=(None, 0, 0, 0, None)))(dp_policy, stacked, obs, keys, beta)
    for i, s in enumerate(sketches):
        one = it.steer(dp_policy, it.Sketch(s), "ss", obs={k: START + i for k in KEYS}, key=keys[i],
                       batch_size=2, mcmc_steps=2)
        np.testing.assert_allclose(batched.actions[i], one.actions, rtol=1e-4, atol=1e-4)


BAD = [
    (dict(z=it.Sketch(np.full((5, 2), np.nan))), ValueError, "NaN"),
    (dict(z=it.Sketch(np.zeros((0, 2)))), ValueError, "empty"),
    (dict(z=it.Sketch(np.zeros((5, 3)))), ValueError, "2-D"),
    (dict(z=it.Sketch(np.zeros(5))), ValueError, "shape"),
    (dict(z=it.Point(np.array([np.inf, 0.0]))), ValueError, "inf"),
    (dict(z=np.zeros((5, 2))), TypeError, "Sketch"),
    (dict(method="xx"), ValueError, "Unknown method"),
    (dict(obs={KEYS[0]: START}), ValueError, "lacks"),
    (dict(obs={k: np.full((2, 2), np.nan) for k in KEYS}), ValueError, "NaN"),
    (dict(obs={k: np.zeros((3, 2)) for k in KEYS}), ValueError, "shape"),
    (dict(batch_size=0), ValueError, "batch_size"),
    (dict(mcmc_steps=0), ValueError, "mcmc_steps"),
    (dict(method="gd", mcmc_steps=3), ValueError, "'ss' only"),
    (dict(guide_ratio=np.ones(3)), ValueError, "guide_ratio"),
    (dict(guide_ratio=float("nan")), ValueError, "guide_ratio"),
    (dict(num_inference_steps=0), ValueError, "num_inference_steps"),
    (dict(z=None, method="ss"), ValueError, "interaction"),
    (dict(noise={"init": np.zeros((1, 64, 2))}), ValueError, "noise"),
    (dict(key=None), ValueError, "key"),
    (dict(z=it.Nudge(np.zeros((70, 2))), method="op"), ValueError, "executes 63 steps"),
    (dict(z=it.Nudge(np.zeros((3, 2))), method="bi"), ValueError, "BI"),
]


@pytest.mark.parametrize("kwargs,exc,msg", BAD)
def test_bad_input_raises_clear_error(dp_policy, kwargs, exc, msg):
    args = dict(z=it.Sketch(SKETCH), method="ss", obs=OBS, key=jax.random.key(0), batch_size=2) | kwargs
    with pytest.raises(exc, match=msg):
        it.steer(dp_policy, **args)


def test_act_rejects_diffusion_methods(act_policy):
    with pytest.raises(ValueError, match="diffusion policy"):
        it.steer(act_policy, it.Sketch(SKETCH), "ss", obs={k: START[:1] for k in KEYS}, key=jax.random.key(0))


# ------------------------------------------------------------------ no silent wrong results


def test_a_diverged_sample_is_ranked_last_never_first(act_policy):
    # One batch row's observation at 1e30 drives that sample to NaN: PR must not rank it first
    # (its cost used to be 0), and the call says so.
    obs = {k: np.broadcast_to(START[:1], (4, 1, 2)).copy() for k in KEYS}
    obs[KEYS[0]][0] = 1e30
    with pytest.warns(RuntimeWarning, match="1 of 4"):
        out = it.steer(act_policy, it.Point(np.array([2.0, 3.0])), "pr", obs=obs, key=jax.random.key(0),
                       batch_size=4)
    finite = np.asarray(out.info.finite)
    assert finite.tolist() == [True, True, True, False]
    assert np.isinf(out.cost[-1]) and np.all(np.isfinite(out.cost[:-1]))
    assert np.all(np.isfinite(out.actions[0])) and not np.all(np.isfinite(out.actions[-1]))


@pytest.mark.parametrize("case", ["guide_ratio", "weights", "observation"])
def test_an_all_diverged_batch_is_an_error(dp_policy, case):
    import dataclasses

    policy, kw = dp_policy, dict(obs=OBS)
    if case == "guide_ratio":
        kw["guide_ratio"] = 3e38  # finite in float32; the guided step overflows
    elif case == "weights":
        policy = dataclasses.replace(dp_policy, params=jax.tree.map(lambda p: p * np.nan, dp_policy.params))
    else:
        kw["obs"] = {k: np.full((2, 2), 1e38, np.float32) for k in KEYS}
    with pytest.raises(FloatingPointError, match="all 2 steered trajectories"):
        it.steer(policy, it.Sketch(SKETCH), "gd", key=jax.random.key(0), batch_size=2, **kw)


def test_inputs_are_checked_in_the_dtype_the_program_computes_in(dp_policy):
    kw = dict(obs=OBS, key=jax.random.key(0), batch_size=2)
    with pytest.raises(ValueError, match="float32"):  # 1e39 is finite in float64, inf in float32
        it.steer(dp_policy, it.Sketch(np.full((5, 2), 1e39)), "gd", **kw)
    with pytest.raises(TypeError, match="complex"):
        it.steer(dp_policy, it.Sketch(SKETCH + 0j), "gd", **kw)
    with pytest.raises(TypeError, match="observation.state"):
        it.steer(dp_policy, it.Sketch(SKETCH), "gd", key=jax.random.key(0), batch_size=2,
                 obs={KEYS[0]: np.array([["a", "b"], ["c", "d"]]), KEYS[1]: START})
    with pytest.raises(ValueError, match="does not take"):
        it.steer(dp_policy, it.Sketch(SKETCH), "gd", key=jax.random.key(0), batch_size=2,
                 obs={**OBS, "observation.image": START})
    with pytest.raises(ValueError, match="does not draw"):
        it.steer(dp_policy, it.Sketch(SKETCH), "rs", noise={"init": np.zeros((2, 64, 2)), "extra": 1}, **kw)


def test_act_refuses_num_inference_steps(act_policy):
    with pytest.raises(ValueError, match="ACT predicts its chunk in one pass"):
        it.steer(act_policy, it.Sketch(SKETCH), "pr", obs={k: START[:1] for k in KEYS}, key=jax.random.key(0),
                 num_inference_steps=5)


@pytest.mark.parametrize("fixture", ["dp_policy", "act_policy"])
def test_op_with_a_point_replans_from_the_point_not_from_zero(request, fixture):
    # A Point as OP's correction moves the robot there: the plan is the policy's from the point
    # (the same draws as RS observing the point), with the point spliced in front; it used to
    # restart from the zero padding at (0, 0) whatever the observation.
    policy = request.getfixturevalue(fixture)
    n_obs = policy.config.n_obs_steps
    p = np.array([2.0, 3.0], np.float32)
    kw = dict(key=jax.random.key(3), batch_size=2)
    op = it.steer(policy, it.Point(p), "op", obs={k: START[:n_obs] for k in KEYS}, **kw)
    at_p = it.steer(policy, it.Point(p), "rs", obs={k: np.tile(p, (n_obs, 1)) for k in KEYS}, **kw)
    at_0 = it.steer(policy, it.Point(p), "rs", obs={k: np.zeros((n_obs, 2)) for k in KEYS}, **kw)
    np.testing.assert_allclose(op.actions[:, 0], np.tile(p, (2, 1)))
    for row in np.asarray(op.plan):
        assert min(np.abs(row - r).max() for r in np.asarray(at_p.plan)) < 1e-5
        assert min(np.abs(row - r).max() for r in np.asarray(at_0.plan)) > 1e-3


def test_an_interaction_can_constrain_the_first_action_dimensions(dp_policy):
    # A 1-D point constrains x only: the cost is the mean |x_t - p| and y is free.
    out = it.steer(dp_policy, it.Point(np.array([3.0])), "rs", obs=OBS, key=jax.random.key(2), batch_size=2)
    want = np.abs(np.asarray(out.actions)[..., 0] - 3.0).mean(-1)
    np.testing.assert_allclose(out.cost, want, rtol=1e-5)
    gd = it.steer(dp_policy, it.Point(np.array([3.0])), "gd", obs=OBS, key=jax.random.key(2), batch_size=2)
    assert float(gd.cost.mean()) < float(out.cost.mean())


def test_a_user_objective_steers_ranks_and_is_reported(dp_policy):
    # objective= replaces the interaction's L2: here "stay near y = 1" on the normalised plan.
    target = dp_policy.normalize_action(np.array([0.0, 1.0], np.float32))[1]

    def near_y(plan):
        return jnp.mean(jnp.abs(plan[..., 1] - target), axis=-1)

    kw = dict(obs=OBS, key=jax.random.key(4), batch_size=2)
    rs = it.steer(dp_policy, None, "rs", objective=near_y, **kw)
    gd = it.steer(dp_policy, None, "gd", objective=near_y, guide_ratio=20.0, **kw)
    pr = it.steer(dp_policy, None, "pr", objective=near_y, **kw)
    np.testing.assert_allclose(rs.cost, near_y(rs.plan), rtol=1e-6)
    assert float(gd.cost.mean()) < float(rs.cost.mean())
    assert np.all(np.diff(np.asarray(pr.cost)) >= 0)
    assert gd.info.step_cost.shape == (10, 2) and float(jnp.abs(gd.info.step_cost).sum()) > 0
    with pytest.raises(TypeError, match="objective"):
        it.steer(dp_policy, it.Sketch(SKETCH), "gd", objective="smooth", **kw)


def test_an_avoid_objective_steers_away_through_the_front_door(dp_policy):
    # "Not this way": keep away from where the unsteered plans run (their mean normalised plan).
    kw = dict(obs=OBS, key=jax.random.key(6), batch_size=4)
    rs = it.steer(dp_policy, None, "rs", **kw)
    away = it.objectives.avoid(jnp.asarray(rs.plan).mean(0), radius=0.3)
    base = it.steer(dp_policy, None, "rs", objective=away, **kw)
    ss = it.steer(dp_policy, None, "ss", objective=away, guide_ratio=20.0, **kw)
    np.testing.assert_allclose(base.cost, away(base.plan), rtol=1e-5)
    assert float(ss.cost.mean()) < float(base.cost.mean())
    with pytest.raises(ValueError, match="radius"):
        it.objectives.avoid(jnp.zeros((1, 2)), radius=0.0)


def test_smc_resamples_toward_the_sketch_and_is_rs_at_zero_scale(dp_policy):
    kw = dict(obs=OBS, key=jax.random.key(8), batch_size=8)
    rs = it.steer(dp_policy, it.Sketch(SKETCH), "rs", **kw)
    flat = it.steer(dp_policy, it.Sketch(SKETCH), "smc", guide_ratio=0.0, **kw)
    np.testing.assert_array_equal(flat.actions, rs.actions)        # λ = 0: nothing resampled, RS's draws
    smc = it.steer(dp_policy, it.Sketch(SKETCH), "smc", guide_ratio=10.0, **kw)
    again = it.steer(dp_policy, it.Sketch(SKETCH), "smc", guide_ratio=10.0, **kw)
    np.testing.assert_array_equal(smc.actions, again.actions)      # one key, one answer
    # Selection, not motion: SMC's batch is made of fewer distinct plans, nearer the sketch on average
    # (here 3.96 against RS's 4.17; 4.00 against 4.21 with key 9).
    assert float(smc.cost.mean()) < float(rs.cost.mean())
    assert len(np.unique(np.asarray(smc.actions)[:, 0, 0])) < 8
    assert "smc" not in it.METHODS and it.steering.default_guide_ratio("smc", {"gd": 25.0}) == 60.0


def test_the_sampler_diagnostics_are_returned(dp_policy):
    out = it.steer(dp_policy, it.Sketch(SKETCH), "ss", obs=OBS, key=jax.random.key(5), batch_size=2)
    assert out.info.step_cost.shape == (10, 2) and out.info.clip_fraction.shape == (10,)
    assert np.all(np.asarray(out.info.finite))
    # the alignment cost of the entering sample falls as SS denoises toward the sketch
    assert float(out.info.step_cost[-1].mean()) < float(out.info.step_cost[0].mean())


def test_a_clean_sample_policy_is_steered_through_its_implied_noise(dp_policy):
    # A U-Net that predicts the clean plan: the denoiser hands the samplers the ε it implies,
    # so guidance, added to ε, pulls toward the sketch as it does for an ε-network.
    import dataclasses

    from itps_jax import schedules as sch

    x0_cfg = dataclasses.replace(dp_policy.config, prediction_type="sample")
    x0_pol = dataclasses.replace(dp_policy, config=x0_cfg)
    cond = x0_pol.global_cond(x0_pol.normalize_obs({k: jnp.asarray(START)[None] for k in KEYS}))
    x = jax.random.normal(jax.random.key(7), (1, 64, 2))
    raw = dp_policy.denoiser(cond)(x, 40)  # the same weights' output, read as is
    a = sch.make_schedule(100).alphas_cumprod[40]
    np.testing.assert_allclose(x0_pol.denoiser(cond)(x, 40), (x - np.sqrt(a) * raw) / np.sqrt(1 - a),
                               rtol=1e-4, atol=1e-4)
    assert x0_pol.schedule.prediction_type == "epsilon"
    # Guidance is added to ε, so one guided step's clean estimate moves down the cost (adding
    # the gradient to the clean plan itself would move it up).
    from itps_jax.samplers import guided_eps

    def linear(tau):
        return tau.sum(axis=(1, 2))

    split = x0_pol.denoiser(cond)
    unclipped = dataclasses.replace(x0_pol.schedule, clip_sample=False)

    def estimate_cost(beta, objective):
        e, _ = guided_eps(split.eps, objective, x, split.condition(40), beta)
        return float(linear(sch.predict_x0(unclipped, e, x, 40)[0])[0])

    assert np.sign(estimate_cost(5.0, linear) - estimate_cost(0.0, None)) == -1
