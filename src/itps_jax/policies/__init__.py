"""Frozen generative policies: the diffusion policy (U-Net ε-network) and ACT."""

from itps_jax.policies.act import ACTPolicy
from itps_jax.policies.configs import ACTConfig, DiffusionConfig
from itps_jax.policies.diffusion import DiffusionPolicy

__all__ = ["ACTConfig", "ACTPolicy", "DiffusionConfig", "DiffusionPolicy"]
