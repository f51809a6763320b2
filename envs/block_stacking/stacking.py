"""Block stacking behind the scene contract (:class:`itps_jax.scenes.Scene`): ``envs.block_stacking.SCENE``.

The paper's second experiment (§IV-B, Table "Block Stacking Results"): a multimodal
pick-and-place policy steered by 3-D sketches toward the cube the user wants picked next.

* Action (4,): the gripper's xyz target (m) and grip (> 0.5 closes). Interactions are 3-D
  (``interaction_dim = 3``): a Sketch or Point constrains the xyz and leaves the grip free.
* Observation: ``observation.state`` (4,) gripper xyz and grip; ``observation.environment_state``
  the four cubes' centres (12), or centres then quaternions (28) for a policy trained on those
  (:func:`envs.block_stacking.scene.policy_inputs`).
* World: :class:`envs.block_stacking.world.BlockStackingWorld` (MJX collisions, C MuJoCo execution).
* Tasks: :mod:`envs.block_stacking.tasks`: ``"pick"`` (the default; trials
  ``envs/block_stacking/data/paper_trials.jsonl``) and ``"place"`` (the gripper starts holding a cube;
  ``place_trials.jsonl``); trials and the synthetic user: :mod:`envs.block_stacking.trials`;
  metrics: :mod:`envs.block_stacking.metrics`.

Example:
    >>> from itps_jax.scenes import load_scene
    >>> scene = load_scene("block_stacking")
    >>> scene.world.action_dim, list(scene.tasks), len(scene.tasks["pick"].load_trials())
    (4, ['pick', 'place'], 100)
"""

from __future__ import annotations

import numpy as np

from envs.block_stacking.tasks import PickTask, PlaceTask
from envs.block_stacking.world import BlockStackingWorld

__all__ = ["BlockStacking", "SCENE"]


class BlockStacking:
    """The block-stacking scene: one world, the pick and place tasks, view and demonstrations;
    see :class:`itps_jax.scenes.Scene` for what each member means."""

    name = "block_stacking"
    world = BlockStackingWorld()
    tasks = {"pick": PickTask(world), "place": PlaceTask(world)}
    policies = {"dp": "block_stacking_dp"}

    def view(self, policy=None, **options):
        """The steering page's view (:class:`envs.block_stacking.view.BlockStackingView`) over
        ``policy`` (default: the shipped ``block_stacking_dp``); ``options``: ``trials_path``, ``layout``."""
        from envs.block_stacking.view import BlockStackingView

        return BlockStackingView(self, policy, **options)

    def training_arrays(self, demos):
        """The trainer's arrays from saved demonstrations (:func:`envs.block_stacking.demos.training_arrays`,
        the cubes' centres as the environment state)."""
        from envs.block_stacking.demos import training_arrays

        return training_arrays(demos)

    def draw(self, ax, trial, samples, collided, widths, method: str = "rs") -> None:
        """Table, cubes, samples (blue → red over time; colliding ones thin and pale) and the
        sketch in black, in 3-D (on a 2-D axis, in a 3-D inset that fills it)."""
        from envs.block_stacking.draw import draw as draw3d

        if getattr(ax, "name", "") != "3d":
            # The caller keeps its axis (for titles); the 3-D view fills it as an inset.
            ax.set_axis_off()
            ax = ax.inset_axes([0.0, 0.0, 1.0, 1.0], projection="3d")
        samples = np.asarray(samples)
        ok = ~np.asarray(collided, bool)
        draw3d(trial.block_pos, trial.block_quat, samples[ok] if ok.any() else None,
               sketch=None if trial is None else trial.sketch, ax=ax)
        if (~ok).any():
            for p in samples[~ok]:
                ax.plot(*p[:, :3].T, color="0.7", lw=0.5)


SCENE = BlockStacking()
