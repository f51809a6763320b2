"""Paper Figure 3: SS samples the product p·q, GD approximates the sum (closed-form denoiser).

And a negative goal (``objectives.avoid``), alone and composed with a positive one; and SMC
(Feynman–Kac resampling, the library's ``"smc"``) against the exact product, by quadrature.

And GD_CLIP (GD whose DDIM direction term takes the ε re-derived from the clipped x̂₀) on the same
mixture: where the x̂₀ clip binds, GD's unclipped β∇ξ in the direction term pushes the samples
away from the target; GD_CLIP is GD wherever the clip does not bind and under DDPM.
"""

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


def _sample(mcmc_steps, beta, batch=256, objective=None):
    s = sch.make_schedule(100, clip_sample=False)
    ts = jnp.asarray(sch.inference_timesteps(100, 10))
    k1, k2 = jax.random.split(jax.random.key(0))
    init = jax.random.normal(k1, (batch, 1, 2))
    mcmc = jax.random.normal(k2, (10, mcmc_steps - 1, batch, 1, 2))
    cost = objectives.point(TARGET) if objective is None else objective
    run = jax.jit(lambda i, m: samplers.sample(_gmm_denoiser(s), cost, s, i, ts,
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


def _guided(beta, n_steps, scheduler="ddim", clipped_eps=False, clip=True, bound=1.0, batch=256):
    """GD (or GD_CLIP) on the mixture toward TARGET: the final samples and the per-step clip share."""
    s = sch.make_schedule(100, clip_sample=clip, clip_sample_range=bound)
    ts = jnp.asarray(sch.inference_timesteps(100, n_steps))
    k1, k2 = jax.random.split(jax.random.key(0))
    init = jax.random.normal(k1, (batch, 1, 2))
    step_noise = jax.random.normal(k2, (n_steps, batch, 1, 2))
    run = jax.jit(lambda: samplers.sample(
        _gmm_denoiser(s), objectives.point(TARGET), s, init, ts, jnp.full(n_steps, beta),
        jnp.zeros((n_steps, 0, batch, 1, 2)), 100 // n_steps, scheduler=scheduler, step_noise=step_noise,
        clipped_eps=clipped_eps))
    x, info = run()
    return np.asarray(x), np.asarray(info.clip_fraction)


def _mean_cost(x):
    return float(np.asarray(objectives.point(TARGET)(jnp.asarray(x))).mean())


def test_gd_clip_is_gd_where_the_clip_does_not_bind():
    # Clip off: the same DDIM samples, bit for bit (100 steps, as below).
    gd, clip_gd = _guided(5.0, 100, clip=False)
    gd_clip, _ = _guided(5.0, 100, clipped_eps=True, clip=False)
    assert not clip_gd.any()
    np.testing.assert_array_equal(gd_clip, gd)
    # A bound nothing reaches: every entry keeps the model's ε; the kernel differs only in how XLA
    # contracts its multiply-adds (1-ulp steps, grown by the sharp mixture over 10 steps).
    gd, clip_gd = _guided(5.0, 10, bound=100.0)
    gd_clip, _ = _guided(5.0, 10, clipped_eps=True, bound=100.0)
    assert not clip_gd.any()
    np.testing.assert_allclose(gd_clip, gd, atol=1e-3)


def test_gd_clip_is_gd_under_ddpm():
    # DDPM reads ε only through the clipped x̂₀, so the variant changes nothing, clip binding or not.
    gd, clip_gd = _guided(5.0, 20, "ddpm")
    gd_clip, _ = _guided(5.0, 20, "ddpm", clipped_eps=True)
    assert clip_gd.mean() > 0.3
    np.testing.assert_array_equal(gd_clip, gd)


def test_gd_clip_keeps_the_guidance_the_ddim_clip_cuts_from_gd():
    # β = 5, 100 DDIM steps, x̂₀ clipped to ±1: the guided x̂₀ leaves the bound in most early steps.
    # GD then ends farther from the target than no guidance at all (measured 1.55 vs 0.79); GD_CLIP
    # gets where GD gets under DDPM (0.37; DDPM GD 0.42).
    unguided = _mean_cost(_guided(0.0, 100)[0])
    gd, clip_frac = _guided(5.0, 100)
    gd = _mean_cost(gd)
    gd_clip = _mean_cost(_guided(5.0, 100, clipped_eps=True)[0])
    ddpm_gd = _mean_cost(_guided(5.0, 100, "ddpm")[0])
    assert clip_frac.mean() > 0.5
    assert gd > 1.5 * unguided  # the failure: the unclipped direction term pushes away from z
    assert gd_clip < 0.6 * unguided and gd_clip < 0.4 * gd
    assert gd_clip < ddpm_gd + 0.1


def test_avoid_steers_away_from_a_mode_alone_and_against_a_goal():
    share = lambda x, k: np.mean(np.linalg.norm(x - np.asarray(MODES[k]), axis=-1) < 0.15)  # noqa: E731
    away = objectives.avoid(MODES[1][None], radius=0.3)
    free, ss_away = _sample(1, 0.0), _sample(4, 5.0, objective=away)
    assert 0.35 < share(free, 1) < 0.65                  # unsteered: both modes
    assert share(ss_away, 0) > 0.85                      # "not this way": the other mode
    # Composed with a goal nearer the avoided mode: the goal alone takes SS there, "this way but not
    # that way" takes it to the other mode, still on the data (a product, not a sum).
    toward = _sample(4, 5.0)
    both_cost = objectives.combine(objectives.point(TARGET), away, weights=(1.0, 2.0))
    both, gd_both = _sample(4, 5.0, objective=both_cost), _sample(1, 5.0, objective=both_cost)
    assert share(toward, 1) > 0.6 and share(both, 0) > share(toward, 0) + 0.2   # measured 0.78; 0.54 vs 0.22
    dist_to_mode = lambda x: np.min(np.linalg.norm(x[:, None] - np.asarray(MODES)[None], axis=-1), 1).mean()  # noqa: E731
    assert dist_to_mode(both) < 0.15                     # measured 0.08
    assert dist_to_mode(gd_both) > 0.3                   # GD sums the two pulls, off both modes (0.60)


def _fk_sample(lam, batch=1024, seed=0):
    """SMC on the mixture: the unguided DDIM loop, resampled by λ·ξ_point of each clean estimate."""
    s = sch.make_schedule(100, clip_sample=False)
    ts = jnp.asarray(sch.inference_timesteps(100, 10))
    k1, k2 = jax.random.split(jax.random.key(seed))
    init = jax.random.normal(k1, (batch, 1, 2))
    u = jax.random.uniform(k2, (10,))
    run = jax.jit(lambda i, uu: samplers.sample(_gmm_denoiser(s), None, s, i, ts, jnp.zeros(10),
                                                jnp.zeros((10, 0, batch, 1, 2)), 10,
                                                potential=objectives.point(TARGET),
                                                potential_scale=jnp.full(10, lam), resample_u=uu)[0])
    return np.asarray(run(init, u))[:, 0]


def _exact_product_share(lam):
    """The right mode's share of p(x)·exp(−λ‖x − z‖) for the mixture, by quadrature on a grid."""
    g = np.linspace(-1.0, 1.0, 801)
    xx, yy = np.meshgrid(g, np.linspace(-0.3, 0.3, 241))
    pts = np.stack([xx, yy], -1)
    dens = sum(np.exp(-np.sum((pts - np.asarray(m)) ** 2, -1) / (2 * MODE_VAR)) for m in MODES)
    w = dens * np.exp(-lam * np.linalg.norm(pts - np.asarray(TARGET), axis=-1))
    return float(w[xx > 0].sum() / w.sum())


def test_smc_samples_the_exact_product_on_the_mixture():
    # The paper's "product, not sum" measured, not argued: SMC's share of the mode nearer z against
    # the exact product's, at two tilts; unsteered the modes are even, and SMC never leaves them.
    for lam in (2.0, 5.0):
        x = _fk_sample(lam)
        right = np.mean(np.linalg.norm(x - np.asarray(MODES[1]), axis=-1) < 0.15)
        dist = np.min(np.linalg.norm(x[:, None] - np.asarray(MODES)[None], axis=-1), 1)
        exact = _exact_product_share(lam)
        assert abs(right - exact) < 0.08, (lam, right, exact)     # measured 0.61 / 0.65, 0.76 / 0.82
        assert dist.mean() < 0.05
    assert abs(np.mean(_fk_sample(0.0)[:, 0] > 0) - 0.5) < 0.08
