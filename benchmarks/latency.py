"""Steering latency per method: one trial (B = 32) and 100 trials x 32 (B = 3200) in one call.

Times the same compiled programs the sweep runs (:class:`benchmarks.runner.Program`,
``jit(vmap(build_steer(...)))`` over trials) on whatever device JAX sees, for

* ``paper_dp``: the paper's DP size (U-Net down_dims 128/256/512, horizon 64, step embedding 128)
  with random weights -- latency does not depend on the weights;
* ``shipped_dp``: the shipped maze DP (``--dp``), skipped if it is not installed.

Latency is the median of ``--runs`` calls after one warm-up call, each ended by
``block_until_ready``; compile time is ``lower + compile`` of the program. The published
numbers to beat (the paper's DP size) are printed beside.

Usage::

    python -m benchmarks.latency [--quick] [--out results/latency] [--dp maze2d_dp]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from tqdm import tqdm

import itps_jax
from itps_jax.policies.unet import IMPLS
from benchmarks.runner import Program, device_info, random_variables, write_text
from itps_jax.steering import DEFAULT_GUIDE_RATIO, default_guide_ratio
from envs.maze2d import SCENE as MAZE

#: The maze's sketch task (its trials are the timed inputs).
SKETCH = MAZE.tasks["sketch"]

__all__ = ["PUBLISHED", "paper_dp", "time_program", "markdown", "main"]

#: Published steering latency to beat (ms, the paper's DP size), by device and batch size.
PUBLISHED = {
    "H100": {32: {"ss": 319.0, "pr": 59.0, "gd": 78.0}, 3200: {"ss": 1091.0}},
    "2-core CPU": {32: {"ss": 5000.0, "gd": 1200.0}},
}
#: The methods ``--quick`` times (the full run times all of ``itps_jax.METHODS``).
QUICK_METHODS = ("pr", "gd", "ss")


def paper_dp(seed: int = 0):
    """The paper's maze DP architecture with random weights and maze statistics."""
    from itps_jax import DiffusionConfig, DiffusionPolicy

    cfg = DiffusionConfig(horizon=64, n_action_steps=63, down_dims=(128, 256, 512), diffusion_step_embed_dim=128,
                          noise_scheduler_type="DDIM", num_inference_steps=10)
    shell = DiffusionPolicy(params=None, stats=None, config=cfg)
    params = random_variables(shell.unet.init, jax.random.key(seed), jnp.zeros((1, 64, 2)),
                               jnp.zeros((1,), jnp.int32), jnp.zeros((1, cfg.global_cond_dim)))
    lo, hi = MAZE.world.bounds
    stats = {k: {"min": jnp.asarray(lo), "max": jnp.asarray(hi)}
             for k in ("observation.state", "observation.environment_state", "action")}
    return DiffusionPolicy(params=params, stats=stats, config=cfg)


def time_program(prog: Program, n_trials: int, runs: int) -> dict:
    """Compile seconds and median/min call milliseconds of ``prog`` on its first ``n_trials``."""
    t0 = time.perf_counter()
    fn = prog.compiled(n_trials)
    compile_s = time.perf_counter() - t0
    args = prog.args(np.arange(n_trials), default_guide_ratio(prog.method))
    jax.block_until_ready(fn(*args))  # warm-up: first-call allocations, host-to-device copies
    times = []
    for _ in range(runs):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t0)
    return {"compile_s": round(compile_s, 3), "median_ms": round(1e3 * float(np.median(times)), 2),
            "min_ms": round(1e3 * float(np.min(times)), 2), "runs": runs}


def _fmt(ms) -> str:
    if ms is None:
        return "-"
    return f"{ms / 1e3:.2f} s" if ms >= 1e3 else f"{ms:.0f} ms"


def markdown(results: dict, device: str) -> str:
    """One table per policy: methods x batch sizes (latency, compile), published numbers beside."""
    pub_cols = [(dev, b) for dev, d in PUBLISHED.items() for b in d]
    out = [f"Steering latency on {device} (median after warm-up; compile = lower + compile). "
           "Published: the numbers to beat, for the paper's DP size.", ""]
    for pol, rows in results.items():
        batches = sorted({b for r in rows.values() for b in r})
        out += [f"**{pol}**", "",
                "| Method | " + " | ".join(f"B={b} | compile" for b in batches) + " | "
                + " | ".join(f"published {dev} B={b}" for dev, b in pub_cols) + " |",
                "|---|" + "---|---|" * len(batches) + "---|" * len(pub_cols)]
        for m, r in rows.items():
            cells = [f"{_fmt(r[b]['median_ms'])} | {r[b]['compile_s']:.1f} s" if b in r else "- | -" for b in batches]
            pub = [_fmt(PUBLISHED[dev][b].get(m)) for dev, b in pub_cols]
            out.append(f"| {m.upper()} | " + " | ".join(cells + pub) + " |")
        out.append("")
    return "\n".join(out)


def main(argv=None) -> dict:
    """CLI entry point; returns the report it writes as ``latency.json``."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="PR/GD/SS at B=32 only, 3 runs")
    ap.add_argument("--out", type=Path, default=Path("results/latency"))
    ap.add_argument("--dp", default="maze2d_dp", help="the shipped DP ('none' skips it)")
    ap.add_argument("--policies", default="paper_dp,shipped_dp")
    ap.add_argument("--methods", default=None, help="comma list (default: all six; --quick: pr,gd,ss)")
    ap.add_argument("--batches", default=None, help="trials per call x 32, e.g. '1,100' (default 1,100; --quick 1)")
    ap.add_argument("--runs", type=int, default=None, help="timed calls (default 5; --quick 3)")
    ap.add_argument("--trials", type=Path, default=SKETCH.default_trials)
    ap.add_argument("--dtypes", default="float32",
                    help="U-Net compute dtypes to time, e.g. 'float32,bfloat16' (params stay float32)")
    ap.add_argument("--impls", default="reference",
                    help="U-Net implementations to time, e.g. 'reference,gemm' (see ConditionalUnet1D.impl)")
    args = ap.parse_args(argv)
    bad = [i for i in args.impls.split(",") if i not in IMPLS]
    if bad:
        ap.error(f"--impls: unknown {bad}; choose from {list(IMPLS)}")

    info = device_info()
    print("device:", jax.devices()[0].device_kind, f"({info['platform']})")
    methods = args.methods.split(",") if args.methods else list(QUICK_METHODS if args.quick else itps_jax.METHODS)
    n_list = [int(x) for x in (args.batches or ("1" if args.quick else "1,100")).split(",")]
    runs = args.runs or (3 if args.quick else 5)
    trials = SKETCH.load_trials(args.trials)
    policies = {}
    for name in args.policies.split(","):
        if name == "paper_dp":
            policies[name] = paper_dp()
        elif name == "shipped_dp" and args.dp.lower() != "none":
            try:
                policies[name] = itps_jax.load_pretrained(args.dp)
            except FileNotFoundError as e:
                print(f"skipping shipped_dp: {e}")
    # The compute dtype and the U-Net implementation are static metadata of the policy: each
    # combination is its own program, named like paper_dp_gemm_bfloat16.
    def variant(name, impl, dtype):
        return "_".join([name] + [x for x in (impl, dtype) if x not in ("reference", "float32")])

    policies = {variant(n, i, d): dataclasses.replace(p, compute_dtype=d, unet_impl=i)
                for n, p in policies.items() for i in args.impls.split(",")
                for d in args.dtypes.split(",")}

    results, t_start = {}, time.perf_counter()
    for pol_name, policy in policies.items():
        results[pol_name] = {}
        for m in tqdm(methods, desc=pol_name, unit="method"):
            results[pol_name][m] = {}
            for n in n_list:
                prog = Program(SKETCH, policy, m, trials[:n], batch_size=32)
                results[pol_name][m][32 * n] = time_program(prog, n, runs)
                del prog  # frees the compiled executable before the next shape

    table = markdown(results, info["device"])
    report = {**info, "wall_s": round(time.perf_counter() - t_start, 3), "num_inference_steps": 10,
              "ss_mcmc_steps": 4, "beta": DEFAULT_GUIDE_RATIO, "results": results,
              "published_ms": {d: {str(b): v for b, v in x.items()} for d, x in PUBLISHED.items()}}
    args.out.mkdir(parents=True, exist_ok=True)
    write_text(args.out / "latency.md", table + "\n")
    write_text(args.out / "latency.json", json.dumps(report, indent=2) + "\n")
    print(table)
    return report


if __name__ == "__main__":
    main()
