"""Flax port of the 1-D conditional U-Net used by LeRobot's DiffusionPolicy.

The network follows Chi et al., "Diffusion Policy" (``DiffusionConditionalUnet1d`` in LeRobot): a
temporal U-Net over the action sequence whose residual blocks are modulated (FiLM) by the
diffusion-step embedding concatenated with a global observation conditioning vector.

Internally everything runs in NWC layout, ``(batch, time, channels)``, which is also the public
layout, so no transposes are needed at the boundary. Submodule names mirror the PyTorch module
names with ``.`` replaced by ``_`` (``down_modules.0.1.conv1.block.0`` becomes
``down_modules_0_1/conv1/block_0``), which makes the state-dict mapping a mechanical rename plus a
per-kind weight-layout transpose.
"""

from __future__ import annotations

import functools
import math
import re
from collections.abc import Mapping
from typing import Any, Optional

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from itps_jax.policies import conv_ops
from itps_jax.policies.conv_ops import mish as _mish
from itps_jax.policies.pallas_group_norm import taps_group_norm_mish

__all__ = ["IMPLS", "OBJECT_TOKENS", "ConditionalUnet1D", "gemm_weights", "params_from_state_dict",
           "params_to_state_dict"]


def _sinusoidal_embedding(t: jax.Array, dim: int) -> jax.Array:
    """Diffusion-step embedding ``concat(sin(t f), cos(t f))``, computed in float32.

    Args:
        t: Timesteps, shape (B,).
        dim: Embedding size (even).

    Returns:
        Array of shape (B, dim).
    """
    half = dim // 2
    # (half - 1) in the denominator, not half: this is what the reference does, so the last
    # frequency is exactly 1/10000.
    freq = jnp.exp(-math.log(10000.0) * jnp.arange(half, dtype=jnp.float32) / (half - 1))
    emb = t.astype(jnp.float32)[:, None] * freq[None, :]
    return jnp.concatenate([jnp.sin(emb), jnp.cos(emb)], axis=-1)


IMPLS = ("reference", "gemm", "pallas")
#: GroupNorm groups of the final conv block, fixed as in LeRobot's ``DiffusionConditionalUnet1d``.
FINAL_BLOCK_GROUPS = 8


class _Conv1d(nn.Module):
    """``torch.nn.Conv1d`` with same padding in NWC, parameters laid out as ``flax.linen.Conv``'s.

    ``impl="reference"`` is XLA's convolution (what ``nn.Conv`` runs). ``impl="gemm"`` computes
    the same sum as one matrix product and a shifted sum: ``Z = x @ [W_0 | … | W_{K-1}]`` gives
    every tap's contribution for every input step, and ``y_t = b + Σ_k Z[t + k - K//2, k]``.
    The product is a single GEMM (cuBLAS on a GPU, far faster than a small-batch convolution
    there) and the shifted sum is elementwise, so XLA fuses it into whatever reads ``y``.
    """

    features: int
    kernel_size: int
    impl: str = "reference"
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array, taps: bool = False, extra: Optional[jax.Array] = None):
        """``y`` (B, T, features); with ``taps``, the unsummed ``(Z (B, T, K, features), bias)``.

        ``extra`` (C_in, features), with ``taps``: one more matrix the same GEMM applies to ``x``
        (a residual 1×1 convolution's), returned as ``Z``'s tap ``K``.
        """
        k, c_in = self.kernel_size, x.shape[-1]
        kernel, bias = _conv_params(self, k, c_in, self.features)
        x, kernel, bias = x.astype(self.dtype), kernel.astype(self.dtype), bias.astype(self.dtype)
        if self.impl == "reference":
            pad = k // 2
            y = jax.lax.conv_general_dilated(
                x, kernel, (1,), [(pad, pad)], dimension_numbers=("NWC", "WIO", "NWC"))
            return y + bias
        batch, horizon = x.shape[:2]
        if k == 1 and not taps:
            return _gemm(self, x.reshape(batch * horizon, c_in), kernel[0]).reshape(batch, horizon, -1) + bias
        if extra is not None:
            if not taps or extra.shape != (c_in, self.features):
                raise ValueError(f"extra must be a ({c_in}, {self.features}) matrix, with taps=True")
            kernel = jnp.concatenate([kernel, extra.astype(self.dtype)[None]], 0)
        w = _prepared(self, lambda: conv_ops.taps_side_by_side(kernel))
        z = _gemm(self, x.reshape(batch * horizon, c_in), w).reshape(batch, horizon, -1, self.features)
        return (z, bias) if taps else conv_ops.shifted_sum(z) + bias


def _gemm(module: nn.Module, x: jax.Array, w: jax.Array) -> jax.Array:
    """``x (M, K) @ w (K, N)`` for a gemm/pallas layer: float32 products for ``impl="gemm"``.

    With bfloat16 parameters the ``"gemm"`` U-Net multiplies bfloat16 operands into float32
    and keeps every elementwise step (shifted sum, GroupNorm, Mish, FiLM, residual) in float32;
    only the GEMM inputs are rounded. XLA:CPU runs such matmuls on the AMX bf16 units (2.8-4.6x
    its float32 GEMM rate at the U-Net's shapes on a 2-core Sapphire Rapids Xeon), while a
    bfloat16-output matmul falls back to a path slower than float32. The ``"pallas"`` GEMMs
    return the compute dtype: their kernel reads the products and accumulates in float32.
    """
    return jnp.dot(x, w, preferred_element_type=jnp.float32 if module.impl == "gemm" else None)


def _conv_params(module: nn.Module, k: int, c_in: int, c_out: int) -> tuple[jax.Array, jax.Array]:
    """A convolution's float32 ``kernel`` (K, C_in, C_out) and ``bias`` (C_out,), as ``nn.Conv``'s."""
    return (module.param("kernel", nn.initializers.lecun_normal(), (k, c_in, c_out), jnp.float32),
            module.param("bias", nn.initializers.zeros, (c_out,), jnp.float32))


class _ConvParams(nn.Module):
    """A ``_Conv1d``'s parameters alone, for a caller that applies them inside another GEMM."""

    features: int
    kernel_size: int

    @nn.compact
    def __call__(self, c_in: int) -> tuple[jax.Array, jax.Array]:
        return _conv_params(self, self.kernel_size, c_in, self.features)


def _prepared(module: nn.Module, rearrange) -> jax.Array:
    """A layer's GEMM-layout weight, from the ``"gemm_weights"`` collection when it holds one.

    The rearrangement is a transpose, i.e. a kernel launch per layer per evaluation if left
    inside a sampler's loop (XLA does not hoist it); :func:`gemm_weights` computes the whole
    collection once, outside, and without it the layer rearranges its own kernel.
    """
    if module.has_variable("gemm_weights", "w"):
        return module.get_variable("gemm_weights", "w")
    return rearrange()


def _pair_weight(kernel: jax.Array) -> jax.Array:
    """A (3, C_in, C) strided kernel as ``[[W_1, 0], [W_2, W_0]]`` for input pairs ``[x_2t | x_2t+1]``."""
    zero = jnp.zeros_like(kernel[0])
    return jnp.concatenate([jnp.concatenate([kernel[1], zero], 1),
                            jnp.concatenate([kernel[2], kernel[0]], 1)], 0)


class _Downsample1d(nn.Module):
    """``torch.nn.Conv1d(c, c, 3, stride=2, padding=1)``, parameters as ``flax.linen.Conv``'s.

    ``impl="reference"`` is XLA's strided convolution. Otherwise the input is read as pairs
    ``[x_2t | x_2t+1]`` (B, T/2, 2C) and multiplied once by ``[[W_1, 0], [W_2, W_0]]``, giving
    ``P_0 = x_2t W_1 + x_2t+1 W_2`` and ``P_1 = x_2t+1 W_0``; then ``y_t = P_0[t] + P_1[t-1] + b``.
    """

    features: int
    impl: str = "reference"
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        c_in = x.shape[-1]
        kernel, bias = _conv_params(self, 3, c_in, self.features)
        x, kernel, bias = x.astype(self.dtype), kernel.astype(self.dtype), bias.astype(self.dtype)
        if self.impl == "reference":
            y = jax.lax.conv_general_dilated(
                x, kernel, (2,), [(1, 1)], dimension_numbers=("NWC", "WIO", "NWC"))
            return y + bias

        b, t = x.shape[:2]
        p = _gemm(self, x.reshape(b * (t // 2), 2 * c_in), _prepared(self, lambda: _pair_weight(kernel)))
        p = p.reshape(b, t // 2, 2, self.features)
        return p[:, :, 0] + conv_ops.shift_time(p[:, :, 1], 1) + bias


_RESIDUAL_BLOCK_RE = re.compile(r"^(down_modules_\d+_[01]|mid_modules_\d+|up_modules_\d+_[01])$")


def gemm_weights(module: "ConditionalUnet1D", variables: dict) -> dict:
    """``variables`` plus the ``"gemm_weights"`` collection for a ``"gemm"``/``"pallas"`` module.

    The one-time weight preparation, as an explicit pure function of the parameters: every K-tap
    convolution's kernel side by side (``[W_0 | … | W_{K-1}]``; for ``"pallas"`` a width-changing
    residual block's 1×1 residual kernel rides along as one more tap of its first convolution),
    the strided down-sampling kernels as pair weights and the transposed up-sampling kernels side
    by side, in the module's compute dtype. Pass the result to ``module.apply`` in place of
    ``variables``; a ``"reference"`` module needs nothing and gets ``variables`` back.

    Example:
      >>> prepared = gemm_weights(unet.clone(impl="gemm"), variables)  # doctest: +SKIP
    """
    if module.impl == "reference":
        return variables
    dt = module.dtype
    params = variables["params"]
    out: dict = {}
    for name, sub in params.items():
        if _RESIDUAL_BLOCK_RE.match(name):
            entry = {}
            for conv in ("conv1", "conv2"):
                kernel = jnp.asarray(sub[conv]["block_0"]["kernel"]).astype(dt)
                if conv == "conv1" and module.impl == "pallas" and "residual_conv" in sub:
                    extra = jnp.asarray(sub["residual_conv"]["kernel"][0]).astype(dt)
                    kernel = jnp.concatenate([kernel, extra[None]], 0)
                entry[conv] = {"block_0": {"w": conv_ops.taps_side_by_side(kernel)}}
            out[name] = entry
        elif re.match(r"^down_modules_\d+_2$", name):
            out[name] = {"w": _pair_weight(jnp.asarray(sub["kernel"]).astype(dt))}
        elif _UPSAMPLE_RE.match(name):
            out[name] = {"w": conv_ops.taps_side_by_side(jnp.asarray(sub["kernel"]).astype(dt))}
        elif name == "final_conv_0":
            out[name] = {"block_0": {"w": conv_ops.taps_side_by_side(jnp.asarray(sub["block_0"]["kernel"]).astype(dt))}}
    return {**variables, "gemm_weights": out}


def _group_norm_one_pass(x: jax.Array, scale: jax.Array, bias: jax.Array, groups: int, eps: float):
    """GroupNorm whose two statistics, ``E[x]`` and ``E[x²]``, come from one fused reduction."""
    b, t, c = x.shape
    xg = x.astype(jnp.float32).reshape(b, t, groups, c // groups)
    mean = jnp.mean(xg, axis=(1, 3), keepdims=True)
    var = jnp.maximum(jnp.mean(jnp.square(xg), axis=(1, 3), keepdims=True) - jnp.square(mean), 0.0)
    y = ((xg - mean) * jax.lax.rsqrt(var + eps)).reshape(b, t, c)
    return (y * scale + bias).astype(x.dtype)


class _GroupNorm(nn.Module):
    """``nn.GroupNorm``'s parameters (``scale``, ``bias``) with a one-pass variance."""

    n_groups: int
    epsilon: float = 1e-5
    dtype: Any = jnp.float32

    @nn.compact
    def affine(self, channels: int) -> tuple[jax.Array, jax.Array]:
        """The (scale, bias) parameters, for callers that normalise elsewhere."""
        return (self.param("scale", nn.initializers.ones, (channels,), jnp.float32),
                self.param("bias", nn.initializers.zeros, (channels,), jnp.float32))

    def __call__(self, x: jax.Array) -> jax.Array:
        scale, bias = self.affine(x.shape[-1])
        return _group_norm_one_pass(x, scale, bias, self.n_groups, self.epsilon)


class _Conv1dBlock(nn.Module):
    """Conv1d (same padding) -> GroupNorm -> Mish [-> FiLM] [+ residual].

    FiLM and the residual belong to the enclosing residual block; they are taken here so that the
    ``"pallas"`` implementation can apply them inside its single kernel.
    """

    features: int
    kernel_size: int
    n_groups: int
    dtype: Any = jnp.float32
    impl: str = "reference"

    @nn.compact
    def __call__(self, x: jax.Array, film=None, residual=None, residual_bias=None,
                 residual_tap=None, extra=None):
        """``film``: (B, 2C) ``[scale | shift]`` or (B, C) shift; ``residual (+ residual_bias)``.

        ``"pallas"`` only: ``residual_tap`` reads the residual as that tap of a ``(B, T, K', C)``
        GEMM output; ``extra`` (C_in, C) is multiplied in the convolution's GEMM too and the
        block then returns ``(y, Z)``, ``Z``'s last tap being ``x @ extra``.
        """
        conv = _Conv1d(self.features, self.kernel_size, self.impl, self.dtype, name="block_0")
        if self.impl == "pallas":
            z, bias = conv(x, taps=True, extra=extra)
            gamma, beta = _GroupNorm(self.n_groups, 1e-5, self.dtype, name="block_1").affine(self.features)
            y = taps_group_norm_mish(z, bias, gamma, beta, self.n_groups, 1e-5, film, residual,
                                           residual_bias, taps=self.kernel_size, residual_tap=residual_tap)
            return y if extra is None else (y, z)
        if residual_tap is not None or extra is not None:
            raise ValueError("residual_tap and extra are for impl='pallas'")
        x = conv(x)
        if self.impl == "reference":
            # Torch's GroupNorm default eps is 1e-5 (Flax defaults to 1e-6); the two-pass variance
            # keeps float32 agreement tight.
            x = nn.GroupNorm(
                num_groups=self.n_groups,
                epsilon=1e-5,
                use_fast_variance=False,
                dtype=self.dtype,
                name="block_1",
            )(x)
        else:
            x = _GroupNorm(self.n_groups, 1e-5, self.dtype, name="block_1")(x)
        return conv_ops.film_and_residual(_mish(x), film, residual, residual_bias)


class _ConditionalResidualBlock1D(nn.Module):
    """Two conv blocks with FiLM conditioning in between, plus a residual path."""

    features: int
    kernel_size: int
    n_groups: int
    use_film_scale_modulation: bool
    dtype: Any = jnp.float32
    impl: str = "reference"

    @nn.compact
    def __call__(self, x: Optional[jax.Array], cond: Optional[jax.Array], film=None) -> jax.Array:
        """The block's output; with ``x=None``, only its FiLM vector (B, 2C or C) from ``cond``.

        ``film`` given (from an ``x=None`` call) replaces the conditioning encoder, so ``cond``
        may be None.
        """
        block = functools.partial(_Conv1dBlock, self.features, self.kernel_size, self.n_groups,
                                  self.dtype, self.impl)
        if film is None:
            cond_channels = 2 * self.features if self.use_film_scale_modulation else self.features
            # The torch cond_encoder is Sequential(Mish, Linear); the Linear is index 1.
            film = nn.Dense(cond_channels, dtype=self.dtype, name="cond_encoder_1")(_mish(cond))
        if x is None:
            return film
        if x.shape[-1] != self.features and self.impl == "pallas":
            # The 1x1 residual convolution gets no GEMM of its own: it is multiplied in conv1's
            # GEMM as a sixth tap, which conv2's kernel reads in place (no sliced copies).
            kernel, bias = _ConvParams(self.features, 1, name="residual_conv")(x.shape[-1])
            out, z = block(name="conv1")(x, film=film, extra=kernel[0])
            return block(name="conv2")(out, residual=z, residual_bias=bias.astype(self.dtype),
                                       residual_tap=self.kernel_size)
        out = block(name="conv1")(x, film=film)
        residual = x
        if x.shape[-1] != self.features:
            residual = _Conv1d(self.features, 1, self.impl, self.dtype, name="residual_conv")(x)
        return block(name="conv2")(out, residual=residual)


class _ConvTranspose1d(nn.Module):
    """Exact equivalent of ``torch.nn.ConvTranspose1d(c, c, kernel_size, stride, padding)``.

    The kernel is stored as (k, in, out), i.e. the torch (in, out, k) weight moved to WIO without
    flipping; the flip that turns a transposed convolution into a correlation over the dilated
    input happens in the forward pass.
    """

    features: int
    kernel_size: int = 4
    stride: int = 2
    padding: int = 1
    dtype: Any = jnp.float32
    impl: str = "reference"

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        in_features = x.shape[-1]
        kernel, bias = _conv_params(self, self.kernel_size, in_features, self.features)
        x, kernel, bias = x.astype(self.dtype), kernel.astype(self.dtype), bias.astype(self.dtype)
        if self.impl != "reference" and (self.kernel_size, self.stride, self.padding) == (4, 2, 1):
            # y_2t = x_t W_1 + x_t-1 W_3 and y_2t+1 = x_t W_2 + x_t+1 W_0: one GEMM for all four
            # taps, then an interleave.
            b, t = x.shape[:2]
            w = _prepared(self, lambda: conv_ops.taps_side_by_side(kernel))
            z = _gemm(self, x.reshape(b * t, in_features), w).reshape(b, t, 4, self.features)
            even = z[:, :, 1] + conv_ops.shift_time(z[:, :, 3], 1)
            odd = z[:, :, 2] + conv_ops.shift_time(z[:, :, 0], -1)
            return jnp.stack([even, odd], 2).reshape(b, 2 * t, self.features) + bias
        pad = self.kernel_size - 1 - self.padding
        y = jax.lax.conv_general_dilated(
            x,
            jnp.flip(kernel, axis=0),
            window_strides=(1,),
            padding=[(pad, pad)],
            lhs_dilation=(self.stride,),
            dimension_numbers=("NWC", "WIO", "NWC"),
        )
        return y + bias


class _ObjectAttention(nn.Module):
    """Cross-attention from every time step of the features to the per-object tokens, added back.

    A plan that goes for one of several observed objects must weigh them by how near the noised
    plan runs to each; a softmax over objects expresses that directly, where FiLM conditioning
    on their concatenated poses has to learn it (``docs/block_stacking.md``).
    """

    features: int
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, h: jax.Array, tokens: jax.Array) -> jax.Array:
        heads, width = _ATTENTION_HEADS, _ATTENTION_HEAD_DIM
        b, t, _ = h.shape
        q = nn.Dense(heads * width, dtype=self.dtype, name="query")(nn.LayerNorm(dtype=self.dtype, name="norm")(h))
        k = nn.Dense(heads * width, dtype=self.dtype, name="key")(tokens)
        v = nn.Dense(heads * width, dtype=self.dtype, name="value")(tokens)
        q, k, v = q.reshape(b, t, heads, width), k.reshape(b, -1, heads, width), v.reshape(b, -1, heads, width)
        w = jax.nn.softmax(jnp.einsum("bthd,bkhd->bhtk", q, k) / math.sqrt(width), axis=-1)
        o = jnp.einsum("bhtk,bkhd->bthd", w, v).reshape(b, t, heads * width)
        return h + nn.Dense(self.features, dtype=self.dtype, name="out")(o)


# Object attention's shape: heads x width per head, and the width of the encoded object tokens;
# small, so that the block-stacking DP with it stays within the shipped weights' size budget.
_ATTENTION_HEADS, _ATTENTION_HEAD_DIM, _TOKEN_WIDTH = 4, 16, 64
#: The conditioning entry holding the encoded object tokens (beside the FiLM vectors).
OBJECT_TOKENS = "object_tokens"


class ConditionalUnet1D(nn.Module):
    """1-D conditional U-Net predicting diffusion noise for an action sequence.

    Attributes:
        action_dim: Size of each action vector (input and output channels).
        global_cond_dim: Size of the global conditioning vector (flattened observation history).
        down_dims: Channel width of each U-Net level; the horizon is halved between levels.
        kernel_size: Temporal kernel size of the residual-block convolutions.
        n_groups: Number of GroupNorm groups.
        diffusion_step_embed_dim: Size of the diffusion-step embedding.
        use_film_scale_modulation: If True, FiLM applies a per-channel scale and bias; otherwise
            only a bias.
        dtype: Computation dtype. Parameters are always float32.
        impl: How convolutions and GroupNorms are computed (the parameters are the same):
            ``"reference"`` — XLA convolutions and a two-pass GroupNorm variance, the published
            network's float32 arithmetic; ``"gemm"`` — each convolution as one matrix product
            plus a fused shifted sum (see ``_Conv1d``; the down- and up-sampling convolutions
            likewise, see ``_Downsample1d``, ``_ConvTranspose1d``) and one-pass GroupNorm statistics;
            with bfloat16 only the GEMM operands are rounded (products and elementwise math in
            float32), the fastest choice on CPUs with bf16 matrix units (see ``_gemm``);
            ``"pallas"`` — the same GEMMs, each followed by one Pallas kernel doing the shifted
            sum, bias, two-pass GroupNorm, Mish and FiLM/residual
            (:mod:`itps_jax.policies.pallas_group_norm`; needs a power-of-two horizon and channels
            per group; interpreted, slowly, off GPUs).
            All three replay the published sampler traces to ~1e-6 in float32.
        object_tokens: 0 (LeRobot's network) or the number of objects K in the environment
            state. With K > 0 the U-Net also reads the observation as K tokens, object k's slice
            of the environment state at every observed step, encoded by a small MLP; after the
            middle blocks and after each up level's residual blocks, every time step attends to
            them (:class:`_ObjectAttention`). FiLM conditioning on the whole vector stays.
        token_split: ``(n_obs_steps, state_dim, env_dim)``, how ``global_cond`` is laid out
            (``[s₀, e₀, s₁, e₁, …]``); needed only with ``object_tokens``.
    """

    action_dim: int
    global_cond_dim: int
    down_dims: tuple[int, ...] = (512, 1024, 2048)
    kernel_size: int = 5
    n_groups: int = 8
    diffusion_step_embed_dim: int = 128
    use_film_scale_modulation: bool = True
    dtype: Any = jnp.float32
    impl: str = "reference"
    object_tokens: int = 0
    token_split: tuple[int, ...] = ()

    @property
    def horizon_multiple(self) -> int:
        """The horizon must be a multiple of this (one halving per level below the top)."""
        return 2 ** (len(self.down_dims) - 1)

    def _residual_blocks(self) -> list[tuple[str, int]]:
        """(name, width) of every FiLM-conditioned residual block, in evaluation order."""
        down = [(f"down_modules_{i}_{k}", d) for i, d in enumerate(self.down_dims) for k in (0, 1)]
        mid = [(f"mid_modules_{k}", self.down_dims[-1]) for k in (0, 1)]
        up = [(f"up_modules_{j}_{k}", d) for j, d in enumerate(reversed(self.down_dims[:-1])) for k in (0, 1)]
        return down + mid + up

    def conditioning(self, timestep: jax.Array, global_cond: jax.Array) -> dict[str, jax.Array]:
        """Every residual block's FiLM vector, ``{block name: (B, 2C) [scale | shift]}``.

        They depend on the timestep and the observation only, not on the noisy sample, so a
        sampler that evaluates the network several times at one timestep (SS's M passes, or
        every step of a fixed schedule) computes them once and passes them to ``__call__`` as
        ``films``. (B, C) shifts without scale modulation. With ``object_tokens``, the encoded
        tokens ride along as :data:`OBJECT_TOKENS`, ``(B, K, width)``.
        """
        return self(None, timestep, global_cond)

    def split_objects(self, global_cond: jax.Array) -> jax.Array:
        """``(B, K, n_obs·e/K)``: object k's slice of the environment state at every observed step.

        The tokens' raw features, before the encoder (``global_cond`` as ``__call__`` takes it).
        """
        n_obs, s_dim, e_dim = self.token_split
        k = self.object_tokens
        env = global_cond.reshape(global_cond.shape[0], n_obs, s_dim + e_dim)[:, :, s_dim:]
        env = env.reshape(env.shape[0], n_obs, k, e_dim // k)
        return jnp.swapaxes(env, 1, 2).reshape(env.shape[0], k, n_obs * (e_dim // k))

    @nn.compact
    def __call__(self, x: Optional[jax.Array], timestep: Optional[jax.Array] = None,
                 global_cond: Optional[jax.Array] = None,
                 films: Optional[Mapping[str, jax.Array]] = None):
        """Predict the noise.

        Args:
            x: Noisy (normalised) actions, shape (B, T, action_dim); None returns the FiLM
                vectors instead (what :meth:`conditioning` does).
            timestep: Diffusion timesteps, shape (B,) or scalar (broadcast), int or float.
            global_cond: Global conditioning, shape (B, global_cond_dim).
            films: The FiLM vectors from :meth:`conditioning` for these inputs; when given,
                ``timestep`` and ``global_cond`` are not used.

        Returns:
            Predicted noise, shape (B, T, action_dim), float32.

        Raises:
            ValueError: If the input shapes are inconsistent with the configuration.
        """
        if self.impl not in IMPLS:
            raise ValueError(f"impl must be one of {IMPLS}, got {self.impl!r}")
        blocks = self._residual_blocks()
        if x is not None:
            if x.ndim != 3 or x.shape[-1] != self.action_dim:
                raise ValueError(f"x must have shape (B, T, {self.action_dim}), got {x.shape}")
            if x.shape[1] % self.horizon_multiple != 0:
                raise ValueError(
                    f"horizon {x.shape[1]} must be divisible by 2**(len(down_dims)-1) = "
                    f"{self.horizon_multiple} (down_dims={tuple(self.down_dims)})"
                )
        if self.object_tokens:
            n_obs, s_dim, e_dim = (tuple(self.token_split) + (0, 0, 0))[:3]
            if (len(self.token_split) != 3 or e_dim % self.object_tokens
                    or n_obs * (s_dim + e_dim) != self.global_cond_dim):
                raise ValueError(f"token_split {self.token_split} must be (n_obs_steps, state_dim, env_dim) "
                                 f"laying out global_cond ({self.global_cond_dim}) with env_dim divisible by "
                                 f"object_tokens ({self.object_tokens})")
        expected = {name for name, _ in blocks} | ({OBJECT_TOKENS} if self.object_tokens else set())
        if films is not None:
            if set(films) != expected:
                raise ValueError(f"films must hold one vector per residual block {[n for n, _ in blocks]}"
                                 f"{' and ' + repr(OBJECT_TOKENS) if self.object_tokens else ''}, got {sorted(films)}")
            cond = None
        else:
            batch = x.shape[0] if x is not None else jnp.shape(global_cond)[0]
            if global_cond is None or global_cond.shape != (batch, self.global_cond_dim):
                got = None if global_cond is None else global_cond.shape
                raise ValueError(f"global_cond must have shape ({batch}, {self.global_cond_dim}), got {got}")
            timestep = jnp.broadcast_to(jnp.asarray(timestep), (batch,))
            dsed = self.diffusion_step_embed_dim
            emb = _sinusoidal_embedding(timestep, dsed)
            # Torch indices: Sequential(SinusoidalPosEmb, Linear, Mish, Linear) -> Linear at 1 and 3.
            emb = nn.Dense(4 * dsed, dtype=self.dtype, name="diffusion_step_encoder_1")(emb)
            emb = nn.Dense(dsed, dtype=self.dtype, name="diffusion_step_encoder_3")(_mish(emb))
            cond = jnp.concatenate([emb, global_cond.astype(self.dtype)], axis=-1)

        tokens = None
        if self.object_tokens:
            if films is not None:
                tokens = films[OBJECT_TOKENS]
            else:
                tokens = self.split_objects(global_cond.astype(self.dtype))
                tokens = nn.Dense(_TOKEN_WIDTH, dtype=self.dtype, name="object_encoder_0")(tokens)
                tokens = nn.Dense(_TOKEN_WIDTH, dtype=self.dtype, name="object_encoder_2")(_mish(tokens))

        modules = {
            name: _ConditionalResidualBlock1D(features, self.kernel_size, self.n_groups,
                                              self.use_film_scale_modulation, self.dtype, self.impl,
                                              name=name)
            for name, features in blocks
        }
        if x is None:
            films = {name: module(None, cond) for name, module in modules.items()}
            return {**films, OBJECT_TOKENS: tokens} if self.object_tokens else films

        def attend(name: str, h: jax.Array) -> jax.Array:
            if not self.object_tokens:
                return h
            return _ObjectAttention(h.shape[-1], self.dtype, name=name)(h, tokens)

        def res_block(name: str):
            return lambda h: modules[name](h, cond, None if films is None else films[name])

        h = x.astype(self.dtype)
        n_levels = len(self.down_dims)
        skips = []
        for i, dim_out in enumerate(self.down_dims):
            h = res_block(f"down_modules_{i}_0")(h)
            h = res_block(f"down_modules_{i}_1")(h)
            skips.append(h)
            if i < n_levels - 1:
                h = _Downsample1d(dim_out, self.impl, self.dtype, name=f"down_modules_{i}_2")(h)

        h = res_block("mid_modules_0")(h)
        h = res_block("mid_modules_1")(h)
        h = attend("mid_attention", h)

        # Each up level consumes the skip of the matching down level, deepest first, then upsamples;
        # there is one up level fewer than down levels, so the top-level skip is never used (as in
        # the reference).
        for j, dim_out in enumerate(reversed(self.down_dims[:-1])):
            # Concatenation order is [current, skip] along channels, as in the reference.
            h = jnp.concatenate([h, skips.pop()], axis=-1)
            h = res_block(f"up_modules_{j}_0")(h)
            h = res_block(f"up_modules_{j}_1")(h)
            h = attend(f"up_attention_{j}", h)
            h = _ConvTranspose1d(dim_out, dtype=self.dtype, impl=self.impl, name=f"up_modules_{j}_2")(h)

        # LeRobot's (and the published fork's) final block keeps its default 8 groups whatever
        # n_groups says; so does this one, or n_groups != 8 checkpoints would load wrong.
        h = _Conv1dBlock(
            self.down_dims[0], self.kernel_size, FINAL_BLOCK_GROUPS, self.dtype, self.impl,
            name="final_conv_0",
        )(h)
        h = _Conv1d(self.action_dim, 1, self.impl, self.dtype, name="final_conv_1")(h)
        return h.astype(jnp.float32)


# Flax leaf name -> torch parameter name.
_LEAF_TO_TORCH = {"kernel": "weight", "scale": "weight", "bias": "bias"}
_UPSAMPLE_RE = re.compile(r"^up_modules_\d+_2$")


def _torch_key(path: tuple[str, ...]) -> str:
    """Map a Flax parameter path to its torch state-dict key (without prefix)."""
    *modules, leaf = path
    parts = [re.sub(r"_(\d+)", r".\1", m) for m in modules]
    return ".".join(parts + [_LEAF_TO_TORCH[leaf]])


def _to_torch(path: tuple[str, ...], value: np.ndarray) -> np.ndarray:
    """Convert a Flax parameter to the torch layout."""
    if path[-1] != "kernel":
        return value
    if value.ndim == 2:  # Dense (in, out) -> Linear (out, in)
        return value.T
    if _UPSAMPLE_RE.match(path[0]):  # (k, in, out) -> ConvTranspose1d (in, out, k)
        return value.transpose(1, 2, 0)
    return value.transpose(2, 1, 0)  # (k, in, out) -> Conv1d (out, in, k)


def _from_torch(path: tuple[str, ...], value: np.ndarray) -> np.ndarray:
    """Convert a torch parameter to the Flax layout (inverse of ``_to_torch``)."""
    if path[-1] != "kernel":
        return value
    if value.ndim == 2:
        return value.T
    if _UPSAMPLE_RE.match(path[0]):
        return value.transpose(2, 0, 1)
    return value.transpose(2, 1, 0)


def _abstract_params(module: ConditionalUnet1D) -> dict[tuple[str, ...], tuple[int, ...]]:
    """Flax parameter paths and shapes of ``module``, without allocating anything."""
    # Parameter shapes do not depend on the computation dtype, so it is left out of the key.
    return _abstract_params_cached(
        module.action_dim,
        module.global_cond_dim,
        tuple(module.down_dims),
        module.kernel_size,
        module.n_groups,
        module.diffusion_step_embed_dim,
        module.use_film_scale_modulation,
        module.object_tokens,
        tuple(module.token_split),
    )


@functools.lru_cache(maxsize=32)
def _abstract_params_cached(*config) -> dict[tuple[str, ...], tuple[int, ...]]:
    # Tracing the init costs ~0.5 s; loaders and converters call this repeatedly.
    *unet, object_tokens, token_split = config
    module = ConditionalUnet1D(*unet, object_tokens=object_tokens, token_split=token_split)
    x = jax.ShapeDtypeStruct((1, module.horizon_multiple, module.action_dim), jnp.float32)
    t = jax.ShapeDtypeStruct((1,), jnp.int32)
    c = jax.ShapeDtypeStruct((1, module.global_cond_dim), jnp.float32)
    shapes = jax.eval_shape(module.init, jax.random.PRNGKey(0), x, t, c)["params"]
    flat = jax.tree_util.tree_flatten_with_path(shapes)[0]
    return {tuple(k.key for k in kp): tuple(leaf.shape) for kp, leaf in flat}


def _torch_shape(path: tuple[str, ...], shape: tuple[int, ...]) -> tuple[int, ...]:
    return _to_torch(path, np.empty(shape, np.float32)).shape


def params_from_state_dict(
    state_dict: Mapping[str, np.ndarray],
    module: ConditionalUnet1D,
    prefix: str = "diffusion.unet.",
) -> dict:
    """Build Flax variables from a LeRobot/PyTorch state dict.

    Args:
        state_dict: Mapping from torch keys to arrays (e.g. from ``safetensors.numpy.load_file``).
        module: The module whose configuration the weights must match.
        prefix: Prefix of the U-Net keys; keys not starting with it are ignored.

    Returns:
        Flax variables ``{"params": ...}`` (float32).

    Raises:
        ValueError: Listing every missing key, every unexpected key under ``prefix`` and every
            shape mismatch.
    """
    expected = _abstract_params(module)
    by_key = {prefix + _torch_key(p): p for p in expected}
    present = {k for k in state_dict if k.startswith(prefix)}

    errors = [f"missing key: {k}" for k in sorted(set(by_key) - present)]
    errors += [f"unexpected key: {k}" for k in sorted(present - set(by_key))]
    params: dict = {}
    for key in sorted(set(by_key) & present):
        path = by_key[key]
        value = np.asarray(state_dict[key], dtype=np.float32)
        want = _torch_shape(path, expected[path])
        if value.shape != want:
            errors.append(f"shape mismatch for {key}: expected {want}, got {value.shape}")
            continue
        node = params
        for name in path[:-1]:
            node = node.setdefault(name, {})
        node[path[-1]] = jnp.asarray(_from_torch(path, value))
    if errors:
        raise ValueError("state dict does not match ConditionalUnet1D:\n  " + "\n  ".join(errors))
    return {"params": params}


def params_to_state_dict(
    variables: dict,
    module: ConditionalUnet1D,
    prefix: str = "diffusion.unet.",
) -> dict[str, np.ndarray]:
    """Convert Flax variables back to a torch-layout state dict (inverse of ``params_from_state_dict``).

    Args:
        variables: Flax variables ``{"params": ...}`` of ``module``.
        module: The module the variables belong to.
        prefix: Prefix prepended to every key.

    Returns:
        Mapping from torch keys to float32 numpy arrays in torch layouts.

    Raises:
        ValueError: If the parameter tree does not match the module's structure.
    """
    expected = _abstract_params(module)
    flat = jax.tree_util.tree_flatten_with_path(variables["params"])[0]
    got = {tuple(k.key for k in kp): leaf for kp, leaf in flat}
    if set(got) != set(expected):
        missing = sorted("/".join(p) for p in set(expected) - set(got))
        extra = sorted("/".join(p) for p in set(got) - set(expected))
        raise ValueError(f"parameter tree does not match module: missing {missing}, unexpected {extra}")
    out = {}
    for path, leaf in got.items():
        value = np.asarray(leaf, dtype=np.float32)
        if value.shape != expected[path]:
            raise ValueError(f"shape mismatch for {'/'.join(path)}: expected {expected[path]}, got {value.shape}")
        out[prefix + _torch_key(path)] = np.ascontiguousarray(_to_torch(path, value))
    return out
