"""LeRobot ``pretrained_model`` folders, in the layouts of LeRobot 0.4 and of the ITPS fork.

``"lerobot"`` (LeRobot 0.4, what :func:`save_pretrained` writes by default): ``config.json``
with ``type``, ``input_features`` and ``normalization_mapping``; ``model.safetensors`` with the
network only; and the normalisation statistics in the processor pipelines
``policy_preprocessor.json`` / ``policy_postprocessor.json``, whose normaliser steps name their
``.safetensors`` state files. ``"fork"`` (the LeRobot fork the published ITPS code ships, and the
shipped maze weights): ``config.json`` with ``input_shapes``; ``model.safetensors`` holding the
network and the buffers ``normalize_inputs.buffer_<key>.<stat>`` and
``unnormalize_outputs.buffer_action.<stat>`` (dots in keys written as underscores).

Every file is checked before it is trusted: that it is a regular file (a named pipe would block
the load for ever), safetensors headers (length, dtypes, shapes, offsets) before the tensors are
read, weights for finiteness in float32 (what the network computes with), processor steps against
the config, statistics for shape and finiteness. What cannot be reproduced faithfully is refused
with the key named. Nothing here unpickles. A save is all or nothing: the new folder is written
whole beside the old one and swapped in.
"""

from __future__ import annotations

import dataclasses
import json
import os
import secrets
import shutil
import stat
import struct
from pathlib import Path
from typing import Union

import jax
import jax.numpy as jnp
import numpy as np
from safetensors.numpy import load as st_load
from safetensors.numpy import save as st_save

from itps_jax.policies import act_model, unet
from itps_jax.policies.act import ACTPolicy
from itps_jax.policies.configs import (
    ACTION_KEY, LAYOUTS, ACTConfig, DiffusionConfig, config_from_dict, config_to_dict, detect_layout,
)
from itps_jax.policies.diffusion import DiffusionPolicy
from itps_jax.policies.normalize import STAT_NAMES

__all__ = ["load_pretrained", "save_pretrained", "shipped_policies", "atomic_write_bytes", "read_safetensors"]

Policy = Union[DiffusionPolicy, ACTPolicy]
CONFIG_NAME = "config.json"
WEIGHTS_NAME = "model.safetensors"
PREPROCESSOR_NAME = "policy_preprocessor.json"
POSTPROCESSOR_NAME = "policy_postprocessor.json"
PRE_STATE_NAME = "policy_preprocessor_step_3_normalizer_processor.safetensors"
POST_STATE_NAME = "policy_postprocessor_step_0_unnormalizer_processor.safetensors"
# Fields of ours that LeRobot's config parser would refuse, kept beside config.json; its presence
# also says the folder was written by itps_jax.
OWN_NAME = "itps_jax.json"
_WEIGHTS_DIR = Path(__file__).parent / "weights"
_PREFIX = {DiffusionConfig: "diffusion.unet.", ACTConfig: "model."}
# ACT's latent at inference when nothing says otherwise: what each layout's authors do. The ITPS
# fork samples it (the diverse batch that steering ranks and guides); LeRobot's select_action
# takes zeros (one deterministic chunk).
_LATENT_DEFAULT = {"fork": "normal", "lerobot": "zeros"}

# Safetensors limits: LeRobot's and ITPS's headers are a few kB; 4 GiB exceeds LeRobot's
# largest state-only diffusion policy (~1 GB in float32).
_MAX_HEADER = 16 << 20
_MAX_FILE = 4 << 30
_DTYPES = {"F16": 2, "BF16": 2, "F32": 4, "F64": 8}
# Processor steps with no effect on a state-only policy's numbers (LeRobot 0.4's registry names).
_INERT_STEPS = ("rename_observations_processor", "to_batch_processor", "device_processor")
_EPS = 1e-8


def shipped_policies() -> list[str]:
    """Names accepted by :func:`load_pretrained` for the weights installed with the package."""
    if not _WEIGHTS_DIR.is_dir():
        return []
    return sorted(p.name for p in _WEIGHTS_DIR.iterdir() if (p / CONFIG_NAME).is_file())


def _is_path(path_or_name) -> bool:
    """A ``PathLike``, or a string with a separator or a leading ``.``/``~``, is a path."""
    if isinstance(path_or_name, os.PathLike):
        return True
    if not isinstance(path_or_name, str):
        raise TypeError(f"Expected a path or a shipped policy name, got {type(path_or_name).__name__}.")
    seps = {os.sep, "/"} | ({os.altsep} if os.altsep else set())
    return any(s in path_or_name for s in seps) or path_or_name.startswith((".", "~"))


def _resolve(path_or_name) -> Path:
    # A bare name is only ever a shipped policy, so a folder in the working directory cannot
    # shadow one, and a name is never joined to the weights folder (no "../" escapes). A bare
    # name that is also a folder here is refused: preferring either would hand the wrong weights
    # to whoever meant the other.
    if not _is_path(path_or_name):
        if path_or_name in shipped_policies():
            shipped, local = _WEIGHTS_DIR / path_or_name, Path(path_or_name)
            if local.is_dir() and not os.path.samefile(local, shipped):
                raise ValueError(
                    f"{path_or_name!r} is ambiguous: a shipped policy's name and a folder here "
                    f"({local.resolve()}). Pass './{path_or_name}' for the folder or "
                    f"Path({str(shipped)!r}) for the shipped policy."
                )
            return shipped
        raise FileNotFoundError(
            f"No shipped policy named {path_or_name!r} (shipped: {shipped_policies() or 'none'}). "
            f"For a folder, pass a path: Path({path_or_name!r}) or './{path_or_name}'."
        )
    p = Path(path_or_name).expanduser()
    if p.is_dir():
        return p
    if p.exists():
        raise NotADirectoryError(f"{p} is a file; pass the pretrained_model folder holding {CONFIG_NAME} and {WEIGHTS_NAME}.")
    raise FileNotFoundError(f"No pretrained_model folder at {str(p)!r} (and no shipped policy: this is a path).")


def _kind(mode: int) -> str:
    for test, kind in ((stat.S_ISFIFO, "a named pipe (FIFO)"), (stat.S_ISDIR, "a folder"),
                       (stat.S_ISCHR, "a character device"), (stat.S_ISBLK, "a block device"),
                       (stat.S_ISSOCK, "a socket")):
        if test(mode):
            return kind
    return f"of file type {stat.S_IFMT(mode):#o}"


def _check_regular(path: Path, mode: int) -> None:
    if not stat.S_ISREG(mode):
        raise ValueError(f"{path} is not a regular file but {_kind(mode)}; a checkpoint's files must be regular files.")


def _is_regular_file(path: Path) -> bool:
    """False if ``path`` does not exist, True if it is a regular file (or a link to one).

    Raises:
      ValueError: ``path`` exists and is something else (a FIFO, a device, a folder).
    """
    try:
        mode = path.stat().st_mode
    except FileNotFoundError:
        return False
    _check_regular(path, mode)
    return True


def _open_regular(path: Path):
    """Opens ``path`` for binary reading, refused unless it is a regular file.

    A named pipe would block the open or the read for ever and a device can stream without end.
    The type is checked before the open (so no device is opened) and again on the open file (so
    nothing swapped in between is read); ``O_NONBLOCK`` keeps the open itself from waiting.
    """
    _check_regular(path, os.stat(path).st_mode)
    nonblock = getattr(os, "O_NONBLOCK", 0)
    fd = os.open(path, os.O_RDONLY | nonblock | getattr(os, "O_BINARY", 0))
    try:
        _check_regular(path, os.fstat(fd).st_mode)
        if nonblock:
            os.set_blocking(fd, True)
        return os.fdopen(fd, "rb")
    except BaseException:
        os.close(fd)
        raise


def read_safetensors(path: Path, max_values: int | None = None) -> dict[str, np.ndarray]:
    """Reads a safetensors file after checking its header against the file and the network.

    That it is a regular file, the header's length, every tensor's dtype, shape and byte range,
    the file size and, with ``max_values``, the total number of values are checked first; only
    then is the file read. Every tensor must then be finite in float32, the dtype itps_jax
    computes with (a float64 1e300 is finite as stored and inf once cast). (Each tensor's shape
    is checked against the network by the parameter converters.) The tensors keep their stored
    dtype.

    Args:
      path: the file.
      max_values: optional bound on the number of values all tensors hold together.

    Raises:
      ValueError: naming the file and the first problem (and the tensors at fault).
    """
    path = Path(path)
    with _open_regular(path) as f:
        size = os.fstat(f.fileno()).st_size
        if size > _MAX_FILE:
            raise ValueError(f"{path} is {size} bytes, over the {_MAX_FILE}-byte limit for a policy's weights.")
        tensors = _read_checked_safetensors(f, path, size, max_values)
    stored = [k for k, v in tensors.items() if not np.all(np.isfinite(v))]
    if stored:  # a NaN/inf weight would only show later, as diverged plans
        more = " ..." if len(stored) > 5 else ""
        raise ValueError(f"{path}: tensors {stored[:5]}{more} hold non-finite values (NaN or inf).")
    with np.errstate(over="ignore"):
        cast = [k for k, v in tensors.items() if not np.all(np.isfinite(v.astype(np.float32)))]
    if cast:
        raise ValueError(
            f"{path}: tensors {cast[:5]}{' ...' if len(cast) > 5 else ''} hold values beyond float32's range "
            f"(|x| > {float(np.finfo(np.float32).max):.3g}): inf once cast to float32, the dtype itps_jax "
            "computes with."
        )
    return tensors


def _read_checked_safetensors(f, path: Path, size: int, max_values: int | None) -> dict[str, np.ndarray]:
    """The tensors of the open file ``f`` of ``size`` bytes, its header checked before the data is read."""
    head = f.read(8)
    if len(head) < 8:
        raise ValueError(f"{path} is not a readable safetensors file (truncated or corrupt?): {size} bytes.")
    (n,) = struct.unpack("<Q", head)
    if n > min(_MAX_HEADER, size - 8):
        raise ValueError(
            f"{path} is not a readable safetensors file (truncated or corrupt?): header length {n} "
            f"exceeds {'the file' if n > size - 8 else f'the {_MAX_HEADER}-byte limit'}."
        )
    try:
        header = json.loads(f.read(n))
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ValueError(f"{path} is not a readable safetensors file (truncated or corrupt?): header: {e}") from None
    if not isinstance(header, dict):
        raise ValueError(f"{path}: safetensors header is not a JSON object.")
    end = values = 0
    for key, entry in header.items():
        if key == "__metadata__":
            continue
        if not isinstance(entry, dict) or set(entry) != {"dtype", "shape", "data_offsets"}:
            raise ValueError(f"{path}: malformed safetensors entry {key!r}.")
        if entry["dtype"] not in _DTYPES:
            raise ValueError(f"{path}: tensor {key!r} has dtype {entry['dtype']!r}; expected one of {sorted(_DTYPES)}.")
        shape, offsets = entry["shape"], entry["data_offsets"]
        if not (isinstance(shape, list) and all(isinstance(d, int) and d >= 0 for d in shape)):
            raise ValueError(f"{path}: tensor {key!r} has a malformed shape {shape!r}.")
        if not (isinstance(offsets, list) and len(offsets) == 2 and all(isinstance(o, int) for o in offsets)):
            raise ValueError(f"{path}: tensor {key!r} has malformed data_offsets {offsets!r}.")
        nbytes = int(np.prod(shape, dtype=np.int64)) * _DTYPES[entry["dtype"]] if shape else _DTYPES[entry["dtype"]]
        if offsets[1] - offsets[0] != nbytes or offsets[0] < 0:
            raise ValueError(f"{path}: tensor {key!r} claims {offsets[1] - offsets[0]} bytes for shape {shape}.")
        end = max(end, offsets[1])
        values += nbytes // _DTYPES[entry["dtype"]]
    if max_values is not None and values > max_values:
        raise ValueError(f"{path}: the header describes {values} values; the network in config.json has {max_values} at most.")
    if 8 + n + end != size:
        raise ValueError(
            f"{path} is not a readable safetensors file (truncated or corrupt?): the header describes "
            f"{8 + n + end} bytes, the file has {size}."
        )
    # Through the descriptor the header came from: a file renamed over it after the checks is not read.
    f.seek(0)
    data = f.read(size + 1)
    if len(data) != size:
        raise ValueError(f"{path} changed while it was read ({size} bytes, then {len(data)}).")
    try:
        return st_load(data)
    except Exception as e:  # safetensors raises its own error type for corrupt data
        raise ValueError(f"{path} is not a readable safetensors file (truncated or corrupt?): {e}") from None


def _check_stat(name: str, value, dim: int, where: str) -> jax.Array:
    value = np.asarray(value, np.float32)
    if value.shape != (dim,):
        raise ValueError(f"Normalisation statistic {name} in {where} has shape {value.shape}, expected ({dim},).")
    if not np.all(np.isfinite(value)):
        raise ValueError(
            f"Normalisation statistic {name} in {where} holds non-finite values (LeRobot writes inf when a "
            "policy was saved without dataset statistics)."
        )
    return jnp.asarray(value)


def _modes(config) -> dict[str, str]:
    return {**config.input_normalization_modes, **config.output_normalization_modes}


def _dims(config) -> dict[str, int]:
    return {k: int(s[0]) for k, s in {**config.input_shapes, **config.output_shapes}.items()}


def _buffer_key(group: str, key: str, stat: str) -> str:
    return f"{group}.buffer_{key.replace('.', '_')}.{stat}"


def _read_fork_stats(state: dict, config, w_path: Path) -> dict:
    stats, missing = {}, []
    modes, dims = _modes(config), _dims(config)
    groups = [("normalize_inputs", k) for k in config.input_keys] + [("unnormalize_outputs", ACTION_KEY)]
    for group, key in groups:
        entry = {}
        for stat in STAT_NAMES[modes[key]]:
            name = _buffer_key(group, key, stat)
            if name not in state:
                missing.append(name)
                continue
            entry[stat] = _check_stat(name, state[name], dims[key], w_path.name)
        stats[key] = entry
    if missing:
        raise ValueError(f"{WEIGHTS_NAME} lacks normalisation buffers: {', '.join(missing)}.")
    return stats


def _read_json(path: Path):
    with _open_regular(path) as f:
        data = f.read()
    try:
        return json.loads(data.decode())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ValueError(f"{path} is not valid JSON: {e}") from None


def _pipeline_step(folder: Path, pipeline: str, registry_name: str, config) -> tuple[dict, dict]:
    """The (un)normaliser step of a processor pipeline: its config and its statistics."""
    path = folder / pipeline
    if not _is_regular_file(path):
        raise FileNotFoundError(
            f"{folder} has a LeRobot 0.4 config.json but no {pipeline}, which holds the normalisation "
            "statistics in that layout."
        )
    raw = _read_json(path)
    steps = raw.get("steps") if isinstance(raw, dict) else None
    if not isinstance(steps, list):
        raise ValueError(f"{path}: expected an object with a 'steps' list.")
    found = None
    for i, step in enumerate(steps):
        name = step.get("registry_name") if isinstance(step, dict) else None
        if name == registry_name and found is None:
            found = step
        elif name == "rename_observations_processor" and step.get("config", {}).get("rename_map"):
            raise ValueError(f"{path}: steps[{i}] renames observations ({step['config']['rename_map']}); not implemented.")
        elif name == "device_processor" and step.get("config", {}).get("float_dtype") not in (None, "float32"):
            raise ValueError(f"{path}: steps[{i}] casts to {step['config']['float_dtype']}; itps_jax computes in float32.")
        elif name not in _INERT_STEPS:
            raise ValueError(
                f"{path}: steps[{i}] is {name or step.get('class')!r}, a processor itps_jax does not implement "
                f"(it reads {registry_name!r} and the inert {', '.join(_INERT_STEPS)})."
            )
    if found is None:
        raise ValueError(f"{path} has no {registry_name!r} step.")
    cfg = found.get("config", {})
    unknown = sorted(set(cfg) - {"eps", "features", "norm_map", "normalize_observation_keys"})
    if unknown:
        raise ValueError(f"{path}: {registry_name} config has keys {unknown} that itps_jax does not implement.")
    if cfg.get("eps", _EPS) != _EPS:
        raise ValueError(f"{path}: {registry_name} eps={cfg['eps']!r}; itps_jax implements LeRobot's default {_EPS}.")
    if cfg.get("normalize_observation_keys") is not None:
        raise ValueError(f"{path}: {registry_name} normalize_observation_keys is not implemented.")
    want = config_to_dict(config, "lerobot")
    feats = {**want["input_features"], **want["output_features"]}
    # The preprocessor (un)normalises inputs and actions, the postprocessor actions; a feature it
    # does not list passes through it unchanged, so the set must be exactly that.
    need = set(feats) if registry_name == "normalizer_processor" else set(want["output_features"])
    if set(cfg.get("features", {})) != need:
        raise ValueError(
            f"{path}: {registry_name} lists features {sorted(cfg.get('features', {}))}; {CONFIG_NAME} needs {sorted(need)}."
        )
    for key, ft in cfg.get("features", {}).items():
        if key not in feats or feats[key] != {"type": ft.get("type"), "shape": list(ft.get("shape", []))}:
            raise ValueError(f"{path}: {registry_name} feature {key!r} = {ft!r} disagrees with {CONFIG_NAME} ({feats.get(key)!r}).")
    types = {ft["type"] for ft in cfg.get("features", {}).values()}
    norm_map = cfg.get("norm_map", {})
    mapping = want["normalization_mapping"]
    for t in types:
        if norm_map.get(t, "IDENTITY") != mapping.get(t, "IDENTITY"):
            raise ValueError(
                f"{path}: {registry_name} norm_map[{t!r}] = {norm_map.get(t)!r} disagrees with "
                f"{CONFIG_NAME}'s normalization_mapping ({mapping.get(t)!r})."
            )
    state_file = found.get("state_file")
    if state_file is None:
        return cfg, {}
    if not isinstance(state_file, str) or Path(state_file).name != state_file or state_file.startswith("."):
        raise ValueError(f"{path}: state_file {state_file!r} must be a file name in the same folder.")
    if not _is_regular_file(folder / state_file):
        raise FileNotFoundError(f"{path}: state_file {state_file!r} is not in {folder}.")
    flat = read_safetensors(folder / state_file)
    stats: dict = {}
    for flat_key, value in flat.items():
        key, _, stat = flat_key.rpartition(".")
        stats.setdefault(key, {})[stat] = value
    return cfg, {"file": state_file, "stats": stats}


def _read_lerobot_stats(folder: Path, config) -> dict:
    modes, dims = _modes(config), _dims(config)
    _, pre = _pipeline_step(folder, PREPROCESSOR_NAME, "normalizer_processor", config)
    _, post = _pipeline_step(folder, POSTPROCESSOR_NAME, "unnormalizer_processor", config)
    # Observations are normalised by the preprocessor; actions leave through the postprocessor.
    sources = {k: pre for k in config.input_keys} | {ACTION_KEY: post}
    stats = {}
    for key, src in sources.items():
        have = src.get("stats", {}).get(key, {})
        need = STAT_NAMES[modes[key]]
        missing = [f"{key}.{s}" for s in need if s not in have]
        if missing:
            # LeRobot passes a feature through unchanged when its statistics are absent; a policy
            # trained with them would then act wrongly without a word, so this refuses instead.
            raise ValueError(
                f"{folder}: {modes[key]} normalisation of {key!r} needs {', '.join(missing)}, absent from "
                f"{src.get('file', 'the processor (no state_file)')}."
            )
        stats[key] = {s: _check_stat(f"{key}.{s}", have[s], dims[key], src["file"]) for s in need}
    return stats


def _network_size(policy: Policy) -> int:
    """Number of values in the network's state dict, from abstract shapes (nothing allocated)."""
    c = policy.config
    if isinstance(policy, DiffusionPolicy):
        module = policy.unet
        args = (jax.ShapeDtypeStruct((1, c.horizon, c.action_dim), jnp.float32),
                jax.ShapeDtypeStruct((1,), jnp.int32), jax.ShapeDtypeStruct((1, c.global_cond_dim), jnp.float32))
        abstract = jax.eval_shape(module.init, jax.random.PRNGKey(0), *args)
        return sum(int(np.prod(leaf.shape)) for leaf in jax.tree_util.tree_leaves(abstract))
    return sum(int(np.prod(s)) for s in act_model.state_dict_shapes(policy.model).values())


def load_pretrained(path_or_name, *, latent_sampling: str | None = None) -> Policy:
    """Loads a diffusion policy or ACT from a ``pretrained_model`` folder or a shipped name.

    Both layouts are read (module docstring): LeRobot 0.4's and the ITPS fork's, told apart by
    ``config.json``.

    Args:
      path_or_name: a shipped policy's name such as ``"maze2d_dp"`` (a bare string is only
        ever that), or a folder given as a path: a ``pathlib.Path``, or a string that contains
        a separator or starts with ``.`` or ``~`` (``"./maze2d_dp"``). A bare name that is also
        a folder in the working directory is refused as ambiguous: pass ``"./maze2d_dp"`` for
        the folder, or the shipped folder's full path.
      latent_sampling: ACT only: ``"normal"`` or ``"zeros"`` for the latent at inference.
        None takes the folder's: what ``itps_jax.json`` records, else the layout's authors'
        choice (``"normal"`` for the ITPS fork, which samples a diverse batch; ``"zeros"`` for
        LeRobot 0.4, whose ``select_action`` uses zeros).

    Returns:
      A :class:`DiffusionPolicy` or :class:`ACTPolicy`.

    Raises:
      FileNotFoundError, ValueError: naming the file, key or field that is wrong (a file that
        is not a regular file, such as a named pipe, is a ValueError).

    Example:
      >>> policy = load_pretrained("maze2d_dp")  # doctest: +SKIP
    """
    folder = _resolve(path_or_name)
    cfg_path, w_path = folder / CONFIG_NAME, folder / WEIGHTS_NAME
    for f in (cfg_path, w_path):
        if not _is_regular_file(f):
            raise FileNotFoundError(f"{folder} has no {f.name}.")
    raw = _read_json(cfg_path)
    try:
        layout = detect_layout(raw) if isinstance(raw, dict) else "fork"
        config = config_from_dict(raw, layout)
        own = _read_json(folder / OWN_NAME) if layout == "lerobot" and _is_regular_file(folder / OWN_NAME) else None
        if own is not None and (not isinstance(own, dict) or set(own) - {"written_by", "latent_sampling"}):
            raise ValueError(f"{OWN_NAME} may hold only 'written_by' and 'latent_sampling', got {own!r}.")
        own = own or {}
        if isinstance(config, ACTConfig):
            choice = latent_sampling or own.get("latent_sampling") or (
                config.latent_sampling if layout == "fork" else _LATENT_DEFAULT[layout])
            config = dataclasses.replace(config, latent_sampling=choice)
        elif latent_sampling is not None:
            raise ValueError("latent_sampling applies to ACT only; this is a diffusion policy.")
    except ValueError as e:
        raise ValueError(f"{cfg_path}: {e}") from None
    cls = DiffusionPolicy if isinstance(config, DiffusionConfig) else ACTPolicy
    shell = cls(params=None, stats={}, config=config)
    # Statistics buffers (fork layout) add a few vectors to the network's own values.
    state = read_safetensors(w_path, max_values=_network_size(shell) + 64 * 4096)
    stats = _read_fork_stats(state, config, w_path) if layout == "fork" else _read_lerobot_stats(folder, config)
    module, mod = (shell.unet, unet) if cls is DiffusionPolicy else (shell.model, act_model)
    prefix = _PREFIX[type(config)]
    if layout == "lerobot":
        stray = sorted(k for k in state if not k.startswith(prefix))
        if stray:
            raise ValueError(f"{w_path} holds keys outside {prefix!r} that itps_jax does not implement: {stray[:5]}.")
    try:
        params = mod.params_from_state_dict(state, module, prefix=prefix)
    except ValueError as e:
        raise ValueError(f"{w_path} does not match {cfg_path.name}: {e}") from None
    return cls(params=_to_jax(params), stats=stats, config=config)


def _to_jax(tree):
    return jax.tree_util.tree_map(lambda x: jnp.asarray(x, jnp.float32), tree)


def network_state_dict(policy: Policy, dtype=np.float32) -> dict[str, np.ndarray]:
    """The network's LeRobot state dict (what LeRobot 0.4's ``model.safetensors`` holds)."""
    mod = unet if isinstance(policy, DiffusionPolicy) else act_model
    module = policy.unet if isinstance(policy, DiffusionPolicy) else policy.model
    return {k: np.asarray(v, dtype) for k, v in
            mod.params_to_state_dict(policy.params, module, prefix=_PREFIX[type(policy.config)]).items()}


def policy_state_dict(policy: Policy, dtype=np.float32) -> dict[str, np.ndarray]:
    """The policy's full fork-layout state dict (network and normalisation buffers)."""
    config = policy.config
    state = network_state_dict(policy, dtype)
    for key in config.input_keys:
        for stat, v in policy.stats[key].items():
            state[_buffer_key("normalize_inputs", key, stat)] = np.asarray(v, np.float32)
    for group in ("normalize_targets", "unnormalize_outputs"):
        for stat, v in policy.stats[ACTION_KEY].items():
            state[_buffer_key(group, ACTION_KEY, stat)] = np.asarray(v, np.float32)
    return state


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Writes a file so readers see the old or the new content, never a torn one.

    The file gets the permissions of an ordinary new file (0644 under the usual umask of 022).
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.parent / f".{path.name}.{secrets.token_hex(6)}.tmp"
    # os.open with mode 0o666 lets the umask decide, as open() does; mkstemp would force 0600.
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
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


def _json_bytes(obj) -> bytes:
    return (json.dumps(obj, indent=2, sort_keys=True) + "\n").encode()


def _processor_files(policy: Policy) -> dict[str, bytes]:
    """LeRobot 0.4's two processor pipelines and their statistics files for ``policy``."""
    c = policy.config
    lr = config_to_dict(c, "lerobot")
    step_cfg = lambda feats: {"eps": _EPS, "features": feats, "norm_map": lr["normalization_mapping"]}  # noqa: E731
    flat = lambda keys: {f"{k}.{s}": np.asarray(v, np.float32)  # noqa: E731
                         for k in keys for s, v in policy.stats[k].items()}
    pre_state, post_state = flat((*c.input_keys, ACTION_KEY)), flat((ACTION_KEY,))
    pre_file, post_file = PRE_STATE_NAME, POST_STATE_NAME
    normalizer = {"registry_name": "normalizer_processor",
                  "config": step_cfg({**lr["input_features"], **lr["output_features"]})}
    unnormalizer = {"registry_name": "unnormalizer_processor", "config": step_cfg(lr["output_features"])}
    if pre_state:
        normalizer["state_file"] = pre_file
    if post_state:
        unnormalizer["state_file"] = post_file
    pre = {"name": "policy_preprocessor", "steps": [
        {"registry_name": "rename_observations_processor", "config": {"rename_map": {}}},
        {"registry_name": "to_batch_processor", "config": {}},
        {"registry_name": "device_processor", "config": {"device": "cpu", "float_dtype": None}},
        normalizer]}
    post = {"name": "policy_postprocessor", "steps": [
        unnormalizer, {"registry_name": "device_processor", "config": {"device": "cpu", "float_dtype": None}}]}
    files = {PREPROCESSOR_NAME: _json_bytes(pre), POSTPROCESSOR_NAME: _json_bytes(post)}
    if pre_state:
        files[pre_file] = st_save(pre_state)
    if post_state:
        files[post_file] = st_save(post_state)
    return files


# Every name a save writes, in either layout: what replacing a folder replaces. Other files in
# it are carried over to the new one.
_SAVED_NAMES = frozenset({CONFIG_NAME, WEIGHTS_NAME, OWN_NAME, PREPROCESSOR_NAME, POSTPROCESSOR_NAME,
                          PRE_STATE_NAME, POST_STATE_NAME})


def _fsync_dir(path: Path) -> None:
    if os.name != "posix":  # folders cannot be opened for fsync elsewhere
        return
    fd = os.open(path, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _carried(dest: Path) -> list[os.DirEntry]:
    """The entries of an existing ``dest`` that a save does not write, to keep in the new folder.

    Raises:
      ValueError: one of them is a folder or a special file, which the swap would have to copy.
    """
    keep = []
    with os.scandir(dest) as entries:
        for e in entries:
            if e.name in _SAVED_NAMES or (e.name.startswith(".") and e.name.endswith(".tmp") and e.is_file()):
                continue  # the new checkpoint's, or what a killed atomic_write_bytes left
            if not (e.is_symlink() or e.is_file(follow_symlinks=False)):
                raise ValueError(
                    f"{dest} holds {e.name!r}, which is not a regular file; save_pretrained replaces the whole "
                    "folder and would have to copy it. Move it out or save to another folder."
                )
            keep.append(e)
    return keep


def _write_folder(dest: Path, files: dict[str, bytes]) -> None:
    """Makes ``dest`` a folder holding ``files``, all or nothing.

    The new folder is written whole beside ``dest`` (each file by :func:`atomic_write_bytes`,
    fsynced, then the folder), then swapped in: the old folder renamed aside, the new one renamed
    in, the old one deleted. A reader sees the old checkpoint or the new one (or, between the two
    renames, no folder), never a mix of both; an error on the way leaves ``dest`` as it was. Other
    files of the old folder are carried over (hard links, or copies where links fail).
    """
    dest = dest.resolve()  # the real folder: a link to it is swapped where it points
    cwd = Path.cwd().resolve()
    if dest == Path(dest.anchor) or dest == cwd or dest in cwd.parents:
        raise ValueError(
            f"save_pretrained replaces the folder it writes; {dest} is the root or holds the working directory.")
    old_mode = None
    if dest.exists():
        if not dest.is_dir():
            raise NotADirectoryError(f"{dest} exists and is not a folder.")
        if not os.access(dest, os.W_OK | os.X_OK):
            raise PermissionError(
                f"{dest} is not writable; save_pretrained does not replace a folder it could not write into.")
        old_mode = stat.S_IMODE(dest.stat().st_mode)
        carried = _carried(dest)
    else:
        carried = []
    dest.parent.mkdir(parents=True, exist_ok=True)
    token = secrets.token_hex(6)
    tmp, aside = dest.parent / f".{dest.name}.{token}.tmp", dest.parent / f".{dest.name}.{token}.old"
    tmp.mkdir()
    try:
        for name, data in files.items():
            atomic_write_bytes(tmp / name, data)
        for e in carried:
            if e.is_symlink():
                os.symlink(os.readlink(e.path), tmp / e.name)
                continue
            try:
                os.link(e.path, tmp / e.name)
            except OSError:
                shutil.copy2(e.path, tmp / e.name)
        if old_mode is not None:
            os.chmod(tmp, old_mode)  # after the writes, so a read-only folder stays writable until then
        _fsync_dir(tmp)
        try:
            os.rename(dest, aside)
        except FileNotFoundError:
            aside = None
        try:
            os.rename(tmp, dest)
        except BaseException:
            if aside is not None:
                os.rename(aside, dest)
            raise
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    _fsync_dir(dest.parent)
    if aside is not None:
        shutil.rmtree(aside)


def save_pretrained(policy: Policy, path, dtype=np.float32, *, layout: str = "lerobot") -> Path:
    """Writes a ``pretrained_model`` folder that LeRobot reads back.

    The save is all or nothing: the new folder is written whole beside ``path`` and swapped in,
    so an error or a full disk part way leaves ``path`` as it was, and readers never see a mix
    of the old and the new checkpoint. Files in ``path`` that a save does not write are kept;
    checkpoint files of an earlier save (in the other layout) are not.

    Args:
      policy: the policy to save.
      path: the folder to write (created if needed, replaced if it exists). A bare string
        that is a shipped policy's name (``"maze2d_dp"``) is refused, since
        :func:`load_pretrained` reads that string as the shipped policy; write
        ``"./maze2d_dp"`` or ``Path("maze2d_dp")``. ``~`` is expanded, as
        :func:`load_pretrained` expands it.
      dtype: storage dtype of the network weights (``np.float16`` halves the file; statistics
        stay float32). :func:`load_pretrained` reads either.
      layout: ``"lerobot"`` (LeRobot 0.4: ``config.json``, network-only ``model.safetensors``,
        the two processor pipelines with their statistics, and ``itps_jax.json`` saying who
        wrote it and, for ACT, the latent choice) or ``"fork"`` (the ITPS fork: ``config.json`` and a
        ``model.safetensors`` with normalisation buffers).

    Raises:
      ValueError: when the layout cannot express the policy (named in the message), when
        ``path`` is a bare shipped name, or when the folder holds a subfolder or special file.

    Example:
      >>> save_pretrained(policy, "out/pretrained_model")  # doctest: +SKIP
    """
    if layout not in LAYOUTS:
        raise ValueError(f"layout must be one of {LAYOUTS}, got {layout!r}.")
    if isinstance(path, str) and not _is_path(path) and path in shipped_policies():
        raise ValueError(
            f"{path!r} is a shipped policy's name: load_pretrained({path!r}) would load the shipped policy, "
            f"not this folder. Pass './{path}' or Path({path!r}) to write a folder by that name."
        )
    path = Path(path).expanduser()
    config_dict = config_to_dict(policy.config, layout)  # raises before anything is written
    if layout == "fork":
        files = {WEIGHTS_NAME: st_save(policy_state_dict(policy, dtype), metadata={"format": "pt"})}
    else:
        files = {WEIGHTS_NAME: st_save(network_state_dict(policy, dtype), metadata={"format": "pt"}),
                 **_processor_files(policy)}
        own = {"written_by": "itps_jax"}
        if isinstance(policy.config, ACTConfig):
            own["latent_sampling"] = policy.config.latent_sampling
        files[OWN_NAME] = _json_bytes(own)
    files[CONFIG_NAME] = _json_bytes(config_dict)
    _write_folder(path, files)
    return path
