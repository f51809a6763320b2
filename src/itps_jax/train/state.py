"""The training state: parameters packed into one vector, optimiser state, EMA, and the
checkpoint's per-parameter layout of them."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from itps_jax.train.config import PolicyConfig, TrainConfig, compiler_options
from itps_jax.train.losses import init_variables
from itps_jax.train.optim import make_optimizer

__all__ = ["ParamLayout", "param_layout", "init_state", "init_fn", "state_to_tree", "state_from_tree",
           "checkpoint_template", "place"]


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
    return _compiled_init(cfg.arith_key())(key)


@functools.lru_cache(maxsize=16)
def _compiled_init(cfg: TrainConfig):
    # Compiled: running a U-Net's init op by op costs ~15 s of dispatch on CPU.
    return jax.jit(init_fn(cfg), compiler_options=compiler_options(cfg))


def init_fn(cfg: TrainConfig):
    """The pure ``key -> (state, consts)`` behind :func:`init_state`."""
    cfg = cfg.resolved()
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
    state = jax.eval_shape(init_fn(cfg.math_key()), jax.random.key(0))[0]
    return state_to_tree(state, param_layout(cfg.policy))


def place(tree, sharding):
    """Puts a host pytree on the devices of ``sharding``.

    A trip through numpy gives fresh and restored states identical types (no weak types), so
    both compile to the same program and a resumed run matches an uninterrupted one.
    """
    return jax.device_put(jax.tree_util.tree_map(np.asarray, tree), sharding)
