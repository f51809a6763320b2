"""LeRobot's per-key normalisation modes, as its current ``NormalizerProcessorStep`` applies them.

``min_max``, ``quantiles`` and ``quantile10`` map ``[lo, hi]`` to ``[-1, 1]`` with
``lo, hi`` = (min, max), (q01, q99) or (q10, q90); ``mean_std`` centres and scales by the
standard deviation; ``identity`` passes the value through. The statistics are plain arrays in a
``{key: {"min": …, "max": …}}`` mapping (empty for ``identity``), so a policy pytree carries
them as traced leaves.

The range formula is LeRobot 0.4's (a zero range is replaced by ``1e-8``). The old ITPS fork
added ``1e-8`` to every range instead; the two agree to float32 rounding unless a range is
below about 1e-4, so both layouts use this one.
"""

from __future__ import annotations

from typing import Mapping

import jax.numpy as jnp

__all__ = ["normalize", "unnormalize", "MODES", "STAT_NAMES", "NormalizedIO"]

# The statistics each mode reads, in LeRobot's names.
STAT_NAMES = {
    "identity": (),
    "mean_std": ("mean", "std"),
    "min_max": ("min", "max"),
    "quantiles": ("q01", "q99"),
    "quantile10": ("q10", "q90"),
}
MODES = tuple(STAT_NAMES)
# LeRobot's epsilon; matching it keeps outputs equal to the reference.
_EPS = 1e-8


def _range(stats, mode):
    lo, hi = (stats[s] for s in STAT_NAMES[mode])
    span = hi - lo
    return lo, jnp.where(span == 0, jnp.asarray(_EPS, span.dtype), span)


def normalize(x, stats: Mapping[str, jnp.ndarray], mode: str):
    """Maps env-unit values to the network's normalised space.

    Example:
      >>> float(normalize(3.0, {"min": jnp.array(1.0), "max": jnp.array(5.0)}, "min_max"))
      0.0
    """
    if mode == "identity":
        return x
    if mode == "mean_std":
        return (x - stats["mean"]) / (stats["std"] + _EPS)
    if mode in STAT_NAMES:
        lo, span = _range(stats, mode)
        return (x - lo) / span * 2.0 - 1.0
    raise ValueError(f"Unknown normalisation mode {mode!r}; expected one of {MODES}.")


def unnormalize(x, stats: Mapping[str, jnp.ndarray], mode: str):
    """Inverse of :func:`normalize` (as LeRobot's unnormaliser: no epsilon on the std)."""
    if mode == "identity":
        return x
    if mode == "mean_std":
        return x * stats["std"] + stats["mean"]
    if mode in STAT_NAMES:
        lo, span = _range(stats, mode)
        return (x + 1.0) / 2.0 * span + lo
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
