"""Benchmarks reproducing the paper's Maze2D evaluation and timing the steering programs.

* :mod:`benchmarks.maze_sweep` -- Table "Maze2D Results" (alignment vs collision) and plots.
* :mod:`benchmarks.latency` -- steering latency per method and batch size.
* :mod:`benchmarks.maze_policies` -- unconditional collision rate and multimodality of a policy.
"""
