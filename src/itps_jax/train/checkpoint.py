"""Files a run writes: atomic writes with normal permissions, verified checkpoints, the export.

A checkpoint is one safetensors file of named tensors plus a JSON index that names it and holds
its SHA-256; nothing is pickled. Every file goes through :func:`write_atomic`: a temp file in the
same folder, fsync, ``os.replace``, so a reader (or a resume after a kill) sees the old or the
new file, never a torn one.
"""

from __future__ import annotations

import hashlib
import json
import os
import warnings
from pathlib import Path
from typing import Any, Mapping

import jax
import jax.numpy as jnp
import numpy as np
from safetensors.numpy import load as st_load
from safetensors.numpy import save as st_save

from itps_jax.checkpoints import atomic_write_bytes, save_pretrained

__all__ = [
    "CKPT_META",
    "TEMP_SUFFIX",
    "write_atomic",
    "save_checkpoint",
    "load_checkpoint",
    "read_index",
    "export_pretrained",
]

CKPT_META = "checkpoint.json"
CKPT_FORMAT = 2  # 2: checkpoint.json holds the tensor file's sha256
#: How the temp files of :func:`write_atomic` end (``.<name>.<random>.tmp``).
TEMP_SUFFIX = ".tmp"


def write_atomic(path, data: bytes) -> Path:
    """:func:`itps_jax.checkpoints.atomic_write_bytes` (the project's one atomic writer), returning
    ``path``: a temp file ``.<name>.<random>.tmp`` in the same folder, fsynced, then renamed over
    ``path``, with the permissions ``open`` would give (0644 under a 022 umask). A killed write
    leaves the temp file for :func:`itps_jax.train.remove_temp_files`.
    """
    path = Path(path)
    atomic_write_bytes(path, data)
    return path


def _sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def _flatten(tree) -> dict[str, np.ndarray]:
    """Pytree to ``{"a/b/0/mu/…": array}``; the names come from the pytree paths."""
    flat = {}
    for path, leaf in jax.tree_util.tree_flatten_with_path(tree)[0]:
        flat[jax.tree_util.keystr(path, simple=True, separator="/")] = np.asarray(leaf)
    return flat


def _unflatten_like(template, flat: Mapping[str, np.ndarray], source: str):
    """Fills ``template``'s structure from named tensors, checking names, shapes and dtypes."""
    paths, treedef = jax.tree_util.tree_flatten_with_path(template)
    leaves, problems = [], []
    names = set()
    for path, leaf in paths:
        name = jax.tree_util.keystr(path, simple=True, separator="/")
        names.add(name)
        if name not in flat:
            problems.append(f"missing {name}")
            leaves.append(None)
            continue
        arr = flat[name]
        want = (tuple(np.shape(leaf)), np.dtype(leaf.dtype))
        if (arr.shape, arr.dtype) != want:
            problems.append(f"{name}: expected {want[0]} {want[1]}, got {arr.shape} {arr.dtype}")
        leaves.append(arr)
    problems += [f"unexpected {n}" for n in sorted(set(flat) - names)]
    if problems:
        raise ValueError(f"{source} does not match this run's training state: " + "; ".join(problems))
    return jax.tree_util.tree_unflatten(treedef, leaves)


def save_checkpoint(directory, state: dict, key: jax.Array, meta: Mapping[str, Any]) -> Path:
    """Writes a state pytree (with a scalar ``step``) and an RNG key atomically.

    Tensor names are the pytree paths (``state/opt_state/1/0/mu/<param path>``); the key is
    stored as its raw key data. Returns the tensor file's path.

    The tensors go to ``state-<step>.safetensors`` first and ``checkpoint.json`` (which names
    that file and holds its SHA-256) second, each by :func:`write_atomic`; a crash at any point
    leaves the previous checkpoint intact and readable. Older tensor files are then removed.
    """
    directory = Path(directory)
    host = jax.device_get(state)
    step = int(host["step"])
    tensors = _flatten({"state": host})
    tensors["rng/key_data"] = np.asarray(jax.random.key_data(key))
    name = f"state-{step:08d}.safetensors"
    blob = st_save(tensors, metadata={"step": str(step)})
    write_atomic(directory / name, blob)
    index = {"format": CKPT_FORMAT, "step": step, "weights": name, "sha256": {name: _sha256(blob)},
             "rng_impl": str(jax.random.key_impl(key)), "tensors": sorted(tensors), **meta}
    write_atomic(directory / CKPT_META, (json.dumps(index, indent=2, sort_keys=True) + "\n").encode())
    for old in directory.glob("state-*.safetensors"):
        if old.name != name:
            old.unlink(missing_ok=True)
    return directory / name


def read_index(directory) -> dict:
    """The ``checkpoint.json`` of a checkpoint folder, checked to be a readable index.

    Raises:
      FileNotFoundError: no checkpoint there.
      ValueError: the index is not valid JSON or not a supported format.
    """
    meta_path = Path(directory) / CKPT_META
    if not meta_path.is_file():
        raise FileNotFoundError(f"No {CKPT_META} in {directory}.")
    try:
        meta = json.loads(meta_path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ValueError(f"{meta_path} is not valid JSON: {e}") from None
    if not isinstance(meta, dict) or meta.get("format") not in (1, CKPT_FORMAT):
        raise ValueError(f"{meta_path}: unsupported checkpoint format {meta.get('format')!r}.")
    return meta


def load_checkpoint(directory, template: dict) -> tuple[dict, jax.Array, dict]:
    """Reads the latest checkpoint into ``template``'s structure, verifying its checksum.

    Args:
      directory: the ``checkpoint`` folder.
      template: the tree to fill, e.g. :func:`checkpoint_template` (structure, shapes, dtypes;
        arrays or ``jax.ShapeDtypeStruct``).

    Returns:
      ``(state as numpy arrays, base RNG key, checkpoint.json contents)``.

    Raises:
      FileNotFoundError: no checkpoint there.
      ValueError: naming the file that is corrupt (checksum mismatch, unreadable) or belongs to
        a different run structure.
    """
    directory = Path(directory)
    meta = read_index(directory)
    w_path = directory / meta["weights"]
    if not w_path.is_file():
        raise FileNotFoundError(f"{directory / CKPT_META} names {w_path.name}, which is missing.")
    blob = w_path.read_bytes()
    try:
        tensors = st_load(blob)
    except Exception as e:  # safetensors raises its own error type on a corrupt header
        raise ValueError(f"{w_path} is not a readable safetensors file: {e}") from None
    # A flipped bit in the tensor data still parses; only the checksum tells.
    if meta["format"] == 1:
        warnings.warn(f"{directory / CKPT_META} predates checksums; {w_path.name} is not verified.")
    else:
        want = meta.get("sha256", {}).get(w_path.name)
        if want is None:
            raise ValueError(f"{directory / CKPT_META} holds no sha256 for {w_path.name}.")
        got = _sha256(blob)
        if got != want:
            raise ValueError(f"{w_path} is corrupt: its sha256 is {got}, but {CKPT_META} recorded {want}.")
    key_data = tensors.pop("rng/key_data", None)
    if key_data is None:
        raise ValueError(f"{w_path} lacks rng/key_data.")
    state = {k[len("state/"):]: v for k, v in tensors.items() if k.startswith("state/")}
    extra = sorted(k for k in tensors if not k.startswith("state/"))
    if extra:
        raise ValueError(f"{w_path} holds unexpected tensors: {extra}.")
    state = _unflatten_like(template, state, str(w_path))
    if int(state["step"]) != meta["step"]:
        raise ValueError(f"{w_path} is at step {int(state['step'])} but {CKPT_META} says {meta['step']}.")
    key = jax.random.wrap_key_data(jnp.asarray(key_data), impl=meta.get("rng_impl", "threefry2x32"))
    return state, key, meta


def export_pretrained(policy, folder, dtype=np.float16) -> Path:
    """Writes ``policy`` as a LeRobot ``pretrained_model`` folder: :func:`itps_jax.save_pretrained`
    (LeRobot 0.4's layout, every file written atomically).

    Args:
      policy: the trained policy.
      folder: the ``pretrained_model`` folder (created if needed).
      dtype: storage dtype of the network weights; normalisation statistics stay float32.
    """
    return save_pretrained(policy, Path(folder), dtype)
