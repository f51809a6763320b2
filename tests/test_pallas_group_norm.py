"""The ``"pallas"`` U-Net's kernel (shifted sum → GroupNorm → Mish → FiLM/residual) against its
jax.numpy specification and hand-written loops."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from itps_jax.policies import pallas_group_norm as pgn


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
    got = pgn.taps_group_norm_mish_xla(z, bias, gamma, beta, 4, **kw)
    np.testing.assert_allclose(got, _direct(z, bias, gamma, beta, 4, **kw), rtol=2e-5, atol=2e-5)


@pytest.mark.parametrize("extra", ["none", "film", "shift", "residual"])
def test_kernel_matches_spec(extra):
    z, bias, gamma, beta, film, residual = _inputs()
    kw = _extras(extra, film, residual, gamma)
    got = jax.jit(lambda *a: pgn.taps_group_norm_mish(*a, 4, **kw))(z, bias, gamma, beta)
    want = pgn.taps_group_norm_mish_xla(z, bias, gamma, beta, 4, **kw)
    assert got.shape == (2, 8, 16) and got.dtype == jnp.float32
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)


def test_kernel_gradient_is_the_specs():
    z, bias, gamma, beta, film, residual = _inputs()

    def loss(f):
        return lambda z, s: jnp.sum(jnp.sin(f(z, bias, gamma, beta, 4, film=s, residual=residual)))

    g_kernel = jax.grad(loss(pgn.taps_group_norm_mish), argnums=(0, 1))(z, film)
    g_spec = jax.grad(loss(pgn.taps_group_norm_mish_xla), argnums=(0, 1))(z, film)
    for a, b in zip(g_kernel, g_spec):
        assert float(jnp.max(jnp.abs(b))) > 0
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-5)


def test_non_power_of_two_tile_is_refused():
    z, bias, gamma, beta, _, _ = _inputs(t=12)
    with pytest.raises(ValueError, match="power-of-two"):
        pgn.taps_group_norm_mish(z, bias, gamma, beta, 4)
    with pytest.raises(ValueError, match="divisible"):
        pgn.check_shapes(8, 16, 3)
    z, bias, gamma, beta, film, _ = _inputs()
    with pytest.raises(ValueError, match="film must have shape"):
        pgn.taps_group_norm_mish(z, bias, gamma, beta, 4, film=film[:, :5])


def test_extra_tap_and_in_place_residual():
    # A 6-tap GEMM output: the first 5 taps are the convolution, the 6th a residual 1x1
    # convolution's product. taps=5 must ignore the 6th, residual_tap=5 must add exactly it —
    # the same as slicing first, in the spec, the kernel and the kernel's gradient.
    z6, bias, gamma, beta, film, _ = _inputs(k=6)
    r6 = _inputs(k=6, seed=1)[0]
    kw = dict(film=film, residual=r6, residual_bias=gamma, taps=5, residual_tap=5)
    sliced = dict(film=film, residual=r6[:, :, 5], residual_bias=gamma)
    want = _direct(z6[:, :, :5], bias, gamma, beta, 4, **sliced)
    np.testing.assert_allclose(pgn.taps_group_norm_mish_xla(z6, bias, gamma, beta, 4, **kw), want,
                               rtol=2e-5, atol=2e-5)
    got = jax.jit(lambda *a: pgn.taps_group_norm_mish(*a, 4, **kw))(z6, bias, gamma, beta)
    np.testing.assert_allclose(got, want, rtol=2e-5, atol=2e-5)

    def loss(f):
        return lambda z, r: jnp.sum(jnp.sin(f(z, bias, gamma, beta, 4, film=film, residual=r,
                                              taps=5, residual_tap=5)))

    g_kernel = jax.grad(loss(pgn.taps_group_norm_mish), argnums=(0, 1))(z6, r6)
    g_spec = jax.grad(loss(pgn.taps_group_norm_mish_xla), argnums=(0, 1))(z6, r6)
    for a, b in zip(g_kernel, g_spec):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-5)
    assert float(jnp.max(jnp.abs(g_spec[0][:, :, 5]))) == 0  # the ignored tap gets no gradient
    assert float(jnp.max(jnp.abs(g_spec[1][:, :, :5]))) == 0
    with pytest.raises(ValueError, match="taps must be in"):
        pgn.taps_group_norm_mish(z6, bias, gamma, beta, 4, taps=7)
    with pytest.raises(ValueError, match="does not fit"):
        pgn.taps_group_norm_mish(z6, bias, gamma, beta, 4, residual=r6, residual_tap=6)
    with pytest.raises(ValueError, match="does not fit"):
        pgn.taps_group_norm_mish(z6, bias, gamma, beta, 4, residual=r6)  # 4-D needs a tap


TRITON = "__gpu$xla.gpu.triton"


def _lowered_for_cuda(monkeypatch, f, *args) -> str:
    """The StableHLO text of ``jit(f)`` exported for CUDA with Pallas' interpreter off."""
    from jax import export

    monkeypatch.setattr(pgn, "_interpret", lambda: False)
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
        return pgn.taps_group_norm_mish(z, bias, gamma, beta, groups, film=film, residual=z,
                                          residual_bias=res_bias, taps=5, residual_tap=5)

    text = _lowered_for_cuda(monkeypatch, f, z, v, v, v, film, v)
    assert text.count(TRITON) == 1 and "taps_group_norm_mish" in text
