"""Demonstrations as the trainer reads them: named arrays, windows inside episodes, statistics.

A dataset is a mapping of arrays with one row per frame:

* ``observation.state`` (N, d_s): what the robot senses of itself;
* ``observation.environment_state`` (N, d_e), optional: what it senses of the scene;
* ``action`` (N, d_a): what the policy outputs for that frame;
* ``episode_ends`` (E,): cumulative frame counts, the last one N;
* ``sample_weight`` (N,), optional: non-negative integers, how many times the window that starts
  at each frame is counted when batches are drawn (:func:`weighted_starts`). Without it every
  window is equally likely. A scene uses it to draw the rare frames where the demonstrator
  decides (and its own motion does not yet tell) more often than their share of the data.

A scene converts its own demonstration layout into this one
(:meth:`itps_jax.scenes.Scene.training_arrays`); the policy's input and output shapes follow from it
(:func:`fit_to_data`) and the normalisation statistics are computed per key.

Samples are windows that lie wholly inside one episode:

* diffusion policy (LeRobot convention): observations at ``t-1, t`` (``n_obs_steps`` = 2) and an
  action window of ``horizon`` frames starting at ``t-1``;
* ACT: the observation at ``t`` and the chunk of actions ``t .. t+chunk-1`` (never padded).
"""

from __future__ import annotations

import dataclasses
import hashlib
import zipfile
import zlib
from pathlib import Path
from typing import Mapping

import jax
import jax.numpy as jnp
import numpy as np

from itps_jax.policies.configs import ACTION_KEY, ENV_STATE_KEY, STATE_KEY, DiffusionConfig
from itps_jax.train.config import PolicyConfig

__all__ = [
    "EPISODE_ENDS",
    "FRAME_KEYS",
    "load_demos",
    "check_demos",
    "fit_to_data",
    "window_lengths",
    "window_starts",
    "sample_weights",
    "weighted_starts",
    "gather_windows",
    "compute_stats",
    "data_hash",
]

EPISODE_ENDS = "episode_ends"
#: The optional per-frame window weights (see the module docstring).
SAMPLE_WEIGHT = "sample_weight"
#: The per-frame keys a dataset may hold, in a fixed order (the state and the action are required).
FRAME_KEYS = (STATE_KEY, ENV_STATE_KEY, ACTION_KEY)
_REQUIRED = (STATE_KEY, ACTION_KEY, EPISODE_ENDS)

# How a file starts: a zip (an .npz; an empty one), a single .npy array, a pickle (protocol 2+).
_ZIP_MAGIC = (b"PK\x03\x04", b"PK\x05\x06")
_NPY_MAGIC = b"\x93NUMPY"


def load_demos(path) -> dict[str, np.ndarray]:
    """Reads a demonstration ``.npz`` (never unpickling) into a dict of arrays.

    Raises:
      FileNotFoundError: there is no such file.
      IsADirectoryError: the path is a folder.
      ValueError: naming the file, for anything but a whole ``.npz`` archive of arrays: another
        kind of file (text, a single ``.npy`` array, a pickle), a truncated or corrupt archive, a
        member that is not an array or holds Python objects.
    """
    path = Path(path)
    if path.is_dir():
        raise IsADirectoryError(f"{path} is a folder, not an .npz file of demonstrations.")
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such file.")
    with open(path, "rb") as f:
        head = f.read(len(_NPY_MAGIC))
    if not head.startswith(_ZIP_MAGIC):  # np.load would try to unpickle it
        raise ValueError(f"{path} is not an .npz archive ({_what_it_is(head)}).")
    try:
        with np.load(path, allow_pickle=False) as f:
            out = {}
            for k in f.files:
                try:
                    v = f[k]
                except ValueError as e:       # a bad .npy header, or an object array
                    raise ValueError(f"{path}: array {k!r} cannot be read ({e}).") from None
                if not isinstance(v, np.ndarray):
                    raise ValueError(f"{path}: member {k!r} is not a .npy array.")
                out[k] = np.asarray(v)
            return out
    except (zipfile.BadZipFile, EOFError, zlib.error) as e:
        # A zip's table of contents is at its end, so a cut-off download fails here.
        raise ValueError(f"{path} is not a whole .npz archive (truncated or corrupt: {e}).") from None


def _what_it_is(head: bytes) -> str:
    if not head:
        return "it is empty"
    if head.startswith(_NPY_MAGIC):
        return "it is a single .npy array; save named arrays with np.savez"
    if head[:1] == b"\x80":
        return "it looks like a pickle, which is never loaded"
    return f"it starts with {head!r}, not a zip header"


def check_demos(data: Mapping[str, np.ndarray]) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """Validates a dataset; returns ``(frames, episode_ends)``.

    ``frames`` maps each per-frame key present (:data:`FRAME_KEYS` order) to a float32
    ``(N, d)`` array; other keys of ``data`` are ignored.

    Raises:
      KeyError: a required key is missing.
      ValueError: naming the key whose shape, dtype or values are wrong.
    """
    missing = [k for k in _REQUIRED if k not in data]
    if missing:
        hint = (" (a maze demonstration file? convert it with envs.maze2d.demos.training_arrays)"
                if "observations" in data else "")
        raise KeyError(f"Demonstration data lacks {missing} (has {sorted(data)}){hint}.")
    frames = {k: np.asarray(data[k], np.float32) for k in FRAME_KEYS if k in data}
    n = len(frames[STATE_KEY])
    for key, x in frames.items():
        if x.ndim != 2 or x.shape[0] != n or x.shape[1] < 1:
            raise ValueError(f"{key} must be (N={n}, d) with d >= 1, got {x.shape}.")
        if not np.all(np.isfinite(x)):
            raise ValueError(f"{key} holds non-finite values.")
    ends = np.asarray(data[EPISODE_ENDS])
    if ends.ndim != 1 or ends.size == 0 or not np.issubdtype(ends.dtype, np.integer):
        raise ValueError(f"episode_ends must be a non-empty 1-D integer array, got {ends.dtype} {ends.shape}.")
    ends = ends.astype(np.int64)
    if np.any(np.diff(ends) <= 0) or ends[0] <= 0 or ends[-1] != n:
        raise ValueError(
            f"episode_ends must increase strictly and end at the frame count {n}; "
            f"got first {ends[0]}, last {ends[-1]}.")
    return frames, ends


def fit_to_data(config: PolicyConfig, data: Mapping[str, np.ndarray]) -> PolicyConfig:
    """``config`` with the input and output shapes of ``data`` (and a normalisation mode per key).

    Each key keeps the mode ``config`` gives it; a key ``config`` has no mode for takes the mode
    of ``observation.state``. An environment state absent from ``data`` is dropped.

    Example:
      >>> from itps_jax.train import act_config
      >>> data = {"observation.state": np.zeros((4, 3)), "action": np.zeros((4, 1)),
      ...         "episode_ends": np.array([4])}
      >>> fit_to_data(act_config(chunk_size=2), data).input_shapes
      {'observation.state': (3,)}
    """
    frames, _ = check_demos(data)
    dims = {k: (int(v.shape[1]),) for k, v in frames.items()}
    inputs = {k: d for k, d in dims.items() if k != ACTION_KEY}
    default = config.input_normalization_modes.get(STATE_KEY, "min_max")
    modes = {k: config.input_normalization_modes.get(k, default) for k in inputs}
    return dataclasses.replace(config, input_shapes=inputs, output_shapes={ACTION_KEY: dims[ACTION_KEY]},
                               input_normalization_modes=modes)


def window_lengths(config: PolicyConfig) -> tuple[int, int]:
    """``(n_obs, n_action)``: both windows start at the same frame (for DP that is ``t-1``)."""
    if isinstance(config, DiffusionConfig):
        return config.n_obs_steps, config.horizon
    return 1, config.chunk_size


def window_starts(episode_ends: np.ndarray, length: int) -> np.ndarray:
    """Every start index ``s`` whose window ``s .. s+length-1`` lies inside one episode.

    Example:
      >>> window_starts(np.array([5, 7]), 3).tolist()
      [0, 1, 2]
    """
    begins = np.concatenate([[0], episode_ends[:-1]])
    parts = [np.arange(b, e - length + 1) for b, e in zip(begins, episode_ends) if e - b >= length]
    return np.concatenate(parts).astype(np.int32) if parts else np.zeros((0,), np.int32)


def sample_weights(data: Mapping[str, np.ndarray]) -> np.ndarray | None:
    """The dataset's ``sample_weight`` as an ``(N,)`` int64 array, or None when it has none.

    Raises:
      ValueError: a weight array that is not ``(N,)`` non-negative integers, or all zero.
    """
    if SAMPLE_WEIGHT not in data:
        return None
    w = np.asarray(data[SAMPLE_WEIGHT])
    n = len(np.asarray(data[STATE_KEY]))
    if w.shape != (n,) or not np.issubdtype(w.dtype, np.integer):
        raise ValueError(f"{SAMPLE_WEIGHT} must be (N={n},) integers, got {w.dtype} {w.shape}.")
    if np.any(w < 0) or not np.any(w > 0):
        raise ValueError(f"{SAMPLE_WEIGHT} must be non-negative with at least one positive weight.")
    return w.astype(np.int64)


def weighted_starts(starts: np.ndarray, weights: np.ndarray | None) -> np.ndarray:
    """``starts`` with each start repeated ``weights[start]`` times (unchanged for None).

    A uniform draw over the result (:func:`gather_windows`) then picks each window with
    probability proportional to its weight, exactly.

    Raises:
      ValueError: every valid start has weight 0.

    Example:
      >>> weighted_starts(np.array([0, 1, 2]), np.array([1, 0, 3, 5])).tolist()
      [0, 2, 2, 2]
    """
    if weights is None:
        return starts
    out = np.repeat(starts, weights[starts]).astype(np.int32)
    if out.size == 0:
        raise ValueError(f"every window start has {SAMPLE_WEIGHT} 0; nothing to train on.")
    return out


def gather_windows(frames, starts: jax.Array, key: jax.Array, batch: int, length: int):
    """Draws ``batch`` valid starts uniformly (with replacement) and gathers their windows.

    Runs on the device inside the compiled step, so no batch ever crosses the host.

    Args:
      frames: an ``(N, d)`` array, or a pytree of them (e.g. the dataset's named arrays); every
        leaf is windowed at the same starts.
      starts: valid window starts (:func:`window_starts`).
      key: picks the starts.
      batch, length: the number of windows and their length.

    Returns:
      ``frames``' structure with ``(batch, length, d)`` leaves.
    """
    pick = jax.random.randint(key, (batch,), 0, starts.shape[0])
    idx = starts[pick][:, None] + jnp.arange(length)[None, :]
    return jax.tree_util.tree_map(lambda x: x[idx], frames)


def compute_stats(data: Mapping[str, np.ndarray], config: PolicyConfig) -> dict[str, dict[str, np.ndarray]]:
    """Normalisation statistics of each of the config's keys, from that key's array, in its mode.

    ``std`` is the population standard deviation, as LeRobot's dataset statistics. Computed in
    float64, stored in float32.
    """
    modes = {**config.input_normalization_modes, **config.output_normalization_modes}
    stats = {}
    for key in config.input_keys + (ACTION_KEY,):
        if key not in data:
            raise KeyError(f"The policy takes {key!r} but the data hold {sorted(data)}.")
        x = np.asarray(data[key], np.float64)
        if modes[key] == "min_max":
            entry = {"min": x.min(0), "max": x.max(0)}
        else:
            entry = {"mean": x.mean(0), "std": x.std(0)}
        stats[key] = {k: v.astype(np.float32) for k, v in entry.items()}
    return stats


def data_hash(frames: Mapping[str, np.ndarray], ends: np.ndarray, weights: np.ndarray | None = None) -> str:
    """SHA-256 over the named float32 frames, the episode ends and any sample weights (a resume
    checks it)."""
    h = hashlib.sha256()
    for key in sorted(frames):
        h.update(key.encode())
        h.update(np.ascontiguousarray(frames[key], np.float32).tobytes())
    h.update(np.ascontiguousarray(ends, np.int64).tobytes())
    if weights is not None:
        h.update(SAMPLE_WEIGHT.encode())
        h.update(np.ascontiguousarray(weights, np.int64).tobytes())
    return h.hexdigest()
