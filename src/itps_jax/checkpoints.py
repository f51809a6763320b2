"""LeRobot/ITPS ``pretrained_model`` folders: ``config.json`` + ``model.safetensors``.

The safetensors file holds the policy's full PyTorch state dict: the network under
``diffusion.unet.`` (diffusion policy) or ``model.`` (ACT), and the normalisation buffers
``normalize_inputs.buffer_<key>.<stat>``, ``normalize_targets.buffer_action.<stat>`` and
``unnormalize_outputs.buffer_action.<stat>`` with dots in keys written as underscores. The
published ITPS maze weights are such folders, and :func:`save_pretrained` writes the same layout,
so files move freely between this library and LeRobot. Nothing here unpickles.
"""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path
from typing import Union

import jax
import jax.numpy as jnp
import numpy as np
from safetensors.numpy import load as st_load
from safetensors.numpy import save as st_save

from itps_jax.policies import act_model, unet
from itps_jax.policies.act import ACTPolicy
from itps_jax.policies.configs import ACTION_KEY, ACTConfig, DiffusionConfig, config_from_dict
from itps_jax.policies.diffusion import DiffusionPolicy

__all__ = ["load_pretrained", "save_pretrained", "shipped_policies", "atomic_write_bytes"]

Policy = Union[DiffusionPolicy, ACTPolicy]
CONFIG_NAME = "config.json"
WEIGHTS_NAME = "model.safetensors"
_WEIGHTS_DIR = Path(__file__).parent / "weights"
_STATS = {"min_max": ("min", "max"), "mean_std": ("mean", "std")}
_PREFIX = {DiffusionConfig: "diffusion.unet.", ACTConfig: "model."}


def shipped_policies() -> list[str]:
    """Names accepted by :func:`load_pretrained` for the weights installed with the package."""
    if not _WEIGHTS_DIR.is_dir():
        return []
    return sorted(p.name for p in _WEIGHTS_DIR.iterdir() if (p / CONFIG_NAME).is_file())


def _resolve(path_or_name) -> Path:
    p = Path(path_or_name)
    if p.is_dir():
        return p
    if isinstance(path_or_name, str) and (_WEIGHTS_DIR / path_or_name).is_dir():
        return _WEIGHTS_DIR / path_or_name
    if p.exists():
        raise NotADirectoryError(f"{p} is a file; pass the pretrained_model folder holding {CONFIG_NAME} and {WEIGHTS_NAME}.")
    raise FileNotFoundError(
        f"No pretrained_model folder at {str(p)!r} and no shipped policy of that name "
        f"(shipped: {shipped_policies() or 'none'})."
    )


def _buffer_key(group: str, key: str, stat: str) -> str:
    return f"{group}.buffer_{key.replace('.', '_')}.{stat}"


def _read_stats(state: dict, config) -> dict:
    stats, missing = {}, []
    groups = [("normalize_inputs", k, config.input_normalization_modes[k]) for k in config.input_keys]
    groups.append(("unnormalize_outputs", ACTION_KEY, config.output_normalization_modes[ACTION_KEY]))
    for group, key, mode in groups:
        entry = {}
        for stat in _STATS[mode]:
            name = _buffer_key(group, key, stat)
            if name not in state:
                missing.append(name)
                continue
            value = np.asarray(state[name], np.float32)
            dim = int((config.input_shapes | config.output_shapes)[key][0])
            if value.shape != (dim,):
                raise ValueError(f"Normalisation buffer {name} has shape {value.shape}, expected ({dim},).")
            if not np.all(np.isfinite(value)):
                raise ValueError(
                    f"Normalisation buffer {name} holds non-finite values (LeRobot writes inf when a "
                    "policy was saved without dataset statistics)."
                )
            entry[stat] = jnp.asarray(value)
        stats[key] = entry
    if missing:
        raise ValueError(f"{WEIGHTS_NAME} lacks normalisation buffers: {', '.join(missing)}.")
    return stats


def load_pretrained(path_or_name) -> Policy:
    """Loads a diffusion policy or ACT from a ``pretrained_model`` folder or a shipped name.

    Args:
      path_or_name: a folder with ``config.json`` and ``model.safetensors`` (LeRobot/ITPS
        layout), or the name of shipped weights such as ``"maze2d_dp"``.

    Returns:
      A :class:`DiffusionPolicy` or :class:`ACTPolicy`.

    Raises:
      FileNotFoundError, ValueError, TypeError: naming the file, key or field that is wrong.

    Example:
      >>> policy = load_pretrained("maze2d_dp")  # doctest: +SKIP
    """
    folder = _resolve(path_or_name)
    cfg_path, w_path = folder / CONFIG_NAME, folder / WEIGHTS_NAME
    for f in (cfg_path, w_path):
        if not f.is_file():
            raise FileNotFoundError(f"{folder} has no {f.name}.")
    try:
        raw = json.loads(cfg_path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ValueError(f"{cfg_path} is not valid JSON: {e}") from None
    try:
        config = config_from_dict(raw)
    except (TypeError, ValueError) as e:
        raise type(e)(f"{cfg_path}: {e}") from None
    try:
        state = st_load(w_path.read_bytes())
    except Exception as e:  # safetensors raises its own error type for truncated/corrupt headers
        raise ValueError(f"{w_path} is not a readable safetensors file (truncated or corrupt?): {e}") from None
    stats = _read_stats(state, config)
    prefix = _PREFIX[type(config)]
    if isinstance(config, DiffusionConfig):
        policy = DiffusionPolicy(params=None, stats=stats, config=config)
        module, mod = policy.unet, unet
    else:
        policy = ACTPolicy(params=None, stats=stats, config=config)
        module, mod = policy.model, act_model
    try:
        params = mod.params_from_state_dict(state, module, prefix=prefix)
    except ValueError as e:
        raise ValueError(f"{w_path} does not match {cfg_path.name}: {e}") from None
    params = _to_jax(params)
    return type(policy)(params=params, stats=stats, config=config)


def _to_jax(tree):
    return jax.tree_util.tree_map(lambda x: jnp.asarray(x, jnp.float32), tree)


def policy_state_dict(policy: Policy, dtype=np.float32) -> dict[str, np.ndarray]:
    """The policy's full LeRobot state dict (network and normalisation buffers)."""
    config = policy.config
    mod = unet if isinstance(policy, DiffusionPolicy) else act_model
    module = policy.unet if isinstance(policy, DiffusionPolicy) else policy.model
    state = {k: np.asarray(v, dtype) for k, v in
             mod.params_to_state_dict(policy.params, module, prefix=_PREFIX[type(config)]).items()}
    for key in config.input_keys:
        for stat, v in policy.stats[key].items():
            state[_buffer_key("normalize_inputs", key, stat)] = np.asarray(v, np.float32)
    for group in ("normalize_targets", "unnormalize_outputs"):
        for stat, v in policy.stats[ACTION_KEY].items():
            state[_buffer_key(group, ACTION_KEY, stat)] = np.asarray(v, np.float32)
    return state


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Writes a file so readers see the old or the new content, never a torn one."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def save_pretrained(policy: Policy, path, dtype=np.float32) -> Path:
    """Writes ``config.json`` and ``model.safetensors`` in the LeRobot/ITPS layout.

    Args:
      policy: the policy to save.
      path: the folder to write (created if needed).
      dtype: storage dtype of the network weights (``np.float16`` halves the file; buffers stay
        float32). :func:`load_pretrained` reads either.

    Example:
      >>> save_pretrained(policy, "out/pretrained_model")  # doctest: +SKIP
    """
    path = Path(path)
    state = policy_state_dict(policy, dtype)
    atomic_write_bytes(path / WEIGHTS_NAME, st_save(state, metadata={"format": "pt"}))
    atomic_write_bytes(path / CONFIG_NAME, (policy.config.to_json() + "\n").encode())
    return path
