"""Per-layer timing of the ``"pallas"`` U-Net's convolution kernels, one shape at a time.

For every K = 5 convolution of a DP U-Net (default: the paper's, 128/256/512, horizon 64) at
batch ``--batch``, times three ways to compute "conv → GroupNorm → Mish → FiLM/residual":

* ``xla``: :func:`itps_jax.policies.fused.conv_group_norm_mish_xla` compiled by XLA;
* ``gemm_taps``: one XLA GEMM for all taps, then the taps kernel
  (:func:`~itps_jax.policies.fused.taps_group_norm_mish`);
* ``conv[...]``: :func:`~itps_jax.policies.fused.conv_group_norm_mish`, the whole chain in one
  kernel, for several tile / block-K / warp / stage settings.

Each timing is one compiled program making ``--repeat`` independent calls on distinct inputs
(so launches go through one command buffer, as in the sampler's loop), median over ``--runs``,
divided by ``--repeat``. The report sums the per-layer times over the network (each layer
weighted by how often it occurs) and checks each kernel against the ``xla`` output.

Usage::

    python -m benchmarks.conv_kernels [--batch 32] [--dtype bfloat16] [--out results/conv_kernels]
"""

from __future__ import annotations

import argparse
import collections
import json
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from itps_jax.policies import fused
from benchmarks.maze_sweep import _write, device_info

# (samples-per-program rows aim, channels aim, block_k, num_warps, num_stages)
CONFIGS = [(64, 64, 64, 4, 2), (64, 64, 64, 4, 3), (64, 64, 128, 4, 3), (64, 64, 32, 4, 3),
           (64, 64, 64, 8, 3), (128, 64, 64, 4, 3), (64, 128, 64, 4, 3), (128, 128, 64, 8, 3),
           (32, 64, 64, 4, 3)]


def unet_convs(action_dim=2, down_dims=(128, 256, 512), horizon=64):
    """Every K=5 conv of the U-Net as (T, C_in, C, film, residual C_r or 0 or None)."""
    convs = []
    t, c_prev, skips = horizon, action_dim, []
    for i, d in enumerate(down_dims):
        for k in range(2):
            c_in = c_prev if k == 0 else d
            convs += [(t, c_in, d, True, None), (t, d, d, False, c_in if c_in != d else 0)]
        skips.append(d)
        c_prev = d
        if i < len(down_dims) - 1:
            t //= 2
    convs += [(t, d, d, True, None), (t, d, d, False, 0)] * 2
    for d in reversed(down_dims[:-1]):
        c_in = c_prev + skips.pop()
        convs += [(t, c_in, d, True, None), (t, d, d, False, c_in), (t, d, d, True, None), (t, d, d, False, 0)]
        c_prev, t = d, t * 2
    convs.append((t, down_dims[0], down_dims[0], False, None))
    return convs


def _inputs(key, b, t, c_in, c, film, res, dtype, repeat):
    ks = jax.random.split(key, 8)
    w = (jax.random.normal(ks[0], (5, c_in, c)) / np.sqrt(5 * c_in)).astype(dtype)
    bias, gamma, beta = (jax.random.normal(ks[i], (c,)).astype(dtype) for i in (1, 2, 3))
    kw = {}
    if film:
        kw["film"] = jax.random.normal(ks[4], (b, 2 * c)).astype(dtype)
    xs = [jax.random.normal(jax.random.fold_in(ks[5], r), (b, t, c_in)).astype(dtype) for r in range(repeat)]
    if res is not None:  # the residual block's input: (C_r) through the 1x1 conv, or (C) as is
        kw["residuals"] = [jax.random.normal(jax.random.fold_in(ks[6], r), (b, t, res or c)).astype(dtype)
                           for r in range(repeat)]
        kw["residual_kernel"] = None if res == 0 else (jax.random.normal(ks[6], (res, c)) / np.sqrt(res)).astype(dtype)
        kw["residual_bias"] = None if res == 0 else jax.random.normal(ks[7], (c,)).astype(dtype)
    return xs, (w, bias, gamma, beta), kw


def _time(fn, args, runs):
    out = fn(*args)
    jax.block_until_ready(out)
    ts = []
    for _ in range(runs):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        ts.append(time.perf_counter() - t0)
    return float(np.median(ts)), out


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument("--dtype", default="bfloat16")
    ap.add_argument("--repeat", type=int, default=16)
    ap.add_argument("--runs", type=int, default=20)
    ap.add_argument("--groups", type=int, default=8)
    ap.add_argument("--configs", type=int, default=len(CONFIGS), help="time the first N kernel settings")
    ap.add_argument("--out", type=Path, default=Path("results/conv_kernels"))
    args = ap.parse_args(argv)
    dtype = jnp.dtype(args.dtype)
    b, g, rep = args.batch, args.groups, args.repeat
    convs = unet_convs()
    counts = collections.Counter(convs)
    rows = []
    for shape, n in counts.items():
        t, c_in, c, film, res = shape
        xs, (w, bias, gamma, beta), kw = _inputs(jax.random.PRNGKey(len(rows)), b, t, c_in, c, film, res, dtype, rep)

        data = (tuple(xs), tuple(kw.pop("residuals", [None] * rep)))
        extra = {k: v for k, v in kw.items() if k != "residual_kernel" and k != "residual_bias"}

        def run_xla(xs, rs):
            return tuple(fused.conv_group_norm_mish_xla(x, w, bias, gamma, beta, g, 1e-5, residual=r,
                                                        residual_kernel=kw.get("residual_kernel"),
                                                        residual_bias=kw.get("residual_bias"), **extra) for x, r in zip(xs, rs))

        def run_taps(xs, rs):
            outs = []
            rk = kw.get("residual_kernel")
            for x, r in zip(xs, rs):
                z = jnp.dot(x.reshape(b * t, c_in), fused.taps_side_by_side(w)).reshape(b, t, 5, c)
                tap = None
                if rk is not None:  # the 1x1 residual conv's product, read in place as a tap
                    r, tap = jnp.dot(r.reshape(b * t, -1), rk).reshape(b, t, 1, c), 0
                outs.append(fused.taps_group_norm_mish(z, bias, gamma, beta, g, 1e-5, residual=r,
                                                       residual_bias=kw.get("residual_bias"),
                                                       residual_tap=tap, **extra))
            return tuple(outs)

        entry = {"T": t, "C_in": c_in, "C": c, "film": film, "residual": res, "count": n}
        sec, ref = _time(jax.jit(run_xla), data, args.runs)
        entry["xla_us"] = 1e6 * sec / rep
        sec, out = _time(jax.jit(run_taps), data, args.runs)
        entry["gemm_taps_us"] = 1e6 * sec / rep
        entry["gemm_taps_err"] = float(max(jnp.max(jnp.abs(o.astype(jnp.float32) - r.astype(jnp.float32)))
                                           for o, r in zip(out, ref)))
        for rows_aim, cols_aim, bk, nw, ns in CONFIGS[:args.configs]:
            tile = fused.conv_tile(b, t, c, g, rows_aim, cols_aim)
            name = f"conv[{tile[0]}x{t},{tile[1]}x{c // g},bk{bk},w{nw},s{ns}]"

            def run_conv(xs, rs, tile=tile, bk=bk, nw=nw, ns=ns):
                return tuple(fused.conv_group_norm_mish(x, w, bias, gamma, beta, g, 1e-5, residual=r,
                                                        residual_kernel=kw.get("residual_kernel"),
                                                        residual_bias=kw.get("residual_bias"), tile=tile,
                                                        block_k=bk, num_warps=nw, num_stages=ns, **extra)
                             for x, r in zip(xs, rs))
            try:
                sec, out = _time(jax.jit(run_conv), data, args.runs)
            except Exception as e:  # a setting Triton cannot compile: report it, go on
                entry[name] = f"failed: {type(e).__name__}: {str(e)[:200]}"
                continue
            err = max(float(jnp.max(jnp.abs(o.astype(jnp.float32) - r.astype(jnp.float32)))) for o, r in zip(out, ref))
            entry[name] = {"us": 1e6 * sec / rep, "err": err}
        timed = {k: v["us"] for k, v in entry.items() if k.startswith("conv[") and isinstance(v, dict)}
        if timed:
            entry["best"] = min(timed, key=timed.get)
            entry["best_us"] = timed[entry["best"]]
        rows.append(entry)
        print(json.dumps({k: (round(v, 2) if isinstance(v, float) else v) for k, v in entry.items()
                          if not k.startswith("conv[")}), flush=True)
    tot = {k: sum(r[k] * r["count"] for r in rows if k in r) for k in ("xla_us", "gemm_taps_us", "best_us")}
    report = {**device_info(), "batch": b, "dtype": args.dtype, "repeat": rep, "runs": args.runs,
              "per_network_us": tot, "layers": rows}
    print("per network (sum over convs):", {k: round(v, 1) for k, v in tot.items()})
    args.out.mkdir(parents=True, exist_ok=True)
    _write(args.out / "conv_kernels.json", json.dumps(report, indent=2) + "\n")
    return report


if __name__ == "__main__":
    main()
