"""Tests for the Flax port of LeRobot's conditional 1-D U-Net against the PyTorch reference."""

from __future__ import annotations

import functools
import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from safetensors.numpy import load_file

from itps_jax.policies.unet import ConditionalUnet1D, params_from_state_dict, params_to_state_dict

REF_DIR = Path(__file__).parent / "data" / "reference"
PREFIX = "diffusion.unet."


@functools.cache
def _config() -> dict:
    return json.loads((REF_DIR / "dp_small" / "config.json").read_text())


@functools.cache
def _state_dict() -> dict[str, np.ndarray]:
    return load_file(REF_DIR / "dp_small" / "model.safetensors")


@functools.cache
def _vectors() -> dict[str, np.ndarray]:
    return dict(np.load(REF_DIR / "dp_small_vectors.npz"))


def _module() -> ConditionalUnet1D:
    cfg = _config()
    action_dim = cfg["output_shapes"]["action"][0]
    obs_dim = sum(shape[0] for shape in cfg["input_shapes"].values())
    return ConditionalUnet1D(
        action_dim=action_dim,
        global_cond_dim=cfg["n_obs_steps"] * obs_dim,
        down_dims=tuple(cfg["down_dims"]),
        kernel_size=cfg["kernel_size"],
        n_groups=cfg["n_groups"],
        diffusion_step_embed_dim=cfg["diffusion_step_embed_dim"],
        use_film_scale_modulation=cfg["use_film_scale_modulation"],
    )


def _rel_err(out, ref) -> float:
    return float(np.linalg.norm(np.asarray(out) - ref) / np.linalg.norm(ref))


def test_forward_matches_reference():
    module = _module()
    variables = params_from_state_dict(_state_dict(), module)
    v = _vectors()
    out = jax.jit(module.apply)(variables, v["unet_x"], v["unet_t"], v["unet_global_cond"])
    assert out.shape == v["unet_eps"].shape
    assert out.dtype == jnp.float32
    err = _rel_err(out, v["unet_eps"])
    print(f"U-Net relative error vs reference: {err:.3e}")
    assert err <= 1e-4


@pytest.mark.parametrize("impl", ["gemm", "pallas"])
def test_fast_impls_match_reference(impl):
    # Same parameters, other arithmetic: convolutions as one GEMM per layer (+ one Pallas kernel
    # per conv block, interpreted on CPU); the output must still match the torch reference.
    module = _module().clone(impl=impl)
    variables = params_from_state_dict(_state_dict(), module)
    v = _vectors()
    out = jax.jit(module.apply)(variables, v["unet_x"], v["unet_t"], v["unet_global_cond"])
    assert out.dtype == jnp.float32
    assert _rel_err(out, v["unet_eps"]) <= 1e-4


def _dots(module, variables, v):
    """(operand dtypes, result dtype) of every XLA matrix product in ``module.apply``'s jaxpr, and
    the names of its Pallas kernels."""
    jaxpr = jax.make_jaxpr(module.apply)(variables, v["unet_x"], v["unet_t"], v["unet_global_cond"])
    out, kernels = [], []

    def walk(jp):
        for eqn in jp.eqns:
            if eqn.primitive.name == "pallas_call":
                kernels.append(eqn.params["name"])
                continue
            if eqn.primitive.name == "dot_general":
                out.append((tuple(str(x.aval.dtype) for x in eqn.invars), str(eqn.outvars[0].aval.dtype)))
            for param in eqn.params.values():
                if hasattr(param, "jaxpr"):
                    walk(param.jaxpr)

    walk(jaxpr.jaxpr)
    return out, kernels


def test_bf16_gemm_impl_multiplies_into_float32():
    # impl="gemm" in bf16: every convolution's GEMM takes bf16 operands and returns float32 (the
    # product XLA:CPU runs on its bf16 matrix units), the Dense layers keep bf16 results; pallas
    # keeps bf16 results throughout (its kernel accumulates the taps in float32).
    v = _vectors()
    for impl in ("gemm", "pallas"):
        module = _module().clone(impl=impl, dtype=jnp.bfloat16)
        variables = params_from_state_dict(_state_dict(), module)
        kernels = [leaf.shape for leaf in jax.tree_util.tree_leaves(variables["params"]) if leaf.ndim >= 2]
        n_conv, n_dense = sum(len(s) == 3 for s in kernels), sum(len(s) == 2 for s in kernels)
        n_k5, n_1x1 = sum(len(s) == 3 and s[0] == 5 for s in kernels), sum(len(s) == 3 and s[0] == 1 for s in kernels)
        dots, calls = _dots(module, variables, v)
        results = [res for ops, res in dots if ops == ("bfloat16", "bfloat16")]
        if impl == "gemm":
            assert (results.count("float32"), results.count("bfloat16")) == (n_conv, n_dense)
            assert calls == []
        else:
            assert "float32" not in results and len(results) >= n_dense + n_conv // 2
            assert calls == ["taps_group_norm_mish"] * n_k5


def test_gemm_weights_are_the_rearranged_kernels():
    # The collection holds [W_0 | ... | W_4] for every K=5 conv (and a GEMM-layout weight for
    # each down/up-sampling conv), and applying with it changes nothing.
    from itps_jax.policies.unet import gemm_weights

    module = _module().clone(impl="gemm")
    variables = params_from_state_dict(_state_dict(), module)
    v = _vectors()
    args = (v["unet_x"], v["unet_t"], v["unet_global_cond"])
    prepared = gemm_weights(module, variables)
    flat = jax.tree_util.tree_flatten_with_path(prepared["gemm_weights"])[0]
    # 2 res blocks per down level, 2 mid, 2 per up level (one level fewer): 2 convs each, + final;
    # one down- and one up-sampling conv per level but the last.
    n = len(module.down_dims)
    assert len(flat) == 2 * (2 * n + 2 + 2 * (n - 1)) + 1 + 2 * (n - 1)
    for path, w in flat:
        mod = [k.key for k in path][:-1]
        kernel = variables["params"]
        for name in mod:
            kernel = kernel[name]
        kernel = kernel["kernel"]
        k, c_in, c_out = kernel.shape
        if k == 3:  # downsampling: [[W_1, 0], [W_2, W_0]] on [x_2t | x_2t+1]
            assert w.shape == (2 * c_in, 2 * c_out)
            np.testing.assert_array_equal(w[c_in:, c_out:], kernel[0])
            continue
        np.testing.assert_array_equal(w[:, 2 * c_out : 3 * c_out], kernel[2])
        assert w.shape == (c_in, k * c_out)
    out = jax.jit(module.apply)(prepared, *args)
    np.testing.assert_array_equal(out, jax.jit(module.apply)(variables, *args))
    assert gemm_weights(_module(), variables) is variables  # reference: nothing to prepare
    # pallas: a width-changing block's 1x1 residual kernel rides along as a sixth tap of conv1
    pallas = gemm_weights(module.clone(impl="pallas"), variables)["gemm_weights"]
    for name, sub in variables["params"].items():
        if "residual_conv" in sub:
            k, c_in, c_out = sub["conv1"]["block_0"]["kernel"].shape
            w = pallas[name]["conv1"]["block_0"]["w"]
            assert w.shape == (c_in, (k + 1) * c_out)
            np.testing.assert_array_equal(w[:, k * c_out:], sub["residual_conv"]["kernel"][0])


def test_precomputed_films_give_the_same_eps():
    # conditioning() is the timestep/observation half of the network: feeding its FiLM vectors
    # back must reproduce the one-call output (to float32 rounding: the two programs fuse
    # differently), and a wrong set of blocks is refused.
    module = _module()
    variables = params_from_state_dict(_state_dict(), module)
    v = _vectors()
    films = jax.jit(lambda t, c: module.apply(variables, t, c, method=ConditionalUnet1D.conditioning))(
        v["unet_t"], v["unet_global_cond"])
    names = [n for n, _ in module._residual_blocks()]
    assert sorted(films) == sorted(names) and len(names) == 4 * len(module.down_dims)
    for name, width in module._residual_blocks():
        assert films[name].shape == (v["unet_x"].shape[0], 2 * width)
    direct = jax.jit(module.apply)(variables, v["unet_x"], v["unet_t"], v["unet_global_cond"])
    split = jax.jit(lambda x, f: module.apply(variables, x, films=f))(v["unet_x"], films)
    np.testing.assert_allclose(split, direct, rtol=0, atol=1e-5)
    assert _rel_err(split, direct) <= 1e-6
    del films[names[0]]
    with pytest.raises(ValueError, match="one vector per residual block"):
        module.apply(variables, v["unet_x"], films=films)


@pytest.mark.parametrize("kind", ["down", "up"])
def test_gemm_resampling_convs_match_xla(kind):
    # The strided (down) and transposed (up) convolutions as one GEMM each: same parameters, same
    # output as XLA's convolutions, including both sequence ends.
    from itps_jax.policies.unet import _ConvTranspose1d, _Downsample1d

    make = (lambda impl: _Downsample1d(24, impl)) if kind == "down" else (lambda impl: _ConvTranspose1d(24, impl=impl))
    x = jax.random.normal(jax.random.key(0), (3, 8, 16))
    params = make("reference").init(jax.random.key(1), x)
    params = jax.tree.map(lambda p: p + 0.1 * jax.random.normal(jax.random.key(2), p.shape), params)  # bias != 0
    ref = make("reference").apply(params, x)
    out = make("gemm").apply(params, x)
    assert ref.shape == out.shape == (3, 4 if kind == "down" else 16, 24)
    np.testing.assert_allclose(out, ref, rtol=1e-5, atol=1e-5)


def test_unknown_impl_raises():
    module = _module().clone(impl="cudnn")
    variables = params_from_state_dict(_state_dict(), _module())
    v = _vectors()
    with pytest.raises(ValueError, match="impl must be one of"):
        module.apply(variables, v["unet_x"], v["unet_t"], v["unet_global_cond"])


def test_state_dict_round_trip_is_exact():
    module = _module()
    sd = _state_dict()
    back = params_to_state_dict(params_from_state_dict(sd, module), module)
    unet_keys = {k for k in sd if k.startswith(PREFIX)}
    assert set(back) == unet_keys
    for key in unet_keys:
        assert back[key].dtype == np.float32
        np.testing.assert_array_equal(back[key], sd[key], err_msg=key)


def test_bad_state_dict_names_the_key():
    module = _module()
    sd = dict(_state_dict())

    bad_shape = dict(sd)
    key = PREFIX + "up_modules.0.2.weight"
    bad_shape[key] = np.zeros((64, 64, 3), np.float32)
    with pytest.raises(ValueError, match=r"up_modules\.0\.2\.weight.*expected \(64, 64, 4\)"):
        params_from_state_dict(bad_shape, module)

    missing = dict(sd)
    key = PREFIX + "mid_modules.1.cond_encoder.1.bias"
    del missing[key]
    extra_key = PREFIX + "mid_modules.2.conv1.block.0.bias"
    missing[extra_key] = np.zeros((128,), np.float32)
    with pytest.raises(ValueError) as info:
        params_from_state_dict(missing, module)
    assert key in str(info.value)
    assert extra_key in str(info.value)


def test_random_init_jit_float_timestep():
    module = ConditionalUnet1D(
        action_dim=3, global_cond_dim=5, down_dims=(16, 32), n_groups=4, diffusion_step_embed_dim=16
    )
    x = jnp.linspace(-1.0, 1.0, 3 * 8 * 3).reshape(3, 8, 3)
    cond = jnp.ones((3, 5))
    t = jnp.full((3,), 7.5, jnp.float32)  # non-integer on purpose

    # The parameter tree comes from module.init (traced only); the values are drawn with numpy
    # because compiling ~70 threefry draws takes XLA:CPU longer than this whole file should.
    shapes = jax.eval_shape(module.init, jax.random.PRNGKey(0), x, t, cond)
    rng = np.random.default_rng(0)
    variables = jax.tree.map(
        lambda s: jnp.asarray(0.3 * rng.standard_normal(s.shape), jnp.float32), shapes
    )

    # One jitted program for both forwards: CPU compiles dominate this file's runtime.
    @jax.jit
    def run(variables):
        return module.apply(variables, x, t, cond), module.apply(variables, x, jnp.float32(7.5), cond)

    out, scalar_t = run(variables)
    assert out.shape == (3, 8, 3)
    assert out.dtype == jnp.float32
    assert np.all(np.isfinite(out))
    assert np.std(np.asarray(out)) > 0
    # A scalar timestep broadcasts over the batch.
    np.testing.assert_allclose(scalar_t, out, rtol=1e-6, atol=1e-6)

    # The state-dict conversion works for any configuration, not only the reference one.
    again = params_from_state_dict(params_to_state_dict(variables, module), module)
    jax.tree.map(np.testing.assert_array_equal, again, variables)


def test_bad_horizon_raises():
    module = _module()
    variables = params_from_state_dict(_state_dict(), module)
    with pytest.raises(ValueError, match="divisible"):
        jax.jit(module.apply)(variables, jnp.zeros((1, 62, 2)), jnp.zeros((1,)), jnp.zeros((1, 8)))
