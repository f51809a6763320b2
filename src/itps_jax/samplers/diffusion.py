"""Diffusion-specific steering kernels: RS, BI, GD and SS share one annealed reverse loop.

All four are the same loop over denoising steps i = N … 1 (Algorithm 1, line 2) with different
settings, which is how the paper presents them:

* RS — no objective, M = 1: plain DDIM (or DDPM) sampling.
* BI — no objective, M = 1, the loop starts at a lower timestep from a noised interaction
  (:func:`biased_init`).
* GD — ε + β∇ξ at every step, M = 1 (Eq. 5). With ``clipped_eps`` (the library's ``"gd_clip"``,
  not in the paper) each DDIM step's direction term takes the ε re-derived from the clipped x̂₀
  (:func:`itps_jax.schedules.ddim_step`), so a clip that cuts the guidance out of x̂₀ cuts it out of
  the direction term too, instead of leaving the unclipped β∇ξ pushing there.
* SS — ε + β∇ξ, and M − 1 extra annealed-MCMC passes per step (Algorithm 1, lines 3–7): each
  pass takes the guided clean estimate x̂₀ and re-noises it to the same level t (Eq. 6's
  implementation), the M-th pass takes the reverse step to i − 1 (line 9).
* SMC (the library's ``"smc"``, not in the paper; Feynman–Kac steering, arXiv 2501.06848) — the
  unguided loop, the batch resampled after every step by how much each sample's clean estimate
  improved the objective (``potential``): particles, not gradients.

The kernels are pure functions of arrays and of two callables, ``denoiser(x, t) -> ε`` and
``objective(x) -> cost (B,)``, so any ε-network and any alignment objective plug in. A denoiser
whose timestep dependence can be computed apart from the sample (a U-Net's FiLM vectors) comes as
a :class:`StepConditioned`; the loop then computes that part once per visited timestep, before
the loop, instead of once per network evaluation.
"""

from __future__ import annotations

from typing import Callable, NamedTuple, Optional, Union

import jax
import jax.numpy as jnp

from itps_jax import schedules as sch

__all__ = ["StepInfo", "StepConditioned", "guided_eps", "build_kernel", "sample", "biased_init",
           "systematic_resample"]

Denoiser = Callable[[jax.Array, jax.Array], jax.Array]
Objective = Callable[[jax.Array], jax.Array]


class StepConditioned(NamedTuple):
    """A denoiser split at its timestep: ``eps(x, condition(t))`` is ``ε(x, t)``.

    ``condition(t)`` maps a scalar timestep to any pytree (it may close over the observation);
    ``eps(x, c)`` evaluates the network with it. Calling the pair as ``denoiser(x, t)`` works
    like any plain denoiser.
    """

    condition: Callable[[jax.Array], object]
    eps: Callable[[jax.Array, object], jax.Array]

    def __call__(self, x: jax.Array, t: jax.Array) -> jax.Array:
        return self.eps(x, self.condition(t))


def _split(denoiser) -> StepConditioned:
    """Any denoiser as a StepConditioned (a plain one is conditioned on t itself)."""
    if isinstance(denoiser, StepConditioned):
        return denoiser
    return StepConditioned(lambda t: t, denoiser)


class StepInfo(NamedTuple):
    """Diagnostics of one denoising step (returned, never carried)."""

    cost: jax.Array  # (B,) ξ of the sample entering the step's last pass (0 without objective)
    clip_fraction: jax.Array  # share of x̂₀ entries the clip_sample bound touched


def guided_eps(denoiser: Denoiser, objective: Optional[Objective], x, t, guide_ratio):
    """ε_θ(τ_i, i) + β_i ∇ξ(τ_i, z) (Algorithm 1, lines 4–5) and ξ(τ_i) per sample.

    ``t`` is whatever ``denoiser`` takes second: the timestep, or a StepConditioned's condition.

    The gradient is taken of the batch sum, so each sample gets its own ∇ξ; it flows into the
    noisy sample only, not through the network, as in the published code.
    """
    eps = denoiser(x, t)
    if objective is None:
        return eps, jnp.zeros(x.shape[:1], x.dtype)
    cost_each, vjp = jax.vjp(objective, x)
    (grad,) = vjp(jnp.ones_like(cost_each))
    return eps + guide_ratio * grad, cost_each


def build_kernel(
    denoiser: Union[Denoiser, StepConditioned],
    objective: Optional[Objective],
    schedule: sch.Schedule,
    scheduler: str = "ddim",
    clipped_eps: bool = False,
):
    """Returns ``step(x, t, prev_t, guide_ratio, mcmc_noise, step_noise, cond) -> (x, StepInfo)``.

    ``mcmc_noise`` has shape ``(M − 1, B, …)``: its leading length sets the number of extra
    MCMC passes (0 for RS, BI and GD). ``step_noise`` is used by the DDPM step only. ``cond`` is
    a :class:`StepConditioned` denoiser's ``condition(t)`` if already computed (else computed
    once here, for all M passes). ``clipped_eps`` (static) makes the DDIM step's direction term
    use the ε re-derived from the clipped x̂₀ (``schedules.ddim_step``); the DDPM step reads ε
    only through the clipped x̂₀, so there it changes nothing.
    """
    step_out = _step_out(denoiser, objective, schedule, scheduler, clipped_eps)

    def step(x, t, prev_t, guide_ratio, mcmc_noise, step_noise=None, cond=None):
        out, info = step_out(x, t, prev_t, guide_ratio, mcmc_noise, step_noise, cond)
        return out.prev_sample, info

    return step


def _step_out(denoiser, objective, schedule, scheduler, clipped_eps):
    """:func:`build_kernel`'s step, returning the scheduler's whole output (``prev_sample`` and
    the clean estimate ``pred_original_sample``) instead of the next sample alone."""
    if scheduler not in ("ddim", "ddpm"):
        raise ValueError(f"scheduler must be 'ddim' or 'ddpm', got {scheduler!r}.")
    split = _split(denoiser)

    def mcmc_pass(x, noise, t, cond, guide_ratio):
        eps, _ = guided_eps(split.eps, objective, x, cond, guide_ratio)
        x0, _ = sch.predict_x0(schedule, eps, x, t)
        return sch.add_noise(schedule, x0, noise, t)

    def step_out(x, t, prev_t, guide_ratio, mcmc_noise, step_noise=None, cond=None):
        if cond is None:
            cond = split.condition(t)
        x, _ = jax.lax.scan(lambda y, n: (mcmc_pass(y, n, t, cond, guide_ratio), None), x,
                            mcmc_noise)
        eps, cost = guided_eps(split.eps, objective, x, cond, guide_ratio)
        if scheduler == "ddim":
            out = sch.ddim_step(schedule, eps, x, t, prev_t, clipped_eps=clipped_eps)
        else:
            out = sch.ddpm_step(schedule, eps, x, t, prev_t, step_noise)
        bound = schedule.clip_sample_range if schedule.clip_sample else jnp.inf
        clip = jnp.mean(jnp.abs(out.pred_original_sample) >= bound)
        return out, StepInfo(cost=cost, clip_fraction=clip)

    return step_out


def systematic_resample(log_weights: jax.Array, u: jax.Array) -> jax.Array:
    """Indices ``(B,)`` of a systematic resampling of B particles by ``log_weights`` ``(B,)``,
    from one uniform ``u`` in [0, 1): particle k is copied about ``B·w_k`` times.

    A non-finite log-weight counts as weight 0; if none is finite, every particle keeps its place.

    Example:
      >>> systematic_resample(jnp.log(jnp.array([0.0, 1.0, 0.0, 0.0])), jnp.asarray(0.5)).tolist()
      [1, 1, 1, 1]
    """
    b = log_weights.shape[0]
    finite = jnp.isfinite(log_weights)
    lw = jnp.where(finite, log_weights, -jnp.inf)
    w = jax.nn.softmax(jnp.where(finite.any(), lw, 0.0))
    cdf = jnp.cumsum(w)
    idx = jnp.searchsorted(cdf, (u + jnp.arange(b)) / b, side="right")
    return jnp.clip(idx, 0, b - 1).astype(jnp.int32)


def sample(
    denoiser: Denoiser,
    objective: Optional[Objective],
    schedule: sch.Schedule,
    init: jax.Array,
    timesteps: jax.Array,
    guide_ratio: jax.Array,
    mcmc_noise: jax.Array,
    step_ratio: int,
    scheduler: str = "ddim",
    step_noise: Optional[jax.Array] = None,
    guide_final_step: bool = False,
    clipped_eps: bool = False,
    potential: Optional[Objective] = None,
    potential_scale: Optional[jax.Array] = None,
    resample_u: Optional[jax.Array] = None,
):
    """Runs the reverse loop from ``init`` over ``timesteps`` in one ``lax.scan``.

    Args:
      denoiser: ``eps(x (B, H, D), t scalar int) -> (B, H, D)``, or a :class:`StepConditioned`
        (its ``condition`` is evaluated for all S timesteps before the loop).
      objective: ``cost(x) -> (B,)`` or None (no guidance).
      schedule: the noise schedule.
      init: τ at the first timestep, ``(B, H, D)``.
      timesteps: the S integer timesteps to visit, descending, ``(S,)``.
      guide_ratio: β per visited step, ``(S,)``.
      mcmc_noise: ``(S, M − 1, B, H, D)`` standard-normal draws for SS's inner passes.
      step_ratio: N // num_inference_steps; the step from t goes to t − step_ratio.
      scheduler: ``"ddim"`` (eta 0) or ``"ddpm"``.
      step_noise: ``(S, B, H, D)`` draws for the DDPM steps (unused by DDIM).
      guide_final_step: whether β applies at t = 0. The published code guides only while
        t > 0 (its GD and SS traces replay only so); SS's inner passes still run at t = 0.
      clipped_eps: the DDIM direction term takes the ε re-derived from the clipped x̂₀
        (:func:`build_kernel`; ``"gd_clip"``). Default off: the published step.
      potential: with ``potential_scale`` and ``resample_u``, Feynman–Kac resampling (the
        library's ``"smc"``): after step i the batch is resampled
        (:func:`systematic_resample`) by the weights ``exp(−(λ_i ξ(x̂₀_i) − λ_{i−1} ξ(x̂₀_{i−1})))``,
        ``x̂₀_i`` the step's clean estimate, ``λ_0 ξ = 0``. The weights telescope, so the batch
        targets ``p(τ)·exp(−λ_S ξ(x̂₀_S))`` (the last step's estimate standing for τ): the
        product of the policy and the objective's tilt, reached by selection, not by moving samples.
      potential_scale: λ per visited step, ``(S,)`` (not switched off at t = 0).
      resample_u: ``(S,)`` uniforms in [0, 1), one per step's resampling.

    Returns:
      ``(final sample, StepInfo stacked over steps)``.

    Example:
      >>> s = sch.make_schedule(100)
      >>> ts = jnp.asarray(sch.inference_timesteps(100, 10))
      >>> x, info = sample(lambda x, t: jnp.zeros_like(x), None, s, jnp.ones((2, 8, 2)), ts,
      ...                  jnp.zeros(10), jnp.zeros((10, 0, 2, 8, 2)), 10)
      >>> x.shape, info.cost.shape
      ((2, 8, 2), (10, 2))
    """
    step_out = _step_out(denoiser, objective, schedule, scheduler, clipped_eps)
    timesteps = jnp.asarray(timesteps, jnp.int32)
    if step_noise is None:
        step_noise = jnp.zeros(timesteps.shape[0], init.dtype)  # a placeholder the DDIM step ignores
    guide_ratio = jnp.asarray(guide_ratio, init.dtype)
    if not guide_final_step:
        guide_ratio = jnp.where(timesteps > 0, guide_ratio, 0.0)
    # The timestep-only part of the network, for every visited step at once, outside the loop.
    conds = jax.vmap(_split(denoiser).condition)(timesteps)
    xs = (timesteps, timesteps - step_ratio, guide_ratio, mcmc_noise, step_noise, conds)

    if potential is None:
        def body(x, inp):
            out, info = step_out(x, *inp)
            return out.prev_sample, info

        return jax.lax.scan(body, init, xs)
    if potential_scale is None or resample_u is None:
        raise ValueError("a potential needs potential_scale (S,) and resample_u (S,)")

    def fk_body(carry, inp):
        x, before = carry
        step_inputs, lam, u = inp
        out, info = step_out(x, *step_inputs)
        now = lam * potential(out.pred_original_sample)
        idx = systematic_resample(-(now - before), u)
        return (out.prev_sample[idx], now[idx]), info

    scale = jnp.asarray(potential_scale, init.dtype)
    zero = jnp.zeros(init.shape[:1], init.dtype)
    (x, _), info = jax.lax.scan(fk_body, (init, zero), (xs, scale, jnp.asarray(resample_u, init.dtype)))
    return x, info


def biased_init(target: jax.Array, noise: jax.Array, noise_std: float = 0.5) -> jax.Array:
    """BI's τ at its first timestep: the interaction plus Gaussian noise, ẑ + σ·η."""
    return target + noise_std * noise
