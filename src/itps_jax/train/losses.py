"""The behaviour-cloning losses and the networks' fresh variables.

Both losses take a window: a dict of ``(B, L, d)`` arrays, one per dataset key
(:func:`itps_jax.train.gather_windows`), whose frame 0 is the first observation.
"""

from __future__ import annotations

from typing import Mapping, Union

import jax
import jax.numpy as jnp

from itps_jax import schedules as sch
from itps_jax.policies.act import ACTPolicy
from itps_jax.policies.act_model import kl_divergence
from itps_jax.policies.configs import ACTION_KEY, ENV_STATE_KEY, STATE_KEY, DiffusionConfig
from itps_jax.policies.diffusion import DiffusionPolicy
from itps_jax.train.config import PolicyConfig

__all__ = ["Policy", "make_policy", "init_variables", "dp_loss", "act_loss", "loss_fn"]

Policy = Union[DiffusionPolicy, ACTPolicy]


def make_policy(config: PolicyConfig, variables, stats) -> Policy:
    """The policy class of ``config`` holding ``variables`` and ``stats``."""
    cls = DiffusionPolicy if isinstance(config, DiffusionConfig) else ACTPolicy
    return cls(params=variables, stats=stats, config=config)


def init_variables(config: PolicyConfig, key: jax.Array) -> dict:
    """Fresh Flax variables of the policy's network (``{"params": …}``, ACT also ``"buffers"``)."""
    policy = make_policy(config, None, None)
    d = config.action_dim
    if isinstance(config, DiffusionConfig):
        x = jnp.zeros((1, config.horizon, d))
        return policy.unet.init(key, x, jnp.zeros((1,), jnp.int32), jnp.zeros((1, config.global_cond_dim)))
    m = policy.model
    args = (jnp.zeros((1, m.state_dim)), jnp.zeros((1, m.env_state_dim)), jnp.zeros((1, m.latent_dim)),
            jnp.zeros((1, m.chunk_size, d)), jnp.zeros((1, m.chunk_size), bool), jnp.zeros((1, m.latent_dim)))
    # Tracing with an action builds the VAE encoder too (it only exists on the training path).
    return m.init(key, *args, deterministic=True)


def _observations(config: PolicyConfig, window: Mapping[str, jax.Array], frames) -> dict[str, jax.Array]:
    return {k: window[k][:, frames] for k in config.input_keys}


def dp_loss(policy: DiffusionPolicy, window: Mapping[str, jax.Array], key: jax.Array, shard) -> jax.Array:
    """MSE between the U-Net's prediction and its target (ε or x₀) at a random timestep.

    Args:
      policy: the policy being trained (its params are the differentiated variables).
      window: per-key ``(B, L, d)`` windows starting at ``t-1``; the observations are frames
        ``t-1, t`` (``n_obs_steps`` of them), the action target the first ``horizon`` frames.
      key: randomness for the timesteps and the noise.
      shard: constrains a per-sample array to the batch sharding.
    """
    c = policy.config
    obs = policy.normalize_obs(_observations(c, window, slice(0, c.n_obs_steps)))
    x0 = policy.normalize_action(window[ACTION_KEY][:, : c.horizon])
    k_t, k_eps = jax.random.split(key)
    b = x0.shape[0]
    t = shard(jax.random.randint(k_t, (b,), 0, c.num_train_timesteps))
    eps = shard(jax.random.normal(k_eps, x0.shape, x0.dtype))
    noisy = sch.add_noise(policy.schedule, x0, eps, t)
    pred = policy.unet.apply(policy.params, noisy, t, policy.global_cond(obs))
    target = eps if c.prediction_type == "epsilon" else x0
    return jnp.mean((pred - target) ** 2)


def act_loss(policy: ACTPolicy, window: Mapping[str, jax.Array], key: jax.Array, shard) -> jax.Array:
    """ACT's loss: masked L1 on the normalised chunk plus ``kl_weight`` times the VAE KL term.

    Args:
      policy: the policy being trained.
      window: per-key ``(B, chunk, d)`` windows starting at ``t``: the observation is frame 0,
        the action target the whole chunk.
      key: randomness for the reparameterisation noise and dropout.
      shard: constrains a per-sample array to the batch sharding.
    """
    c = policy.config
    obs = policy.normalize_obs(_observations(c, window, 0))
    action = policy.normalize_action(window[ACTION_KEY][:, : c.chunk_size])
    # Windows lie wholly inside episodes, so nothing is padded; the mask keeps LeRobot's form.
    is_pad = jnp.zeros(action.shape[:2], bool)
    k_lat, k_drop = jax.random.split(key)
    b = action.shape[0]
    noise = shard(jax.random.normal(k_lat, (b, c.latent_dim)))
    env = obs[ENV_STATE_KEY] if ENV_STATE_KEY in obs else jnp.zeros((b, 0))
    actions_hat, (mu, log_sigma_x2) = policy.model.apply(
        policy.params, obs[STATE_KEY], env, None, action=action, action_is_pad=is_pad,
        latent_noise=noise, deterministic=False, rngs={"dropout": k_drop})
    l1 = jnp.mean(jnp.abs(action - actions_hat) * ~is_pad[..., None])
    if mu is None:  # use_vae=False: no latent posterior, no KL term
        return l1
    return l1 + c.kl_weight * kl_divergence(mu, log_sigma_x2)


def loss_fn(config: PolicyConfig):
    """:func:`dp_loss` or :func:`act_loss`, by the config's policy type."""
    return dp_loss if isinstance(config, DiffusionConfig) else act_loss
