"""Maze2D behind the scene contract (:class:`itps_jax.scenes.Scene`): ``envs.maze2d.SCENE``.

The paper's first experiment (§IV-A, Table "Maze2D Results"): a point agent in D4RL's
maze2d-large, steered by 2-D sketches. The state is the observation (``observation.state`` and
``observation.environment_state`` are both the xy position) and the action is the next xy.

Example:
    >>> from envs.maze2d import SCENE
    >>> trials = SCENE.tasks["sketch"].load_trials()
    >>> len(trials), SCENE.world.action_dim
    (100, 2)
"""

from __future__ import annotations

from typing import Mapping, Sequence

import numpy as np

import itps_jax
from itps_jax.steering import DEFAULT_GUIDE_RATIO
from envs.maze2d import metrics
from envs.maze2d.scene import MAZE2D_LARGE
from envs.maze2d.world import Maze2DWorld
from envs.maze2d.trials import DEFAULT_PATH, Trial, load_trials, sketch_collides, synthesize_trials

__all__ = ["Maze2D", "SCENE", "SketchTask"]


class SketchTask:
    """The paper's maze task: reach along a 2-D sketch; see :class:`itps_jax.scenes.Task` for
    what each member means."""

    name = "sketch"
    interaction_dim = 2
    #: Both inputs are the xy position (the maze's state is its observation).
    input_dims = {"observation.state": 2, "observation.environment_state": 2}
    #: GD and SS at the library's defaults (the paper's maze settings, §III-A).
    guide_ratio = DEFAULT_GUIDE_RATIO
    #: None: the L2 metrics are distances and a trial's collision is its share of colliding
    #: samples, not a yes/no per trial.
    proportion_metrics = {}
    default_trials = DEFAULT_PATH

    def load_trials(self, path=None) -> list[Trial]:
        return load_trials(DEFAULT_PATH if path is None else path)

    def synthesize_trials(self, n: int, seed: int = 0) -> list[Trial]:
        return synthesize_trials(n, seed)

    def interaction(self, trial: Trial, method: str, policy):
        """The trial's Sketch; OP gets the reference's correction (:func:`metrics.op_nudge`)."""
        if method == "op":
            return metrics.op_nudge(trial.sketch, max_len=policy.config.n_action_steps)
        return itps_jax.Sketch(np.asarray(trial.sketch, np.float32))

    def observation(self, trial: Trial, policy) -> dict:
        """The start, repeated n_obs_steps times (the reference's static agent)."""
        s = np.repeat(np.asarray(trial.start, np.float32)[None], policy.config.n_obs_steps, axis=0)
        return {k: s for k in policy.config.input_keys}

    def op_obs_fn(self, policy):
        """The robot reset to the correction's last state, held (the published OP)."""
        return itps_jax.held_obs_fn(policy)

    def evaluate(self, method: str, outputs: Mapping[str, np.ndarray], trials: Sequence[Trial], seed: int = 0):
        """The reference's metrics; OP is scored on the policy's own samples from the restart
        state, and the summary also holds ``"spliced"``, OP scored with the correction in front."""
        sketches = [t.sketch for t in trials]
        own = outputs["policy_actions"] if method == "op" else outputs["actions"]
        per = metrics.trial_metrics(own, sketches, method, seed)
        summary = metrics.summarize(per)
        if method == "op":
            summary["spliced"] = metrics.summarize(metrics.trial_metrics(outputs["actions"], sketches, method, seed))
        return summary, per

    def summarize(self, per_trial):
        return metrics.summarize(per_trial)

    def trial_groups(self, trials: Sequence[Trial], runs=None) -> dict[str, np.ndarray]:
        crossing = np.array([sketch_collides(t.sketch) for t in trials], bool)
        return {"crossing": crossing, "free": ~crossing}


class Maze2D:
    """The maze scene: its world, its one task (``"sketch"``), view and demonstrations; see
    :class:`itps_jax.scenes.Scene` for what each member means."""

    name = "maze2d"
    world = Maze2DWorld()
    tasks = {"sketch": SketchTask()}
    policies = {"act": "maze2d_act", "dp": "maze2d_dp"}

    def view(self, policy=None, **options):
        """The steering page's view (:class:`envs.maze2d.view.Maze2DView`) over ``policy``
        (default: the shipped ``maze2d_dp``); ``options``: ``grid``."""
        from envs.maze2d.view import Maze2DView

        return Maze2DView(self, policy, **options)

    def training_arrays(self, demos):
        """The trainer's arrays from saved maze demonstrations (:func:`envs.maze2d.demos.training_arrays`)."""
        from envs.maze2d.demos import training_arrays

        return training_arrays(demos)

    def draw_background(self, ax) -> None:
        """The maze: walls dark, free cells light, rows downwards as in the reference GUI."""
        rows, cols = MAZE2D_LARGE.shape
        ax.imshow(1 - np.asarray(MAZE2D_LARGE), cmap="gray", vmin=-0.3, vmax=1,
                  extent=(-0.5, cols - 0.5, rows - 0.5, -0.5))
        ax.set_xticks([])
        ax.set_yticks([])

    def draw(self, ax, trial, samples, collided, widths, method: str = "rs") -> None:
        """Maze, samples (blue → red over time, colliding ones tinted white), sketch in grey,
        start in red; OP's restart point as a black cross."""
        from matplotlib.collections import LineCollection
        import matplotlib.pyplot as plt

        self.draw_background(ax)
        traj = np.asarray(samples)
        b, t, _ = traj.shape
        xy = traj[..., ::-1]  # plot (column, row)
        segs = np.stack([xy[:, :-1], xy[:, 1:]], axis=2)
        col = np.tile(plt.get_cmap("rainbow")(np.linspace(0, 1, t - 1)), (b, 1, 1))
        col[collided, :, :3] = 0.2 * col[collided, :, :3] + 0.8  # the reference's 0.8 white blend
        order = np.argsort(widths, kind="stable")  # draw the best-ranked last, on top
        ax.add_collection(LineCollection(segs[order].reshape(-1, 2, 2), colors=col[order].reshape(-1, 4),
                                         linewidths=np.repeat(np.asarray(widths)[order], t - 1)))
        if trial is None:
            return
        s = np.asarray(trial.sketch)
        ax.plot(s[:, 1], s[:, 0], color="0.45", lw=2, alpha=0.6)
        ax.plot(trial.start[1], trial.start[0], "o", color="red", ms=5)
        if method == "op":
            j = metrics.op_start_index(s)
            ax.plot(s[j, 1], s[j, 0], "x", color="black", ms=6, mew=2)


SCENE = Maze2D()
