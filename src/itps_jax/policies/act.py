"""ACT (Zhao et al.) as a frozen policy: a CVAE decoder whose latent is drawn at inference."""

from __future__ import annotations

import dataclasses
from typing import Any, Mapping

import jax
import jax.numpy as jnp

from itps_jax.policies.act_model import ACTModel
from itps_jax.policies.configs import ENV_STATE_KEY, STATE_KEY, ACTConfig
from itps_jax.policies.normalize import NormalizedIO

__all__ = ["ACTPolicy"]


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class ACTPolicy(NormalizedIO):
    """An action-chunking transformer without an image backbone.

    Attributes:
      params: the network's Flax variables.
      stats: normalisation statistics per key.
      config: the static :class:`ACTConfig`.
    """

    params: Any
    stats: Mapping[str, Mapping[str, jax.Array]]
    config: ACTConfig = dataclasses.field(metadata=dict(static=True))

    @property
    def model(self) -> ACTModel:
        c = self.config
        return ACTModel(
            state_dim=int(c.input_shapes[STATE_KEY][0]),
            env_state_dim=int(c.input_shapes[ENV_STATE_KEY][0]) if ENV_STATE_KEY in c.input_shapes else 0,
            action_dim=c.action_dim,
            chunk_size=c.chunk_size,
            dim_model=c.dim_model,
            n_heads=c.n_heads,
            dim_feedforward=c.dim_feedforward,
            feedforward_activation=c.feedforward_activation,
            n_encoder_layers=c.n_encoder_layers,
            n_decoder_layers=c.n_decoder_layers,
            # A fork-layout config has n_vae_encoder_layers set to n_encoder_layers when read
            # (the fork builds its VAE encoder that way), so this is right for both layouts.
            n_vae_encoder_layers=c.n_vae_encoder_layers,
            latent_dim=c.latent_dim,
            use_vae=c.use_vae,
            pre_norm=c.pre_norm,
            dropout=c.dropout,
        )

    @property
    def horizon(self) -> int:
        return self.config.chunk_size

    def predict(self, obs_norm: Mapping[str, jax.Array], latent: jax.Array) -> jax.Array:
        """Normalised action chunk ``(B, chunk, D)`` from the last observation step and a latent."""
        state = obs_norm[STATE_KEY][:, -1]
        env = obs_norm[ENV_STATE_KEY][:, -1] if ENV_STATE_KEY in obs_norm else jnp.zeros(state.shape[:1] + (0,))
        actions, _ = self.model.apply(self.params, state, env, latent)
        return actions

    def action_slice(self, plan: jax.Array) -> jax.Array:
        return plan[..., : self.config.n_action_steps, :]
