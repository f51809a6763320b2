"""Typed, validated policy configurations in LeRobot's ``config.json`` vocabulary.

Field names and defaults are those of LeRobot's ``DiffusionConfig`` and ``ACTConfig``. Two
``config.json`` layouts are read and written:

* ``"fork"``: the LeRobot fork the published ITPS code ships (per-key ``input_shapes`` and
  ``input_normalization_modes``, no ``type``);
* ``"lerobot"``: LeRobot 0.4 (``type``, ``input_features`` with feature types, and a
  ``normalization_mapping`` by feature type in which a missing type means identity).

Internally both become the same typed config. Every value is checked when a config is built
(type and bounds, naming the field), so a bad file fails at load, not in the middle of a
sampler. Keys with no effect on inference (image backbones, optimiser settings, hub metadata)
are kept verbatim in ``extra``; a key that is unknown, or that would change the network or the
actions in a way not implemented here, is refused by name.
"""

from __future__ import annotations

import dataclasses
import json
import math
import numbers
from typing import Any, Mapping

from itps_jax.policies.normalize import MODES
from itps_jax.schedules import BETA_SCHEDULES, PREDICTION_TYPES, SCHEDULERS

__all__ = ["DiffusionConfig", "ACTConfig", "config_from_dict", "config_to_dict", "detect_layout", "LAYOUTS"]

LAYOUTS = ("lerobot", "fork")

_SHAPE_FIELDS = ("input_shapes", "output_shapes")
_MODE_FIELDS = ("input_normalization_modes", "output_normalization_modes")
STATE_KEY = "observation.state"
ENV_STATE_KEY = "observation.environment_state"
ACTION_KEY = "action"
# Fields of ours, not LeRobot's: written to config.json only when they differ from the default.
_OWN_FIELDS = ("latent_sampling",)
# Fields of ours that change the network: written, in both layouts, only when they differ from
# the default, so a file LeRobot could not build is one its parser refuses by the key's name.
_NETWORK_FIELDS = ("object_tokens",)
# Largest feature size accepted; far above any state vector, small enough to allocate.
_MAX_FEATURE_DIM = 4096

# Bounds per field, checked before any arithmetic so a wrong type or an absurd size fails at
# load with the field named (a 1e9-step schedule or 1e9-channel U-Net would otherwise exhaust
# memory on the first call). The upper bounds sit far above every published policy.
_INT_BOUNDS = {
    "n_obs_steps": (1, 64), "horizon": (1, 4096), "n_action_steps": (1, 4096),
    "kernel_size": (1, 63), "n_groups": (1, 4096), "diffusion_step_embed_dim": (2, 8192),
    "num_train_timesteps": (1, 10_000), "object_tokens": (0, 256),
    "chunk_size": (1, 4096), "dim_model": (1, 8192), "n_heads": (1, 256),
    "dim_feedforward": (1, 65_536), "n_encoder_layers": (1, 64), "n_decoder_layers": (1, 64),
    "n_vae_encoder_layers": (1, 64), "latent_dim": (1, 4096),
}
_BOOL_FIELDS = ("use_film_scale_modulation", "clip_sample", "do_mask_loss_for_padding", "pre_norm", "use_vae")
# Interval notation per field, parsed by _in_interval.
_FLOAT_BOUNDS = {
    "beta_start": "(0, 1)", "beta_end": "(0, 1)", "clip_sample_range": "(0, 1e6]",
    "dropout": "[0, 1)", "kl_weight": "[0, 1e12]",
}
_CHOICES = {
    "noise_scheduler_type": SCHEDULERS,
    "beta_schedule": BETA_SCHEDULES,
    "prediction_type": PREDICTION_TYPES,
    "feedforward_activation": ("relu", "gelu", "glu"),
    "latent_sampling": ("normal", "zeros"),
}
_MAX_DOWN_DIM, _MAX_DOWN_LEVELS = 8192, 8

# Keys of the fork's and of LeRobot 0.4's config.json that do not change a state-only policy's
# inference (image backbone settings, training and hub metadata): kept verbatim in ``extra``.
_FORK_EXTRAS = {
    "diffusion": ("vision_backbone", "crop_shape", "crop_is_random", "pretrained_backbone_weights",
                  "use_group_norm", "spatial_softmax_num_keypoints"),
    "act": ("vision_backbone", "pretrained_backbone_weights", "replace_final_stride_with_dilation",
            "temporal_ensemble_momentum"),
}
_LEROBOT_BASE_EXTRAS = ("device", "use_amp", "use_peft", "push_to_hub", "repo_id", "private", "tags",
                        "license", "pretrained_path")
_LEROBOT_EXTRAS = {
    "diffusion": _LEROBOT_BASE_EXTRAS + (
        "drop_n_last_frames", "vision_backbone", "resize_shape", "crop_ratio", "crop_shape",
        "crop_is_random", "pretrained_backbone_weights", "use_group_norm", "spatial_softmax_num_keypoints",
        "use_separate_rgb_encoder_per_camera", "compile_model", "compile_mode", "optimizer_lr",
        "optimizer_betas", "optimizer_eps", "optimizer_weight_decay", "scheduler_name",
        "scheduler_warmup_steps"),
    "act": _LEROBOT_BASE_EXTRAS + (
        "vision_backbone", "pretrained_backbone_weights", "replace_final_stride_with_dilation",
        "temporal_ensemble_coeff", "optimizer_lr", "optimizer_weight_decay", "optimizer_lr_backbone"),
}
# Extras that change what the policy outputs unless they hold this value: refused otherwise.
_INERT_VALUE = {"temporal_ensemble_momentum": None, "temporal_ensemble_coeff": None, "use_peft": False}
# LeRobot 0.4's feature types and normalisation modes, and the key each feature must have.
_FEATURE_KEYS = {"STATE": STATE_KEY, "ENV": ENV_STATE_KEY, "ACTION": ACTION_KEY}
_LEROBOT_MODES = {m.upper(): m for m in MODES}
# LeRobot's default entry for image features, which a state-only policy never uses.
_UNUSED_MAPPING_DEFAULT = {"VISUAL": "MEAN_STD"}


def _freeze(value):
    """JSON-like values to hashable ones, so a config can be static jit metadata."""
    if isinstance(value, Mapping):
        return tuple((k, _freeze(v)) for k, v in value.items())
    if isinstance(value, (list, tuple)):
        return tuple(_freeze(v) for v in value)
    return value


def _is_int(v) -> bool:
    return isinstance(v, numbers.Integral) and not isinstance(v, bool)


def _in_interval(v, interval: str) -> bool:
    lo, hi = (float(x) for x in interval[1:-1].split(","))
    above = v >= lo if interval[0] == "[" else v > lo
    below = v <= hi if interval[-1] == "]" else v < hi
    return above and below


def _check_int(owner: str, name: str, v, lo: int, hi: int) -> None:
    if not _is_int(v) or not lo <= v <= hi:
        raise ValueError(f"{owner}.{name} must be an integer in [{lo}, {hi}], got {v!r}.")


class _ConfigBase:
    """Shared parsing, validation and serialisation."""

    def _check_values(self):
        """Type and bounds of every scalar field, before anything computes with them."""
        owner = type(self).__name__
        names = {f.name for f in dataclasses.fields(self)}
        for name, (lo, hi) in _INT_BOUNDS.items():
            if name in names:
                _check_int(owner, name, getattr(self, name), lo, hi)
        for name in _BOOL_FIELDS:
            if name in names and not isinstance(getattr(self, name), bool):
                raise ValueError(f"{owner}.{name} must be true or false, got {getattr(self, name)!r}.")
        for name, interval in _FLOAT_BOUNDS.items():
            if name not in names:
                continue
            v = getattr(self, name)
            ok = isinstance(v, numbers.Real) and not isinstance(v, bool) and math.isfinite(v)
            if not ok or not _in_interval(v, interval):
                raise ValueError(f"{owner}.{name} must be a finite number in {interval}, got {v!r}.")
        for name, choices in _CHOICES.items():
            if name in names and getattr(self, name) not in choices:
                raise ValueError(f"{owner}.{name} must be one of {choices}, got {getattr(self, name)!r}.")
        if not isinstance(self.extra, Mapping):
            raise ValueError(f"{owner}.extra must be a mapping, got {self.extra!r}.")
        for key, inert in _INERT_VALUE.items():
            if key in self.extra and self.extra[key] != inert:
                raise ValueError(
                    f"{owner}: {key}={self.extra[key]!r} is not implemented in itps_jax (only {inert!r}); "
                    "refusing rather than giving different actions."
                )

    def _check_io(self):
        owner = type(self).__name__
        for name in _SHAPE_FIELDS + _MODE_FIELDS:
            if not isinstance(getattr(self, name), Mapping):
                raise ValueError(f"{owner}.{name} must be a mapping, got {getattr(self, name)!r}.")
        for key in self.input_shapes:
            if key.startswith("observation.image"):
                raise ValueError(
                    f"Input {key!r} is an image; itps_jax policies take state inputs only "
                    "(observation.state, observation.environment_state)."
                )
            if key not in (STATE_KEY, ENV_STATE_KEY):
                raise ValueError(f"Unsupported input key {key!r}; expected {STATE_KEY!r} and/or {ENV_STATE_KEY!r}.")
        if STATE_KEY not in self.input_shapes:
            raise ValueError(f"input_shapes must contain {STATE_KEY!r}, got {list(self.input_shapes)}.")
        if list(self.output_shapes) != [ACTION_KEY]:
            raise ValueError(f"output_shapes must hold exactly {ACTION_KEY!r}, got {list(self.output_shapes)}.")
        for field, shapes in (("input_shapes", self.input_shapes), ("output_shapes", self.output_shapes)):
            for key, shape in shapes.items():
                if (not isinstance(shape, (tuple, list)) or len(shape) != 1 or not _is_int(shape[0])
                        or not 1 <= shape[0] <= _MAX_FEATURE_DIM):
                    raise ValueError(
                        f"{owner}.{field}[{key!r}] must be [dim] with an integer dim in [1, {_MAX_FEATURE_DIM}], "
                        f"got {shape!r}."
                    )
        for field, shapes in (("input_normalization_modes", self.input_shapes),
                              ("output_normalization_modes", self.output_shapes)):
            modes = getattr(self, field)
            for key in shapes:
                if key not in modes:
                    raise ValueError(f"{field} has no entry for {key!r}.")
                if modes[key] not in MODES:
                    raise ValueError(f"{field}[{key!r}] = {modes[key]!r}; expected one of {MODES}.")

    @property
    def action_dim(self) -> int:
        return int(self.output_shapes[ACTION_KEY][0])

    @property
    def input_keys(self) -> tuple[str, ...]:
        """Observation keys in the order their features are concatenated."""
        return tuple(k for k in (STATE_KEY, ENV_STATE_KEY) if k in self.input_shapes)

    def to_dict(self) -> dict[str, Any]:
        """The fork-layout dict with every extra (the canonical form: equality and hashing)."""
        out = dict(self.extra)
        for f in dataclasses.fields(self):
            if f.name == "extra":
                continue
            v = getattr(self, f.name)
            if f.name in _OWN_FIELDS + _NETWORK_FIELDS and v == f.default:
                continue  # keep config.json loadable by LeRobot, which knows no such field
            out[f.name] = list(v) if isinstance(v, tuple) else v
        return dict(sorted(out.items()))

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2, sort_keys=True)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]):
        """Reads a fork-layout dict (see :func:`config_from_dict` for both layouts)."""
        if not isinstance(d, Mapping):
            raise ValueError(f"A config must be a JSON object, got {type(d).__name__}.")
        names = {f.name for f in dataclasses.fields(cls)} - {"extra"}
        known = {k: v for k, v in d.items() if k in names}
        extra = {k: v for k, v in d.items() if k not in names and k != "type"}
        unknown = sorted(set(extra) - set(_FORK_EXTRAS[cls.policy_type]))
        if unknown:
            raise ValueError(
                f"Unknown {cls.__name__} config key(s) {unknown}: not a field of itps_jax or of the "
                "ITPS LeRobot fork; refusing to guess what they change."
            )
        for k, v in list(known.items()):
            if isinstance(v, list):
                known[k] = tuple(v)
            if k in _SHAPE_FIELDS + _MODE_FIELDS and not isinstance(v, Mapping):
                raise ValueError(f"{cls.__name__}.{k} must be a mapping, got {v!r}.")
            if k in _SHAPE_FIELDS:
                known[k] = {kk: tuple(vv) if isinstance(vv, list) else vv for kk, vv in v.items()}
        return cls._build(known, extra)

    @classmethod
    def _build(cls, known, extra):
        for name in cls._REQUIRED_KEYS:
            if name not in known:
                raise ValueError(
                    f"{cls.__name__} config lacks {name!r}; write it out (LeRobot itself would take "
                    f"{getattr(cls, name)!r}, its dataclass default, which may not be what was trained)."
                )
        try:
            return cls(**known, extra=extra)
        except TypeError as e:
            raise ValueError(f"Bad {cls.__name__} in config: {e}") from None

    # Dict-valued fields make the generated hash fail; hash the canonical JSON form instead so
    # equal configs share one compiled program.
    def __hash__(self):
        return hash(_freeze(self.to_dict()))

    def __eq__(self, other):
        return type(self) is type(other) and self.to_dict() == other.to_dict()


@dataclasses.dataclass(frozen=True, eq=False)
class DiffusionConfig(_ConfigBase):
    """LeRobot ``DiffusionConfig`` (state inputs only). Defaults are LeRobot's.

    One field is an itps_jax extension: ``object_tokens`` (default 0, LeRobot's U-Net) splits the
    environment state into that many equal per-object slices, which the U-Net attends to
    (:class:`~itps_jax.policies.unet.ConditionalUnet1D`). A config.json with it set is one
    LeRobot refuses, by the key's name.

    Example:
      >>> cfg = DiffusionConfig(down_dims=(32, 64), horizon=16, n_action_steps=8)
      >>> cfg.global_cond_dim
      8
    """

    n_obs_steps: int = 2
    horizon: int = 16
    n_action_steps: int = 8
    input_shapes: Mapping[str, tuple] = dataclasses.field(
        default_factory=lambda: {STATE_KEY: (2,), ENV_STATE_KEY: (2,)})
    output_shapes: Mapping[str, tuple] = dataclasses.field(default_factory=lambda: {ACTION_KEY: (2,)})
    input_normalization_modes: Mapping[str, str] = dataclasses.field(
        default_factory=lambda: {STATE_KEY: "min_max", ENV_STATE_KEY: "min_max"})
    output_normalization_modes: Mapping[str, str] = dataclasses.field(
        default_factory=lambda: {ACTION_KEY: "min_max"})
    down_dims: tuple = (512, 1024, 2048)
    kernel_size: int = 5
    n_groups: int = 8
    diffusion_step_embed_dim: int = 128
    use_film_scale_modulation: bool = True
    noise_scheduler_type: str = "DDPM"
    num_train_timesteps: int = 100
    beta_schedule: str = "squaredcos_cap_v2"
    beta_start: float = 0.0001
    beta_end: float = 0.02
    prediction_type: str = "epsilon"
    clip_sample: bool = True
    clip_sample_range: float = 1.0
    num_inference_steps: int | None = None
    do_mask_loss_for_padding: bool = False
    object_tokens: int = 0
    extra: Mapping[str, Any] = dataclasses.field(default_factory=dict)

    policy_type = "diffusion"
    # The sampler differs per value and a file without it is ambiguous: LeRobot would read DDPM.
    _REQUIRED_KEYS = ("noise_scheduler_type",)

    def __post_init__(self):
        self._check_values()
        self._check_io()
        dims = self.down_dims
        if (not isinstance(dims, (tuple, list)) or not 1 <= len(dims) <= _MAX_DOWN_LEVELS
                or not all(_is_int(d) and 1 <= d <= _MAX_DOWN_DIM for d in dims)):
            raise ValueError(
                f"DiffusionConfig.down_dims must be 1 to {_MAX_DOWN_LEVELS} integers in [1, {_MAX_DOWN_DIM}], "
                f"got {dims!r}."
            )
        if self.kernel_size % 2 == 0:
            raise ValueError(f"DiffusionConfig.kernel_size must be odd (same-length convolutions), got {self.kernel_size}.")
        if self.diffusion_step_embed_dim % 2:
            raise ValueError(
                f"DiffusionConfig.diffusion_step_embed_dim must be even (sine and cosine halves), "
                f"got {self.diffusion_step_embed_dim}."
            )
        factor = 2 ** (len(self.down_dims) - 1)
        if self.horizon % factor:
            raise ValueError(
                f"horizon ({self.horizon}) must be a multiple of 2**(len(down_dims)-1) = {factor} "
                "for the U-Net's down-sampling."
            )
        if self.n_obs_steps - 1 + self.n_action_steps > self.horizon:
            raise ValueError(
                f"n_obs_steps - 1 + n_action_steps ({self.n_obs_steps - 1 + self.n_action_steps}) "
                f"exceeds horizon ({self.horizon})."
            )
        if any(int(d) % self.n_groups for d in self.down_dims):
            raise ValueError(f"Every down_dim must be divisible by n_groups={self.n_groups}: {self.down_dims}.")
        if int(self.down_dims[0]) % 8:
            raise ValueError(f"down_dims[0] ({self.down_dims[0]}) must be divisible by 8: the U-Net's final conv "
                             "block normalises with 8 GroupNorm groups (as LeRobot's does).")
        if self.num_inference_steps is not None:
            _check_int("DiffusionConfig", "num_inference_steps", self.num_inference_steps, 1, self.num_train_timesteps)
        if self.object_tokens:
            env = self.input_shapes.get(ENV_STATE_KEY)
            if env is None or int(env[0]) % self.object_tokens:
                raise ValueError(
                    f"DiffusionConfig.object_tokens ({self.object_tokens}) must divide the environment state's "
                    f"size ({None if env is None else int(env[0])}) into equal per-object slices.")

    @property
    def global_cond_dim(self) -> int:
        return self.n_obs_steps * sum(int(self.input_shapes[k][0]) for k in self.input_keys)


@dataclasses.dataclass(frozen=True, eq=False)
class ACTConfig(_ConfigBase):
    """LeRobot ``ACTConfig`` without an image backbone. Defaults are LeRobot's.

    ``latent_sampling`` says what the latent is at inference: ``"normal"`` draws it from N(0, I)
    as the ITPS ACT does (a diverse batch for steering comes from there), ``"zeros"`` is what
    LeRobot's ``select_action`` uses. :func:`itps_jax.load_pretrained` picks the default of the
    layout a folder is in and takes ``latent_sampling=`` to switch.

    Example:
      >>> ACTConfig(chunk_size=20, n_action_steps=20).dim_model
      512
    """

    n_obs_steps: int = 1
    chunk_size: int = 100
    n_action_steps: int = 100
    input_shapes: Mapping[str, tuple] = dataclasses.field(
        default_factory=lambda: {STATE_KEY: (2,), ENV_STATE_KEY: (2,)})
    output_shapes: Mapping[str, tuple] = dataclasses.field(default_factory=lambda: {ACTION_KEY: (2,)})
    input_normalization_modes: Mapping[str, str] = dataclasses.field(
        default_factory=lambda: {STATE_KEY: "mean_std", ENV_STATE_KEY: "mean_std"})
    output_normalization_modes: Mapping[str, str] = dataclasses.field(
        default_factory=lambda: {ACTION_KEY: "mean_std"})
    pre_norm: bool = False
    dim_model: int = 512
    n_heads: int = 8
    dim_feedforward: int = 3200
    feedforward_activation: str = "relu"
    n_encoder_layers: int = 4
    n_decoder_layers: int = 1
    use_vae: bool = True
    latent_dim: int = 32
    n_vae_encoder_layers: int = 4
    dropout: float = 0.1
    kl_weight: float = 10.0
    latent_sampling: str = "normal"
    extra: Mapping[str, Any] = dataclasses.field(default_factory=dict)

    policy_type = "act"
    _REQUIRED_KEYS = ()

    def __post_init__(self):
        self._check_values()
        self._check_io()
        if self.n_obs_steps != 1:
            raise ValueError(f"ACT takes a single observation step (n_obs_steps=1), got {self.n_obs_steps}.")
        if not 1 <= self.n_action_steps <= self.chunk_size:
            raise ValueError(f"n_action_steps must be in [1, chunk_size={self.chunk_size}], got {self.n_action_steps}.")
        if self.dim_model % self.n_heads:
            raise ValueError(f"dim_model ({self.dim_model}) must be divisible by n_heads ({self.n_heads}).")

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]):
        # The fork builds its VAE encoder with n_encoder_layers whatever n_vae_encoder_layers says;
        # the config read here describes the network that the fork's weights are.
        if isinstance(d, Mapping) and "n_encoder_layers" in d:
            d = {**d, "n_vae_encoder_layers": d["n_encoder_layers"]}
        return super().from_dict(d)


_CLASSES = {"diffusion": DiffusionConfig, "act": ACTConfig}


def _lerobot_features(cls, d, field):
    """``input_features``/``output_features`` to per-key shapes and feature types."""
    feats = d.get(field)
    if not isinstance(feats, Mapping) or not feats:
        raise ValueError(f"{cls.__name__}.{field} must be a non-empty mapping, got {feats!r}.")
    shapes, types = {}, {}
    for key, ft in feats.items():
        if not isinstance(ft, Mapping) or set(ft) != {"type", "shape"}:
            raise ValueError(f"{field}[{key!r}] must be {{'type': ..., 'shape': [...]}}, got {ft!r}.")
        kind = ft["type"]
        if kind == "VISUAL":
            raise ValueError(
                f"{field}[{key!r}] is an image feature (VISUAL); itps_jax reads state-only policies "
                "(image encoders are not implemented)."
            )
        if kind not in _FEATURE_KEYS or _FEATURE_KEYS[kind] != key:
            raise ValueError(
                f"{field}[{key!r}] has type {kind!r}; supported: "
                + ", ".join(f"{k!r} as {t}" for t, k in _FEATURE_KEYS.items()) + "."
            )
        if not isinstance(ft["shape"], (list, tuple)):
            raise ValueError(f"{field}[{key!r}].shape must be a list, got {ft['shape']!r}.")
        shapes[key], types[key] = tuple(ft["shape"]), kind
    return shapes, types


def _from_lerobot(cls, d: Mapping[str, Any]):
    names = {f.name for f in dataclasses.fields(cls)} - {"extra", *_OWN_FIELDS} - set(_SHAPE_FIELDS + _MODE_FIELDS)
    layout_keys = {"type", "input_features", "output_features", "normalization_mapping"}
    extra = {k: v for k, v in d.items() if k not in names | layout_keys}
    unknown = sorted(set(extra) - set(_LEROBOT_EXTRAS[cls.policy_type]))
    if unknown:
        raise ValueError(
            f"Unknown {cls.__name__} config key(s) {unknown}: not a field of LeRobot 0.4's "
            f"{cls.__name__}; refusing to guess what they change."
        )
    known = {k: tuple(v) if isinstance(v, list) else v for k, v in d.items() if k in names}
    in_shapes, in_types = _lerobot_features(cls, d, "input_features")
    out_shapes, out_types = _lerobot_features(cls, d, "output_features")
    mapping = d.get("normalization_mapping", {})
    if not isinstance(mapping, Mapping):
        raise ValueError(f"{cls.__name__}.normalization_mapping must be a mapping, got {mapping!r}.")
    for kind, mode in mapping.items():
        if mode not in _LEROBOT_MODES:
            raise ValueError(
                f"normalization_mapping[{kind!r}] = {mode!r}; itps_jax implements {sorted(_LEROBOT_MODES)}."
            )

    def modes(types):  # LeRobot normalises a feature type with no entry as identity
        return {k: _LEROBOT_MODES[mapping.get(t, "IDENTITY")] for k, t in types.items()}

    used = set(in_types.values()) | set(out_types.values())
    # Entries for feature types the policy has none of (VISUAL) change nothing; kept for writing back.
    unused = {t: m for t, m in mapping.items() if t not in used}
    if unused != _UNUSED_MAPPING_DEFAULT:  # the default is what config_to_dict writes anyway
        extra["normalization_mapping"] = unused
    known.update(input_shapes=in_shapes, output_shapes=out_shapes,
                 input_normalization_modes=modes(in_types), output_normalization_modes=modes(out_types))
    return cls._build(known, extra)


def config_from_dict(d: Mapping[str, Any], layout: str | None = None):
    """Reads a LeRobot config dict of either layout, telling diffusion from ACT.

    Args:
      d: the parsed ``config.json``.
      layout: ``"lerobot"`` (LeRobot 0.4: ``type`` and ``input_features``), ``"fork"`` (the ITPS
        fork: ``input_shapes``), or None to tell from the keys.

    Returns:
      A :class:`DiffusionConfig` or :class:`ACTConfig`.

    Raises:
      ValueError: naming the key that is missing, malformed, out of bounds or not implemented.

    Example:
      >>> config_from_dict({"type": "act", "input_features": {"observation.state": {"type": "STATE", "shape": [2]}},
      ...                   "output_features": {"action": {"type": "ACTION", "shape": [2]}}}).input_normalization_modes
      {'observation.state': 'identity'}
    """
    if not isinstance(d, Mapping):
        raise ValueError(f"A config must be a JSON object, got {type(d).__name__}.")
    if layout is None:
        layout = detect_layout(d)
    if layout not in LAYOUTS:
        raise ValueError(f"layout must be one of {LAYOUTS}, got {layout!r}.")
    kind = d.get("type")
    if kind is None and layout == "fork":
        kind = "diffusion" if "down_dims" in d else "act" if "chunk_size" in d else None
    if kind not in _CLASSES:
        raise ValueError(
            f"config.json is neither a diffusion policy nor an ACT config (type={kind!r}; "
            "without 'type', neither 'down_dims' nor 'chunk_size')."
        )
    if layout == "lerobot":
        return _from_lerobot(_CLASSES[kind], d)
    return _CLASSES[kind].from_dict(d)


def detect_layout(d: Mapping[str, Any]) -> str:
    """``"lerobot"`` for a LeRobot 0.4 config dict, ``"fork"`` for the ITPS fork's."""
    new = {"input_features", "output_features", "normalization_mapping"} & set(d)
    old = set(_SHAPE_FIELDS + _MODE_FIELDS) & set(d)
    if new and old:
        raise ValueError(f"config.json mixes two layouts: {sorted(new)} (LeRobot 0.4) and {sorted(old)} (ITPS fork).")
    return "lerobot" if new or ("type" in d and not old) else "fork"


def config_to_dict(config, layout: str = "lerobot") -> dict[str, Any]:
    """The ``config.json`` dict of ``config`` in a layout (see :data:`LAYOUTS`).

    Only keys the target reader knows are written: LeRobot 0.4's parser refuses unknown keys, so
    fork-only extras (inert by construction) are dropped for ``"lerobot"`` and LeRobot-only
    extras for ``"fork"``. Own fields (``latent_sampling``) are never in a ``"lerobot"`` file.

    Raises:
      ValueError: when the layout cannot express the config (e.g. identity normalisation or
        ``n_vae_encoder_layers != n_encoder_layers`` in the fork's).
    """
    kind = config.policy_type
    if layout == "fork":
        bad = {k: m for k, m in {**config.input_normalization_modes, **config.output_normalization_modes}.items()
               if m not in ("min_max", "mean_std")}
        if bad:
            raise ValueError(f"The fork layout has only min_max and mean_std normalisation; this config has {bad}.")
        if kind == "act" and config.n_vae_encoder_layers != config.n_encoder_layers:
            raise ValueError(
                f"The fork builds n_encoder_layers ({config.n_encoder_layers}) VAE encoder layers, not "
                f"n_vae_encoder_layers ({config.n_vae_encoder_layers}); save in the 'lerobot' layout."
            )
        out = config.to_dict()
        return {k: v for k, v in out.items() if k not in config.extra or k in _FORK_EXTRAS[kind]}
    if layout != "lerobot":
        raise ValueError(f"layout must be one of {LAYOUTS}, got {layout!r}.")
    out = {k: v for k, v in config.to_dict().items()
           if k not in _SHAPE_FIELDS + _MODE_FIELDS + _OWN_FIELDS
           and (k not in config.extra or k in _LEROBOT_EXTRAS[kind])}
    # LeRobot's default entry for images when the config came from elsewhere; no feature uses it.
    mapping = dict(config.extra.get("normalization_mapping", _UNUSED_MAPPING_DEFAULT))
    types = {STATE_KEY: "STATE", ENV_STATE_KEY: "ENV", ACTION_KEY: "ACTION"}
    feats = lambda shapes: {k: {"type": types[k], "shape": list(s)} for k, s in shapes.items()}  # noqa: E731
    for k, m in {**config.input_normalization_modes, **config.output_normalization_modes}.items():
        if m != "identity":  # LeRobot reads a missing type as identity
            mapping[types[k]] = m.upper()
    out.update(type=kind, input_features=feats(config.input_shapes), output_features=feats(config.output_shapes),
               normalization_mapping=mapping)
    return dict(sorted(out.items()))
