"""LeRobot's per-key normalisation (min_max to [-1, 1], mean_std to zero mean, unit std).

The statistics are plain arrays in a ``{key: {"min": …, "max": …}}`` or
``{key: {"mean": …, "std": …}}`` mapping, so a policy pytree carries them as traced leaves.
"""

from __future__ import annotations

from typing import Mapping

import jax.numpy as jnp

__all__ = ["normalize", "unnormalize", "MODES"]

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
