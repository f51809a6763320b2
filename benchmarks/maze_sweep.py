"""``python -m benchmarks.maze_sweep``: the maze benchmark (:mod:`benchmarks.maze2d`) by its first name."""

from benchmarks.maze2d import main

__all__ = ["main"]

if __name__ == "__main__":
    main(prog="python -m benchmarks.maze_sweep")
