"""Statistics the benchmarks report: paired differences between methods run on the same trials."""

from __future__ import annotations

import numpy as np

__all__ = ["paired_difference", "wilson_interval"]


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


def wilson_interval(successes: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """Wilson score interval of a proportion ``successes / n`` (95% at the default ``z``)."""
    if n <= 0 or not 0 <= successes <= n:
        raise ValueError(f"need 0 <= successes <= n and n >= 1, got {successes} of {n}")
    p = successes / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z / (1 + z * z / n) * np.sqrt(p * (1 - p) / n + z * z / (4 * n * n))
    return float(max(0.0, centre - half)), float(min(1.0, centre + half))
