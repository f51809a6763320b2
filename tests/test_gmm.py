"""Paper Figure 3: SS samples the product p·q, GD approximates the sum (closed-form denoiser)."""

import jax
import jax.numpy as jnp
import numpy as np

from itps_jax import objectives, samplers
from itps_jax import schedules as sch

MODES = jnp.array([[-0.6, 0.0], [0.6, 0.0]])
MODE_VAR = 0.03**2
TARGET = jnp.array([0.2, 0.5])  # off both modes, nearer the right one


def _gmm_denoiser(schedule):
    """Exact ε of a two-mode Gaussian mixture under the variance-preserving forward process."""

    def eps(x, t):
        a = schedule.alphas_cumprod[t]
        var = a * MODE_VAR + 1.0 - a
        diff = x[:, :, None, :] - jnp.sqrt(a) * MODES
        resp = jax.nn.softmax(-jnp.sum(diff**2, -1) / (2 * var), axis=-1)
        score = -jnp.sum(resp[..., None] * diff, -2) / var
        return -jnp.sqrt(1.0 - a) * score

    return eps


def _sample(mcmc_steps, beta, batch=256):
    s = sch.make_schedule(100, clip_sample=False)
    ts = jnp.asarray(sch.inference_timesteps(100, 10))
    k1, k2 = jax.random.split(jax.random.key(0))
    init = jax.random.normal(k1, (batch, 1, 2))
    mcmc = jax.random.normal(k2, (10, mcmc_steps - 1, batch, 1, 2))
    run = jax.jit(lambda i, m: samplers.sample(_gmm_denoiser(s), objectives.point(TARGET), s, i, ts,
                                               jnp.full(10, beta), m, 10)[0])
    return np.asarray(run(init, mcmc))[:, 0]


def test_ss_lands_on_closest_mode_gd_spreads_between():
    gd, ss = _sample(1, 5.0), _sample(4, 5.0)
    dist_to_mode = lambda x: np.min(np.linalg.norm(x[:, None] - np.asarray(MODES)[None], axis=-1), 1)
    at_closest = lambda x: np.mean(np.linalg.norm(x - np.asarray(MODES[1]), axis=-1) < 0.15)
    # Product of distributions: SS stays on the data manifold, mostly at the mode nearest z.
    assert dist_to_mode(ss).mean() < 0.15
    assert at_closest(ss) > 0.6
    # Sum: GD is pulled off the modes toward z, between them.
    assert dist_to_mode(gd).mean() > 0.3
    assert at_closest(gd) < 0.2
    assert dist_to_mode(gd).mean() > 3 * dist_to_mode(ss).mean()


def test_step_conditioned_denoiser_is_conditioned_once_before_the_loop():
    # Splitting ε at its timestep (here: ᾱ_t) changes nothing in the samples, and the sampler
    # evaluates condition(t) once, vmapped over all visited steps, not per pass.
    s = sch.make_schedule(100, clip_sample=False)
    ts = jnp.asarray(sch.inference_timesteps(100, 10))
    plain = _gmm_denoiser(s)
    traced = []

    def condition(t):
        traced.append(t)
        return t

    split = samplers.StepConditioned(condition, plain)
    init = jax.random.normal(jax.random.key(3), (8, 1, 2))
    mcmc = jax.random.normal(jax.random.key(4), (10, 3, 8, 1, 2))
    rest = (objectives.point(TARGET), s, init, ts, jnp.full(10, 5.0), mcmc, 10)
    a = jax.jit(lambda: samplers.sample(plain, *rest)[0])()
    b = jax.jit(lambda: samplers.sample(split, *rest)[0])()
    np.testing.assert_array_equal(a, b)
    assert len(traced) == 1
    np.testing.assert_array_equal(split(init, ts[0]), plain(init, ts[0]))  # still a plain denoiser
