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

__all__ = ["TABLE", "main"]

#: The paper's Table "Maze2D Results": Min L2, Avg L2 (maze units / 9) and the collision rate;
#: its findings "SS collides no more than GD and BI", and PR ranks RS's own samples.
TABLE = sweep.Table(
    methods={"act": ("rs", "pr", "op"), "dp": ("rs", "pr", "op", "bi", "gd", "ss")},
    paper={role: {m: dict(zip(("min_l2", "avg_l2", "collision"), v)) for m, v in rows.items()}
           for role, rows in {
               "act": {"rs": (0.26, 0.26, 0.16), "pr": (0.26, 0.26, 0.16), "op": (0.26, 0.26, 0.35)},
               "dp": {"rs": (0.27, 0.28, 0.01), "pr": (0.16, 0.28, 0.01), "op": (0.16, 0.28, 0.02),
                      "bi": (0.11, 0.14, 0.06), "gd": (0.11, 0.18, 0.06), "ss": (0.10, 0.12, 0.01)},
           }.items()},
    metric_rows=(("min_l2", "Min L2 ↓"), ("avg_l2", "Avg L2 ↓"), ("collision", "Collision ↓")),
    units="L2 in maze units / 9",
    paired_findings=(("ss", "bi", "collision"), ("ss", "gd", "collision"), ("pr", "rs", "collision")),
)


def main(argv=None, prog: str = "python -m benchmarks.maze2d") -> dict:
    """``python -m benchmarks.maze2d``: :func:`benchmarks.sweep.main` on the maze."""
    return sweep.main("maze2d", argv, prog=prog, table=TABLE)


if __name__ == "__main__":
    main()
