"""The training run's configuration: :class:`TrainConfig` and the maze's policy recipes."""

from __future__ import annotations

import dataclasses
from typing import Any, Optional, Sequence, Union

from itps_jax.policies.configs import ACTConfig, DiffusionConfig

__all__ = ["PolicyConfig", "TrainConfig", "dp_config", "act_config", "compiler_options"]

PolicyConfig = Union[DiffusionConfig, ACTConfig]

# Optimiser recipes (LeRobot's): fields of TrainConfig left as None take these per policy type.
_RECIPES = {
    "diffusion": dict(lr=1e-4, warmup_steps=500, lr_schedule="cosine", b1=0.95, weight_decay=1e-6, ema=True),
    "act": dict(lr=1e-5, warmup_steps=0, lr_schedule="constant", b1=0.9, weight_decay=1e-4, ema=False),
}
# Fields that steer a run but not its arithmetic: they may change between a run and its resumption.
_RUN_CONTROL = ("ckpt_every", "log_every", "max_seconds", "stop_at", "resume", "overwrite", "progress")
# XLA debug options behind TrainConfig.fast_compile (per executable, nothing global changes).
_FAST_COMPILE = {"xla_backend_optimization_level": 0, "xla_llvm_disable_expensive_passes": True}


def dp_config(
    down_dims: Sequence[int] = (64, 128, 256),
    diffusion_step_embed_dim: int = 128,
    kernel_size: int = 5,
    n_groups: int = 8,
    horizon: int = 64,
    n_obs_steps: int = 2,
    n_action_steps: int = 63,
    **overrides,
) -> DiffusionConfig:
    """A diffusion-policy config with the ITPS maze schedule (DDIM, 100 steps, cosine, ε, 10 steps).

    Its input and output shapes are the maze's (2-D everywhere) unless ``overrides`` set them;
    :func:`itps_jax.train.fit_to_data` sets them from a dataset.

    Example:
      >>> dp_config(down_dims=(16, 32), horizon=16, n_action_steps=15).noise_scheduler_type
      'DDIM'
    """
    fields = dict(
        down_dims=tuple(int(d) for d in down_dims),
        diffusion_step_embed_dim=int(diffusion_step_embed_dim),
        kernel_size=int(kernel_size),
        n_groups=int(n_groups),
        horizon=int(horizon),
        n_obs_steps=int(n_obs_steps),
        n_action_steps=int(n_action_steps),
        noise_scheduler_type="DDIM",
        num_train_timesteps=100,
        beta_schedule="squaredcos_cap_v2",
        prediction_type="epsilon",
        clip_sample=True,
        clip_sample_range=1.0,
        num_inference_steps=10,
    )
    fields.update(overrides)
    return DiffusionConfig(**fields)


def act_config(chunk_size: int = 100, n_action_steps: Optional[int] = None, **overrides) -> ACTConfig:
    """An ACT config (LeRobot defaults) whose ``n_action_steps`` defaults to the whole chunk.

    Example:
      >>> act_config(chunk_size=8, dim_model=32, n_heads=4).n_action_steps
      8
    """
    n = int(chunk_size if n_action_steps is None else n_action_steps)
    return ACTConfig(chunk_size=int(chunk_size), n_action_steps=n, **overrides)


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """Everything that defines a training run. Frozen and hashable (it keys the compile cache).

    Fields left as None take the policy type's recipe (LeRobot's): diffusion policy AdamW
    lr 1e-4, b1 0.95, weight decay 1e-6, 500 warm-up steps then cosine decay to 0, EMA on;
    ACT AdamW lr 1e-5, b1 0.9, weight decay 1e-4, constant lr, no EMA.

    Attributes:
      policy: the network's :class:`DiffusionConfig` or :class:`ACTConfig`; its input and output
        shapes must be the dataset's (see :func:`itps_jax.train.fit_to_data`).
      steps: total optimiser steps (the lr schedule spans them).
      batch: global batch size, split evenly over the devices (``jax.devices()`` unless
        :func:`itps_jax.train.train` is given ``devices``).
      lr: peak learning rate.
      warmup_steps: linear warm-up steps from 0 to ``lr``.
      lr_schedule: ``"cosine"`` (to 0 at ``steps``) or ``"constant"`` after the warm-up.
      b1, b2, eps, weight_decay: AdamW settings.
      grad_clip: global-norm gradient clip.
      ema: keep an exponential moving average of the weights and export it.
      ema_power, ema_inv_gamma, ema_max: EMA decay ``1 - (1 + k/inv_gamma)^-power`` capped at
        ``ema_max`` (diffusers' ``EMAModel`` warm-up, as LeRobot's diffusion policy).
      seed: seeds the initialisation and every batch.
      ckpt_every: checkpoint period in steps (a checkpoint is also written when a run stops).
      log_every: steps per log record; the host syncs with the device once per record.
      max_seconds: wall-clock budget of this invocation, counted from the start of training;
        the run stops before a log block would exceed it, then checkpoints and exports (leave
        headroom for interpreter start-up, that export and a slow last block).
      stop_at: stop (checkpoint and export) at this step while the schedule still spans
        ``steps``; splits a long run into invocations deterministically.
      init_from: a ``pretrained_model`` folder or shipped policy name (see
        :func:`itps_jax.load_pretrained`) whose weights start the run instead of a random
        initialisation (fine-tuning); its normalisation statistics are kept and exported, and
        its config must equal ``policy``. The optimiser state starts fresh.
      resume: continue from ``out/checkpoint`` if there is one.
      overwrite: start from scratch in an output folder that already holds a run (without it,
        and without ``resume``, such a folder is refused).
      progress: show a tqdm progress bar.
      fast_compile: compile with XLA's backend optimisation off: several times faster to
        compile on CPU, slower to run. For tests and smoke runs; leave off on accelerators. It
        can change float rounding, so a run resumes only with the same setting.
    """

    policy: PolicyConfig = dataclasses.field(default_factory=dp_config)
    steps: int = 20_000
    batch: int = 256
    lr: Optional[float] = None
    warmup_steps: Optional[int] = None
    lr_schedule: Optional[str] = None
    b1: Optional[float] = None
    b2: float = 0.999
    eps: float = 1e-8
    weight_decay: Optional[float] = None
    grad_clip: float = 10.0
    ema: Optional[bool] = None
    ema_power: float = 0.75
    ema_inv_gamma: float = 1.0
    ema_max: float = 0.9999
    seed: int = 0
    ckpt_every: int = 1000
    log_every: int = 100
    max_seconds: Optional[float] = None
    stop_at: Optional[int] = None
    resume: bool = False
    progress: bool = True
    fast_compile: bool = False
    init_from: Optional[str] = None
    overwrite: bool = False

    def __post_init__(self):
        if not isinstance(self.policy, (DiffusionConfig, ACTConfig)):
            raise TypeError(f"policy must be a DiffusionConfig or ACTConfig, got {type(self.policy).__name__}.")
        for name in ("steps", "batch", "ckpt_every", "log_every"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}.")
        if self.lr is not None and not self.lr > 0:
            raise ValueError(f"lr must be > 0, got {self.lr}.")
        if self.warmup_steps is not None and self.warmup_steps < 0:
            raise ValueError(f"warmup_steps must be >= 0, got {self.warmup_steps}.")
        if self.lr_schedule not in (None, "cosine", "constant"):
            raise ValueError(f"lr_schedule must be 'cosine' or 'constant', got {self.lr_schedule!r}.")
        if self.stop_at is not None and not 1 <= self.stop_at <= self.steps:
            raise ValueError(f"stop_at must be in [1, steps={self.steps}], got {self.stop_at}.")
        if self.max_seconds is not None and not self.max_seconds > 0:
            raise ValueError(f"max_seconds must be > 0, got {self.max_seconds}.")
        if self.init_from is not None:
            object.__setattr__(self, "init_from", str(self.init_from))  # a Path stays hashable and JSON-ready
        if not 0.0 <= self.ema_max < 1.0:
            raise ValueError(f"ema_max must be in [0, 1), got {self.ema_max}.")
        if self.resume and self.overwrite:
            raise ValueError("resume and overwrite exclude each other: continue the run or start over.")

    @property
    def kind(self) -> str:
        """``"diffusion"`` or ``"act"``."""
        return self.policy.policy_type

    def resolved(self) -> "TrainConfig":
        """A copy with every None field replaced by the policy type's recipe value."""
        recipe = _RECIPES[self.kind]
        return dataclasses.replace(
            self, **{k: v for k, v in recipe.items() if getattr(self, k) is None})

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form; the policy config in its LeRobot vocabulary plus ``type``."""
        out = {f.name: getattr(self, f.name) for f in dataclasses.fields(self) if f.name != "policy"}
        out["policy"] = {"type": self.kind, **self.policy.to_dict()}
        return out

    def math_key(self) -> "TrainConfig":
        """This config with the run-control fields reset: equal keys mean identical arithmetic."""
        defaults = {f.name: f.default for f in dataclasses.fields(self) if f.name in _RUN_CONTROL}
        return dataclasses.replace(self.resolved(), **defaults)

    def arith_key(self) -> "TrainConfig":
        """The key of the compiled init and step: the starting weights do not change the program."""
        return dataclasses.replace(self.math_key(), init_from=None)


def compiler_options(cfg: TrainConfig) -> Optional[dict]:
    """The XLA compiler options of the run's programs (None: XLA's defaults)."""
    return dict(_FAST_COMPILE) if cfg.fast_compile else None
