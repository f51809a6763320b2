"""LeRobot's per-key normalisation (min_max to [-1, 1], mean_std to zero mean, unit std).

The statistics are plain arrays in a ``{key: {"min": …, "max": …}}`` or
``{key: {"mean": …, "std": …}}`` mapping, so a policy pytree carries them as traced leaves.
"""

from __future__ import annotations

from typing import Mapping

import jax.numpy as jnp

__all__ = ["normalize", "unnormalize", "MODES", "NormalizedIO"]

MODES = ("min_max", "mean_std")
# LeRobot adds this to the denominator; matching it keeps outputs equal to the reference.
_EPS = 1e-8


def normalize(x, stats: Mapping[str, jnp.ndarray], mode: str):
    """Maps env-unit values to the network's normalised space."""
    if mode == "min_max":
        return (x - stats["min"]) / (stats["max"] - stats["min"] + _EPS) * 2.0 - 1.0
    if mode == "mean_std":
        return (x - stats["mean"]) / (stats["std"] + _EPS)
    raise ValueError(f"Unknown normalisation mode {mode!r}; expected one of {MODES}.")


def unnormalize(x, stats: Mapping[str, jnp.ndarray], mode: str):
    """Inverse of :func:`normalize` (as LeRobot's ``Unnormalize``, without the epsilon)."""
    if mode == "min_max":
        return (x + 1.0) / 2.0 * (stats["max"] - stats["min"]) + stats["min"]
    if mode == "mean_std":
        return x * stats["std"] + stats["mean"]
    raise ValueError(f"Unknown normalisation mode {mode!r}; expected one of {MODES}.")


# configs.ACTION_KEY; configs imports this module, so the name is repeated rather than imported.
_ACTION_KEY = "action"


class NormalizedIO:
    """Env-unit <-> network-space mapping shared by the policies (needs ``config`` and ``stats``)."""

    def normalize_obs(self, obs: Mapping[str, jnp.ndarray]) -> dict[str, jnp.ndarray]:
        modes = self.config.input_normalization_modes
        return {k: normalize(jnp.asarray(obs[k]), self.stats[k], modes[k]) for k in self.config.input_keys}

    def normalize_action(self, a):
        return normalize(a, self.stats[_ACTION_KEY], self.config.output_normalization_modes[_ACTION_KEY])

    def unnormalize_action(self, a):
        return unnormalize(a, self.stats[_ACTION_KEY], self.config.output_normalization_modes[_ACTION_KEY])
