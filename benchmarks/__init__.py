"""Benchmarks: each reproduces a table of the paper on a scene, or times the steering programs.

* :mod:`benchmarks.maze2d` (also ``benchmarks.maze_sweep``) -- Table "Maze2D Results" (alignment
  vs collision), its plots and a β sweep.
* :mod:`benchmarks.block_stacking` -- Table "Block Stacking Results", a β sweep and the full-tower
  run (:mod:`benchmarks.block_stacking_towers`).
* :mod:`benchmarks.latency` -- steering latency per method and batch size.

:mod:`benchmarks.sweep` is the scene-generic sweep they share (:mod:`benchmarks.runner` compiles
and runs it, :mod:`benchmarks.stats` and :mod:`benchmarks.plots` report it). Ablations, policy
reports and probes live in ``experiments/``.
"""
