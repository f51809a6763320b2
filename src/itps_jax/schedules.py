"""Noise schedules and single reverse steps (DDPM, DDIM) as pure functions.

A :class:`Schedule` is an immutable pytree: its arrays are leaves and its integer and boolean
settings are static metadata, so a jitted sampler closes over one schedule without retracing
and a schedule can be passed through ``jax.jit`` like any other argument.

The formulas and defaults follow the diffusers schedulers that LeRobot's diffusion policy (and so
the published ITPS code) uses: ``DDIMScheduler`` with ``set_alpha_to_one=True``, eta 0 and the
"leading" timestep spacing, and ``DDPMScheduler`` with the "fixed_small" variance.
"""

from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

__all__ = [
    "SCHEDULERS",
    "Schedule",
    "StepOutput",
    "make_betas",
    "make_schedule",
    "inference_timesteps",
    "add_noise",
    "ddim_step",
    "ddpm_step",
    "predict_x0",
]

BETA_SCHEDULES = ("linear", "scaled_linear", "squaredcos_cap_v2")
PREDICTION_TYPES = ("epsilon", "sample")
#: The reverse steps a diffusion policy's ``noise_scheduler_type`` names (:func:`ddpm_step`, :func:`ddim_step`).
SCHEDULERS = ("DDPM", "DDIM")


def make_betas(
    num_train_timesteps: int,
    beta_schedule: str = "squaredcos_cap_v2",
    beta_start: float = 1e-4,
    beta_end: float = 0.02,
) -> np.ndarray:
    """The per-step variances β_1..β_N of the forward process, in float32.

    Args:
      num_train_timesteps: N, the number of training diffusion steps.
      beta_schedule: ``"linear"``, ``"scaled_linear"`` or ``"squaredcos_cap_v2"`` (the cosine
        schedule of Nichol & Dhariwal with β capped at 0.999).
      beta_start: first β of the linear schedules.
      beta_end: last β of the linear schedules.

    Returns:
      A float32 array of shape ``(num_train_timesteps,)``.

    Example:
      >>> make_betas(100).shape
      (100,)
    """
    n = int(num_train_timesteps)
    if n < 1:
        raise ValueError(f"num_train_timesteps must be >= 1, got {num_train_timesteps}.")
    if beta_schedule == "linear":
        return np.linspace(beta_start, beta_end, n, dtype=np.float32)
    if beta_schedule == "scaled_linear":
        return (np.linspace(beta_start**0.5, beta_end**0.5, n, dtype=np.float32) ** 2).astype(np.float32)
    if beta_schedule == "squaredcos_cap_v2":
        def alpha_bar(t):
            return math.cos((t + 0.008) / 1.008 * math.pi / 2) ** 2

        betas = [min(1 - alpha_bar((i + 1) / n) / alpha_bar(i / n), 0.999) for i in range(n)]
        return np.asarray(betas, dtype=np.float32)
    raise ValueError(f"Unknown beta_schedule {beta_schedule!r}; expected one of {BETA_SCHEDULES}.")


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Schedule:
    """A discrete variance-preserving diffusion schedule.

    Attributes:
      alphas_cumprod: ᾱ_t for t = 0..N-1, float32 (a traced leaf).
      final_alpha_cumprod: ᾱ used for the step after t = 0 (1.0, as diffusers'
        ``set_alpha_to_one``), a traced leaf.
      num_train_timesteps: N (static).
      prediction_type: ``"epsilon"`` or ``"sample"`` (static).
      clip_sample: whether the clean estimate x̂₀ is clipped (static).
      clip_sample_range: the clip bound (static).
    """

    alphas_cumprod: jax.Array
    final_alpha_cumprod: jax.Array
    num_train_timesteps: int = dataclasses.field(metadata=dict(static=True), default=100)
    prediction_type: str = dataclasses.field(metadata=dict(static=True), default="epsilon")
    clip_sample: bool = dataclasses.field(metadata=dict(static=True), default=True)
    clip_sample_range: float = dataclasses.field(metadata=dict(static=True), default=1.0)


def make_schedule(
    num_train_timesteps: int = 100,
    beta_schedule: str = "squaredcos_cap_v2",
    beta_start: float = 1e-4,
    beta_end: float = 0.02,
    prediction_type: str = "epsilon",
    clip_sample: bool = True,
    clip_sample_range: float = 1.0,
) -> Schedule:
    """Builds a :class:`Schedule` (the defaults are the ITPS maze policy's).

    Example:
      >>> s = make_schedule(100)
      >>> s.alphas_cumprod.shape
      (100,)
    """
    if prediction_type not in PREDICTION_TYPES:
        raise ValueError(f"Unknown prediction_type {prediction_type!r}; expected one of {PREDICTION_TYPES}.")
    if clip_sample and not clip_sample_range > 0:
        raise ValueError(f"clip_sample_range must be > 0, got {clip_sample_range}.")
    betas = make_betas(num_train_timesteps, beta_schedule, beta_start, beta_end)
    # Cumulative product in float32, as torch does, so ᾱ matches the reference to the last bit.
    alphas_cumprod = np.cumprod(1.0 - betas, dtype=np.float32)
    return Schedule(
        alphas_cumprod=jnp.asarray(alphas_cumprod),
        final_alpha_cumprod=jnp.asarray(1.0, jnp.float32),
        num_train_timesteps=int(num_train_timesteps),
        prediction_type=prediction_type,
        clip_sample=bool(clip_sample),
        clip_sample_range=float(clip_sample_range),
    )


def inference_timesteps(num_train_timesteps: int, num_inference_steps: int) -> np.ndarray:
    """diffusers' default ("leading") spacing: ``[k·r, …, r, 0]`` with r = N // num_steps.

    Example:
      >>> inference_timesteps(100, 10).tolist()
      [90, 80, 70, 60, 50, 40, 30, 20, 10, 0]
    """
    if not 1 <= num_inference_steps <= num_train_timesteps:
        raise ValueError(
            f"num_inference_steps must be in [1, {num_train_timesteps}], got {num_inference_steps}."
        )
    ratio = num_train_timesteps // num_inference_steps
    return (np.arange(num_inference_steps) * ratio)[::-1].astype(np.int32)


def _alpha(schedule: Schedule, t) -> jax.Array:
    """ᾱ_t, with the final ᾱ for t < 0 (the step after the last)."""
    t = jnp.asarray(t)
    safe = jnp.clip(t, 0, schedule.num_train_timesteps - 1)
    return jnp.where(t >= 0, schedule.alphas_cumprod[safe], schedule.final_alpha_cumprod)


def add_noise(schedule: Schedule, x0: jax.Array, noise: jax.Array, t) -> jax.Array:
    """Forward diffusion q(x_t | x_0): √ᾱ_t x₀ + √(1-ᾱ_t) ε.

    Args:
      schedule: the schedule.
      x0: clean samples ``(B, ...)``.
      noise: standard-normal noise, same shape.
      t: integer timestep, a scalar or one per sample ``(B,)``.

    Example:
      >>> s = make_schedule(100)
      >>> add_noise(s, jnp.zeros((1, 4, 2)), jnp.ones((1, 4, 2)), 99).shape
      (1, 4, 2)
    """
    a = _alpha(schedule, t).astype(x0.dtype)
    a = jnp.reshape(a, a.shape + (1,) * (x0.ndim - a.ndim))
    return jnp.sqrt(a) * x0 + jnp.sqrt(1.0 - a) * noise


class StepOutput(NamedTuple):
    """One reverse step: the sample at the next timestep and the clean estimate x̂₀."""

    prev_sample: jax.Array
    pred_original_sample: jax.Array


def predict_x0(schedule: Schedule, model_output: jax.Array, sample: jax.Array, t):
    """The (clipped) clean estimate x̂₀ and the implied noise ε̂ at timestep t."""
    a = _alpha(schedule, t)
    if schedule.prediction_type == "epsilon":
        x0 = (sample - jnp.sqrt(1.0 - a) * model_output) / jnp.sqrt(a)
        eps = model_output
    else:
        x0 = model_output
        eps = (sample - jnp.sqrt(a) * model_output) / jnp.sqrt(1.0 - a)
    if schedule.clip_sample:
        x0 = jnp.clip(x0, -schedule.clip_sample_range, schedule.clip_sample_range)
    return x0, eps


def ddim_step(schedule: Schedule, model_output, sample, t, prev_t, eta: float = 0.0, noise=None,
              clipped_eps: bool = False) -> StepOutput:
    """DDIM reverse step from timestep t to prev_t (Song et al., Eq. 12).

    As diffusers, the direction term uses the model's ε (not the one re-derived from the
    clipped x̂₀), and ``prev_t < 0`` means the final step to ᾱ = 1. ``eta = 0`` (the default,
    and what ITPS uses) is deterministic; ``eta > 0`` adds ``eta·σ_t·noise`` and needs ``noise``.

    ``clipped_eps=True`` (static; diffusers' ``use_clipped_model_output=True``) uses instead the
    ε re-derived from the clipped x̂₀, ε' = (x_t − √ᾱ_t·x̂₀)/√(1 − ᾱ_t), so that the step's x̂₀ and
    its direction term describe the same clean sample. Only the entries the clip bound take ε'
    (the others keep the model's ε, so they match the default step up to XLA's rounding of a
    differently fused kernel); without ``clip_sample`` the step is the default one, bit for bit.

    Example:
      >>> s = make_schedule(100)
      >>> x = jnp.ones((1, 4, 2))
      >>> ddim_step(s, jnp.zeros_like(x), x, 90, 80).prev_sample.shape
      (1, 4, 2)
    """
    x0, eps = predict_x0(schedule, model_output, sample, t)
    if clipped_eps and schedule.clip_sample:
        eps = _clipped_eps(schedule, eps, x0, sample, t)
    a_prev = _alpha(schedule, prev_t)
    if eta == 0.0:
        prev = jnp.sqrt(a_prev) * x0 + jnp.sqrt(1.0 - a_prev) * eps
        return StepOutput(prev.astype(sample.dtype), x0.astype(sample.dtype))
    if noise is None:
        raise ValueError("ddim_step with eta > 0 needs standard-normal `noise` shaped like the sample.")
    a_t = _alpha(schedule, t)
    std = eta * jnp.sqrt((1.0 - a_prev) / (1.0 - a_t) * (1.0 - a_t / a_prev))
    prev = jnp.sqrt(a_prev) * x0 + jnp.sqrt(1.0 - a_prev - std**2) * eps + std * noise
    return StepOutput(prev.astype(sample.dtype), x0.astype(sample.dtype))


def _clipped_eps(schedule: Schedule, eps, x0, sample, t):
    """ε re-derived from the clipped x̂₀, (x_t − √ᾱ_t·x̂₀)/√(1 − ᾱ_t), where the clip bound it.

    Elsewhere x̂₀ is unclipped and the re-derived ε is ``eps`` up to rounding, so ``eps`` is kept.
    """
    a_t = _alpha(schedule, t)
    rederived = (sample - jnp.sqrt(a_t) * x0) / jnp.sqrt(1.0 - a_t)
    return jnp.where(jnp.abs(x0) >= schedule.clip_sample_range, rederived, eps)


def ddpm_step(schedule: Schedule, model_output, sample, t, prev_t, noise) -> StepOutput:
    """Ancestral DDPM reverse step with the "fixed_small" posterior variance.

    Args:
      noise: standard-normal noise shaped like ``sample``; unused at the last step (t = 0).
    """
    x0, _ = predict_x0(schedule, model_output, sample, t)
    a_t = _alpha(schedule, t)
    a_prev = _alpha(schedule, prev_t)
    alpha_t = a_t / a_prev
    beta_t = 1.0 - alpha_t
    coef_x0 = jnp.sqrt(a_prev) * beta_t / (1.0 - a_t)
    coef_xt = jnp.sqrt(alpha_t) * (1.0 - a_prev) / (1.0 - a_t)
    mean = coef_x0 * x0 + coef_xt * sample
    var = jnp.maximum((1.0 - a_prev) / (1.0 - a_t) * beta_t, 1e-20)
    prev = mean + jnp.where(jnp.asarray(t) > 0, jnp.sqrt(var), 0.0) * noise
    return StepOutput(prev.astype(sample.dtype), x0.astype(sample.dtype))
