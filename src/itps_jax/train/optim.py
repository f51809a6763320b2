"""The optimiser: learning-rate schedule, AdamW with clipping, and the EMA of the weights."""

from __future__ import annotations

import functools

import jax.numpy as jnp
import optax

from itps_jax.train.config import TrainConfig

__all__ = ["lr_at", "make_optimizer", "ema_decay"]


def lr_at(step, cfg: TrainConfig, xp=jnp):
    """Learning rate of (0-based) step ``step``: linear warm-up, then cosine to 0 or constant.

    The cosine follows diffusers' ``get_cosine_schedule_with_warmup`` (LeRobot's DP scheduler).
    ``xp=np`` evaluates it on the host (for logging) without dispatching device work.

    Example:
      >>> import numpy as np
      >>> float(lr_at(0, TrainConfig(), np))
      0.0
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
