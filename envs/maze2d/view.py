"""The maze's view for the steering page (:class:`itps_jax.app.View`): ``SCENE.view()``.

Scene units are the maze's (``x`` = grid row, ``y`` = grid column, cell centres at integers);
the page draws cells as unit squares with ``y`` to the right and ``x`` down, as the published
GUI does. Sketches and corrections are turned into interactions as the benchmark does
(:mod:`envs.maze2d.metrics`): OP re-plans from the state before the drawing's first collision.
"""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np

import itps_jax
from envs.maze2d import MAZE2D_LARGE, grid_rule
from envs.maze2d import metrics
from itps_jax.objectives import mean_l2, resample_sketch
from envs.maze2d import trials as maze_trials
from itps_jax.app.view import InputError, Rollout, Scored, View

__all__ = ["Maze2DView"]


class Maze2DView(View):
    """Maze2D-large and a policy over it.

    Args:
      scene: the scene object (``envs.maze2d.SCENE``, which builds this view with itself).
      policy: the policy to steer (default: the shipped ``maze2d_dp``).
      grid: the maze, 1 = wall.
    """

    name = "maze2d"
    def __init__(self, scene, policy=None, grid: np.ndarray = MAZE2D_LARGE):
        self.scene, self.task = scene, scene.tasks["sketch"]
        self.policy = itps_jax.load_pretrained("maze2d_dp") if policy is None else policy
        self.grid = np.asarray(grid)
        self.horizon = int(self.policy.config.n_action_steps)

    @property
    def guide_ratio(self) -> dict:
        """The sketch task's β (what its benchmark runs)."""
        return dict(self.task.guide_ratio)

    def describe(self) -> dict:
        rows, cols = self.grid.shape
        walls = [[int(j), int(i), 1, 1] for i, j in np.argwhere(self.grid != 0)]
        return {
            "name": self.name,
            "title": "Maze2D-large",
            "size": [cols, rows],
            # view (u, v) = (y + 0.5, x + 0.5): columns run right, rows run down.
            "world_to_view": [[0.0, 1.0, 0.5], [1.0, 0.0, 0.5]],
            "rects": walls,
            "bounds": [[-0.5, rows - 0.5], [-0.5, cols - 0.5]],
            "default_start": [1.0, 1.0],
            "horizon": self.horizon,
            "agent_radius": 0.1,
        }

    def _cell(self, p) -> tuple[int, int]:
        return int(np.round(p[0])), int(np.round(p[1]))

    def _inside(self, p) -> bool:
        (x0, x1), (y0, y1) = self.describe()["bounds"]
        return x0 <= p[0] <= x1 and y0 <= p[1] <= y1

    def check_start(self, start: np.ndarray) -> None:
        if not self._inside(start):
            raise InputError("start", f"start ({start[0]:.2f}, {start[1]:.2f}) lies outside the maze.")
        i, j = self._cell(start)
        if grid_rule(np.asarray(start, np.float64)[None], self.grid, np)[0]:  # the benchmarks' rule
            raise InputError("start", f"start ({start[0]:.2f}, {start[1]:.2f}) is inside a wall (cell {i}, {j}); "
                             "click a free cell.")

    def check_points(self, points: np.ndarray, field: str) -> None:
        for n, p in enumerate(points):
            if not self._inside(p):
                rows, cols = self.grid.shape
                raise InputError(f"{field}[{n}]", f"{field} point {n} ({p[0]:.2f}, {p[1]:.2f}) lies outside the maze "
                                 f"(x in [-0.5, {rows - 0.5}], y in [-0.5, {cols - 0.5}]).")

    def observation(self, start: np.ndarray) -> dict:
        # The agent is at rest, so every observed step sees the start (as the benchmark).
        return self.task.observation(maze_trials.Trial(start=np.asarray(start), sketch=None), self.policy)

    def _nudge(self, points: np.ndarray):
        return metrics.op_nudge(points, grid=self.grid, max_len=self.horizon)

    def interaction(self, kind: str, points: np.ndarray, method: str):
        if kind == "none":
            return None
        if kind == "sketch":
            return self._nudge(points) if method == "op" else itps_jax.Sketch(points.astype(np.float32))
        if kind == "point":
            # OP with a point: the person moves the agent there and the policy re-plans.
            return itps_jax.Nudge(points[:1].astype(np.float32)) if method == "op" else itps_jax.Point(points[0].astype(np.float32))
        if method == "bi":
            raise InputError("method", "BI starts from a noised point or sketch; steer a correction with OP, GD or SS.")
        return self._nudge(points)

    def score(self, actions: np.ndarray, kind: str, points: np.ndarray) -> Scored:
        a = np.asarray(actions, np.float64)
        hits = metrics.collision_steps(a, self.grid)
        if kind == "none":
            cost = np.zeros(a.shape[0])
        elif kind == "sketch":
            cost = metrics.per_sample_l2(a, resample_sketch(np.asarray(points, np.float64), a.shape[1]))
        elif kind == "point":
            cost = metrics.per_sample_l2(a, np.broadcast_to(np.asarray(points[0], np.float64), a.shape[1:]))
        else:  # a correction: the distance over its k corrected steps
            corr = np.asarray(self._nudge(points).points, np.float64)
            target = np.zeros(a.shape[1:])
            target[:len(corr)] = corr
            cost = mean_l2(a, target, np.arange(a.shape[1]) < len(corr), xp=np)
        return Scored(cost=cost, collision_steps=hits)

    def rollout(self, start: np.ndarray, plan: np.ndarray) -> Rollout:
        """The plan tracked in the physics as the world executes it (:meth:`envs.maze2d.world.Maze2DWorld.execute`)."""
        path = self.scene.world.execute(np.asarray(plan)[None], np.asarray(start)[None])["qpos"][0, 1:]
        return Rollout(path=path, collision_steps=metrics.collision_steps(path, self.grid))

    def load_trials(self, path: Path) -> list[tuple[np.ndarray, np.ndarray]]:
        return [(t.start, t.sketch) for t in maze_trials.load_trials(path, skip_empty=False)]

    def save_trials(self, path: Path, trials: Sequence[tuple[np.ndarray, np.ndarray]]) -> Path:
        return maze_trials.save_trials(path, [maze_trials.Trial(start=s, sketch=k) for s, k in trials])
