"""Statistics the benchmarks report: intervals for fractions of trials and paired differences
between methods run on the same trials."""

from __future__ import annotations

import math

import numpy as np

__all__ = ["Z95", "paired_difference", "wilson_interval"]

#: The standard normal's 97.5% quantile: a two-sided 95% interval.
Z95 = 1.959963984540054


def wilson_interval(successes: int, n: int, z: float = Z95) -> tuple[float, float]:
    """Wilson score interval for a proportion: ``successes`` of ``n`` independent yes/no trials.

    The bounds solve ``|p̂ - p| = z sqrt(p (1 - p) / n)`` for p:
    ``(p̂ + z²/2n ± z sqrt(p̂(1 - p̂)/n + z²/4n²)) / (1 + z²/n)``. Unlike the normal
    approximation p̂ ± z sqrt(p̂(1 - p̂)/n) it stays inside [0, 1] and is not of zero width at
    0 or n successes, which matters at 20 trials.

    Example:
      >>> [round(x, 4) for x in wilson_interval(8, 10)]
      [0.4902, 0.9433]
    """
    if n < 1 or not 0 <= successes <= n:
        raise ValueError(f"need 0 <= successes <= n and n >= 1, got {successes} of {n}")
    p, z2 = successes / n, z * z
    centre = (p + z2 / (2 * n)) / (1 + z2 / n)
    half = z * math.sqrt(p * (1 - p) / n + z2 / (4 * n * n)) / (1 + z2 / n)
    # 0 (n) successes put the lower (upper) bound at exactly 0 (1); float rounding would miss it.
    lo = 0.0 if successes == 0 else max(0.0, centre - half)
    hi = 1.0 if successes == n else min(1.0, centre + half)
    return lo, hi


def paired_difference(a: np.ndarray, b: np.ndarray, n_boot: int = 10000, seed: int = 0) -> dict:
    """Mean of ``a - b`` over trials with a 95% paired-bootstrap interval (trials resampled).

    Both methods ran on the same trials, so the trial-to-trial spread (some sketches are just
    harder) cancels in the difference; resampling trials, not samples, respects that the 32
    samples of one trial are not independent.

    Example:
      >>> paired_difference(np.array([1.0, 1.0]), np.array([0.0, 0.0]))["mean"]
      1.0
    """
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    if a.ndim != 1 or a.shape != b.shape or a.size == 0:
        raise ValueError(f"need two equal-length per-trial arrays, got shapes {a.shape} and {b.shape}")
    d = a - b
    idx = np.random.default_rng(seed).integers(0, d.size, (n_boot, d.size))
    lo, hi = np.percentile(d[idx].mean(axis=1), [2.5, 97.5])
    return {"mean": float(d.mean()), "ci95": [float(lo), float(hi)], "n_trials": int(d.size)}
