"""Compile the ``"fused"`` U-Net's Pallas kernels for an H100 (sm_90a) without a GPU.

For every K = 5 convolution of the paper DP (:func:`benchmarks.conv_kernels.unet_convs`) this
lowers :func:`itps_jax.policies.fused.conv_group_norm_mish` to Triton IR for CUDA (as the test
``test_kernel_lowers_to_triton_for_cuda`` does), compiles that IR with the ``triton`` package to
PTX and a cubin, and runs its ``ptxas -v``: whether the kernel compiles at all, whether its
products use Hopper's ``wgmma`` instructions and its loads ``cp.async`` pipelining, its
registers per thread and spills. It cannot time anything.

It needs ``pip install triton`` (not a dependency of the project: ~155 MB) and reads the Triton
module through JAX's private Pallas lowering, so it may need updating with JAX. The ``triton``
version is not the one bundled in XLA, so a pass here is strong evidence, not proof, that the
kernel compiles on the GPU.

Usage::

    python -m benchmarks.triton_offline [--batch 32] [--dtypes bfloat16,float32] [--configs N] [--out results/triton_offline]

``--configs N`` compiles each kernel under the first N settings that ``benchmarks.conv_kernels``
times (tile, block K, warps, stages) instead of the defaults, so a GPU run need not find out
which of them fail to compile or spill.
"""

from __future__ import annotations

import argparse
import collections
import functools
import glob
import inspect
import json
import os
import re
import subprocess
import tempfile
from pathlib import Path

import jax
import jax.numpy as jnp

from itps_jax.policies import fused
from benchmarks.conv_kernels import CONFIGS, unet_convs
from benchmarks.maze_sweep import _write, device_info


H100_SHARED_BYTES = 227 * 1024  # the most shared memory one block may opt into on sm_90
_DEFAULT_WARPS_STAGES = tuple(inspect.signature(fused.conv_group_norm_mish).parameters[k].default
                              for k in ("num_warps", "num_stages"))


def triton_modules(fn, *args) -> list[str]:
    """The Triton IR (text) of every Pallas kernel in ``jax.jit(fn)(*args)``, lowered for CUDA."""
    from jax import export
    from jax._src.pallas.triton import pallas_call_registration as reg

    captured, lower = [], reg.lowering.lower_jaxpr_to_triton_module

    def capture(*a, **k):
        result = lower(*a, **k)
        captured.append(result.module.operation.get_asm(enable_debug_info=False))
        return result

    interpret, fused._interpret = fused._interpret, lambda: False
    reg.lowering.lower_jaxpr_to_triton_module = capture
    try:
        export.export(jax.jit(fn), platforms=["cuda"], disabled_checks=[
            export.DisabledSafetyCheck.custom_call("__gpu$xla.gpu.triton")])(*args)
    finally:
        reg.lowering.lower_jaxpr_to_triton_module = lower
        fused._interpret = interpret
    return captured


def compile_sm90(ttir: str, num_warps: int, num_stages: int) -> dict:
    """Compile Triton IR for sm_90a: instruction counts, registers and spills (``ptxas -v``)."""
    import triton
    from triton.backends.compiler import GPUTarget

    with tempfile.TemporaryDirectory() as d:
        path = os.path.join(d, "kernel.ttir")
        Path(path).write_text(ttir)
        k = triton.compile(path, target=GPUTarget("cuda", 90, 32),
                           options={"num_warps": num_warps, "num_stages": num_stages})
        ptx = k.asm["ptx"]
        Path(d, "k.ptx").write_text(ptx)
        ptxas = glob.glob(os.path.join(os.path.dirname(triton.__file__), "backends/nvidia/bin/ptxas"))[0]
        log = subprocess.run([ptxas, "-v", "--gpu-name", "sm_90a", os.path.join(d, "k.ptx"), "-o",
                              os.path.join(d, "k.cubin")], capture_output=True, text=True, check=True).stderr
    regs = re.search(r"Used (\d+) registers", log)
    spill = re.search(r"(\d+) bytes spill stores", log)
    return {"shared_bytes": k.metadata.shared, "fits_shared": k.metadata.shared <= H100_SHARED_BYTES,
            "wgmma": ptx.count("wgmma.mma_async"),
            "mma_sync": ptx.count("mma.sync"), "cp_async": ptx.count("cp.async.c"),
            "registers": int(regs.group(1)) if regs else None, "spill_bytes": int(spill.group(1)) if spill else 0}


def _conv_block(x, w, bias, gamma, beta, *extra, film, res, **setting):
    """One conv block of the U-Net: ``extra`` is ``[film] [residual] [residual kernel, bias]``."""
    extra, kw = list(extra), {}
    if film:
        kw["film"] = extra.pop(0)
    if res is not None:
        kw["residual"] = extra.pop(0)
    if res:
        kw["residual_kernel"], kw["residual_bias"] = extra
    return fused.conv_group_norm_mish(x, w, bias, gamma, beta, 8, **kw, **setting)


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument("--dtypes", default="bfloat16,float32")
    ap.add_argument("--configs", type=int, default=0,
                    help="compile under the first N conv_kernels settings (default: the kernel's defaults)")
    ap.add_argument("--out", type=Path, default=Path("results/triton_offline"))
    args = ap.parse_args(argv)
    # (rows aim, channels aim, block_k, num_warps, num_stages), or None: the kernel's own choice
    settings = CONFIGS[:args.configs] if args.configs else [None]
    import triton

    s, b, rows = jax.ShapeDtypeStruct, args.batch, []
    for dtype in args.dtypes.split(","):
        dt = jnp.dtype(dtype)
        for (t, c_in, c, film, res), n in collections.Counter(unet_convs()).items():
            shapes = [s((b, t, c_in), dt), s((5, c_in, c), dt), s((c,), dt), s((c,), jnp.float32), s((c,), jnp.float32)]
            shapes += [s((b, 2 * c), dt)] if film else []
            shapes += [] if res is None else [s((b, t, res or c), dt)]
            shapes += [s((res, c), dt), s((c,), dt)] if res else []
            for setting in settings:
                if setting:
                    rows_aim, cols_aim, bk, nw, ns = setting
                    tile = fused.conv_tile(b, t, c, 8, rows_aim, cols_aim)
                else:  # what conv_group_norm_mish picks by itself
                    tile, bk, nw, ns = fused.conv_tile(b, t, c, 8), None, *_DEFAULT_WARPS_STAGES
                entry = {"dtype": dtype, "T": t, "C_in": c_in, "C": c, "film": film, "residual": res,
                         "count": n, "tile": tile}
                if setting:
                    entry.update(block_k=bk, num_warps=nw, num_stages=ns)
                block = functools.partial(_conv_block, film=film, res=res, tile=tile, block_k=bk,
                                          num_warps=nw, num_stages=ns)
                try:
                    [ttir] = triton_modules(block, *shapes)
                    entry.update(compile_sm90(ttir, num_warps=nw, num_stages=ns))
                except Exception as e:  # report and go on: which shapes fail is the point
                    entry["error"] = f"{type(e).__name__}: {str(e)[:300]}"
                rows.append(entry)
                print(json.dumps(entry), flush=True)
    report = {**device_info(), "triton": triton.__version__, "target": "sm_90a", "batch": b, "kernels": rows,
              "all_compiled": all("error" not in r for r in rows),
              "any_spill": any(r.get("spill_bytes") for r in rows),
              "all_fit_shared": all(r.get("fits_shared", True) for r in rows)}
    args.out.mkdir(parents=True, exist_ok=True)
    _write(args.out / "triton_offline.json", json.dumps(report, indent=2) + "\n")
    print("all compiled:", report["all_compiled"], "| any spills:", report["any_spill"],
          "| all fit shared memory:", report["all_fit_shared"])
    return report


if __name__ == "__main__":
    main()
