"""Simulated environments for itps_jax (currently only Maze2D)."""
