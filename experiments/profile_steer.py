"""Where a steering call's time goes: device kernels per call, their busy time, and the top kernels.

Captures a ``jax.profiler`` trace of ``--runs`` calls of one compiled steering program (the same
:class:`benchmarks.runner.Program` the sweep and ``benchmarks.latency`` run), reads the
Perfetto JSON the profiler writes, and reports per call: wall time, the number of device kernel
events, their summed duration ("busy"), the idle share (wall − busy: launch gaps, host syncs),
and the kernels that take the most time, grouped by name. It also counts the kernels XLA
scheduled in the compiled HLO (fusions, library calls) so the launch count can be checked
against the program. The wall time is measured under the profiler, whose tracing adds host
overhead (an SS call at B = 32 on an H100: 56 ms traced, 28 ms in ``benchmarks.latency``), so
the idle share is an upper bound; kernel durations are the device's own.

On a CPU there are no device kernel events; the report then carries only the HLO counts and the
wall time.

Usage::

    python -m experiments.profile_steer [--policy paper_dp|maze2d_dp|FOLDER] [--method ss] [--trials 1]
                                       [--dtype float32] [--impl reference] [--out results/profile]
"""

from __future__ import annotations

import argparse
import collections
import dataclasses
import glob
import gzip
import json
import re
import time
from pathlib import Path

import jax
import numpy as np

import itps_jax
from itps_jax.policies.unet import IMPLS
from benchmarks.latency import paper_dp
from benchmarks.runner import Program, device_info, write_text
from itps_jax.steering import default_guide_ratio
from envs.maze2d import SCENE as MAZE

__all__ = ["hlo_op_counts", "kernel_events", "summarize", "main"]

_HLO_OPS = ("fusion", "custom-call", "convolution", "dot", "while", "conditional", "copy", "transpose")


def hlo_op_counts(hlo_text: str) -> dict:
    """Occurrences of kernel-producing instructions in an optimised HLO module's text.

    Counts each instruction once where it is defined (``name = shape op(...)``), over every
    computation of the module: a ``while`` body's instructions are counted once, not per trip.
    """
    counts = collections.Counter()
    pat = re.compile(r"=\s*[^=]*?\s(" + "|".join(re.escape(o) for o in _HLO_OPS) + r")\(")
    for line in hlo_text.splitlines():
        m = pat.search(line)
        if m:
            counts[m.group(1)] += 1
    return dict(counts)


def kernel_events(trace: dict) -> list:
    """Kernel events of a Chrome/Perfetto trace: complete events (``ph == "X"``) on device streams.

    A device process is one whose ``process_name`` names a GPU or TPU (``/device:GPU:0`` and the
    like). Of its threads only the ``Stream ...`` ones are kept when there are any: the profiler
    also draws derived "XLA Modules"/"XLA Ops" lines over the same kernels, which would count
    them twice.
    """
    events = trace.get("traceEvents", [])
    procs, threads = {}, {}
    for e in events:
        if e.get("ph") == "M" and e.get("name") == "process_name":
            procs[e["pid"]] = e.get("args", {}).get("name", "")
        elif e.get("ph") == "M" and e.get("name") == "thread_name":
            threads[(e["pid"], e.get("tid"))] = e.get("args", {}).get("name", "")
    dev = {p for p, n in procs.items() if re.search(r"GPU|TPU", n) and "host" not in n.lower()}
    streams = {k for k, n in threads.items() if k[0] in dev and n.startswith("Stream")}
    keep = (lambda e: (e["pid"], e.get("tid")) in streams) if streams else (lambda e: e["pid"] in dev)
    return [e for e in events if e.get("ph") == "X" and "dur" in e and e.get("pid") in dev and keep(e)]


def summarize(events: list, calls: int, top: int = 15) -> dict:
    """Per-call kernel count and busy milliseconds, and the ``top`` kernel names by total time."""
    by_name = collections.defaultdict(lambda: [0, 0.0])
    for e in events:
        k = re.sub(r"\d+", "#", e["name"])[:90]  # fusion_12 / fusion_13 -> one row
        by_name[k][0] += 1
        by_name[k][1] += float(e["dur"])
    busy_us = sum(float(e["dur"]) for e in events)
    rows = sorted(by_name.items(), key=lambda kv: -kv[1][1])[:top]
    n = max(calls, 1)
    return {"kernels_per_call": len(events) / n, "busy_ms_per_call": busy_us / 1e3 / n,
            "mean_kernel_us": busy_us / max(len(events), 1),
            "top": [{"name": k, "count_per_call": c / n, "ms_per_call": t / 1e3 / n} for k, (c, t) in rows]}


def main(argv=None) -> dict:
    """CLI entry point; returns the report it writes as ``profile.json``."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--policy", default="paper_dp", help="paper_dp (random weights) or a DP name/folder")
    ap.add_argument("--method", default="ss")
    ap.add_argument("--trials", type=int, default=1, help="trials per call (x 32 samples)")
    ap.add_argument("--dtype", default="float32")
    ap.add_argument("--impl", default="reference", choices=IMPLS, help="U-Net implementation (ConditionalUnet1D.impl)")
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--out", type=Path, default=Path("results/profile"))
    args = ap.parse_args(argv)

    trials = MAZE.tasks["sketch"].load_trials()
    if not 1 <= args.trials <= len(trials):
        ap.error(f"--trials must be in 1..{len(trials)} (the shipped trials), got {args.trials}")
    policy = paper_dp() if args.policy == "paper_dp" else itps_jax.load_pretrained(args.policy)
    policy = dataclasses.replace(policy, compute_dtype=args.dtype, unet_impl=args.impl)
    prog = Program(MAZE.tasks["sketch"], policy, args.method, trials[:args.trials], batch_size=32)
    fn = prog.compiled(args.trials)
    fn_args = prog.args(np.arange(args.trials), default_guide_ratio(args.method))
    hlo = hlo_op_counts(fn.as_text())
    for _ in range(3):
        jax.block_until_ready(fn(*fn_args))

    args.out.mkdir(parents=True, exist_ok=True)
    trace_dir = args.out / "trace"
    walls = []
    with jax.profiler.trace(str(trace_dir), create_perfetto_trace=True):
        for _ in range(args.runs):
            t0 = time.perf_counter()
            jax.block_until_ready(fn(*fn_args))
            walls.append(time.perf_counter() - t0)
    files = sorted(glob.glob(str(trace_dir / "**" / "*.trace.json.gz"), recursive=True))
    summary = {}
    if files:  # the profiler names the newest run's folder by time
        with gzip.open(files[-1], "rt") as f:
            trace = json.load(f)
        summary = summarize(kernel_events(trace), args.runs)
    wall_ms = 1e3 * float(np.median(walls))
    report = {**device_info(), "policy": args.policy, "method": args.method, "batch": 32 * args.trials,
              "dtype": args.dtype, "impl": args.impl, "wall_ms_median": round(wall_ms, 3),
              "hlo_op_counts": hlo, "trace_file": files[-1] if files else None, **summary}
    if summary.get("kernels_per_call"):
        report["idle_share"] = round(1 - summary["busy_ms_per_call"] / wall_ms, 3)
    write_text(args.out / "profile.json", json.dumps(report, indent=2) + "\n")
    print(json.dumps({k: v for k, v in report.items() if k != "top"}, indent=2))
    for r in summary.get("top", []):
        print(f"{r['ms_per_call']:8.3f} ms  {r['count_per_call']:7.1f}x  {r['name']}")
    return report


if __name__ == "__main__":
    main()
