"""The diffusion policy: a frozen ε-network, its schedule and its normalisation statistics.

The network predicts ε(x, t, cond) (or the clean plan, which the policy turns into ε, so the
samplers see ε either way) and nothing else; sampling lives in
:mod:`itps_jax.samplers`. The policy is a pytree whose parameters and statistics are traced leaves
and whose config is static, so it passes through ``jax.jit`` as an ordinary argument.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Mapping

import jax
import jax.numpy as jnp

from itps_jax import schedules as sch
from itps_jax.policies.configs import DiffusionConfig
from itps_jax.policies.normalize import NormalizedIO
from itps_jax.policies.unet import ConditionalUnet1D, gemm_weights
from itps_jax.samplers.diffusion import StepConditioned

__all__ = ["DiffusionPolicy"]


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class DiffusionPolicy(NormalizedIO):
    """A diffusion policy (Chi et al.) in LeRobot's conventions.

    Attributes:
      params: the U-Net's Flax variables (``{"params": …}``).
      stats: normalisation statistics per key, ``{key: {"min"/"max" or "mean"/"std": (dim,)}}``.
      config: the static :class:`DiffusionConfig`.
      compute_dtype: the U-Net's arithmetic dtype (static): ``"float32"`` (the reference's) or
        ``"bfloat16"`` for speed on accelerators; parameters stay float32 either way.
      unet_impl: how the U-Net computes (static; same parameters): ``"reference"`` (XLA
        convolutions, two-pass GroupNorm: the published arithmetic), ``"gemm"`` (convolutions
        as single matrix products, one-pass GroupNorm), or ``"pallas"`` (the GEMMs plus
        one Pallas GPU kernel per conv block's GroupNorm chain; fastest at small batch on a GPU,
        interpreted off GPUs). See
        :class:`~itps_jax.policies.unet.ConditionalUnet1D`.
    """

    params: Any
    stats: Mapping[str, Mapping[str, jax.Array]]
    config: DiffusionConfig = dataclasses.field(metadata=dict(static=True))
    compute_dtype: str = dataclasses.field(default="float32", metadata=dict(static=True))
    unet_impl: str = dataclasses.field(default="reference", metadata=dict(static=True))

    def with_scheduler(self, scheduler: str) -> "DiffusionPolicy":
        """The same policy sampling with another reverse step (``"DDPM"`` or ``"DDIM"``,
        :data:`itps_jax.schedules.SCHEDULERS`); itself when it already does.

        Raises:
          ValueError: a scheduler that is neither.
        """
        if scheduler not in sch.SCHEDULERS:
            raise ValueError(f"scheduler must be one of {sch.SCHEDULERS}, got {scheduler!r}.")
        if scheduler == self.config.noise_scheduler_type:
            return self
        return dataclasses.replace(self, config=dataclasses.replace(self.config, noise_scheduler_type=scheduler))

    @property
    def unet(self) -> ConditionalUnet1D:
        c = self.config
        return ConditionalUnet1D(
            action_dim=c.action_dim,
            global_cond_dim=c.global_cond_dim,
            down_dims=tuple(int(d) for d in c.down_dims),
            kernel_size=c.kernel_size,
            n_groups=c.n_groups,
            diffusion_step_embed_dim=c.diffusion_step_embed_dim,
            use_film_scale_modulation=c.use_film_scale_modulation,
            dtype=jnp.dtype(self.compute_dtype),
            impl=self.unet_impl,
            object_tokens=c.object_tokens,
            token_split=self._token_split(),
        )

    def _token_split(self) -> tuple[int, ...]:
        c = self.config
        if not c.object_tokens:
            return ()
        s_dim, e_dim = (int(c.input_shapes[k][0]) for k in c.input_keys)  # object_tokens needs both keys
        return (c.n_obs_steps, s_dim, e_dim)

    @property
    def schedule(self) -> sch.Schedule:
        """The noise schedule of the ε that :meth:`denoiser` returns (always ε-typed).

        A U-Net trained to predict the clean plan (``prediction_type="sample"``) has its output
        turned into ε in :meth:`denoiser`, so guidance, which adds cost gradients to ε, and the
        stochastic sampler's score mean the same for both kinds of policy.
        """
        return self._schedule("epsilon")

    def _schedule(self, prediction_type: str) -> sch.Schedule:
        c = self.config
        return sch.make_schedule(
            c.num_train_timesteps, c.beta_schedule, c.beta_start, c.beta_end,
            prediction_type, c.clip_sample, c.clip_sample_range,
        )

    @property
    def horizon(self) -> int:
        return self.config.horizon

    def global_cond(self, obs_norm: Mapping[str, jax.Array]) -> jax.Array:
        """Flattens ``(B, n_obs_steps, dim)`` observations to ``[s₀, e₀, s₁, e₁, …]`` (B, C)."""
        feats = jnp.concatenate([obs_norm[k] for k in self.config.input_keys], axis=-1)
        return feats.reshape(feats.shape[0], -1)

    def denoiser(self, global_cond: jax.Array) -> StepConditioned:
        """``eps(x (B, H, D), t) -> (B, H, D)`` for fixed conditioning.

        Returned split at the timestep (:class:`~itps_jax.samplers.StepConditioned`): the FiLM
        vectors are computed per timestep, the convolutions per call, so the sampler computes
        the former once per visited step before its loop.
        """
        unet, params = self.unet, self.params
        if unet.dtype != jnp.float32:  # cast once here, not once per layer per evaluation
            params = jax.tree.map(lambda p: p.astype(unet.dtype), params)
        params = gemm_weights(unet, params)  # GEMM-layout weights once, not per evaluation

        def condition(t):  # every residual block's FiLM vector: depends on t and obs only
            tt = jnp.broadcast_to(jnp.asarray(t), global_cond.shape[:1])
            return unet.apply(params, tt, global_cond, method=ConditionalUnet1D.conditioning)

        def eps(x, films):
            return unet.apply(params, x, films=films)

        if self.config.prediction_type == "epsilon":
            return StepConditioned(condition, eps)
        clean = self._schedule(self.config.prediction_type)

        def condition_at(t):  # the conversion to ε needs t itself
            return condition(t), t

        def eps_from_clean(x, films_t):
            films, t = films_t
            return sch.predict_x0(clean, unet.apply(params, x, films=films), x, t)[1].astype(x.dtype)

        return StepConditioned(condition_at, eps_from_clean)

    def action_slice(self, plan: jax.Array) -> jax.Array:
        """The executed actions: steps ``n_obs_steps − 1 … n_obs_steps − 2 + n_action_steps``."""
        start = self.config.n_obs_steps - 1
        return plan[..., start:start + self.config.n_action_steps, :]
