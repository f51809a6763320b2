"""Flax port of the Action Chunking Transformer network used by ITPS (LeRobot's ``ACT``).

Only the state-based variant is ported: the transformer encoder sees a latent token, a robot-state
token and an environment-state token (no image backbone). The parameter tree mirrors the PyTorch
module names so that :func:`params_from_state_dict` / :func:`params_to_state_dict` convert a LeRobot
``ACTPolicy`` state dict losslessly.

Everything here is batch-first ``(B, S, D)``; torch's sequence-first layout does not leak into the
weights, so the conversion is a per-parameter rename/transpose.

Variables returned by ``ACTModel.init`` / :func:`params_from_state_dict`:

* ``"params"``: the trainable weights.
* ``"buffers"`` (only with ``use_vae``): ``vae_encoder_pos_enc``, the fixed sinusoidal table of
  the VAE encoder. It is a torch buffer, so it lives outside ``"params"`` where an optimiser would
  update it. If it is absent at ``apply`` time the table is regenerated, which gives identical
  numbers.
"""

from __future__ import annotations

import math
import re
from typing import Any, Mapping

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

__all__ = [
    "ACTModel",
    "kl_divergence",
    "params_from_state_dict",
    "params_to_state_dict",
    "sinusoidal_pos_embedding",
    "state_dict_shapes",
]

# torch.nn.LayerNorm's default; flax's default (1e-6) would be a visible semantic difference.
_LN_EPS = 1e-5


# ----------------------------------------------------------------------------------------------
# Initialisers matching torch defaults, so a fresh model trains like the reference one.
# ----------------------------------------------------------------------------------------------


def _uniform(limit: float):
    def init(key, shape, dtype=jnp.float32):
        return jax.random.uniform(key, shape, dtype, -limit, limit)

    return init


# torch.nn.Linear draws weight and bias from U(-1/sqrt(fan_in), 1/sqrt(fan_in)).
_torch_linear_kernel = nn.initializers.variance_scaling(1.0 / 3.0, "fan_in", "uniform")
_xavier = nn.initializers.xavier_uniform()
# torch.nn.Embedding draws from N(0, 1).
_torch_embedding = nn.initializers.normal(1.0)


def _linear(features: int, fan_in: int, name: str, xavier: bool = False) -> nn.Dense:
    # ACT re-initialises every matrix of the transformer encoder/decoder with xavier (but not those
    # of the VAE encoder or the projections); biases always keep the torch Linear default.
    return nn.Dense(
        features,
        kernel_init=_xavier if xavier else _torch_linear_kernel,
        bias_init=_uniform(1.0 / math.sqrt(fan_in)),
        name=name,
    )


def _layer_norm(name: str) -> nn.LayerNorm:
    # Two-pass variance, like torch, to stay within float32 rounding of the reference.
    return nn.LayerNorm(epsilon=_LN_EPS, use_fast_variance=False, name=name)


def _activation(name: str):
    if name == "relu":
        return jax.nn.relu
    if name == "gelu":
        # torch.nn.functional.gelu defaults to the exact erf form.
        return lambda x: jax.nn.gelu(x, approximate=False)
    # LeRobot also accepts "glu", but it halves the width so linear2 cannot consume it there either.
    raise ValueError(f"feedforward_activation must be 'relu' or 'gelu', got {name!r}.")


def sinusoidal_pos_embedding(num_positions: int, dimension: int) -> np.ndarray:
    """Fixed 1-D sinusoidal table of "Attention Is All You Need" / DETR.

    Angle ``pos / 10000 ** (2 * (i // 2) / dimension)``; sine on even channels, cosine on odd ones.
    Computed in float64 and rounded to float32, as the reference does.

    Args:
        num_positions: Number of token positions.
        dimension: Embedding width.

    Returns:
        ``(num_positions, dimension)`` float32 array.
    """
    pos = np.arange(num_positions, dtype=np.float64)[:, None]
    i = np.arange(dimension)
    table = pos / np.power(10000, 2 * (i // 2) / dimension)
    table[:, 0::2] = np.sin(table[:, 0::2])
    table[:, 1::2] = np.cos(table[:, 1::2])
    return table.astype(np.float32)


# ----------------------------------------------------------------------------------------------
# Transformer blocks.
# ----------------------------------------------------------------------------------------------


class _MultiheadAttention(nn.Module):
    """``torch.nn.MultiheadAttention`` with a packed q/k/v input projection."""

    dim_model: int
    n_heads: int
    dropout: float
    xavier_out_proj: bool

    @nn.compact
    def __call__(self, query, key, value, key_padding_mask=None, deterministic=True):
        d, h = self.dim_model, self.n_heads
        if d % h:
            raise ValueError(f"dim_model ({d}) must be divisible by n_heads ({h}).")
        hd = d // h
        # torch's in_proj_weight transposed: columns [0:d] -> q, [d:2d] -> k, [2d:3d] -> v.
        w = self.param("in_proj_kernel", _xavier, (d, 3 * d))
        b = self.param("in_proj_bias", nn.initializers.zeros, (3 * d,))
        q = query @ w[:, :d] + b[:d]
        k = key @ w[:, d : 2 * d] + b[d : 2 * d]
        v = value @ w[:, 2 * d :] + b[2 * d :]

        def heads(x):
            return x.reshape(x.shape[:-1] + (h, hd))

        q, k, v = heads(q), heads(k), heads(v)
        # torch scales q before the product; same maths, same rounding order.
        q = q * (1.0 / math.sqrt(hd))
        logits = jnp.einsum("bqhc,bkhc->bhqk", q, k)
        if key_padding_mask is not None:
            logits = jnp.where(key_padding_mask[:, None, None, :], -jnp.inf, logits)
        weights = jax.nn.softmax(logits, axis=-1)
        # torch applies attention dropout to the weights, not to the output.
        weights = nn.Dropout(self.dropout)(weights, deterministic=deterministic)
        out = jnp.einsum("bhqk,bkhc->bqhc", weights, v).reshape(query.shape[:-1] + (d,))
        return nn.Dense(
            d,
            kernel_init=_xavier if self.xavier_out_proj else _torch_linear_kernel,
            bias_init=nn.initializers.zeros,
            name="out_proj",
        )(out)


def _feed_forward(layer, x, deterministic):
    # A plain function rather than a submodule: torch keeps linear1/linear2 directly on the layer,
    # so they must be created in the calling layer's scope.
    x = _linear(layer.dim_feedforward, layer.dim_model, "linear1", layer.xavier)(x)
    x = _activation(layer.activation)(x)
    x = nn.Dropout(layer.dropout)(x, deterministic=deterministic)
    return _linear(layer.dim_model, layer.dim_feedforward, "linear2", layer.xavier)(x)


def _sublayer(x, norm, fn, pre_norm: bool, drop):
    """A residual sub-layer ``x + drop(fn(·))``, normalised before fn (pre-norm) or after the sum."""
    y = norm(x) if pre_norm else x
    x = x + drop(fn(y))
    return x if pre_norm else norm(x)


class _TransformerLayer(nn.Module):
    """The settings an encoder and a decoder layer share (``_Encoder``/``_Decoder`` pass them)."""

    dim_model: int
    n_heads: int
    dim_feedforward: int
    activation: str
    dropout: float
    pre_norm: bool
    xavier: bool

    def _dropper(self, deterministic):
        return lambda y: nn.Dropout(self.dropout)(y, deterministic=deterministic)


class _EncoderLayer(_TransformerLayer):
    @nn.compact
    def __call__(self, x, pos, key_padding_mask, deterministic):
        drop = self._dropper(deterministic)
        norm1, norm2 = _layer_norm("norm1"), _layer_norm("norm2")
        attn = _MultiheadAttention(
            self.dim_model, self.n_heads, self.dropout, self.xavier, name="self_attn"
        )

        # DETR convention: position enters queries and keys only; values carry pure content.
        x = _sublayer(x, norm1, lambda y: attn(y + pos, y + pos, y, key_padding_mask, deterministic),
                      self.pre_norm, drop)
        return _sublayer(x, norm2, lambda y: _feed_forward(self, y, deterministic), self.pre_norm, drop)


class _Encoder(nn.Module):
    n_layers: int
    layer_kwargs: dict
    pre_norm: bool

    @nn.compact
    def __call__(self, x, pos, key_padding_mask=None, deterministic=True):
        for i in range(self.n_layers):
            x = _EncoderLayer(pre_norm=self.pre_norm, **self.layer_kwargs, name=f"layers_{i}")(
                x, pos, key_padding_mask, deterministic
            )
        # Pre-norm leaves the residual stream unnormalised, hence the extra final norm (torch uses
        # Identity here under post-norm, which has no parameters).
        if self.pre_norm:
            x = _layer_norm("norm")(x)
        return x


class _DecoderLayer(_TransformerLayer):
    @nn.compact
    def __call__(self, x, memory, pos, memory_pos, deterministic):
        drop = self._dropper(deterministic)
        norm1, norm2, norm3 = _layer_norm("norm1"), _layer_norm("norm2"), _layer_norm("norm3")
        mha = lambda name: _MultiheadAttention(  # noqa: E731
            self.dim_model, self.n_heads, self.dropout, self.xavier, name=name
        )
        self_attn, cross_attn = mha("self_attn"), mha("multihead_attn")

        x = _sublayer(x, norm1, lambda y: self_attn(y + pos, y + pos, y, None, deterministic),
                      self.pre_norm, drop)
        x = _sublayer(x, norm2, lambda y: cross_attn(y + pos, memory + memory_pos, memory, None, deterministic),
                      self.pre_norm, drop)
        return _sublayer(x, norm3, lambda y: _feed_forward(self, y, deterministic), self.pre_norm, drop)


class _Decoder(nn.Module):
    n_layers: int
    layer_kwargs: dict
    pre_norm: bool

    @nn.compact
    def __call__(self, x, memory, pos, memory_pos, deterministic=True):
        for i in range(self.n_layers):
            x = _DecoderLayer(pre_norm=self.pre_norm, **self.layer_kwargs, name=f"layers_{i}")(
                x, memory, pos, memory_pos, deterministic
            )
        # Unlike the encoder, the decoder always ends with a norm (also under post-norm).
        return _layer_norm("norm")(x)


def _table(n: int, dim: int, name: str) -> jnp.ndarray:
    # Learned tables (nn.Embedding in torch) are only ever used whole.
    return nn.Embed(n, dim, embedding_init=_torch_embedding, name=name)(jnp.arange(n))


class ACTModel(nn.Module):
    """LeRobot/ITPS ``ACT`` network without image backbone.

    Encoder tokens are ``[latent, robot state, environment state]`` with learned positions; the
    decoder turns ``chunk_size`` zero queries with learned positions into an action chunk. With
    ``use_vae`` a BERT-like VAE encoder over ``[cls, robot state, *actions]`` provides the latent at
    training time.

    Note: the ITPS fork of LeRobot builds its VAE encoder with ``n_encoder_layers`` layers and
    ignores ``n_vae_encoder_layers`` (LeRobot 0.4 uses ``n_vae_encoder_layers``);
    :func:`itps_jax.load_pretrained` sets it from the layout of the folder it reads.

    Attributes:
        state_dim: Size of ``observation.state``.
        env_state_dim: Size of ``observation.environment_state``; 0 drops that token.
        action_dim: Size of one action.
        chunk_size: Number of actions predicted per call.
        dim_model: Transformer width.
        n_heads: Attention heads.
        dim_feedforward: Hidden width of the feed-forward blocks.
        feedforward_activation: ``"relu"`` or ``"gelu"``.
        n_encoder_layers: Transformer encoder layers.
        n_decoder_layers: Transformer decoder layers.
        n_vae_encoder_layers: VAE encoder layers.
        latent_dim: Size of the latent.
        use_vae: Whether the VAE encoder exists.
        pre_norm: Pre-LayerNorm blocks (with final encoder norms) instead of post-norm.
        dropout: Dropout rate, active when ``deterministic=False`` (needs a ``"dropout"`` rng).
    """

    state_dim: int
    env_state_dim: int
    action_dim: int
    chunk_size: int
    # No defaults: the one place ACT's defaults live is ACTConfig (ACTPolicy.model builds this).
    dim_model: int
    n_heads: int
    dim_feedforward: int
    feedforward_activation: str
    n_encoder_layers: int
    n_decoder_layers: int
    n_vae_encoder_layers: int
    latent_dim: int
    use_vae: bool
    pre_norm: bool
    dropout: float

    def _layer_kwargs(self, xavier: bool) -> dict:
        return dict(
            dim_model=self.dim_model,
            n_heads=self.n_heads,
            dim_feedforward=self.dim_feedforward,
            activation=self.feedforward_activation,
            dropout=self.dropout,
            xavier=xavier,
        )

    def _vae_encode(self, state, action, action_is_pad, latent_noise, deterministic):
        if latent_noise is None:
            raise ValueError("latent_noise is required when the VAE encoder runs (action given).")
        b, d = state.shape[0], self.dim_model
        cls = jnp.broadcast_to(_table(1, d, "vae_encoder_cls_embed"), (b, 1, d))
        state_tok = _linear(d, self.state_dim, "vae_encoder_robot_state_input_proj")(state)
        action_tok = _linear(d, self.action_dim, "vae_encoder_action_input_proj")(action)
        tokens = jnp.concatenate([cls, state_tok[:, None], action_tok], axis=1)

        n_tok = 2 + self.chunk_size
        if self.has_variable("buffers", "vae_encoder_pos_enc") or self.is_mutable_collection(
            "buffers"
        ):
            pos = self.variable(
                "buffers",
                "vae_encoder_pos_enc",
                lambda: jnp.asarray(sinusoidal_pos_embedding(n_tok, d)[None]),
            ).value
        else:
            pos = jnp.asarray(sinusoidal_pos_embedding(n_tok, d)[None])

        if action_is_pad is None:
            action_is_pad = jnp.zeros(action.shape[:2], dtype=bool)
        # cls and state tokens are never padding.
        mask = jnp.concatenate([jnp.zeros((b, 2), bool), action_is_pad.astype(bool)], axis=1)
        out = _Encoder(
            self.n_vae_encoder_layers, self._layer_kwargs(False), self.pre_norm, name="vae_encoder"
        )(tokens, pos, mask, deterministic)
        params = _linear(2 * self.latent_dim, d, "vae_encoder_latent_output_proj")(out[:, 0])
        # The second half is log(sigma^2), as in the original ACT; KL and sampling rely on that.
        mu, log_sigma_x2 = params[:, : self.latent_dim], params[:, self.latent_dim :]
        latent = mu + jnp.exp(log_sigma_x2 / 2) * latent_noise
        return latent, mu, log_sigma_x2

    @nn.compact
    def __call__(
        self,
        state,
        env_state,
        latent,
        action=None,
        action_is_pad=None,
        latent_noise=None,
        deterministic=True,
    ):
        """Predicts a normalised action chunk.

        Args:
            state: ``(B, state_dim)`` normalised robot state.
            env_state: ``(B, env_state_dim)`` normalised environment state; None (and no token)
                when ``env_state_dim`` is 0.
            latent: ``(B, latent_dim)`` latent for inference (ITPS draws it from N(0, I)). Ignored,
                and may be None, when the VAE encoder runs. None without VAE means zeros.
            action: ``(B, chunk_size, action_dim)`` normalised target actions; with ``use_vae`` the
                latent then comes from the VAE encoder (training path).
            action_is_pad: ``(B, chunk_size)`` bool, True for padded actions the VAE must not attend
                to. None means no padding.
            latent_noise: ``(B, latent_dim)`` standard-normal reparameterisation noise; required
                when the VAE encoder runs.
            deterministic: Disables dropout.

        Returns:
            ``(actions_hat, (mu, log_sigma_x2))``: ``(B, chunk_size, action_dim)`` normalised
            actions and the latent posterior parameters, ``(B, latent_dim)`` each, which are None
            unless the VAE encoder ran.
        """
        _activation(self.feedforward_activation)  # fail early on an unsupported name
        b, d = state.shape[0], self.dim_model

        mu = log_sigma_x2 = None
        if self.use_vae and action is not None:
            latent, mu, log_sigma_x2 = self._vae_encode(
                state, action, action_is_pad, latent_noise, deterministic
            )
        elif latent is None:
            if self.use_vae:
                # The ITPS policy samples this itself; silently using zeros would change behaviour.
                raise ValueError("latent is required at inference when use_vae=True.")
            latent = jnp.zeros((b, self.latent_dim), dtype=state.dtype)

        tokens = [
            _linear(d, self.latent_dim, "encoder_latent_input_proj")(latent),
            _linear(d, self.state_dim, "encoder_robot_state_input_proj")(state),
        ]
        if self.env_state_dim > 0:
            tokens.append(_linear(d, self.env_state_dim, "encoder_env_state_input_proj")(env_state))
        tokens = jnp.stack(tokens, axis=1)
        enc_pos = _table(tokens.shape[1], d, "encoder_1d_feature_pos_embed")[None]
        memory = _Encoder(
            self.n_encoder_layers, self._layer_kwargs(True), self.pre_norm, name="encoder"
        )(tokens, enc_pos, None, deterministic)

        dec_pos = _table(self.chunk_size, d, "decoder_pos_embed")[None]
        queries = jnp.zeros((b, self.chunk_size, d), dtype=memory.dtype)
        out = _Decoder(
            self.n_decoder_layers, self._layer_kwargs(True), self.pre_norm, name="decoder"
        )(queries, memory, dec_pos, enc_pos, deterministic)
        actions = _linear(self.action_dim, d, "action_head")(out)
        return actions, (mu, log_sigma_x2)


def kl_divergence(mu, log_sigma_x2) -> jnp.ndarray:
    """KL(N(mu, sigma^2) || N(0, I)) summed over the latent and averaged over the batch, as in ACT.

    Args:
        mu: ``(B, latent_dim)`` posterior mean.
        log_sigma_x2: ``(B, latent_dim)`` posterior ``log(sigma^2)``.

    Returns:
        Scalar KL term.
    """
    kl = -0.5 * (1 + log_sigma_x2 - mu**2 - jnp.exp(log_sigma_x2))
    return kl.sum(-1).mean()


# ----------------------------------------------------------------------------------------------
# State-dict conversion.
# ----------------------------------------------------------------------------------------------

# flax leaf name -> (torch leaf name, whether the array is transposed between the two).
_LEAF_MAP = {
    "kernel": ("weight", True),
    "in_proj_kernel": ("in_proj_weight", True),
    "in_proj_bias": ("in_proj_bias", False),
    "bias": ("bias", False),
    "scale": ("weight", False),
    "embedding": ("weight", False),
    "vae_encoder_pos_enc": ("vae_encoder_pos_enc", False),
}


def _dummy_inputs(module: ACTModel) -> tuple:
    f = jnp.zeros
    return (
        f((1, module.state_dim)),
        f((1, module.env_state_dim)) if module.env_state_dim > 0 else None,
        f((1, module.latent_dim)),
        f((1, module.chunk_size, module.action_dim)),
        jnp.zeros((1, module.chunk_size), dtype=bool),
        f((1, module.latent_dim)),
    )


def _variable_layout(module: ACTModel) -> dict[str, tuple[tuple[str, ...], tuple[int, ...], bool]]:
    """Torch key (without prefix) -> (flax path incl. collection, flax shape, transposed)."""
    # Shapes only: nothing is computed, and the layout can never drift from the module definition.
    shapes = jax.eval_shape(lambda: module.init(jax.random.PRNGKey(0), *_dummy_inputs(module)))
    layout = {}
    for path, leaf in jax.tree_util.tree_flatten_with_path(shapes)[0]:
        names = tuple(p.key for p in path)
        torch_leaf, transposed = _LEAF_MAP[names[-1]]
        scopes = [re.sub(r"^layers_(\d+)$", r"layers.\1", n) for n in names[1:-1]]
        layout[".".join(scopes + [torch_leaf])] = (names, tuple(leaf.shape), transposed)
    return layout


def state_dict_shapes(module: ACTModel) -> dict[str, tuple[int, ...]]:
    """Torch key (without prefix) -> torch shape of every variable, without allocating any."""
    return {k: shape[::-1] if transposed else shape for k, (_, shape, transposed) in _variable_layout(module).items()}


def _set_path(tree: dict, path: tuple[str, ...], value) -> None:
    for p in path[:-1]:
        tree = tree.setdefault(p, {})
    tree[path[-1]] = value


def _get_path(tree: Mapping, path: tuple[str, ...]):
    for p in path:
        tree = tree[p]
    return tree


def params_from_state_dict(
    state_dict: Mapping[str, Any], module: ACTModel, prefix: str = "model."
) -> dict:
    """Converts a LeRobot ``ACTPolicy`` (or ``ACT``) state dict into flax variables for ``module``.

    Keys outside ``prefix`` (e.g. normalisation buffers) are ignored.

    Args:
        state_dict: Mapping from torch key to array (numpy, safetensors, ...).
        module: The module the variables are for; its configuration defines the expected keys.
        prefix: Prefix of the network's keys in ``state_dict``.

    Returns:
        ``{"params": ..., "buffers": {"vae_encoder_pos_enc": ...}}`` (``"buffers"`` only with VAE).

    Raises:
        ValueError: Listing every missing, unexpected (under ``prefix``) and wrongly shaped key.
    """
    layout = _variable_layout(module)
    present = {k[len(prefix) :]: k for k in state_dict if k.startswith(prefix)}
    missing = sorted(prefix + k for k in layout if k not in present)
    unexpected = sorted(present[k] for k in present if k not in layout)
    bad_shape = []
    variables: dict = {}
    for key, (path, shape, transposed) in layout.items():
        if key not in present:
            continue
        arr = np.asarray(state_dict[present[key]], dtype=np.float32)
        if transposed:
            arr = arr.T
        if arr.shape != shape:
            torch_shape = shape[::-1] if transposed else shape
            got = np.shape(state_dict[present[key]])
            bad_shape.append(f"{prefix + key}: expected {torch_shape}, got {got}")
            continue
        _set_path(variables, path, jnp.asarray(arr))
    problems = []
    if missing:
        problems.append("missing keys: " + ", ".join(missing))
    if unexpected:
        problems.append("unexpected keys: " + ", ".join(unexpected))
    if bad_shape:
        problems.append("wrong shapes: " + "; ".join(bad_shape))
    if problems:
        raise ValueError("State dict does not match ACTModel: " + " | ".join(problems))
    return variables


def params_to_state_dict(
    variables: Mapping[str, Any], module: ACTModel, prefix: str = "model."
) -> dict[str, np.ndarray]:
    """Inverse of :func:`params_from_state_dict`: flax variables to torch-layout arrays.

    If ``variables`` has no ``"buffers"`` collection the VAE position table is regenerated.

    Args:
        variables: Flax variables of ``module`` (at least ``"params"``).
        module: The module the variables belong to.
        prefix: Prefix added to every key.

    Returns:
        Mapping from torch key to float32 numpy array, including ``vae_encoder_pos_enc``.
    """
    out = {}
    for key, (path, shape, transposed) in _variable_layout(module).items():
        if path[0] == "buffers" and "buffers" not in variables:
            arr = sinusoidal_pos_embedding(shape[1], shape[2])[None]
        else:
            arr = np.asarray(_get_path(variables, path), dtype=np.float32)
        out[prefix + key] = np.ascontiguousarray(arr.T if transposed else arr)
    return out
