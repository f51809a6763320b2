"""Synthetic maze-like demonstrations for the trainer's tests (a helper module, not a test)."""

import numpy as np


def random_walks(seed: int, n_episodes: int):
    """Smooth random walks (integrated random velocities), episodes of 30..60 frames.

    Returns ``(positions (N, 2), velocities (N, 2), episode_ends (E,))``, float32 / int64.
    """
    rng = np.random.default_rng(seed)
    obs, vel = [], []
    for _ in range(n_episodes):
        n = int(rng.integers(30, 61))
        v = np.cumsum(rng.normal(0.0, 0.02, (n, 2)), axis=0) + rng.normal(0.0, 0.1, 2)
        obs.append(rng.uniform(1.0, 4.0, 2) + np.cumsum(v, axis=0))
        vel.append(v)
    ends = np.cumsum([len(v) for v in vel]).astype(np.int64)
    return np.concatenate(obs).astype(np.float32), np.concatenate(vel).astype(np.float32), ends
