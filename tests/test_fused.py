"""The fused kernels against their jax.numpy specifications: the taps kernel (shifted sum →
GroupNorm → Mish → FiLM/residual, ``"pallas"``) and the whole-conv kernel (``"fused"``, checked
against XLA's own convolution)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from itps_jax.policies import fused


def _inputs(b=2, t=8, k=5, c=16, seed=0):
    rng = np.random.default_rng(seed)
    a = lambda *s: jnp.asarray(rng.standard_normal(s), jnp.float32)  # noqa: E731
    return a(b, t, k, c), a(c), a(c), a(c), a(b, 2 * c), a(b, t, c)


def _direct(z, bias, gamma, beta, groups, eps=1e-5, film=None, residual=None, residual_bias=None):
    """Hand-written loops: tap k at step t reads input step t + k - K//2 (zero outside)."""
    z = np.asarray(z, np.float64)
    b, t, k, c = z.shape
    y = np.tile(np.asarray(bias, np.float64), (b, t, 1))
    for j in range(k):
        for s in range(t):
            src = s + j - k // 2
            if 0 <= src < t:
                y[:, s] += z[:, src, j]
    yg = y.reshape(b, t, groups, c // groups)
    mean = yg.mean(axis=(1, 3), keepdims=True)
    var = ((yg - mean) ** 2).mean(axis=(1, 3), keepdims=True)
    y = ((yg - mean) / np.sqrt(var + eps)).reshape(b, t, c) * np.asarray(gamma) + np.asarray(beta)
    y = y * np.tanh(np.log1p(np.exp(y)))
    if film is not None:
        film = np.asarray(film, np.float64)[:, None]
        y = film[..., :c] * y + film[..., c:] if film.shape[-1] == 2 * c else y + film
    if residual is not None:
        y = y + np.asarray(residual)
    if residual_bias is not None:
        y = y + np.asarray(residual_bias)
    return y


def _extras(extra, film, residual, bias):
    return {"none": {}, "film": {"film": film}, "shift": {"film": film[:, :16]},
            "residual": {"residual": residual, "residual_bias": bias}}[extra]


@pytest.mark.parametrize("extra", ["none", "film", "shift", "residual"])
def test_spec_matches_hand_computed(extra):
    z, bias, gamma, beta, film, residual = _inputs()
    kw = _extras(extra, film, residual, gamma)
    got = fused.taps_group_norm_mish_xla(z, bias, gamma, beta, 4, **kw)
    np.testing.assert_allclose(got, _direct(z, bias, gamma, beta, 4, **kw), rtol=2e-5, atol=2e-5)


@pytest.mark.parametrize("extra", ["none", "film", "shift", "residual"])
def test_kernel_matches_spec(extra):
    z, bias, gamma, beta, film, residual = _inputs()
    kw = _extras(extra, film, residual, gamma)
    got = jax.jit(lambda *a: fused.taps_group_norm_mish(*a, 4, **kw))(z, bias, gamma, beta)
    want = fused.taps_group_norm_mish_xla(z, bias, gamma, beta, 4, **kw)
    assert got.shape == (2, 8, 16) and got.dtype == jnp.float32
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)


def test_kernel_gradient_is_the_specs():
    z, bias, gamma, beta, film, residual = _inputs()

    def loss(f):
        return lambda z, s: jnp.sum(jnp.sin(f(z, bias, gamma, beta, 4, film=s, residual=residual)))

    g_kernel = jax.grad(loss(fused.taps_group_norm_mish), argnums=(0, 1))(z, film)
    g_spec = jax.grad(loss(fused.taps_group_norm_mish_xla), argnums=(0, 1))(z, film)
    for a, b in zip(g_kernel, g_spec):
        assert float(jnp.max(jnp.abs(b))) > 0
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-5)


def test_non_power_of_two_tile_is_refused():
    z, bias, gamma, beta, _, _ = _inputs(t=12)
    with pytest.raises(ValueError, match="power-of-two"):
        fused.taps_group_norm_mish(z, bias, gamma, beta, 4)
    with pytest.raises(ValueError, match="divisible"):
        fused.check_shapes(8, 16, 3)
    z, bias, gamma, beta, film, _ = _inputs()
    with pytest.raises(ValueError, match="film must have shape"):
        fused.taps_group_norm_mish(z, bias, gamma, beta, 4, film=film[:, :5])


def test_extra_tap_and_in_place_residual():
    # A 6-tap GEMM output: the first 5 taps are the convolution, the 6th a residual 1x1
    # convolution's product. taps=5 must ignore the 6th, residual_tap=5 must add exactly it —
    # the same as slicing first, in the spec, the kernel and the kernel's gradient.
    z6, bias, gamma, beta, film, _ = _inputs(k=6)
    r6 = _inputs(k=6, seed=1)[0]
    kw = dict(film=film, residual=r6, residual_bias=gamma, taps=5, residual_tap=5)
    sliced = dict(film=film, residual=r6[:, :, 5], residual_bias=gamma)
    want = _direct(z6[:, :, :5], bias, gamma, beta, 4, **sliced)
    np.testing.assert_allclose(fused.taps_group_norm_mish_xla(z6, bias, gamma, beta, 4, **kw), want,
                               rtol=2e-5, atol=2e-5)
    got = jax.jit(lambda *a: fused.taps_group_norm_mish(*a, 4, **kw))(z6, bias, gamma, beta)
    np.testing.assert_allclose(got, want, rtol=2e-5, atol=2e-5)

    def loss(f):
        return lambda z, r: jnp.sum(jnp.sin(f(z, bias, gamma, beta, 4, film=film, residual=r,
                                              taps=5, residual_tap=5)))

    g_kernel = jax.grad(loss(fused.taps_group_norm_mish), argnums=(0, 1))(z6, r6)
    g_spec = jax.grad(loss(fused.taps_group_norm_mish_xla), argnums=(0, 1))(z6, r6)
    for a, b in zip(g_kernel, g_spec):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-5)
    assert float(jnp.max(jnp.abs(g_spec[0][:, :, 5]))) == 0  # the ignored tap gets no gradient
    assert float(jnp.max(jnp.abs(g_spec[1][:, :, :5]))) == 0
    with pytest.raises(ValueError, match="taps must be in"):
        fused.taps_group_norm_mish(z6, bias, gamma, beta, 4, taps=7)
    with pytest.raises(ValueError, match="does not fit"):
        fused.taps_group_norm_mish(z6, bias, gamma, beta, 4, residual=r6, residual_tap=6)
    with pytest.raises(ValueError, match="does not fit"):
        fused.taps_group_norm_mish(z6, bias, gamma, beta, 4, residual=r6)  # 4-D needs a tap


TRITON = "__gpu$xla.gpu.triton"


def _lowered_for_cuda(monkeypatch, f, *args) -> str:
    """The StableHLO text of ``jit(f)`` exported for CUDA with Pallas' interpreter off."""
    from jax import export

    monkeypatch.setattr(fused, "_interpret", lambda: False)
    exported = export.export(jax.jit(f), platforms=["cuda"],
                             disabled_checks=[export.DisabledSafetyCheck.custom_call(TRITON)])(*args)
    return exported.mlir_module()


def test_kernel_lowers_to_triton_for_cuda(monkeypatch):
    # Lowering (Pallas -> Triton IR) runs on this CPU: exporting for CUDA with the interpreter
    # off checks that every op in the kernel has a Triton lowering and that Triton, not Mosaic
    # GPU, is the backend, without a GPU. Compiling the IR to PTX is left to a GPU run (or to
    # benchmarks.triton_offline).
    b, t, c, groups = 4, 16, 64, 8
    z = jax.ShapeDtypeStruct((b, t, 6, c), jnp.bfloat16)
    v = jax.ShapeDtypeStruct((c,), jnp.float32)
    film = jax.ShapeDtypeStruct((b, 2 * c), jnp.float32)

    def f(z, bias, gamma, beta, film, res_bias):
        return fused.taps_group_norm_mish(z, bias, gamma, beta, groups, film=film, residual=z,
                                          residual_bias=res_bias, taps=5, residual_tap=5)

    text = _lowered_for_cuda(monkeypatch, f, z, v, v, v, film, v)
    assert text.count(TRITON) == 1 and "taps_group_norm_mish" in text


# --- conv_group_norm_mish: the whole conv block in one kernel -------------------------------------


def _conv_arrays(b, t, c_in, c, c_res=None, seed=0):
    rng = np.random.default_rng(seed)
    a = lambda *s: jnp.asarray(rng.standard_normal(s), jnp.float32)  # noqa: E731
    x, w = a(b, t, c_in), a(5, c_in, c) / np.sqrt(5 * c_in)
    res = {"film": a(b, 2 * c), "shift": a(b, c), "residual": a(b, t, c)}
    if c_res:
        res["res_in"], res["res_w"], res["res_b"] = a(b, t, c_res), a(c_res, c) / np.sqrt(c_res), a(c)
    return x, w, a(c), a(c), a(c), res


def _by_xla(x, w, bias, gamma, beta, groups, film=None, residual=None, res_w=None, res_b=None, eps=1e-5):
    """XLA's own convolution, then GroupNorm, Mish, FiLM and the residual, in float64 numpy."""
    y = jax.lax.conv_general_dilated(x, w, (1,), [(2, 2)], dimension_numbers=("NWC", "WIO", "NWC"),
                                     precision="highest")
    y = np.asarray(y, np.float64) + np.asarray(bias)
    b, t, c = y.shape
    yg = y.reshape(b, t, groups, c // groups)
    yg = (yg - yg.mean(axis=(1, 3), keepdims=True)) / np.sqrt(yg.var(axis=(1, 3), keepdims=True) + eps)
    y = yg.reshape(b, t, c) * np.asarray(gamma) + np.asarray(beta)
    y = y * np.tanh(np.log1p(np.exp(y)))
    if film is not None:
        film = np.asarray(film, np.float64)[:, None]
        y = film[..., :c] * y + film[..., c:] if film.shape[-1] == 2 * c else y + film
    if residual is not None:
        r = np.asarray(residual, np.float64)
        y = y + (r @ np.asarray(res_w, np.float64) if res_w is not None else r)
    if res_b is not None:
        y = y + np.asarray(res_b)
    return y


CONV_CASES = {  # (B, T, C_in, C, groups, extras, tile)
    "plain": (2, 16, 8, 32, 8, (), None),
    "film, C_in 2 (one masked K block), batch padded": (3, 8, 2, 16, 4, ("film",), None),
    "shift + residual": (4, 16, 24, 64, 8, ("shift", "residual"), None),
    "1x1 residual conv": (2, 32, 40, 64, 8, ("res_conv",), None),
    "film + residual conv, 2x2 tile": (4, 16, 32, 64, 8, ("film", "res_conv"), (2, 2)),
}


def _conv_kwargs(f, case, res):
    b, t, c_in, c, groups, extras, tile = case
    kw = {}
    if "film" in extras:
        kw["film"] = res["film"]
    if "shift" in extras:
        kw["film"] = res["shift"]
    if "residual" in extras:
        kw["residual"] = res["residual"]
    if "res_conv" in extras:
        kw.update(residual=res["res_in"], residual_kernel=res["res_w"], residual_bias=res["res_b"])
    if f is fused.conv_group_norm_mish and tile:
        kw["tile"] = tile
    return kw


@pytest.mark.parametrize("name", list(CONV_CASES))
def test_conv_kernel_and_spec_match_xla_convolution(name):
    case = CONV_CASES[name]
    b, t, c_in, c, groups, extras, tile = case
    x, w, bias, gamma, beta, res = _conv_arrays(b, t, c_in, c, c_res=48 if "res_conv" in extras else None)
    kw = _conv_kwargs(fused.conv_group_norm_mish, case, res)
    want = _by_xla(x, w, bias, gamma, beta, groups, kw.get("film"), kw.get("residual"),
                   kw.get("residual_kernel"), kw.get("residual_bias"))
    spec_kw = {k: v for k, v in kw.items() if k != "tile"}
    spec = fused.conv_group_norm_mish_xla(x, w, bias, gamma, beta, groups, **spec_kw)
    got = jax.jit(lambda *a: fused.conv_group_norm_mish(*a, groups, **kw))(x, w, bias, gamma, beta)
    assert got.shape == (b, t, c) and got.dtype == jnp.float32
    np.testing.assert_allclose(spec, want, rtol=2e-5, atol=2e-5)
    np.testing.assert_allclose(got, want, rtol=2e-5, atol=2e-5)


def test_conv_kernel_gradient_is_the_specs():
    x, w, bias, gamma, beta, res = _conv_arrays(2, 16, 24, 32, c_res=16)
    kw = dict(film=res["film"], residual=res["res_in"], residual_kernel=res["res_w"], residual_bias=res["res_b"])

    def loss(f):
        return lambda x, w, film: jnp.sum(jnp.sin(f(x, w, bias, gamma, beta, 8, **{**kw, "film": film})))

    g_kernel = jax.grad(loss(fused.conv_group_norm_mish), argnums=(0, 1, 2))(x, w, res["film"])
    g_spec = jax.grad(loss(fused.conv_group_norm_mish_xla), argnums=(0, 1, 2))(x, w, res["film"])
    for a, b in zip(g_kernel, g_spec):
        assert float(jnp.max(jnp.abs(b))) > 0
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-5)


def test_conv_tiles_hold_whole_groups():
    # (samples, groups) per program: whole samples x whole GroupNorm groups, >= 16 rows.
    assert fused.conv_tile(32, 64, 128, 8) == (1, 4)
    assert fused.conv_tile(32, 16, 512, 8) == (4, 1)
    assert fused.conv_tile(1, 8, 64, 8) == (2, 8)  # one sample of 8 steps: padded to two
    assert fused.conv_tile(32, 16, 512, 8, rows=128, cols=128) == (8, 2)


def test_conv_bad_inputs_are_refused():
    x, w, bias, gamma, beta, res = _conv_arrays(2, 16, 8, 32, c_res=16)
    with pytest.raises(ValueError, match="power-of-two"):
        fused.conv_group_norm_mish(x[:, :12], w, bias, gamma, beta, 8)
    with pytest.raises(ValueError, match="do not fit"):
        fused.conv_group_norm_mish(x[..., :4], w, bias, gamma, beta, 8)
    with pytest.raises(ValueError, match="film must have shape"):
        fused.conv_group_norm_mish(x, w, bias, gamma, beta, 8, film=res["film"][:, :5])
    with pytest.raises(ValueError, match="does not fit"):
        fused.conv_group_norm_mish(x, w, bias, gamma, beta, 8, residual=res["res_in"])  # 16 != 32, no kernel
    with pytest.raises(ValueError, match="tile"):
        fused.conv_group_norm_mish(x, w, bias, gamma, beta, 8, tile=(1, 3))
    with pytest.raises(ValueError, match="tile"):
        fused.conv_group_norm_mish(x[:, :8], w, bias, gamma, beta, 8, tile=(1, 1))  # 8 rows < 16
    with pytest.raises(ValueError, match="needs a residual"):
        fused.conv_group_norm_mish(x, w, bias, gamma, beta, 8, residual_kernel=res["res_w"])


def test_conv_kernel_lowers_to_triton_for_cuda(monkeypatch):
    # As for the taps kernel: Pallas -> Triton IR lowering of the whole-conv kernel, on this CPU.
    s = jax.ShapeDtypeStruct
    b, t, c_in, c, c_res = 32, 16, 256, 512, 128
    bf, f32 = jnp.bfloat16, jnp.float32
    args = (s((b, t, c_in), bf), s((5, c_in, c), bf), s((c,), bf), s((c,), f32), s((c,), f32),
            s((b, 2 * c), bf), s((b, t, c_res), bf), s((c_res, c), bf), s((c,), bf))

    def f(x, w, bias, gamma, beta, film, r, rw, rb):
        return fused.conv_group_norm_mish(x, w, bias, gamma, beta, 8, film=film, residual=r,
                                          residual_kernel=rw, residual_bias=rb)

    text = _lowered_for_cuda(monkeypatch, f, *args)
    assert text.count(TRITON) == 1 and "conv_group_norm_mish" in text
