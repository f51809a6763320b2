"""Array archives the scenes write (demonstrations): compressed npz, atomic, never pickled."""

from __future__ import annotations

import io
import os
from pathlib import Path

import numpy as np

from itps_jax.checkpoints import atomic_write_bytes

__all__ = ["load_npz", "save_npz"]


def save_npz(path: str | os.PathLike, data: dict[str, np.ndarray]) -> None:
    """Writes ``data`` with ``np.savez_compressed``, atomically
    (:func:`itps_jax.checkpoints.atomic_write_bytes`: readers never see a partial archive)."""
    buf = io.BytesIO()
    np.savez_compressed(buf, **{k: np.asarray(v) for k, v in data.items()})
    atomic_write_bytes(Path(path), buf.getvalue())


def load_npz(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """Reads a :func:`save_npz` archive into a dict of numpy arrays (object arrays refused)."""
    with np.load(path, allow_pickle=False) as f:
        return {k: f[k] for k in f.files}
