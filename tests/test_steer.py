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
    fn = steer_mod._compiled("gd", 2, 1, 10, 50, 0.5, None)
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
