"""One Pallas (Triton) kernel for the U-Net's "taps → bias → GroupNorm → Mish → FiLM / residual" chain.

The ``"pallas"`` U-Net computes each convolution as a single matrix product that leaves the K
taps unsummed, ``z[b, s, k] = x[b, s] @ W_k`` (``(B, T, K, C)``), and hands ``z`` to
:func:`taps_group_norm_mish`, a kernel with one program per (sample, group): it sums the taps at
their offsets (``y_t = Σ_k z[t + k - K//2, k]``, zero outside the sequence), adds the bias,
normalises with the exact two-pass GroupNorm statistics, applies the affine parameters and Mish,
then optionally the FiLM scale/shift of the residual block's conditioning or the residual branch.
On the XLA path the same chain is 4–6 kernels, most of them tiny at the batch sizes of steering;
here it is one.

The forward pass is the Pallas kernel; the gradient is that of :func:`taps_group_norm_mish_xla`,
the same function written in ``jax.numpy``. Off a GPU the kernel runs in Pallas' interpreter
(correct, slow), which is what the CPU tests exercise.
"""

from __future__ import annotations

import functools
from typing import Optional

import jax
import jax.numpy as jnp
from jax.experimental import pallas as pl
from jax.experimental.pallas import triton as plgpu

from itps_jax.policies.conv_ops import film_and_residual, mish, shifted_sum

__all__ = ["check_shapes", "taps_group_norm_mish", "taps_group_norm_mish_xla"]


def _is_pow2(n: int) -> bool:
    return n > 0 and n & (n - 1) == 0


def check_shapes(horizon: int, channels: int, groups: int) -> None:
    """Raises ValueError unless the kernel's tile (horizon × channels/groups) is Triton-shaped."""
    if channels % groups:
        raise ValueError(f"channels {channels} must be divisible by n_groups {groups}")
    if not (_is_pow2(horizon) and _is_pow2(channels // groups) and channels // groups >= 2):
        raise ValueError(
            f"the pallas U-Net needs a power-of-two horizon and channels per group; got horizon "
            f"{horizon}, {channels} channels / {groups} groups (use impl='gemm' or 'reference')"
        )


def taps_group_norm_mish_xla(z, bias, gamma, beta, groups: int, eps: float = 1e-5,
                             film=None, residual=None, residual_bias=None, taps=None, residual_tap=None):
    """The fused chain in ``jax.numpy`` (the kernel's specification and its gradient).

    Args:
      z: ``(B, T, K', C)`` per-tap products of a same-padded convolution; its first ``taps`` are
        the convolution's (all K' by default; the others, e.g. a residual 1×1 convolution's
        product from the same GEMM, are ignored here).
      bias, gamma, beta: ``(C,)`` convolution bias and GroupNorm scale and offset.
      groups: GroupNorm groups.
      eps: GroupNorm epsilon.
      film: optional FiLM conditioning, ``(B, 2C)`` = ``[scale | shift]`` (the residual block's
        ``cond_encoder`` output as is) for ``scale * mish(...) + shift``, or ``(B, C)`` = shift.
      residual: optional ``(B, T, C)`` added last, or ``(B, T, K'', C)`` whose tap
        ``residual_tap`` is added (read in place: no slice of the GEMM's output is copied),
      residual_bias: optional ``(C,)`` added with it (the bias of a 1×1 residual convolution).
      taps: how many leading taps of ``z`` to sum (default: all).
      residual_tap: see ``residual``.

    Returns:
      ``(B, T, C)`` in ``z``'s dtype.
    """
    b, t, k, c = z.shape
    taps = k if taps is None else taps
    if residual_tap is not None:
        residual = residual[:, :, residual_tap]
    y = shifted_sum(z[:, :, :taps].astype(jnp.float32)) + bias.astype(jnp.float32)
    yg = y.reshape(b, t, groups, c // groups)
    mean = jnp.mean(yg, axis=(1, 3), keepdims=True)
    var = jnp.mean(jnp.square(yg - mean), axis=(1, 3), keepdims=True)
    y = ((yg - mean) * jax.lax.rsqrt(var + eps)).reshape(b, t, c) * gamma + beta
    y = mish(y)
    return film_and_residual(y, film, residual, residual_bias).astype(z.dtype)


def _kernel(z_ref, bias_ref, gamma_ref, beta_ref, *refs, horizon, taps, width, channels, eps, film,
            residual, residual_tap, residual_bias):
    out_ref = refs[-1]
    b, g = pl.program_id(0), pl.program_id(1)
    t = jnp.arange(horizon)
    c = g * width + jnp.arange(width)
    acc = jnp.zeros((horizon, width), jnp.float32)
    for k in range(taps):
        rows = t + (k - taps // 2)
        inside = (rows >= 0) & (rows < horizon)
        rows = jnp.clip(rows, 0, horizon - 1)
        zk = plgpu.load(z_ref.at[b, rows[:, None], k, c[None, :]], mask=inside[:, None], other=0.0)
        acc += zk.astype(jnp.float32)
    acc += plgpu.load(bias_ref.at[c])[None, :].astype(jnp.float32)
    n = horizon * width
    mean = jnp.sum(acc) / n
    d = acc - mean
    var = jnp.sum(d * d) / n
    y = d * jax.lax.rsqrt(var + eps)
    y = y * plgpu.load(gamma_ref.at[c])[None, :] + plgpu.load(beta_ref.at[c])[None, :]
    y = mish(y)
    refs = list(refs[:-1])
    if film:  # "scale" or "shift"
        film_ref = refs.pop(0)
        if film == "scale":
            scale = plgpu.load(film_ref.at[b, c])[None, :].astype(jnp.float32)
            y = scale * y + plgpu.load(film_ref.at[b, channels + c])[None, :].astype(jnp.float32)
        else:
            y = y + plgpu.load(film_ref.at[b, c])[None, :].astype(jnp.float32)
    if residual:
        res_ref = refs.pop(0)
        at = (b, t[:, None], c[None, :]) if residual_tap is None else (b, t[:, None], residual_tap, c[None, :])
        y = y + plgpu.load(res_ref.at[at]).astype(jnp.float32)
    if residual_bias:
        y = y + plgpu.load(refs.pop(0).at[c])[None, :].astype(jnp.float32)
    plgpu.store(out_ref.at[b, t[:, None], c[None, :]], y.astype(out_ref.dtype))


def _interpret() -> bool:
    """Whether Pallas runs interpreted (anywhere but on a GPU)."""
    return jax.default_backend() != "gpu"


def _film_kind(film, batch: int, channels: int):
    """How a kernel applies ``film``: ``"scale"`` ((B, 2C) ``[scale | shift]``), ``"shift"``
    ((B, C)) or None; any other shape is refused."""
    if film is None:
        return None
    if film.shape not in ((batch, channels), (batch, 2 * channels)):
        raise ValueError(f"film must have shape ({batch}, {channels}) or ({batch}, {2 * channels}), got {film.shape}")
    return "scale" if film.shape[-1] == 2 * channels else "shift"


def _pallas(z, bias, gamma, beta, film, residual, residual_bias, groups, eps, taps, residual_tap):
    b, t, k, c = z.shape
    check_shapes(t, c, groups)
    film_kind = _film_kind(film, b, c)
    if taps is not None and not 1 <= taps <= k:
        raise ValueError(f"taps must be in [1, {k}] for z of shape {z.shape}, got {taps}")
    if residual is not None:
        want = (b, t, c) if residual_tap is None else (b, t, residual.shape[2], c)
        if residual.shape != want or (residual_tap is not None and not 0 <= residual_tap < want[2]):
            raise ValueError(f"residual of shape {residual.shape} (tap {residual_tap}) does not fit "
                             f"an output of shape {(b, t, c)}")
    extra = [a for a in (film, residual, residual_bias) if a is not None]
    body = functools.partial(
        _kernel, horizon=t, taps=k if taps is None else taps, width=c // groups, channels=c, eps=eps,
        film=film_kind, residual=residual is not None, residual_tap=residual_tap,
        residual_bias=residual_bias is not None)
    return pl.pallas_call(
        body,
        out_shape=jax.ShapeDtypeStruct((b, t, c), z.dtype),
        grid=(b, groups),
        interpret=_interpret(),
        # Triton explicitly: some JAX versions default GPU Pallas calls to Mosaic GPU.
        compiler_params=plgpu.CompilerParams(),
        name="taps_group_norm_mish",
    )(z, bias, gamma, beta, *extra)


@functools.partial(jax.custom_vjp, nondiff_argnums=(7, 8, 9, 10))
def _fused(z, bias, gamma, beta, film, residual, residual_bias, groups, eps, taps, residual_tap):
    return _pallas(z, bias, gamma, beta, film, residual, residual_bias, groups, eps, taps, residual_tap)


def _fused_fwd(*args):
    return _pallas(*args), args[:7]


def _fused_bwd(groups, eps, taps, residual_tap, saved, ct):
    def f(z, bias, gamma, beta, film, residual, residual_bias):
        return taps_group_norm_mish_xla(z, bias, gamma, beta, groups, eps, film, residual, residual_bias,
                                        taps, residual_tap)

    return jax.vjp(f, *saved)[1](ct)


_fused.defvjp(_fused_fwd, _fused_bwd)


def taps_group_norm_mish(z, bias, gamma, beta, groups: int, eps: float = 1e-5,
                         film: Optional[jax.Array] = None, residual: Optional[jax.Array] = None,
                         residual_bias: Optional[jax.Array] = None, taps: Optional[int] = None,
                         residual_tap: Optional[int] = None):
    """:func:`taps_group_norm_mish_xla` as one Pallas kernel (same arguments and result).

    Raises:
      ValueError: unless the horizon and the channels per group are powers of two, if ``film``
        has neither ``C`` nor ``2C`` channels, or if ``taps``/``residual`` do not fit ``z``.
    """
    return _fused(z, bias, gamma, beta, film, residual, residual_bias, groups, eps, taps, residual_tap)


# --- Whole convolution in one kernel ------------------------------------------------------------
