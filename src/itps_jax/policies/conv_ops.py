"""XLA building blocks of the U-Net's GEMM formulation (``unet_impl`` ``"gemm"`` and ``"pallas"``).

A same-padded convolution is computed as one matrix product that leaves its K taps unsummed,
``z[b, s, k] = x[b, s] @ W_k`` (:func:`taps_side_by_side` lays the kernel out for it), then
:func:`shifted_sum` adds the taps at their offsets. :func:`film_and_residual` is the residual
block's tail and :func:`mish` the activation; all are plain ``jax.numpy`` (the Pallas kernel in
:mod:`itps_jax.policies.pallas_group_norm` uses them too).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

__all__ = ["film_and_residual", "mish", "shift_time", "shifted_sum", "taps_side_by_side"]


def mish(x: jax.Array) -> jax.Array:
    """PyTorch's Mish, ``x tanh(softplus(x))``, with one exp and one division.

    ``tanh(log(1 + e)) = n / (n + 2)`` with ``n = e (e + 2)``, ``e = exp(x)``: as accurate as the
    three-transcendental form (max relative error 3e-7 in float32) and ~2.7x cheaper on CPU, where
    Mish was ~30% of a U-Net evaluation. Above 20, ``n / (n + 2)`` is 1 in float32 (and torch's
    softplus is the identity), so ``x`` is returned there and ``exp`` never overflows. Only
    ``jax.numpy`` ops that Triton lowers, so the kernel below uses it too.
    """
    e = jnp.exp(jnp.minimum(x, 20.0))
    n = e * (e + 2.0)
    return jnp.where(x > 20.0, x, x * (n / (n + 2.0)))


def shift_time(z: jax.Array, d: int) -> jax.Array:
    """``out[:, t] = z[:, t - d]``, zero where ``t - d`` falls outside the sequence (B, T, …)."""
    if d == 0:
        return z
    pad = [(0, 0)] * z.ndim
    pad[1] = (d, 0) if d > 0 else (0, -d)
    zp = jnp.pad(z, pad)
    return zp[:, : z.shape[1]] if d > 0 else zp[:, -d:]


def taps_side_by_side(kernel: jax.Array) -> jax.Array:
    """A (K, C_in, C_out) kernel as the (C_in, K·C_out) matrix ``[W_0 | … | W_{K-1}]``: one GEMM
    of the input with it gives every tap's product, ``z`` for :func:`shifted_sum`."""
    return kernel.transpose(1, 0, 2).reshape(kernel.shape[1], -1)


def shifted_sum(z: jax.Array) -> jax.Array:
    """``y_t = Σ_k z[t + k - K//2, k]`` (zero outside the sequence): per-tap products ``z``
    (B, T, K, C) of a same-padded convolution summed into its output (B, T, C)."""
    k = z.shape[2]
    return sum(shift_time(z[:, :, j], k // 2 - j) for j in range(k))


def film_and_residual(y, film=None, residual=None, residual_bias=None):
    """The residual block's tail on a conv block's output ``y`` (B, T, C).

    ``film`` is the cond encoder's output, ``(B, 2C)`` = ``[scale | shift]`` (the reference's
    order) giving ``scale * y + shift``, or ``(B, C)`` giving ``y + shift``; then
    ``+ residual (+ residual_bias)``. Mixed dtypes promote as in ``jax.numpy``.
    """
    c = y.shape[-1]
    if film is not None:
        film = film[:, None]
        y = film[..., :c] * y + film[..., c:] if film.shape[-1] == 2 * c else y + film
    if residual is not None:
        y = y + residual
    if residual_bias is not None:
        y = y + residual_bias
    return y
