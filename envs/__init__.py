"""Scenes for itps_jax, each a package behind the contract in :mod:`itps_jax.scenes` (maze2d,
block_stacking), registered by name in ``pyproject.toml``."""
