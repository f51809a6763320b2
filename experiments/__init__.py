"""Experiments: ablations, policy reports and probes behind claims in the docs (not the paper's tables).

* :mod:`experiments.maze_policies` -- a maze policy's unconditional collision rate and multimodality.
* :mod:`experiments.block_stacking_policy` -- the block-stacking DP's report: how its unconditional
  samples execute, why they fail, which cubes it goes for.
* :mod:`experiments.block_stacking_strokes` -- steering by stroke shape, with and without the x̂₀ clip.
* :mod:`experiments.choice_probe` -- can a DP learn to choose among observed objects.
* :mod:`experiments.profile_steer` -- where a steering call's time goes (XLA profile).
* :mod:`experiments.app_latency` -- the steering page's request latency.
"""
