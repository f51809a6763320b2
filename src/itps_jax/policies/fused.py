"""GPU kernels for the U-Net's "convolution → bias → GroupNorm → Mish → FiLM / residual" chain.

The ``"pallas"`` U-Net computes each convolution as a single matrix product that leaves the K
taps unsummed, ``z[b, s, k] = x[b, s] @ W_k`` (``(B, T, K, C)``), and hands ``z`` to
:func:`taps_group_norm_mish`, a Pallas (Triton) kernel with one program per (sample, group): it
sums the taps at their offsets (``y_t = Σ_k z[t + k - K//2, k]``, zero outside the sequence),
adds the bias, normalises with the exact two-pass GroupNorm statistics, applies the affine
parameters and Mish, then optionally the FiLM scale/shift of the residual block's conditioning or
the residual branch. On the XLA path the same chain is 4–6 kernels, most of them tiny at the
batch sizes of steering; here it is one.

The forward pass is the Pallas kernel; the gradient is that of :func:`taps_group_norm_mish_xla`,
the same function written in ``jax.numpy``. Off a GPU the kernel runs in Pallas' interpreter
(correct, slow), which is what the CPU tests exercise. :func:`mish` is the U-Net's activation
for both paths.

:func:`conv_group_norm_mish` (the ``"fused"`` U-Net) goes one step further: the convolution
runs inside the kernel too, each program multiplying the time-shifted input rows of whole
samples by the taps for whole GroupNorm groups (:func:`conv_tile`), so a conv block is one
kernel and no per-tap products are written out.
"""

from __future__ import annotations

import functools
from typing import Optional

import jax
import jax.numpy as jnp
from jax.experimental import pallas as pl
from jax.experimental.pallas import triton as plgpu

__all__ = ["taps_group_norm_mish", "taps_group_norm_mish_xla", "conv_group_norm_mish", "conv_group_norm_mish_xla",
           "conv_tile", "check_shapes", "film_and_residual", "mish", "shift_time", "shifted_sum", "taps_side_by_side"]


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


def conv_group_norm_mish_xla(x, kernel, bias, gamma, beta, groups: int, eps: float = 1e-5, film=None,
                             residual=None, residual_kernel=None, residual_bias=None):
    """Same-padded convolution → bias → GroupNorm → Mish → FiLM → residual, in ``jax.numpy``.

    The specification (and the gradient) of :func:`conv_group_norm_mish`.

    Args:
      x: ``(B, T, C_in)`` input.
      kernel: ``(K, C_in, C)`` convolution kernel (odd K), ``bias`` ``(C,)``.
      gamma, beta: ``(C,)`` GroupNorm scale and offset; ``groups``, ``eps`` its groups and epsilon.
      film: optional ``(B, 2C)`` ``[scale | shift]`` or ``(B, C)`` shift (see :func:`film_and_residual`).
      residual: optional ``(B, T, C_r)`` added last; with ``residual_kernel`` ``(C_r, C)`` it is
        first multiplied by it (a 1×1 residual convolution), and ``residual_bias`` ``(C,)`` added.

    Returns:
      ``(B, T, C)`` in ``x``'s dtype.
    """
    b, t, c_in = x.shape
    k, _, c = kernel.shape
    z = jnp.dot(x.reshape(b * t, c_in), taps_side_by_side(kernel)).reshape(b, t, k, c)
    if residual_kernel is not None:
        residual = jnp.dot(residual.reshape(b * t, -1), residual_kernel).reshape(b, t, c)
    return taps_group_norm_mish_xla(z, bias, gamma, beta, groups, eps, film, residual, residual_bias)


def conv_tile(batch: int, horizon: int, channels: int, groups: int, rows: int = 64, cols: int = 64):
    """``(samples, groups)`` per program of :func:`conv_group_norm_mish`: whole GroupNorm groups.

    A program's tile is ``samples × horizon`` rows by ``groups × C/groups`` channels, so it holds
    every value its groups' statistics need; it aims at ``rows`` × ``cols`` and at least 16 rows
    (Triton's smallest matrix-multiply tile; the caller pads the batch to a multiple of samples).
    """
    width = channels // groups
    s = 1
    while s * 2 * horizon <= rows and batch % (s * 2) == 0:
        s *= 2
    while s * horizon < 16:
        s *= 2
    g = 1
    while g * 2 * width <= cols and groups % (g * 2) == 0:
        g *= 2
    return s, g


def _dot_precision(dtype):
    """Triton's float32 products as XLA's: TF32 unless JAX's default matmul precision says higher."""
    if (dtype != jnp.float32 or _interpret()
            or jax.config.jax_default_matmul_precision in ("highest", "float32")):
        return None  # bf16: tensor cores anyway; float32 at "highest" (or interpreted): exact
    return jax.lax.DotAlgorithmPreset.TF32_TF32_F32


def _conv_kernel(x_ref, w_ref, bias_ref, gamma_ref, beta_ref, *refs, horizon, samples, width, gpp,
                 c_in, block_k, eps, film, residual, c_res, res_block_k):
    out_ref = refs[-1]
    refs = list(refs[:-1])
    i, j = pl.program_id(0), pl.program_id(1)
    taps = w_ref.shape[0]
    bm, bn = samples * horizon, gpp * width
    rows = i * bm + jnp.arange(bm)
    t = jax.lax.rem(rows, horizon)  # lax, not %: jnp's floor-mod sign fix-up does not lower
    n_rows = x_ref.shape[0]
    cols = j * bn + jnp.arange(bn)
    chunks = -(-c_in // block_k)
    precision = _dot_precision(x_ref.dtype)

    def k_block(c0, width, total):
        """Channel indices of a K block and their mask (None when blocks tile the channels
        exactly: an unclamped ``c0 + arange`` keeps the loads contiguous, so Triton vectorises
        and pipelines them; a clamped index made them 2-byte loads, ptxas for sm_90a)."""
        ks = c0 + jnp.arange(width)
        if total % width == 0:
            return ks, None
        return jnp.minimum(ks, total - 1), ks < total

    def step(n, acc):
        k, c0 = jax.lax.div(n, chunks), jax.lax.rem(n, chunks) * block_k
        src = t + k - taps // 2
        ks, ok_k = k_block(c0, block_k, c_in)
        ok = ((src >= 0) & (src < horizon))[:, None]
        r = jnp.clip(rows + k - taps // 2, 0, n_rows - 1)
        a = plgpu.load(x_ref.at[r[:, None], ks[None, :]], mask=ok if ok_k is None else ok & ok_k[None, :],
                       other=0.0)
        w = plgpu.load(w_ref.at[k, ks[:, None], cols[None, :]],
                       **({} if ok_k is None else dict(mask=ok_k[:, None], other=0.0)))
        return acc + jnp.dot(a, w, precision=precision, preferred_element_type=jnp.float32)

    acc = jax.lax.fori_loop(0, taps * chunks, step, jnp.zeros((bm, bn), jnp.float32))
    acc += plgpu.load(bias_ref.at[cols])[None, :].astype(jnp.float32)
    y = acc.reshape(samples, horizon, gpp, width)
    n = horizon * width
    mean = jnp.sum(y, axis=(1, 3), keepdims=True) / n
    d = y - mean
    var = jnp.sum(d * d, axis=(1, 3), keepdims=True) / n
    y = (d * jax.lax.rsqrt(var + eps)).reshape(bm, bn)
    y = y * plgpu.load(gamma_ref.at[cols])[None, :] + plgpu.load(beta_ref.at[cols])[None, :]
    y = mish(y)
    sample = jax.lax.div(rows, horizon)[:, None]
    if film:
        film_ref = refs.pop(0)
        if film == "scale":
            channels = film_ref.shape[1] // 2
            y = (plgpu.load(film_ref.at[sample, cols[None, :]]).astype(jnp.float32) * y
                 + plgpu.load(film_ref.at[sample, channels + cols[None, :]]).astype(jnp.float32))
        else:
            y = y + plgpu.load(film_ref.at[sample, cols[None, :]]).astype(jnp.float32)
    if residual == "add":
        y = y + plgpu.load(refs.pop(0).at[rows[:, None], cols[None, :]]).astype(jnp.float32)
    elif residual == "conv":
        res_ref, rw_ref = refs.pop(0), refs.pop(0)

        def res_step(n, acc):
            ks, ok_k = k_block(n * res_block_k, res_block_k, c_res)
            masked = {} if ok_k is None else dict(mask=ok_k[None, :], other=0.0)
            a = plgpu.load(res_ref.at[rows[:, None], ks[None, :]], **masked)
            masked = {} if ok_k is None else dict(mask=ok_k[:, None], other=0.0)
            w = plgpu.load(rw_ref.at[ks[:, None], cols[None, :]], **masked)
            return acc + jnp.dot(a, w, precision=precision, preferred_element_type=jnp.float32)

        # accumulated onto y itself: one (bm, bn) accumulator live, not two (bf16, 64 x 64 tiles,
        # sm_90a: 247-255 -> 112-122 registers per thread; benchmarks.triton_offline)
        y = jax.lax.fori_loop(0, -(-c_res // res_block_k), res_step, y)
    if refs:  # residual bias
        y = y + plgpu.load(refs.pop(0).at[cols])[None, :].astype(jnp.float32)
    plgpu.store(out_ref.at[rows[:, None], cols[None, :]], y.astype(out_ref.dtype))


def _block_k(c: int, cap: int = 64) -> int:
    """Input channels per matrix-multiply step: a power of two in [16, cap], no wider than needed."""
    k = 16
    while k < cap and k < c:
        k *= 2
    return k


def _conv_pallas(x, kernel, bias, gamma, beta, film, residual, residual_kernel, residual_bias, groups, eps,
                 tile, block_k, num_warps, num_stages):
    b, t, c_in = x.shape
    k, c_in_w, c = kernel.shape
    check_shapes(t, c, groups)
    if c_in_w != c_in or k % 2 == 0 or bias.shape != (c,):
        raise ValueError(f"kernel {kernel.shape} / bias {bias.shape} do not fit an odd-K conv of x {x.shape}")
    film_kind = _film_kind(film, b, c)
    if residual is not None:
        c_r = residual.shape[-1]
        ok = residual.shape[:2] == (b, t) and (
            residual_kernel.shape == (c_r, c) if residual_kernel is not None else c_r == c)
        if not ok:
            raise ValueError(f"residual {residual.shape} (kernel "
                             f"{None if residual_kernel is None else residual_kernel.shape}) does not fit {(b, t, c)}")
    elif residual_kernel is not None:
        raise ValueError("residual_kernel needs a residual input")
    samples, gpp = tile or conv_tile(b, t, c, groups)
    if not (_is_pow2(samples) and _is_pow2(gpp) and groups % gpp == 0 and samples * t >= 16):
        raise ValueError(f"tile {(samples, gpp)}: powers of two, groups per program dividing {groups}, "
                         f"and at least 16 rows ({samples} x {t}) needed")
    pad = -b % samples
    if pad:  # whole programs: zero samples at the end (their statistics are finite and dropped)
        x = jnp.pad(x, ((0, pad), (0, 0), (0, 0)))
        film = None if film is None else jnp.pad(film, ((0, pad), (0, 0)))
        residual = None if residual is None else jnp.pad(residual, ((0, pad), (0, 0), (0, 0)))
    bp = b + pad
    c_res = 0 if residual is None else residual.shape[-1]
    extra = [] if film is None else [film]
    kind = None
    if residual is not None:
        extra.append(residual.reshape(bp * t, -1))
        kind = "add"
        if residual_kernel is not None:
            extra.append(residual_kernel.astype(x.dtype))
            kind = "conv"
    if residual_bias is not None:
        extra.append(residual_bias)
    body = functools.partial(
        _conv_kernel, horizon=t, samples=samples, width=c // groups, gpp=gpp, c_in=c_in,
        block_k=block_k or _block_k(c_in), eps=eps, film=film_kind, residual=kind, c_res=c_res,
        res_block_k=_block_k(c_res))
    out = pl.pallas_call(
        body,
        out_shape=jax.ShapeDtypeStruct((bp * t, c), x.dtype),
        grid=(bp // samples, groups // gpp),
        interpret=_interpret(),
        compiler_params=plgpu.CompilerParams(num_warps=num_warps, num_stages=num_stages),
        name="conv_group_norm_mish",
    )(x.reshape(bp * t, c_in), kernel.astype(x.dtype), bias, gamma, beta, *extra)
    return out.reshape(bp, t, c)[:b]


@functools.partial(jax.custom_vjp, nondiff_argnums=(9, 10, 11, 12, 13, 14))
def _conv_fused(x, kernel, bias, gamma, beta, film, residual, residual_kernel, residual_bias, groups, eps,
                tile, block_k, num_warps, num_stages):
    return _conv_pallas(x, kernel, bias, gamma, beta, film, residual, residual_kernel, residual_bias, groups,
                        eps, tile, block_k, num_warps, num_stages)


def _conv_fused_fwd(*args):
    return _conv_pallas(*args), args[:9]


def _conv_fused_bwd(groups, eps, tile, block_k, num_warps, num_stages, saved, ct):
    def f(*a):
        return conv_group_norm_mish_xla(*a[:5], groups, eps, *a[5:])

    return jax.vjp(f, *saved)[1](ct)


_conv_fused.defvjp(_conv_fused_fwd, _conv_fused_bwd)


def conv_group_norm_mish(x, kernel, bias, gamma, beta, groups: int, eps: float = 1e-5,
                         film: Optional[jax.Array] = None, residual: Optional[jax.Array] = None,
                         residual_kernel: Optional[jax.Array] = None,
                         residual_bias: Optional[jax.Array] = None, *, tile=None, block_k=None,
                         num_warps: int = 4, num_stages: int = 2):
    """:func:`conv_group_norm_mish_xla` as one Pallas kernel: the convolution too.

    One program per ``samples × groups`` tile (:func:`conv_tile`) multiplies the K time-shifted
    input rows by the kernel's taps, accumulating in float32, then runs the whole chain on its
    tile (the 1×1 residual convolution included) and writes the block's output once.

    Raises:
      ValueError: unless the horizon and the channels per group are powers of two, or if the
        kernel, ``film`` or ``residual`` do not fit ``x``.
    """
    return _conv_fused(x, kernel, bias, gamma, beta, film, residual, residual_kernel, residual_bias, groups,
                       eps, tile, block_k, num_warps, num_stages)
