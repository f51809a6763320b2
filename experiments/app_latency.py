"""The steering app's request round trip, without a browser: HTTP POST ``/api/steer`` to the
answer, through the real server (FastAPI's in-process client), on whatever device JAX sees.

Each request is a new sketch from the same start (so every call reuses the compiled program);
the first call of each setting (compile) is not timed. Reports the median and range of the round
trip and of the server's own steering time (``latency_ms`` in the answer). The page adds its
JSON parse and canvas drawing on top (about 50 ms in headless Chromium on a 2-core CPU).

Usage::

    python -m experiments.app_latency [--method ss] [--batch 32] [--runs 10] [--out results/app_latency]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import tempfile
import time
from pathlib import Path

import numpy as np

from benchmarks.runner import device_info, write_text

__all__ = ["main"]

START = [3.0, 1.0]  # a free cell at the west end of the corridor along row 3


def _sketch(i: int) -> list:
    """A sketch east along row 3, ending a little further each time (a new interaction per call)."""
    n = 12 + i % 5
    return [[3.0 + 0.02 * (i % 3), 1.0 + 0.25 * k] for k in range(n)]


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--method", default="ss")
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument("--runs", type=int, default=10)
    ap.add_argument("--dtype", default="float32", choices=("float32", "bfloat16"))
    ap.add_argument("--unet-impl", default="reference")
    ap.add_argument("--out", type=Path, default=Path("results/app_latency"))
    args = ap.parse_args(argv)

    from fastapi.testclient import TestClient

    from itps_jax.app import create_app, load_view

    scene = load_view("maze2d")
    scene.policy = dataclasses.replace(scene.policy, compute_dtype=args.dtype, unet_impl=args.unet_impl)
    rounds, server = [], []
    with tempfile.TemporaryDirectory() as tmp, TestClient(create_app(scene, [Path(tmp)], log=lambda m: None, host="testserver", port=80)) as c:
        body = {"start": START, "kind": "sketch", "method": args.method, "batch_size": args.batch, "seed": 0}
        for i in range(args.runs + 1):
            t0 = time.perf_counter()
            r = c.post("/api/steer", json={**body, "points": _sketch(i)})
            dt = (time.perf_counter() - t0) * 1e3
            r.raise_for_status()
            if i:  # the first call compiles
                rounds.append(dt)
                server.append(r.json()["methods"][args.method]["latency_ms"])
    stat = lambda x: {"median_ms": float(np.median(x)), "min_ms": float(np.min(x)), "max_ms": float(np.max(x))}  # noqa: E731
    report = {**device_info(), "method": args.method, "batch": args.batch, "runs": args.runs, "dtype": args.dtype,
              "unet_impl": args.unet_impl, "round_trip": stat(rounds), "server_steer": stat(server)}
    args.out.mkdir(parents=True, exist_ok=True)
    write_text(args.out / "app_latency.json", json.dumps(report, indent=2) + "\n")
    print(json.dumps(report, indent=2))
    return report


if __name__ == "__main__":
    main()
