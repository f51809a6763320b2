"""Typed, validated policy configurations in LeRobot's ``config.json`` vocabulary.

Field names and defaults are those of LeRobot's ``DiffusionConfig`` and ``ACTConfig`` (the
versions the published ITPS code ships), so a ``pretrained_model/config.json`` written by LeRobot
or ITPS reads into these classes and writes back unchanged. Fields this library has no use for
(image backbones, crops) are kept verbatim in ``extra`` so nothing is lost on a round trip.
"""

from __future__ import annotations

import dataclasses
import json
from typing import Any, Mapping

from itps_jax.policies.normalize import MODES

__all__ = ["DiffusionConfig", "ACTConfig", "config_from_dict"]

_SHAPE_FIELDS = ("input_shapes", "output_shapes")
_MODE_FIELDS = ("input_normalization_modes", "output_normalization_modes")
STATE_KEY = "observation.state"
ENV_STATE_KEY = "observation.environment_state"
ACTION_KEY = "action"
# Fields of ours, not LeRobot's: written to config.json only when they differ from the default.
_OWN_FIELDS = ("latent_sampling",)


def _freeze(value):
    """JSON-like values to hashable ones, so a config can be static jit metadata."""
    if isinstance(value, Mapping):
        return tuple((k, _freeze(v)) for k, v in value.items())
    if isinstance(value, (list, tuple)):
        return tuple(_freeze(v) for v in value)
    return value


class _ConfigBase:
    """Shared parsing, validation and serialisation."""

    def _check_io(self):
        for name in _SHAPE_FIELDS + _MODE_FIELDS:
            if not isinstance(getattr(self, name), Mapping):
                raise TypeError(f"{type(self).__name__}.{name} must be a mapping, got {getattr(self, name)!r}.")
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
        for key, shape in {**self.input_shapes, **self.output_shapes}.items():
            if len(shape) != 1 or int(shape[0]) < 1:
                raise ValueError(f"Shape of {key!r} must be [dim] with dim >= 1, got {shape!r}.")
        for field, shapes in (("input_normalization_modes", self.input_shapes),
                              ("output_normalization_modes", self.output_shapes)):
            modes = getattr(self, field)
            for key in shapes:
                if key not in modes:
                    raise ValueError(f"{field} has no entry for {key!r}.")
                if modes[key] not in MODES:
                    raise ValueError(f"{field}[{key!r}] = {modes[key]!r}; expected one of {MODES}.")
        if self.n_obs_steps < 1:
            raise ValueError(f"n_obs_steps must be >= 1, got {self.n_obs_steps}.")

    @property
    def action_dim(self) -> int:
        return int(self.output_shapes[ACTION_KEY][0])

    @property
    def input_keys(self) -> tuple[str, ...]:
        """Observation keys in the order their features are concatenated."""
        return tuple(k for k in (STATE_KEY, ENV_STATE_KEY) if k in self.input_shapes)

    def to_dict(self) -> dict[str, Any]:
        out = dict(self.extra)
        for f in dataclasses.fields(self):
            if f.name == "extra":
                continue
            v = getattr(self, f.name)
            if f.name in _OWN_FIELDS and v == f.default:
                continue  # keep config.json loadable by LeRobot, which knows no such field
            out[f.name] = list(v) if isinstance(v, tuple) else v
        return dict(sorted(out.items()))

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2, sort_keys=True)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]):
        if not isinstance(d, Mapping):
            raise TypeError(f"A config must be a JSON object, got {type(d).__name__}.")
        names = {f.name for f in dataclasses.fields(cls)} - {"extra"}
        known = {k: v for k, v in d.items() if k in names}
        extra = {k: v for k, v in d.items() if k not in names and k != "type"}
        for k, v in list(known.items()):
            if isinstance(v, list):
                known[k] = tuple(v)
            if k in _SHAPE_FIELDS:
                known[k] = {kk: tuple(vv) for kk, vv in v.items()}
        try:
            return cls(**known, extra=extra)
        except TypeError as e:  # a wrong-typed field surfaces as a TypeError from validation
            raise TypeError(f"Bad {cls.__name__} in config: {e}") from None

    # Dict-valued fields make the generated hash fail; hash the canonical JSON form instead so
    # equal configs share one compiled program.
    def __hash__(self):
        return hash(_freeze(self.to_dict()))

    def __eq__(self, other):
        return type(self) is type(other) and self.to_dict() == other.to_dict()


@dataclasses.dataclass(frozen=True, eq=False)
class DiffusionConfig(_ConfigBase):
    """LeRobot ``DiffusionConfig`` (state inputs only). Defaults are LeRobot's.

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
    extra: Mapping[str, Any] = dataclasses.field(default_factory=dict)

    policy_type = "diffusion"

    def __post_init__(self):
        self._check_io()
        if not self.down_dims or any(int(d) < 1 for d in self.down_dims):
            raise ValueError(f"down_dims must be positive ints, got {self.down_dims!r}.")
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
        if self.noise_scheduler_type not in ("DDPM", "DDIM"):
            raise ValueError(f"noise_scheduler_type must be 'DDPM' or 'DDIM', got {self.noise_scheduler_type!r}.")
        if self.num_inference_steps is not None and not 1 <= self.num_inference_steps <= self.num_train_timesteps:
            raise ValueError(f"num_inference_steps must be in [1, num_train_timesteps], got {self.num_inference_steps}.")

    @property
    def global_cond_dim(self) -> int:
        return self.n_obs_steps * sum(int(self.input_shapes[k][0]) for k in self.input_keys)


@dataclasses.dataclass(frozen=True, eq=False)
class ACTConfig(_ConfigBase):
    """LeRobot ``ACTConfig`` without an image backbone. Defaults are LeRobot's.

    ``latent_sampling`` says what the latent is at inference: ``"normal"`` draws it from N(0, I)
    as the ITPS ACT does (its multimodality comes from there), ``"zeros"`` is LeRobot's default.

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

    def __post_init__(self):
        self._check_io()
        if self.n_obs_steps != 1:
            raise ValueError(f"ACT takes a single observation step (n_obs_steps=1), got {self.n_obs_steps}.")
        if not 1 <= self.n_action_steps <= self.chunk_size:
            raise ValueError(f"n_action_steps must be in [1, chunk_size={self.chunk_size}], got {self.n_action_steps}.")
        if self.dim_model % self.n_heads:
            raise ValueError(f"dim_model ({self.dim_model}) must be divisible by n_heads ({self.n_heads}).")
        if self.latent_sampling not in ("normal", "zeros"):
            raise ValueError(f"latent_sampling must be 'normal' or 'zeros', got {self.latent_sampling!r}.")
        if self.feedforward_activation not in ("relu", "gelu", "glu"):
            raise ValueError(f"Unknown feedforward_activation {self.feedforward_activation!r}.")


def config_from_dict(d: Mapping[str, Any]):
    """Reads a LeRobot config dict, telling diffusion from ACT by its ``type`` or its fields."""
    kind = d.get("type") if isinstance(d, Mapping) else None
    if kind is None and isinstance(d, Mapping):
        kind = "diffusion" if "down_dims" in d else "act" if "chunk_size" in d else None
    if kind == "diffusion":
        return DiffusionConfig.from_dict(d)
    if kind == "act":
        return ACTConfig.from_dict(d)
    raise ValueError(
        "config.json is neither a diffusion policy nor an ACT config "
        "(no 'type' field, and neither 'down_dims' nor 'chunk_size')."
    )
