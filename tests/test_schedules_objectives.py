"""Closed-form checks of the schedules and objectives (no network)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from itps_jax import objectives as obj
from itps_jax import schedules as sch


@pytest.mark.parametrize("name", ["linear", "scaled_linear", "squaredcos_cap_v2"])
def test_betas_are_valid(name):
    b = sch.make_betas(100, name)
    assert b.shape == (100,) and np.all(b > 0) and np.all(b < 1)


def test_unknown_beta_schedule():
    with pytest.raises(ValueError, match="beta_schedule"):
        sch.make_betas(10, "cosine")


def test_ddim_ddpm_recover_x0_with_exact_eps():
    # With the true noise as the model output, one step lands on the forward marginal at prev_t.
    s = sch.make_schedule(100, clip_sample=False)
    x0 = jnp.linspace(-0.5, 0.5, 16).reshape(1, 8, 2)
    eps = jnp.ones_like(x0) * 0.3
    xt = sch.add_noise(s, x0, eps, 50)
    out = sch.ddim_step(s, eps, xt, 50, 40)
    np.testing.assert_allclose(out.pred_original_sample, x0, atol=1e-5)
    np.testing.assert_allclose(out.prev_sample, sch.add_noise(s, x0, eps, 40), atol=1e-5)
    ddpm = sch.ddpm_step(s, eps, xt, 0, -1, jnp.zeros_like(x0))
    assert ddpm.prev_sample.shape == x0.shape


def test_ddim_eta_needs_noise_and_adds_it():
    s = sch.make_schedule(100)
    x = jnp.zeros((1, 4, 2))
    with pytest.raises(ValueError, match="noise"):
        sch.ddim_step(s, x, x, 50, 40, eta=1.0)
    a = sch.ddim_step(s, x, x, 50, 40, eta=1.0, noise=jnp.ones_like(x)).prev_sample
    assert float(jnp.abs(a).min()) > 0


def test_sample_prediction_type():
    s = sch.make_schedule(100, prediction_type="sample", clip_sample=False)
    x0 = jnp.full((1, 4, 2), 0.2)
    out = sch.ddim_step(s, x0, sch.add_noise(s, x0, jnp.ones_like(x0), 30), 30, 20)
    np.testing.assert_allclose(out.pred_original_sample, x0, atol=1e-6)


@pytest.mark.parametrize("dim", [2, 3])
def test_objectives_in_2d_and_3d(dim):
    tau = jnp.zeros((5, 10, dim))
    p = jnp.ones(dim)
    np.testing.assert_allclose(obj.point(p)(tau), np.full(5, np.sqrt(dim)), rtol=1e-6)
    path = jnp.ones((10, dim))
    np.testing.assert_allclose(obj.sketch(path)(tau), np.full(5, np.sqrt(dim)), rtol=1e-6)
    mask = jnp.arange(10) < 3
    np.testing.assert_allclose(obj.correction(path, mask)(tau), np.full(5, np.sqrt(dim)), rtol=1e-6)
    both = obj.combine(obj.point(p), obj.sketch(path), weights=(1.0, 2.0))
    np.testing.assert_allclose(both(tau), np.full(5, 3 * np.sqrt(dim)), rtol=1e-6)
    g = jax.grad(lambda t: obj.point(p)(t).sum())(tau)
    np.testing.assert_allclose(g, -np.ones((5, 10, dim)) / np.sqrt(dim) / 10, rtol=1e-6)


def test_gradient_is_finite_on_the_target():
    g = jax.grad(lambda t: obj.sketch(jnp.zeros((4, 2)))(t).sum())(jnp.zeros((1, 4, 2)))
    assert np.all(np.isfinite(g)) and float(jnp.abs(g).max()) == 0.0


def test_resample_sketch_and_correction():
    s = np.arange(50.0)[:, None]
    np.testing.assert_array_equal(obj.resample_sketch(s, 64)[:, 0], np.floor(np.linspace(0, 49, 64)))
    tau = jnp.zeros((2, 6, 1))
    out = obj.apply_correction(tau, jnp.ones((6, 1)), 2)
    np.testing.assert_array_equal(out[:, :, 0], [[1, 1, 0, 0, 0, 0]] * 2)
