"""Scenes for itps_jax, each a package behind the contract in :mod:`envs.scene` (maze2d, block_stacking)."""
