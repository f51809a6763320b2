"""itps_jax: inference-time policy steering (Wang et al.) as compiled JAX programs.

Load a frozen policy, then steer its sampling toward an interaction::

    import itps_jax, jax
    policy = itps_jax.load_pretrained("maze2d_dp")
    out = itps_jax.steer(policy, itps_jax.Sketch(path), method="ss", obs=obs, key=jax.random.key(0))
"""

from itps_jax import objectives, samplers, schedules
from itps_jax.checkpoints import load_pretrained, save_pretrained, shipped_policies
from itps_jax.policies import ACTConfig, ACTPolicy, DiffusionConfig, DiffusionPolicy
from itps_jax.steering import (DEFAULTS, METHODS, Nudge, Point, Sketch, SteerInfo, SteerOutput, build_steer,
                               held_obs_fn, prepare_interaction, steer)

__version__ = "0.1.0"

__all__ = [
    "ACTConfig",
    "ACTPolicy",
    "DiffusionConfig",
    "DEFAULTS",
    "DiffusionPolicy",
    "METHODS",
    "Nudge",
    "Point",
    "Sketch",
    "SteerInfo",
    "SteerOutput",
    "build_steer",
    "held_obs_fn",
    "load_pretrained",
    "objectives",
    "prepare_interaction",
    "samplers",
    "save_pretrained",
    "schedules",
    "shipped_policies",
    "steer",
]
