"""Steering kernels: pure functions over arrays, usable with any ε(x, t) and any objective."""

from itps_jax.samplers.diffusion import StepConditioned, StepInfo, biased_init, build_kernel, guided_eps, sample

__all__ = ["StepConditioned", "StepInfo", "biased_init", "build_kernel", "guided_eps", "sample"]
