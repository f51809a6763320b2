"""What the shipped maze policies do unsteered: collision rate and multimodality of RS samples.

* Collision: from ``--n-starts`` random free starts (uniform free cell, jittered by up to 0.3)
  x 32 samples, the share of samples with a state whose rounded cell is a wall (grid rule).
  The default is 500 starts: for a rate near 2%, 50-start estimates of the shipped DP ranged
  1.8-2.1% between seeds, 500-start ones 1.5-1.8%.
* Multimodality: from junction cells (free cells with >= 3 free 4-neighbours), each seeded
  ``--per-junction`` times with a start jittered by up to 0.25 inside the cell, the share of
  starts whose 32 samples end (rounded final state) in >= 2 distinct cells -- a policy that
  has learned the maze's branching should pick several exits.

The paper's robustness figure draws such samples from several starts; ``samples.png`` does the
same (blue -> red over time, colliding samples tinted white).

Usage::

    python -m experiments.maze_policies [--out results/maze_policies] [--dp maze2d_dp] [--act maze2d_act]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from benchmarks.plots import pyplot
from benchmarks.runner import CI_COMPILER_OPTIONS, Program, device_info, load_policies, tiny_policies, write_text
from envs.maze2d import SCENE as MAZE
from envs.maze2d import metrics
from envs.maze2d.scene import MAZE2D_LARGE, free_cells
from envs.maze2d.trials import Trial

__all__ = ["junction_cells", "random_starts", "junction_starts", "end_cells", "main"]


def junction_cells(grid: np.ndarray = MAZE2D_LARGE) -> np.ndarray:
    """Free cells with at least 3 free 4-neighbours, ``(J, 2)`` int."""
    grid = np.asarray(grid)
    cells = free_cells(grid)
    free = lambda i, j: 0 <= i < grid.shape[0] and 0 <= j < grid.shape[1] and grid[i, j] == 0  # noqa: E731
    n = [sum(free(i + a, j + b) for a, b in ((1, 0), (-1, 0), (0, 1), (0, -1))) for i, j in cells]
    return cells[np.asarray(n) >= 3]


def random_starts(n: int, rng: np.random.Generator, grid: np.ndarray = MAZE2D_LARGE) -> np.ndarray:
    """n starts ``(n, 2)``: uniform free cells, jittered by up to 0.3 (stays in the cell)."""
    cells = free_cells(grid)
    return cells[rng.integers(len(cells), size=n)] + rng.uniform(-0.3, 0.3, (n, 2))


def junction_starts(per_junction: int, rng: np.random.Generator, grid: np.ndarray = MAZE2D_LARGE) -> np.ndarray:
    """``per_junction`` starts in every junction cell, jittered by up to 0.25."""
    j = np.repeat(junction_cells(grid), per_junction, axis=0)
    return j + rng.uniform(-0.25, 0.25, j.shape)


def end_cells(actions: np.ndarray, grid: np.ndarray = MAZE2D_LARGE) -> np.ndarray:
    """Rounded final cell of each sample, ``(N, B, T, 2)`` -> ``(N, B, 2)`` int (clipped to the grid)."""
    last = np.clip(actions[:, :, -1], 0, np.array(np.asarray(grid).shape) - 1)
    return np.round(last).astype(np.int64)


def _rs(policy, starts: np.ndarray, batch: int, seed: int, compiler_options=None) -> np.ndarray:
    # RS ignores the interaction; a one-point sketch at the start fills the fixed-shape slot.
    trials = [Trial(start=s, sketch=s[None]) for s in starts]
    return Program(MAZE.tasks["sketch"], policy, "rs", trials, batch, seed=seed, compiler_options=compiler_options)()["actions"]


def plot_samples(samples: dict, starts: np.ndarray, path: Path, n_show: int = 6) -> None:
    """Policies (rows) x starts (columns) of unconditional samples."""
    plt = pyplot()
    fig, axes = plt.subplots(len(samples), n_show, figsize=(2.3 * n_show, 1.9 * len(samples) + 0.3), squeeze=False)
    for r, (name, acts) in enumerate(samples.items()):
        for c in range(n_show):
            ax = axes[r, c]
            MAZE.draw(ax, None, acts[c], metrics.collides(acts[c]), np.ones(acts.shape[1]))
            ax.plot(starts[c, 1], starts[c, 0], "o", color="red", ms=5)
            if c == 0:
                ax.set_ylabel(name.upper())
    fig.suptitle("Unconditional samples (RS): blue -> red over time, collisions tinted white")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None) -> dict:
    """CLI entry point; returns the report written as ``policies.json``."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("results/maze_policies"))
    ap.add_argument("--dp", default="maze2d_dp")
    ap.add_argument("--act", default="maze2d_act")
    ap.add_argument("--n-starts", type=int, default=500)
    ap.add_argument("--per-junction", type=int, default=8)
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--tiny", action="store_true", help=argparse.SUPPRESS)  # CI: tiny random policies
    args = ap.parse_args(argv)

    t_start = time.perf_counter()
    policies = (tiny_policies(MAZE, args.seed) if args.tiny
                else load_policies({"act": args.act, "dp": args.dp}))
    opts = CI_COMPILER_OPTIONS if args.tiny else None
    rng = np.random.default_rng(args.seed)
    starts, jstarts = random_starts(args.n_starts, rng), junction_starts(args.per_junction, rng)
    results, samples = {}, {}
    for name, policy in policies.items():
        acts = _rs(policy, starts, args.batch, args.seed, opts)
        hit = metrics.collides(acts)
        ends = end_cells(_rs(policy, jstarts, args.batch, args.seed, opts))
        n_modes = np.array([len({tuple(c) for c in e}) for e in ends])
        results[name] = {"collision": float(hit.mean()),
                         "starts_with_a_colliding_sample": float(hit.any(-1).mean()),
                         "multimodal_share": float(np.mean(n_modes >= 2)),
                         "mean_end_cells": float(n_modes.mean()),
                         "horizon_T": int(acts.shape[2])}
        samples[name] = acts
        print(f"{name}: {results[name]}")

    lines = [f"Unconditional (RS) samples, {args.batch} per start; device {device_info()['device']}.", "",
             f"| Policy | T | Collision ({args.n_starts} random starts) | Multimodal share "
             f"({len(jstarts)} junction starts, >= 2 end cells) | Mean end cells |",
             "|---|---|---|---|---|"]
    for name, r in results.items():
        lines.append(f"| {name.upper()} | {r['horizon_T']} | {r['collision']:.3f} | {r['multimodal_share']:.3f} | "
                     f"{r['mean_end_cells']:.2f} |")
    table = "\n".join(lines) + "\n"
    report = {**device_info(), "results": results, "n_starts": args.n_starts, "junction_starts": len(jstarts),
              "batch": args.batch, "seed": args.seed, "wall_s": round(time.perf_counter() - t_start, 3)}
    args.out.mkdir(parents=True, exist_ok=True)
    write_text(args.out / "policies.md", table)
    write_text(args.out / "policies.json", json.dumps(report, indent=2) + "\n")
    if samples:
        plot_samples(samples, starts, args.out / "samples.png", n_show=min(6, len(starts)))
    print(table)
    return report


if __name__ == "__main__":
    main()
