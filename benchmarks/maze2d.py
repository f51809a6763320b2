"""Maze2D sketch steering: the paper's Table "Maze2D Results", its trade-off plot and a β sweep.

The maze's instance of the scene-generic sweep (:mod:`benchmarks.sweep`): every trial replays a
sketch from the agent's start (``envs/maze2d/data/trials.jsonl`` unless ``--trials``); the ACT
runs RS/PR/OP and the DP all six methods, 32 samples each with 10 DDIM steps, GD at β = 20 and
SS at β = 60 with M = 4, scored by :mod:`envs.maze2d.metrics` as the reference does.

Usage (``python -m benchmarks.maze_sweep`` is the same command)::

    python -m benchmarks.maze2d [--quick | --full] [--out results/maze2d_sweep] [--dp maze2d_dp]
        [--act maze2d_act] [--trials path]

On a CPU the default is ``--quick`` (20 trials, a three-point β sweep on 5 of them); elsewhere
``--full``. Writes ``table.md``, ``results.json``, ``tradeoff.png``, ``qualitative.png`` and
``beta_sweep.png`` to ``--out``.
"""

from __future__ import annotations

from benchmarks import sweep

__all__ = ["main"]


def main(argv=None, prog: str = "python -m benchmarks.maze2d") -> dict:
    """``python -m benchmarks.maze2d``: :func:`benchmarks.sweep.main` on the maze."""
    return sweep.main("maze2d", argv, prog=prog)


if __name__ == "__main__":
    main()
