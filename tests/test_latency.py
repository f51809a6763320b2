"""benchmarks.latency's command line (the timing itself belongs to GPU runs, not to tests)."""

import pytest


def test_unknown_unet_impl_is_refused_before_any_compile(capsys):
    from benchmarks import latency

    with pytest.raises(SystemExit):
        latency.main(["--impls", "reference,cudnn", "--dp", "none"])
    assert "unknown ['cudnn']" in capsys.readouterr().err


def test_conv_kernels_benchmark_times_the_unets_own_convolutions():
    # benchmarks.conv_kernels lists the U-Net's K=5 convolutions itself; they must be the
    # paper DP's: same (C_in, C) multiset as its parameters, in the same count.
    import collections

    import jax

    from benchmarks import conv_kernels
    from itps_jax import DiffusionConfig, DiffusionPolicy

    cfg = DiffusionConfig(horizon=64, n_action_steps=63, down_dims=(128, 256, 512), diffusion_step_embed_dim=128)
    unet = DiffusionPolicy(params=None, stats=None, config=cfg).unet
    shapes = jax.eval_shape(unet.init, jax.random.key(0), jax.ShapeDtypeStruct((1, 64, 2), "float32"),
                            jax.ShapeDtypeStruct((1,), "int32"),
                            jax.ShapeDtypeStruct((1, cfg.global_cond_dim), "float32"))["params"]
    k5 = [leaf.shape[1:] for leaf in jax.tree_util.tree_leaves(shapes) if leaf.ndim == 3 and leaf.shape[0] == 5]
    listed = conv_kernels.unet_convs(2, (128, 256, 512), 64)
    assert collections.Counter(k5) == collections.Counter((c_in, c) for _, c_in, c, _, _ in listed)
    # residual 1x1 convs where a block changes width: one per such block
    n_1x1 = sum(leaf.ndim == 3 and leaf.shape[0] == 1 for leaf in jax.tree_util.tree_leaves(shapes)) - 1
    assert sum(1 for *_, r in listed if r) == n_1x1


def test_triton_offline_captures_the_kernels_triton_ir():
    # benchmarks.triton_offline reads the Triton IR that the CUDA lowering of a fused conv block
    # produces (compiling it needs the optional `triton` package; that part is not run here).
    import jax
    import jax.numpy as jnp

    from benchmarks.triton_offline import triton_modules
    from itps_jax.policies import fused

    s = jax.ShapeDtypeStruct
    args = (s((4, 16, 32), jnp.bfloat16), s((5, 32, 64), jnp.bfloat16), s((64,), jnp.bfloat16),
            s((64,), jnp.float32), s((64,), jnp.float32))
    [ttir] = triton_modules(lambda *a: fused.conv_group_norm_mish(*a, 8), *args)
    assert ttir.startswith("module @conv_group_norm_mish") and "tt.dot" in ttir and "scf.for" in ttir
    assert fused._interpret() is True  # restored after the capture
