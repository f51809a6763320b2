"""GD_CLIP: the DDIM step's direction term from the ε re-derived from the clipped x̂₀.

The sampler-level behaviour on a closed-form mixture is in ``test_gmm.py``; here the step itself
and how the method reaches it through the front door.
"""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import itps_jax as it
from itps_jax import schedules as sch
from itps_jax import steering

KEYS = ("observation.state", "observation.environment_state")
START = np.array([[1.0, 1.0], [1.0, 1.0]], np.float32)
OBS = {k: START for k in KEYS}
SKETCH = np.stack([np.linspace(1, 3, 30), np.linspace(1, 5, 30)], -1).astype(np.float32)


def _x0_from_direction(s, out, x, t, prev_t):
    """The clean estimate the step's direction term implies: ε from x_prev, then x̂₀ from x_t."""
    a_t, a_prev = (float(s.alphas_cumprod[i]) if i >= 0 else 1.0 for i in (t, prev_t))
    eps = (np.asarray(out.prev_sample, np.float64) - np.sqrt(a_prev) * np.asarray(out.pred_original_sample, np.float64)) \
        / np.sqrt(1 - a_prev)
    return (np.asarray(x, np.float64) - np.sqrt(1 - a_t) * eps) / np.sqrt(a_t)


@pytest.mark.parametrize("t, prev_t", [(90, 80), (40, 30), (10, 0)])
def test_clipped_eps_direction_implies_the_clipped_x0(t, prev_t):
    s = sch.make_schedule(100)
    a_t = float(s.alphas_cumprod[t])
    k1, k2 = jax.random.split(jax.random.key(0))
    x = jax.random.normal(k1, (64, 8, 2))
    raw = 1.5 * np.asarray(jax.random.normal(k2, (64, 8, 2)), np.float64)  # the unclipped x̂₀
    eps = jnp.asarray((np.asarray(x, np.float64) - np.sqrt(a_t) * raw) / np.sqrt(1 - a_t), jnp.float32)
    plain = sch.ddim_step(s, eps, x, t, prev_t)
    fixed = sch.ddim_step(s, eps, x, t, prev_t, clipped_eps=True)
    bound = np.abs(raw) > 1.0
    assert 0.3 < bound.mean() < 0.7
    # Same clipped x̂₀; the direction now describes it, where the published step's describes the
    # unclipped one.
    np.testing.assert_array_equal(fixed.pred_original_sample, plain.pred_original_sample)
    np.testing.assert_allclose(_x0_from_direction(s, fixed, x, t, prev_t), fixed.pred_original_sample, atol=2e-3)
    np.testing.assert_allclose(_x0_from_direction(s, plain, x, t, prev_t), raw, rtol=1e-3, atol=2e-3)
    assert np.abs(_x0_from_direction(s, plain, x, t, prev_t) - np.asarray(plain.pred_original_sample))[bound].mean() > 0.1
    # Unclipped entries keep the model's ε (to rounding); without clip_sample the step is the default.
    np.testing.assert_allclose(np.asarray(fixed.prev_sample)[~bound], np.asarray(plain.prev_sample)[~bound],
                               rtol=1e-6, atol=1e-6)
    off = sch.make_schedule(100, clip_sample=False)
    np.testing.assert_array_equal(sch.ddim_step(off, eps, x, t, prev_t, clipped_eps=True).prev_sample,
                                  sch.ddim_step(off, eps, x, t, prev_t).prev_sample)


def test_clipped_eps_with_eta_and_sample_prediction():
    # eta > 0 and x̂₀-predicting schedules take the same re-derivation.
    s = sch.make_schedule(100, prediction_type="sample")
    k1, k2, k3 = jax.random.split(jax.random.key(1), 3)
    x = jax.random.normal(k1, (32, 4, 2))
    x0_model = 2.0 * jax.random.normal(k2, (32, 4, 2))
    noise = jax.random.normal(k3, (32, 4, 2))
    out = sch.ddim_step(s, x0_model, x, 50, 40, eta=1.0, noise=noise, clipped_eps=True)
    a_t, a_prev = float(s.alphas_cumprod[50]), float(s.alphas_cumprod[40])
    std = np.sqrt((1 - a_prev) / (1 - a_t) * (1 - a_t / a_prev))
    x0 = np.clip(np.asarray(x0_model, np.float64), -1, 1)
    eps = (np.asarray(x, np.float64) - np.sqrt(a_t) * x0) / np.sqrt(1 - a_t)
    want = np.sqrt(a_prev) * x0 + np.sqrt(1 - a_prev - std**2) * eps + std * np.asarray(noise, np.float64)
    np.testing.assert_allclose(out.prev_sample, want, atol=1e-5)


def test_gd_clip_is_a_table_row_with_gds_beta_outside_the_papers_six():
    spec = steering.METHOD_TABLE["gd_clip"]
    assert spec._replace(clipped_eps=False, variant_of=None) == steering.METHOD_TABLE["gd"]
    assert spec.clipped_eps and spec.variant_of == "gd"
    assert it.METHODS == ("rs", "pr", "op", "bi", "gd", "ss")  # scenes, benchmarks and the app run these
    assert "gd_clip" not in steering.DEFAULT_GUIDE_RATIO
    assert steering.default_guide_ratio("gd_clip") == steering.default_guide_ratio("gd") == 20.0
    assert steering.default_guide_ratio("gd_clip", {"gd": 25.0, "ss": 60.0}) == 25.0
    assert steering.default_guide_ratio("gd_clip", {"gd_clip": 5.0, "gd": 25.0}) == 5.0
    np.testing.assert_array_equal(steering.guide_schedule("gd_clip", None, 3), np.full(3, 20.0, np.float32))


def test_gd_clip_through_steer(dp_policy, act_policy):
    z = it.Sketch(SKETCH)
    run = lambda pol, m, **kw: it.steer(pol, z, m, obs=OBS, key=jax.random.key(3), batch_size=4, **kw)
    gd, gd_clip = run(dp_policy, "gd"), run(dp_policy, "gd_clip")
    assert np.all(np.isfinite(gd_clip.actions)) and gd_clip.actions.shape == gd.actions.shape
    assert float(np.max(gd.info.clip_fraction)) > 0  # the shipped DP clips at ±1 under GD's β
    assert not np.array_equal(gd_clip.actions, gd.actions)
    # Without the clip the variant is GD, bit for bit, through the whole program.
    unclipped = dataclasses.replace(dp_policy, config=dataclasses.replace(dp_policy.config, clip_sample=False))
    np.testing.assert_array_equal(run(unclipped, "gd_clip").actions, run(unclipped, "gd").actions)
    with pytest.raises(ValueError, match="diffusion policy"):
        run(act_policy, "gd_clip")
    with pytest.raises(ValueError, match="gd_clip"):  # the error lists every method steer takes
        run(dp_policy, "nope")
