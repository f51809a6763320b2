"""Behaviour-cloning training of the maze policies (diffusion policy and ACT) from demonstrations.

Run as ``python -m itps_jax.train --policy dp --data demos.npz --out runs/dp`` or call
:func:`train`. The policy learns the demonstrated trajectory itself: its "action" is the sequence
of future xy positions, and both observation keys (``observation.state`` and
``observation.environment_state``) are the current position, as in the ITPS maze setup.

Samples are windows that lie wholly inside one episode:

* diffusion policy (LeRobot convention): observations at ``t-1, t`` (``n_obs_steps`` = 2) and an
  action window of ``horizon`` positions starting at ``t-1``;
* ACT: the observation at ``t`` and the chunk of positions ``t .. t+chunk-1`` (never padded).

Design for speed on an accelerator: the dataset lives on the device as one array, windows are
gathered inside the compiled step (one jitted function, state buffers donated), and steps are
dispatched asynchronously with the loss summed on the device, so the host waits for the device
only once every ``log_every`` steps. (A ``lax.fori_loop`` over steps was measured 2-3x slower per
step on XLA:CPU, so the loop stays in Python.) The batch is sharded over all ``jax.devices()`` (or
the ``devices`` given to :func:`train`) along a ``"batch"`` mesh axis; parameters are replicated.

Determinism: step ``s`` draws its batch and noise from ``fold_in(key, s)``, so a run that is killed
and resumed from its checkpoint ends bit-for-bit where an uninterrupted run ends (on the same
device count and backend).

Output folder layout::

    out/log.jsonl                    one JSON record per log block (step, loss, lr, time_s)
    out/checkpoint/checkpoint.json   step, configs, dataset hash, tensor names
    out/checkpoint/state-XXXXXXXX.safetensors  params, EMA, optimiser state, RNG key data
    out/pretrained_model/            LeRobot layout (config.json + model.safetensors, float16)
    out/loss.png, out/command.txt
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import hashlib
import json
import math
import shlex
import sys
import time
import warnings
from pathlib import Path
from typing import Any, Mapping, Optional, Sequence, Union

import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax.sharding import Mesh, NamedSharding, PartitionSpec
from safetensors.numpy import load as st_load
from safetensors.numpy import save as st_save

from itps_jax import schedules as sch
from itps_jax.checkpoints import atomic_write_bytes, load_pretrained, save_pretrained
from itps_jax.policies.act import ACTPolicy
from itps_jax.policies.act_model import kl_divergence
from itps_jax.policies.configs import ACTION_KEY, ENV_STATE_KEY, STATE_KEY, ACTConfig, DiffusionConfig
from itps_jax.policies.diffusion import DiffusionPolicy

__all__ = [
    "TrainConfig",
    "train",
    "main",
    "dp_config",
    "act_config",
    "load_demos",
    "window_lengths",
    "window_starts",
    "gather_windows",
    "compute_stats",
    "lr_at",
    "ema_decay",
    "save_checkpoint",
    "load_checkpoint",
    "checkpoint_template",
    "ParamLayout",
    "param_layout",
    "init_state",
    "state_to_tree",
    "state_from_tree",
    "make_optimizer",
    "dp_loss",
    "act_loss",
    "plot_losses",
    "build_parser",
    "config_from_args",
]

PolicyConfig = Union[DiffusionConfig, ACTConfig]
Policy = Union[DiffusionPolicy, ACTPolicy]

CKPT_DIR = "checkpoint"
CKPT_META = "checkpoint.json"
CKPT_FORMAT = 1
LOG_NAME = "log.jsonl"

# Optimiser recipes (LeRobot's): fields of TrainConfig left as None take these per policy type.
_RECIPES = {
    "diffusion": dict(lr=1e-4, warmup_steps=500, lr_schedule="cosine", b1=0.95, weight_decay=1e-6, ema=True),
    "act": dict(lr=1e-5, warmup_steps=0, lr_schedule="constant", b1=0.9, weight_decay=1e-4, ema=False),
}
# Fields that steer a run but not its arithmetic: they may change between a run and its resumption.
_RUN_CONTROL = ("ckpt_every", "log_every", "max_seconds", "stop_at", "resume", "progress")


# ------------------------------------------------------------------------------------------------
# Configuration.
# ------------------------------------------------------------------------------------------------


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
      policy: the network's :class:`DiffusionConfig` or :class:`ACTConfig`.
      steps: total optimiser steps (the lr schedule spans them).
      batch: global batch size, split evenly over the devices (``jax.devices()`` unless
        :func:`train` is given ``devices``).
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
      max_seconds: wall-clock budget of this invocation, counted from the start of
        :func:`train`; the run stops before a log block would exceed it, then checkpoints and
        exports (leave headroom for interpreter start-up, that export and a slow last block).
      stop_at: stop (checkpoint and export) at this step while the schedule still spans
        ``steps``; splits a long run into invocations deterministically.
      init_from: a ``pretrained_model`` folder or shipped policy name (see
        :func:`itps_jax.load_pretrained`) whose weights start the run instead of a random
        initialisation (fine-tuning); its normalisation statistics are kept and exported, and
        its config must equal ``policy``. The optimiser state starts fresh.
      resume: continue from ``out/checkpoint`` if there is one.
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


# ------------------------------------------------------------------------------------------------
# Data: episodes, windows, statistics.
# ------------------------------------------------------------------------------------------------


def load_demos(path) -> dict[str, np.ndarray]:
    """Reads a demonstration ``.npz`` (never unpickling) into a dict of arrays."""
    with np.load(Path(path), allow_pickle=False) as f:
        return {k: np.asarray(f[k]) for k in f.files}


def _check_data(data: Mapping[str, np.ndarray], dim: int) -> tuple[np.ndarray, np.ndarray]:
    """Validated ``(positions (N, dim) float32, episode_ends (E,) int64)``."""
    for key in ("observations", "episode_ends"):
        if key not in data:
            raise KeyError(f"Demonstration data lacks {key!r} (has {sorted(data)}).")
    pos = np.asarray(data["observations"], np.float32)
    ends = np.asarray(data["episode_ends"])
    if pos.ndim != 2 or pos.shape[1] != dim:
        raise ValueError(f"observations must be (N, {dim}), got {pos.shape}.")
    if not np.all(np.isfinite(pos)):
        raise ValueError("observations hold non-finite values.")
    if ends.ndim != 1 or ends.size == 0 or not np.issubdtype(ends.dtype, np.integer):
        raise ValueError(f"episode_ends must be a non-empty 1-D integer array, got {ends.dtype} {ends.shape}.")
    ends = ends.astype(np.int64)
    if np.any(np.diff(ends) <= 0) or ends[0] <= 0 or ends[-1] != len(pos):
        raise ValueError(
            f"episode_ends must increase strictly and end at len(observations)={len(pos)}; "
            f"got first {ends[0]}, last {ends[-1]}.")
    return pos, ends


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


def gather_windows(positions: jax.Array, starts: jax.Array, key: jax.Array, batch: int, length: int):
    """Draws ``batch`` valid starts uniformly (with replacement) and gathers their windows.

    Runs on the device inside the compiled step, so no batch ever crosses the host.

    Returns:
      ``(batch, length, dim)`` windows.
    """
    pick = jax.random.randint(key, (batch,), 0, starts.shape[0])
    idx = starts[pick][:, None] + jnp.arange(length)[None, :]
    return positions[idx]


def compute_stats(positions: np.ndarray, config: PolicyConfig) -> dict[str, dict[str, np.ndarray]]:
    """Normalisation statistics of the positions for each key, in the config's mode.

    All keys see the same data (the position), so they share statistics. ``std`` is the
    population standard deviation, as LeRobot's dataset statistics.
    """
    x = np.asarray(positions, np.float64)
    modes = {**config.input_normalization_modes, **config.output_normalization_modes}
    stats = {}
    for key in config.input_keys + (ACTION_KEY,):
        if modes[key] == "min_max":
            stats[key] = {"min": x.min(0), "max": x.max(0)}
        else:
            stats[key] = {"mean": x.mean(0), "std": x.std(0)}
        stats[key] = {k: v.astype(np.float32) for k, v in stats[key].items()}
    return stats


def _data_hash(positions: np.ndarray, ends: np.ndarray) -> str:
    h = hashlib.sha256(np.ascontiguousarray(positions, np.float32).tobytes())
    h.update(np.ascontiguousarray(ends, np.int64).tobytes())
    return h.hexdigest()


# ------------------------------------------------------------------------------------------------
# Models and losses.
# ------------------------------------------------------------------------------------------------


def _policy(config: PolicyConfig, variables, stats) -> Policy:
    cls = DiffusionPolicy if isinstance(config, DiffusionConfig) else ACTPolicy
    return cls(params=variables, stats=stats, config=config)


def init_variables(config: PolicyConfig, key: jax.Array) -> dict:
    """Fresh Flax variables of the policy's network (``{"params": …}``, ACT also ``"buffers"``)."""
    policy = _policy(config, None, None)
    d = config.action_dim
    if isinstance(config, DiffusionConfig):
        x = jnp.zeros((1, config.horizon, d))
        return policy.unet.init(key, x, jnp.zeros((1,), jnp.int32), jnp.zeros((1, config.global_cond_dim)))
    m = policy.model
    args = (jnp.zeros((1, m.state_dim)), jnp.zeros((1, m.env_state_dim)), jnp.zeros((1, m.latent_dim)),
            jnp.zeros((1, m.chunk_size, d)), jnp.zeros((1, m.chunk_size), bool), jnp.zeros((1, m.latent_dim)))
    # Tracing with an action builds the VAE encoder too (it only exists on the training path).
    return m.init(key, *args, deterministic=True)


def _obs_dict(config: PolicyConfig, obs: jax.Array) -> dict[str, jax.Array]:
    # The position is both the robot state and the environment state in the maze.
    return {k: obs for k in config.input_keys}


def dp_loss(policy: DiffusionPolicy, window: jax.Array, key: jax.Array, shard) -> jax.Array:
    """MSE between the U-Net's prediction and its target (ε or x₀) at a random timestep.

    Args:
      policy: the policy being trained (its params are the differentiated variables).
      window: ``(B, L, D)`` position windows starting at ``t-1``.
      key: randomness for the timesteps and the noise.
      shard: constrains a per-sample array to the batch sharding.
    """
    c = policy.config
    obs = policy.normalize_obs(_obs_dict(c, window[:, : c.n_obs_steps]))
    x0 = policy.normalize_action(window[:, : c.horizon])
    k_t, k_eps = jax.random.split(key)
    b = window.shape[0]
    t = shard(jax.random.randint(k_t, (b,), 0, c.num_train_timesteps))
    eps = shard(jax.random.normal(k_eps, x0.shape, x0.dtype))
    noisy = sch.add_noise(policy.schedule, x0, eps, t)
    pred = policy.unet.apply(policy.params, noisy, t, policy.global_cond(obs))
    target = eps if c.prediction_type == "epsilon" else x0
    return jnp.mean((pred - target) ** 2)


def act_loss(policy: ACTPolicy, window: jax.Array, key: jax.Array, shard) -> jax.Array:
    """ACT's loss: masked L1 on the normalised chunk plus ``kl_weight`` times the VAE KL term.

    Args:
      policy: the policy being trained.
      window: ``(B, chunk, D)`` position windows starting at ``t``.
      key: randomness for the reparameterisation noise and dropout.
      shard: constrains a per-sample array to the batch sharding.
    """
    c = policy.config
    obs = policy.normalize_obs(_obs_dict(c, window[:, 0]))
    action = policy.normalize_action(window[:, : c.chunk_size])
    # Windows lie wholly inside episodes, so nothing is padded; the mask keeps LeRobot's form.
    is_pad = jnp.zeros(action.shape[:2], bool)
    k_lat, k_drop = jax.random.split(key)
    b = window.shape[0]
    noise = shard(jax.random.normal(k_lat, (b, c.latent_dim)))
    env = obs[ENV_STATE_KEY] if ENV_STATE_KEY in obs else jnp.zeros((b, 0))
    actions_hat, (mu, log_sigma_x2) = policy.model.apply(
        policy.params, obs[STATE_KEY], env, None, action=action, action_is_pad=is_pad,
        latent_noise=noise, deterministic=False, rngs={"dropout": k_drop})
    l1 = jnp.mean(jnp.abs(action - actions_hat) * ~is_pad[..., None])
    if mu is None:  # use_vae=False: no latent posterior, no KL term
        return l1
    return l1 + c.kl_weight * kl_divergence(mu, log_sigma_x2)


# ------------------------------------------------------------------------------------------------
# Optimiser and EMA.
# ------------------------------------------------------------------------------------------------


def lr_at(step, cfg: TrainConfig, xp=jnp):
    """Learning rate of (0-based) step ``step``: linear warm-up, then cosine to 0 or constant.

    The cosine follows diffusers' ``get_cosine_schedule_with_warmup`` (LeRobot's DP scheduler).
    ``xp=np`` evaluates it on the host (for logging) without dispatching device work.
    """
    cfg = cfg.resolved()
    step = xp.asarray(step, xp.float32)
    w = cfg.warmup_steps
    warm = step / max(w, 1)
    if cfg.lr_schedule == "cosine":
        progress = xp.clip((step - w) / max(cfg.steps - w, 1), 0.0, 1.0)
        after = 0.5 * (1.0 + xp.cos(xp.pi * progress))
    else:
        after = xp.ones_like(step)
    return cfg.lr * xp.where(step < w, warm, after)


def make_optimizer(cfg: TrainConfig) -> optax.GradientTransformation:
    """Global-norm clipping, then AdamW with the run's lr schedule (torch's AdamW semantics)."""
    cfg = cfg.resolved()
    return optax.chain(
        optax.clip_by_global_norm(cfg.grad_clip),
        optax.adamw(functools.partial(lr_at, cfg=cfg), b1=cfg.b1, b2=cfg.b2, eps=cfg.eps,
                    weight_decay=cfg.weight_decay),
    )


def ema_decay(n_updates, cfg: TrainConfig, xp=jnp):
    """diffusers' EMA warm-up: 0 at the first update, then ``1 - (1 + (n-1)/γ)^-p`` ≤ max."""
    k = xp.asarray(n_updates, xp.float32) - 1.0
    value = 1.0 - (1.0 + k / cfg.ema_inv_gamma) ** (-cfg.ema_power)
    return xp.where(k <= 0, 0.0, xp.clip(value, 0.0, cfg.ema_max))


# ------------------------------------------------------------------------------------------------
# The compiled training block.
# ------------------------------------------------------------------------------------------------


# XLA debug options behind TrainConfig.fast_compile (per executable, nothing global changes).
_FAST_COMPILE = {"xla_backend_optimization_level": 0, "xla_llvm_disable_expensive_passes": True}


def _compiler_options(cfg: TrainConfig) -> Optional[dict]:
    return dict(_FAST_COMPILE) if cfg.fast_compile else None


def _mesh(devices: Optional[Sequence[jax.Device]] = None) -> Mesh:
    """1-D ``"batch"`` mesh over ``devices`` (default: all of ``jax.devices()``)."""
    return Mesh(np.asarray(jax.devices() if devices is None else devices), ("batch",))


class ParamLayout:
    """Packs a parameter pytree into one float32 vector and back (in ``tree_leaves`` order).

    The optimiser and the EMA work on that single vector: a handful of fused kernels per step
    instead of several per parameter tensor, which cuts both compile time (XLA compiles each
    fusion separately) and per-step launch overhead on accelerators.
    """

    def __init__(self, template):
        leaves, self.treedef = jax.tree_util.tree_flatten(template)
        self.shapes = [tuple(x.shape) for x in leaves]
        self.offsets = np.cumsum([0] + [int(np.prod(s)) for s in self.shapes]).tolist()
        self.size = self.offsets[-1]
        self.abstract = jax.tree_util.tree_unflatten(
            self.treedef, [jax.ShapeDtypeStruct(s, jnp.float32) for s in self.shapes])

    def ravel(self, tree, xp=jnp):
        """Pytree to a ``(size,)`` vector (``xp=np`` on the host)."""
        leaves = self.treedef.flatten_up_to(tree)
        return xp.concatenate([xp.reshape(x, (-1,)).astype(xp.float32) for x in leaves])

    def unravel(self, vec):
        """``(size,)`` vector (numpy or jax) back to the pytree."""
        parts = [vec[o:e].reshape(s) for o, e, s in zip(self.offsets[:-1], self.offsets[1:], self.shapes)]
        return jax.tree_util.tree_unflatten(self.treedef, parts)


@functools.lru_cache(maxsize=16)
def param_layout(config: PolicyConfig) -> ParamLayout:
    """The :class:`ParamLayout` of the policy's trainable parameters (shapes only, no compute)."""
    shapes = jax.eval_shape(lambda k: init_variables(config, k), jax.random.key(0))
    return ParamLayout(shapes["params"])


def init_state(cfg: TrainConfig, key: jax.Array) -> tuple[dict, dict]:
    """``(state, consts)``: the trainable state and the network's non-trainable collections.

    ``state`` holds ``step``, ``params`` (packed, see :class:`ParamLayout`), ``opt_state`` and
    (with EMA) ``ema``; every leaf is an array, so it round-trips through a checkpoint.
    """
    return _compiled_init(_arith_key(cfg))(key)


@functools.lru_cache(maxsize=16)
def _compiled_init(cfg: TrainConfig):
    # Compiled: running a U-Net's init op by op costs ~15 s of dispatch on CPU.
    return jax.jit(_init_fn(cfg), compiler_options=_compiler_options(cfg))


def _init_fn(cfg: TrainConfig):
    """The pure ``key -> (state, consts)`` behind :func:`init_state`."""
    layout = param_layout(cfg.policy)

    def init(key):
        variables = init_variables(cfg.policy, key)
        params = layout.ravel(variables["params"])
        # Buffers (ACT's fixed sinusoidal table) are not trained; they stay out of the optimiser.
        consts = {k: v for k, v in variables.items() if k != "params"}
        state = {"step": jnp.zeros((), jnp.int32), "params": params,
                 "opt_state": make_optimizer(cfg).init(params)}
        if cfg.ema:
            state["ema"] = params
        return state, consts

    return init


def state_to_tree(state, layout: ParamLayout):
    """The checkpoint layout: every packed ``(size,)`` vector (params, EMA, Adam moments)
    unpacked into the parameter tree, so tensors are named by parameter."""
    leaves, treedef = jax.tree_util.tree_flatten(state)

    def expand(x):
        if tuple(np.shape(x)) != (layout.size,):
            return x
        return layout.abstract if isinstance(x, jax.ShapeDtypeStruct) else layout.unravel(np.asarray(x))

    return jax.tree_util.tree_unflatten(treedef, [expand(x) for x in leaves])


def state_from_tree(tree, template, layout: ParamLayout):
    """Inverse of :func:`state_to_tree`, packing into ``template``'s (a fresh state's) structure."""
    leaves, treedef = jax.tree_util.tree_flatten(template)
    parts = treedef.flatten_up_to(tree)
    packed = [layout.ravel(p, np) if tuple(np.shape(t)) == (layout.size,) else p for p, t in zip(parts, leaves)]
    return jax.tree_util.tree_unflatten(treedef, packed)


def checkpoint_template(cfg: TrainConfig):
    """Shapes and dtypes of the tree a checkpoint of this run holds (for :func:`load_checkpoint`)."""
    state = jax.eval_shape(_init_fn(cfg.math_key()), jax.random.key(0))[0]
    return state_to_tree(state, param_layout(cfg.policy))


def _place(tree, sharding):
    # A trip through numpy gives fresh and restored states identical types (no weak types), so
    # both compile to the same program and a resumed run matches an uninterrupted one.
    return jax.device_put(jax.tree_util.tree_map(np.asarray, tree), sharding)


@functools.lru_cache(maxsize=16)
def _compiled_step(cfg: TrainConfig, devices: tuple):
    """The jitted ``step(state, loss_sum, consts, data, key) -> (state, loss_sum + loss)``.

    One optimiser step: draw the batch on the device, differentiate the loss, update the
    parameters and the EMA. ``state`` and ``loss_sum`` are donated, so the update happens in
    place on accelerators; the loss accumulates on the device and is read once per log block.
    Cached on the config's arithmetic (:meth:`TrainConfig.math_key`) and the devices (a tuple,
    which is also the mesh), so repeated :func:`train` calls in one process (resume, tests)
    compile once.
    """
    mesh = _mesh(devices)
    repl = NamedSharding(mesh, PartitionSpec())
    by_batch = NamedSharding(mesh, PartitionSpec("batch"))
    optimizer = make_optimizer(cfg)
    layout = param_layout(cfg.policy)
    loss_of = dp_loss if cfg.kind == "diffusion" else act_loss
    length = max(window_lengths(cfg.policy))

    def shard(x):
        # Per-sample arrays split over the devices; XLA then all-reduces the gradient.
        return jax.lax.with_sharding_constraint(x, by_batch)

    def step(state, loss_sum, consts, data, base_key):
        key = jax.random.fold_in(base_key, state["step"])
        k_batch, k_loss = jax.random.split(key)
        window = shard(gather_windows(data["positions"], data["starts"], k_batch, cfg.batch, length))

        def loss_fn(params):
            policy = _policy(cfg.policy, {"params": layout.unravel(params), **consts}, data["stats"])
            return loss_of(policy, window, k_loss, shard)

        loss, grads = jax.value_and_grad(loss_fn)(state["params"])
        updates, opt_state = optimizer.update(grads, state["opt_state"], state["params"])
        params = optax.apply_updates(state["params"], updates)
        new = {"step": state["step"] + 1, "params": params, "opt_state": opt_state}
        if "ema" in state:
            d = ema_decay(new["step"], cfg)
            new["ema"] = d * state["ema"] + (1.0 - d) * params
        return new, loss_sum + loss

    return jax.jit(step, in_shardings=repl, out_shardings=repl, donate_argnums=(0, 1),
                   compiler_options=_compiler_options(cfg))


# ------------------------------------------------------------------------------------------------
# Checkpoints: one safetensors file of named tensors plus a JSON index. Never pickled.
# ------------------------------------------------------------------------------------------------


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
    that file) second, each by tempfile + ``os.replace``; a crash at any point leaves the
    previous checkpoint intact and readable. Older tensor files are then removed.
    """
    directory = Path(directory)
    host = jax.device_get(state)
    step = int(host["step"])
    tensors = _flatten({"state": host})
    tensors["rng/key_data"] = np.asarray(jax.random.key_data(key))
    name = f"state-{step:08d}.safetensors"
    atomic_write_bytes(directory / name, st_save(tensors, metadata={"step": str(step)}))
    index = {"format": CKPT_FORMAT, "step": step, "weights": name,
             "rng_impl": str(jax.random.key_impl(key)), "tensors": sorted(tensors), **meta}
    atomic_write_bytes(directory / CKPT_META, (json.dumps(index, indent=2, sort_keys=True) + "\n").encode())
    for old in directory.glob("state-*.safetensors"):
        if old.name != name:
            old.unlink(missing_ok=True)
    return directory / name


def load_checkpoint(directory, template: dict) -> tuple[dict, jax.Array, dict]:
    """Reads the latest checkpoint into ``template``'s structure.

    Args:
      directory: the ``checkpoint`` folder.
      template: the tree to fill, e.g. :func:`checkpoint_template` (structure, shapes, dtypes;
        arrays or ``jax.ShapeDtypeStruct``).

    Returns:
      ``(state as numpy arrays, base RNG key, checkpoint.json contents)``.

    Raises:
      FileNotFoundError: no checkpoint there.
      ValueError: the files are corrupt or belong to a different run structure.
    """
    directory = Path(directory)
    meta_path = directory / CKPT_META
    if not meta_path.is_file():
        raise FileNotFoundError(f"No {CKPT_META} in {directory}.")
    meta = json.loads(meta_path.read_text())
    if meta.get("format") != CKPT_FORMAT:
        raise ValueError(f"{meta_path}: unsupported checkpoint format {meta.get('format')!r}.")
    w_path = directory / meta["weights"]
    try:
        tensors = st_load(w_path.read_bytes())
    except Exception as e:  # safetensors raises its own error type on a corrupt header
        raise ValueError(f"{w_path} is not a readable safetensors file: {e}") from None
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


# ------------------------------------------------------------------------------------------------
# Logging, plots, export.
# ------------------------------------------------------------------------------------------------


def _read_log(path: Path) -> list[dict]:
    if not path.is_file():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def _truncate_log(path: Path, step: int) -> float:
    """Drops records after ``step`` (written after the checkpoint a resume starts from).

    Returns the training wall time recorded at ``step`` (0 if none), so time keeps adding up.
    """
    records = [r for r in _read_log(path) if r["step"] <= step]
    atomic_write_bytes(path, "".join(json.dumps(r) + "\n" for r in records).encode())
    return float(records[-1]["time_s"]) if records else 0.0


def plot_losses(log_path: Path, png_path: Path) -> None:
    """Loss curve (log scale) from ``log.jsonl`` to a PNG, with matplotlib's Agg canvas."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    records = _read_log(log_path)
    fig = Figure(figsize=(6, 4), dpi=100)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    if records:
        ax.plot([r["step"] for r in records], [r["loss"] for r in records], lw=1)
        if all(r["loss"] > 0 for r in records):
            ax.set_yscale("log")
    ax.set_xlabel("step")
    ax.set_ylabel("training loss")
    ax.grid(True, alpha=0.3)
    fig.tight_layout()
    png_path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(png_path)


def _export_policy(cfg: TrainConfig, state: dict, consts: dict, stats: dict) -> Policy:
    packed = jax.device_get(state["ema"] if "ema" in state else state["params"])
    variables = {"params": param_layout(cfg.policy).unravel(packed), **jax.device_get(consts)}
    variables = jax.tree_util.tree_map(jnp.asarray, variables)
    return _policy(cfg.policy, variables, jax.tree_util.tree_map(jnp.asarray, stats))


# ------------------------------------------------------------------------------------------------
# The training loop.
# ------------------------------------------------------------------------------------------------


def _differing_keys(a: Mapping[str, Any], b: Mapping[str, Any]) -> list[str]:
    """Sorted keys whose values differ between two JSON-ready dicts, compared as JSON reads them
    back (tuples as lists), so a dict read from a file compares equal to the one that wrote it."""
    a, b = json.loads(json.dumps(a)), json.loads(json.dumps(b))
    return sorted(k for k in set(a) | set(b) if a.get(k) != b.get(k))


def _arith_key(cfg: TrainConfig) -> TrainConfig:
    """The key of the compiled init and step: the starting weights do not change the program."""
    return dataclasses.replace(cfg.math_key(), init_from=None)


def _init_policy(cfg: TrainConfig) -> Optional[Policy]:
    """The policy ``cfg.init_from`` names, checked against ``cfg.policy`` (None without one)."""
    if cfg.init_from is None:
        return None
    policy = load_pretrained(cfg.init_from)
    want = {"type": cfg.kind, **cfg.policy.to_dict()}
    have = {"type": policy.config.policy_type, **policy.config.to_dict()}
    diff = _differing_keys(want, have)
    if diff:
        raise ValueError(f"init_from={cfg.init_from!r} has a different policy config: {diff} "
                         f"(this run {[want.get(k) for k in diff]}, the weights {[have.get(k) for k in diff]}).")
    return policy


def _check_resume(meta: Mapping[str, Any], cfg: TrainConfig, data_hash: str, n_dev: int) -> None:
    """Refuses to continue a checkpoint whose arithmetic differs from this run's."""
    diff = _differing_keys(meta.get("train_config_math", {}), cfg.math_key().to_dict())
    if diff:
        raise ValueError(f"--resume: the checkpoint was trained with different settings: {diff}. "
                         "Pass the original flags (see command.txt) or use a new --out.")
    if meta.get("data_sha256") != data_hash:
        raise ValueError("--resume: the demonstration data differ from the checkpoint's.")
    if meta.get("n_devices") != n_dev:
        warnings.warn(f"Resuming a {meta.get('n_devices')}-device checkpoint on {n_dev} devices: "
                      "training continues, but not bit-identically to an uninterrupted run.")


def _next_stop(step: int, cfg: TrainConfig, end: int) -> int:
    """The next step at which to log, checkpoint or stop."""
    nxt = lambda every: (step // every + 1) * every  # noqa: E731
    return min(nxt(cfg.log_every), nxt(cfg.ckpt_every), end)


def _device_dataset(cfg: TrainConfig, data: Mapping[str, np.ndarray], sharding, stats=None):
    """Validates the demonstrations; returns ``(on-device dataset, host stats, data hash)``.

    ``stats`` (a fine-tuned policy's) replace the statistics of ``data`` when given."""
    positions, ends = _check_data(data, cfg.policy.action_dim)
    for key in cfg.policy.input_keys:
        if int(cfg.policy.input_shapes[key][0]) != positions.shape[1]:
            raise ValueError(f"input_shapes[{key!r}] must be ({positions.shape[1]},) for xy positions.")
    length = max(window_lengths(cfg.policy))
    starts = window_starts(ends, length)
    if starts.size == 0:
        raise ValueError(f"No episode is at least {length} frames long; nothing to train on.")
    if stats is None:
        stats = compute_stats(positions, cfg.policy)
    dataset = _place({"positions": positions, "starts": starts, "stats": stats}, sharding)
    return dataset, stats, _data_hash(positions, ends)


def _start_state(cfg: TrainConfig, out: Path, data_hash: str, n_dev: int, init: Optional[Policy] = None):
    """``(state, consts, base_key, prior_time)``: fresh (from ``init``'s weights when given), or
    restored from ``out/checkpoint``."""
    ckpt_dir, log_path = out / CKPT_DIR, out / LOG_NAME
    resuming = cfg.resume and (ckpt_dir / CKPT_META).is_file()
    if resuming:  # refuse a mismatched run before spending time on compilation
        _check_resume(json.loads((ckpt_dir / CKPT_META).read_text()), cfg, data_hash, n_dev)
    base_key = jax.random.key(cfg.seed)
    state, consts = init_state(cfg, jax.random.fold_in(base_key, 0))
    if resuming:
        # Restoring into the fresh structure keeps optax's state types (named tuples) intact.
        template, layout = jax.device_get(state), param_layout(cfg.policy)
        tree, base_key, meta = load_checkpoint(ckpt_dir, state_to_tree(template, layout))
        state = state_from_tree(tree, template, layout)
        return state, consts, base_key, _truncate_log(log_path, meta["step"])
    if cfg.resume:
        print(f"No checkpoint in {ckpt_dir}; starting from scratch.", file=sys.stderr)
    if init is not None:
        weights = jax.tree_util.tree_map(lambda x: jnp.asarray(x, jnp.float32), init.params["params"])
        params = param_layout(cfg.policy).ravel(weights)
        state = {**state, "params": params, **({"ema": params} if "ema" in state else {})}
    log_path.unlink(missing_ok=True)
    return state, consts, base_key, 0.0


def train(cfg: TrainConfig, data: Mapping[str, np.ndarray], out,
          devices: Optional[Sequence[jax.Device]] = None) -> Policy:
    """Trains a policy on demonstrations and exports it.

    Args:
      cfg: the run's :class:`TrainConfig`.
      data: ``{"observations": (N, 2), "episode_ends": (E,)}`` (other keys are ignored).
      out: output folder (see the module docstring for its layout).
      devices: the devices the batch is split over (default: all of ``jax.devices()``); e.g.
        ``jax.devices()[:1]`` trains on one device of a multi-device host. Not part of the
        config: the device count is recorded in the checkpoint (``n_devices``) instead.

    Returns:
      The trained float32 policy (EMA weights when ``cfg.ema``) with the data's statistics; the
      same weights are written in float16 to ``out/pretrained_model``.

    Example:
      >>> cfg = TrainConfig(policy=dp_config(down_dims=(16, 32), horizon=16, n_action_steps=15),
      ...                   steps=200, batch=64)
      >>> policy = train(cfg, load_demos("demos.npz"), Path("runs/dp"))  # doctest: +SKIP
    """
    t_start = time.monotonic()
    cfg, out = cfg.resolved(), Path(out)
    out.mkdir(parents=True, exist_ok=True)
    devices = tuple(jax.devices() if devices is None else devices)
    if not devices or len(set(devices)) != len(devices):
        raise ValueError(f"devices must be a non-empty sequence of distinct devices, got {devices}.")
    if cfg.batch % len(devices):
        raise ValueError(f"batch ({cfg.batch}) must be divisible by the number of devices ({len(devices)}).")
    repl = NamedSharding(_mesh(devices), PartitionSpec())
    init = _init_policy(cfg)
    init_stats = None if init is None else jax.tree_util.tree_map(np.asarray, init.stats)
    dataset, stats, data_hash = _device_dataset(cfg, data, repl, init_stats)
    state, consts, base_key, prior_time = _start_state(cfg, out, data_hash, len(devices), init)
    state, consts = _place(state, repl), _place(consts, repl)
    # The batch stream uses a key independent of the one that initialised the network.
    loop_key = jax.device_put(jax.random.fold_in(base_key, 1), repl)
    meta = {"train_config": cfg.to_dict(), "train_config_math": cfg.math_key().to_dict(),
            "data_sha256": data_hash, "n_devices": len(devices), "backend": jax.default_backend()}

    def checkpoint(s):
        tree = state_to_tree(jax.device_get(s), param_layout(cfg.policy))
        save_checkpoint(out / CKPT_DIR, tree, base_key, meta)

    step_fn = _compiled_step(_arith_key(cfg), devices)
    clock = lambda: prior_time + time.monotonic() - t_start  # noqa: E731
    with warnings.catch_warnings():
        # CPU cannot donate buffers; that costs memory there, not correctness.
        warnings.filterwarnings("ignore", message="Some donated buffers were not usable")
        state = _loop(cfg, step_fn, state, (consts, dataset, loop_key), out / LOG_NAME,
                      checkpoint, clock, t_start, repl)
    checkpoint(state)
    policy = _export_policy(cfg, state, consts, stats)
    save_pretrained(policy, out / "pretrained_model", dtype=np.float16)
    plot_losses(out / LOG_NAME, out / "loss.png")
    return policy


def _loop(cfg: TrainConfig, step_fn, state, args, log_path: Path, checkpoint, clock, t_start, sharding):
    """Runs steps until ``stop_at``/``steps`` or the time budget; logs and checkpoints on the way.

    Steps are dispatched asynchronously; the host waits for the device only when it reads the
    block's summed loss, once per ``log_every`` steps (and at checkpoints). ``sharding`` is the
    replicated sharding of the run's mesh (it places each block's loss accumulator).
    """
    step = int(jax.device_get(state["step"]))
    end = cfg.stop_at if cfg.stop_at is not None else cfg.steps
    sec_per_step, compiled = None, False
    bar = _progress(cfg, step)

    def over_budget(ahead: int) -> bool:
        if cfg.max_seconds is None:
            return False
        projected = time.monotonic() - t_start + ahead * (sec_per_step or 0.0)
        return projected > cfg.max_seconds

    try:
        with open(log_path, "a") as log:
            while step < end:
                n = _next_stop(step, cfg, end) - step
                # Stop before a block that would overrun the budget, not only after one.
                if over_budget(n):
                    print(f"Wall-clock budget reached at step {step}.", file=sys.stderr)
                    break
                t0 = time.monotonic()
                loss_sum = jax.device_put(np.zeros((), np.float32), sharding)
                for _ in range(n):
                    state, loss_sum = step_fn(state, loss_sum, *args)
                loss = float(loss_sum) / n  # the one host sync per block
                step += n
                # The first block includes compilation; later ones estimate the step time.
                sec_per_step = (time.monotonic() - t0) / n if compiled else None
                compiled = True
                record = {"step": step, "loss": loss, "lr": float(lr_at(step - 1, cfg, np)),
                          "time_s": round(clock(), 3)}
                log.write(json.dumps(record) + "\n")
                log.flush()
                bar.update(n)
                bar.set_postfix(loss=f"{loss:.4g}", lr=f"{record['lr']:.2e}")
                if not math.isfinite(loss):
                    raise FloatingPointError(f"Training loss is {loss} at step {step}.")
                if step % cfg.ckpt_every == 0 and step < end:
                    checkpoint(state)
    finally:
        bar.close()
    return state


def _progress(cfg: TrainConfig, initial: int):
    from tqdm.auto import tqdm

    return tqdm(total=cfg.steps, initial=initial, disable=not cfg.progress, dynamic_ncols=True,
                desc=f"train {cfg.kind}", unit="step")


# ------------------------------------------------------------------------------------------------
# Command line.
# ------------------------------------------------------------------------------------------------


def _int_list(text: str) -> tuple[int, ...]:
    try:
        return tuple(int(v) for v in text.split(",") if v.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers, got {text!r}") from None


def build_parser() -> argparse.ArgumentParser:
    """The ``python -m itps_jax.train`` argument parser."""
    p = argparse.ArgumentParser(
        prog="python -m itps_jax.train",
        description="Train a maze diffusion policy or ACT on demonstrations (npz) and export it.")
    p.add_argument("--policy", choices=("dp", "act"), required=True)
    p.add_argument("--data", type=Path, required=True, help="npz with observations and episode_ends")
    p.add_argument("--out", type=Path, required=True, help="output folder")
    run = p.add_argument_group("run")
    run.add_argument("--steps", type=int, default=20_000)
    run.add_argument("--batch", type=int, default=256)
    run.add_argument("--lr", type=float, default=None, help="peak lr (DP 1e-4, ACT 1e-5)")
    run.add_argument("--warmup", type=int, default=None, help="warm-up steps (DP 500, ACT 0)")
    run.add_argument("--lr-schedule", choices=("cosine", "constant"), default=None,
                     help="after warm-up (DP cosine, ACT constant)")
    run.add_argument("--weight-decay", type=float, default=None, help="(DP 1e-6, ACT 1e-4)")
    run.add_argument("--seed", type=int, default=0)
    run.add_argument("--ckpt-every", type=int, default=1000)
    run.add_argument("--log-every", type=int, default=100)
    run.add_argument("--ema", action=argparse.BooleanOptionalAction, default=None,
                     help="EMA of the weights, exported (default: on for DP, off for ACT)")
    run.add_argument("--max-seconds", type=float, default=None,
                     help="wall-clock budget from the start of training; stop, checkpoint and export "
                          "before exceeding it")
    run.add_argument("--stop-at", type=int, default=None, help="stop (checkpoint+export) at this step")
    run.add_argument("--resume", action="store_true", help="continue from out/checkpoint if present")
    run.add_argument("--init-from", default=None,
                     help="start from these weights (a pretrained_model folder or shipped name, e.g. "
                          "maze2d_dp) and keep their normalisation statistics: fine-tuning")
    run.add_argument("--no-progress", action="store_true", help="no progress bar")
    run.add_argument("--fast-compile", action="store_true",
                     help="XLA backend optimisation off (CPU smoke runs: compiles faster, runs slower)")
    run.add_argument("--compile-cache", type=Path, default=None,
                     help="JAX persistent compilation cache folder: a resumed invocation that finds "
                          "it skips recompiling the train step")
    dp = p.add_argument_group("diffusion policy")
    dp.add_argument("--down-dims", type=_int_list, default=(64, 128, 256))
    dp.add_argument("--step-embed", type=int, default=128)
    dp.add_argument("--kernel", type=int, default=5)
    dp.add_argument("--n-groups", type=int, default=8)
    dp.add_argument("--horizon", type=int, default=64)
    dp.add_argument("--n-obs-steps", type=int, default=2)
    dp.add_argument("--n-action-steps", type=int, default=None, help="DP 63, ACT = --chunk")
    dp.add_argument("--num-inference-steps", type=int, default=10)
    act = p.add_argument_group("ACT")
    act.add_argument("--dim-model", type=int, default=512)
    act.add_argument("--n-heads", type=int, default=8)
    act.add_argument("--ff", type=int, default=3200)
    act.add_argument("--enc-layers", type=int, default=4)
    act.add_argument("--dec-layers", type=int, default=1)
    act.add_argument("--vae-layers", type=int, default=4)
    act.add_argument("--latent-dim", type=int, default=32)
    act.add_argument("--chunk", type=int, default=100)
    act.add_argument("--kl-weight", type=float, default=10.0)
    act.add_argument("--dropout", type=float, default=0.1)
    return p


def config_from_args(args: argparse.Namespace) -> TrainConfig:
    """The :class:`TrainConfig` a parsed command line describes."""
    if args.policy == "dp":
        policy = dp_config(
            down_dims=args.down_dims, diffusion_step_embed_dim=args.step_embed, kernel_size=args.kernel,
            n_groups=args.n_groups, horizon=args.horizon, n_obs_steps=args.n_obs_steps,
            n_action_steps=63 if args.n_action_steps is None else args.n_action_steps,
            num_inference_steps=args.num_inference_steps)
    else:
        policy = act_config(
            chunk_size=args.chunk, n_action_steps=args.n_action_steps, dim_model=args.dim_model,
            n_heads=args.n_heads, dim_feedforward=args.ff, n_encoder_layers=args.enc_layers,
            n_decoder_layers=args.dec_layers, n_vae_encoder_layers=args.vae_layers,
            latent_dim=args.latent_dim, kl_weight=args.kl_weight, dropout=args.dropout)
    return TrainConfig(
        policy=policy, steps=args.steps, batch=args.batch, lr=args.lr, warmup_steps=args.warmup,
        lr_schedule=args.lr_schedule, weight_decay=args.weight_decay, ema=args.ema, seed=args.seed,
        ckpt_every=args.ckpt_every, log_every=args.log_every, max_seconds=args.max_seconds,
        stop_at=args.stop_at, resume=args.resume, progress=not args.no_progress,
        fast_compile=args.fast_compile, init_from=args.init_from)


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Entry point of ``python -m itps_jax.train``; returns the exit status."""
    argv = list(sys.argv[1:] if argv is None else argv)
    args = build_parser().parse_args(argv)
    try:
        cfg = config_from_args(args)
    except (TypeError, ValueError) as e:
        build_parser().error(str(e))
    if args.compile_cache is not None:
        # Process-wide by nature; set before anything compiles.
        jax.config.update("jax_compilation_cache_dir", str(args.compile_cache))
    args.out.mkdir(parents=True, exist_ok=True)
    command = shlex.join(["python", "-m", "itps_jax.train", *argv]) + "\n"
    cmd_path = args.out / "command.txt"
    # A resumed run appends its command, so the file lists every invocation that built the model.
    previous = cmd_path.read_text() if args.resume and cmd_path.is_file() else ""
    atomic_write_bytes(cmd_path, (previous + command).encode())
    train(cfg, load_demos(args.data), args.out)
    print(f"Exported {args.out / 'pretrained_model'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
