"""What the scenes write and read back: array archives (demonstrations; compressed npz, atomic,
never pickled) and the number arrays of their JSON-lines trial files, checked as they are read."""

from __future__ import annotations

import io
import os
from pathlib import Path
from typing import Optional, Sequence

import numpy as np

from itps_jax.checkpoints import atomic_write_bytes

__all__ = ["json_array", "load_npz", "save_npz"]


def save_npz(path: str | os.PathLike, data: dict[str, np.ndarray]) -> None:
    """Writes ``data`` with ``np.savez_compressed``, atomically
    (:func:`itps_jax.checkpoints.atomic_write_bytes`: readers never see a partial archive)."""
    buf = io.BytesIO()
    np.savez_compressed(buf, **{k: np.asarray(v) for k, v in data.items()})
    atomic_write_bytes(Path(path), buf.getvalue())


def load_npz(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """Reads a :func:`save_npz` archive into a dict of numpy arrays: the trainer's reader
    (:func:`itps_jax.train.load_demos`), which refuses object arrays and names the file for
    anything but a whole archive of arrays.

    Raises:
      FileNotFoundError, IsADirectoryError, ValueError: as :func:`itps_jax.train.load_demos`.
    """
    from itps_jax.train.data import load_demos

    return load_demos(path)


def json_array(value, field: str, shape: Sequence[Optional[int]], dtype=np.float64) -> np.ndarray:
    """A trial file's JSON number array as a finite ``dtype`` array of ``shape``.

    Args:
      value: what ``json.loads`` gave for the field.
      field: its name, for the error.
      shape: the shape wanted; ``None`` for an axis of any length of at least 1.
      dtype: the float type returned (finiteness is checked after the cast: 1e39 is not a float32).

    Raises:
      ValueError: starting with ``field``: not a (nested) list of numbers (strings, booleans and
        nulls are refused, not converted), ragged, of another shape, or not finite.

    Example:
      >>> json_array([[0.0, 1.0]], "sketch", (None, 2)).shape
      (1, 2)
    """
    want = "(" + ", ".join("L" if n is None else str(n) for n in shape) + ("," if len(shape) == 1 else "") + ")"
    try:
        raw = np.asarray(value)
    except ValueError:
        raise ValueError(f"{field} must be a {want} array of numbers; it is ragged") from None
    if raw.dtype.kind not in "iuf" or not isinstance(value, list):
        raise ValueError(f"{field} must be a {want} array of numbers, got {_kind(value, raw)}")
    if raw.ndim != len(shape) or any(n is not None and m != n or m < 1 for m, n in zip(raw.shape, shape)):
        raise ValueError(f"{field} must be a {want} array of numbers, got shape {raw.shape}")
    out = raw.astype(dtype)
    if not np.isfinite(out).all():
        raise ValueError(f"{field} holds non-finite values")
    return out


def _kind(value, raw: np.ndarray) -> str:
    if not isinstance(value, list):
        return {type(None): "null", bool: "a boolean", str: "a string", dict: "an object"}.get(type(value), "a number")
    return {"b": "booleans", "U": "strings", "S": "strings", "O": "nulls or mixed values"}.get(raw.dtype.kind,
                                                                                             str(raw.dtype))
