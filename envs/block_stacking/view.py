"""Block stacking's view for the steering page (:class:`itps_jax.app.View`): ``SCENE.view()``.

A layout is one of the shipped trials' scene states (:mod:`envs.block_stacking.trials`): four
cubes and the gripper. The page shows it from above (``x`` to the right, ``y`` up, in
centimetres) and in 3-D (``describe()["view3d"]``), and the person steers the pick policy there;
a live run carries the cubes from plan to plan (:meth:`BlockStackingView.at_state`):

* **Start**: the gripper's ``(x, y, z)``. A click moves it in ``x, y`` at the layout's gripper
  height; it must lie in the workspace (:data:`REACH`) and must not put the gripper inside a cube
  by the scene's collision rule (:func:`envs.block_stacking.plan_collision`).
* **Stroke**: drawn in ``(x, y)`` and lifted to 3-D by one rule (:data:`lift_stroke`,
  :func:`envs.block_stacking.trials.lift_as_reach`): the drawn path is travelled at the
  demonstrated reach's height and pace (the planner style of the policy's demonstrations,
  :data:`envs.block_stacking.planner.DEMO_STYLE`: over at the travel height above the stacks, or
  near-straight to above the cube, rising only over the stacks in the way), then straight down
  onto the grasp height of the cube under the stroke's end; holding a cube (a live run), onto the
  place point above it. It is then the benchmark's interaction
  (:meth:`envs.block_stacking.tasks.StackingTask.interaction`).
* **Score**: the benchmark's ranking distance (:func:`envs.block_stacking.metrics.sample_l2`) and
  the collision rule's per-step flags.
* **Play**: the plan executed in C MuJoCo as the benchmark executes it
  (:meth:`envs.block_stacking.world.BlockStackingWorld.execute`), with the collision rule's contact test on the
  executed states and the benchmark's success rule (:func:`envs.block_stacking.metrics.pick_success`).
* **Trials**: recorded strokes are saved as the benchmark's pick trials (the intended cube is the
  one under the stroke's end), in the format ``python -m benchmarks.block_stacking --trials``
  reads; a trial file is read back with each trial's layout found by its cubes.
"""

from __future__ import annotations

import collections
import copy
import dataclasses
import hashlib
from pathlib import Path
from typing import Sequence

import jax.numpy as jnp
import numpy as np

import itps_jax
from envs.block_stacking import BLOCK_COLORS, BLOCK_NAMES, CUBE_HALF, NUM_BLOCKS, WORKSPACE, metrics
from envs.block_stacking.scene import ACTION_BOUNDS
from envs.block_stacking.trials import (DEFAULT_PATH, Trial, clear_blocks, cube_under, lift_as_reach, load_trials,
                                        save_trials, sketch_cuts)
from envs.tabletop import at_grasp_point, nearest_of
from envs.tabletop.gripper import Z_RANGE, gripper_boxes
from itps_jax.app.view import InputError, Rollout, Scored, View

__all__ = ["BlockStackingView", "REACH", "VIEW_HALF", "cube_under", "lift_stroke"]

#: Largest ``|x|``, ``|y|`` (m) of a start or a stroke point: the cubes' workspace and the half
#: cube by which a cube at its edge reaches beyond it.
REACH = WORKSPACE + CUBE_HALF
#: The top view spans ``[-VIEW_HALF, VIEW_HALF]`` (m) in ``x`` and ``y``.
VIEW_HALF = 0.25
_CM = 100.0
#: The rule that lifts a stroke drawn from above to the 3-D stroke the policy is steered by.
lift_stroke = lift_as_reach
# Gripper heights a start may have: the z joint's lower limit to the policy's action range.
_Z_LIMITS = (float(Z_RANGE[0]), float(ACTION_BOUNDS[1][2]))
# Collision results kept: a person draws many strokes from one start, and every stroke scores
# the same unconditional batch again.
_MAX_CACHED = 32
# How far a cube of a live run's state may be (m, per axis): the physics can fling a cube knocked
# by a fast sweep well off the workspace, onto the table plane, which has no edge.
_STATE_HALF = 10.0
# Largest difference (m, or quaternion units) between a trial's cubes and a layout's for the
# trial to be in that layout (the trial files round to 1e-6).
_SAME_POSE = 1e-4


def _hex(rgba) -> str:
    return "#" + "".join(f"{int(round(255 * c)):02x}" for c in rgba[:3])


class BlockStackingView(View):
    """Block stacking and its pick policy, in one of the shipped trials' layouts.

    Args:
      scene: the scene object whose task the page steers (``envs.block_stacking.SCENE``, which
        builds this view with itself).
      policy: the policy to steer (default: the shipped ``block_stacking_dp``).
      trials_path: the trial file whose scene states are the layouts (default: the shipped trials).
      layout: the default layout's number.
    """

    name = "block_stacking"
    def __init__(self, scene, policy=None, trials_path: Path = DEFAULT_PATH, layout: int = 0):
        self.scene, self.world, self.task = scene, scene.world, scene.tasks["pick"]
        self.policy = itps_jax.load_pretrained("block_stacking_dp") if policy is None else policy
        self.layouts: list[Trial] = load_trials(trials_path)
        if not self.layouts:
            raise ValueError(f"{trials_path} holds no trials to take layouts from")
        if not 0 <= layout < len(self.layouts):
            raise ValueError(f"layout {layout} is out of range; {trials_path} has {len(self.layouts)} layouts")
        self.horizon = int(self.policy.config.n_action_steps)
        # Shared by every layout's view: compiled programs and the views themselves.
        self._shared = {"views": {}, "hits": collections.OrderedDict()}
        self._set_layout(layout)

    def _set_layout(self, index: int) -> None:
        self.layout = index
        trial = self.layouts[index]
        self.qpos = np.asarray(trial.qpos, np.float64)
        self.grip = float(trial.grip)
        self.block_pos = np.asarray(trial.block_pos, np.float64)

    def op_obs_fn(self):
        """The pick task's OP observation (:meth:`envs.block_stacking.tasks.StackingTask.op_obs_fn`): the cubes stay,
        a cube the closed gripper holds moves with it."""
        if "op_obs_fn" not in self._shared:
            self._shared["op_obs_fn"] = self.task.op_obs_fn(self.policy)
        return self._shared["op_obs_fn"]

    @property
    def guide_ratio(self) -> dict:
        """The pick task's β (GD 25, as the paper's block stacking and its benchmark)."""
        return dict(self.task.guide_ratio)

    @property
    def start_dim(self) -> int:
        return 3

    @property
    def point_dim(self) -> int:
        return 2

    def at_layout(self, layout) -> "BlockStackingView":
        if layout is None:
            return self
        n = len(self.layouts)
        if isinstance(layout, bool) or not isinstance(layout, int) or not 0 <= layout < n:
            raise InputError("layout", f"layout must be an integer 0 to {n - 1}, got {layout!r}.")
        if layout == self.layout:
            return self
        views = self._shared["views"]
        if layout not in views:
            view = copy.copy(self)
            view._set_layout(layout)
            views[layout] = view
        return views[layout]

    def at_state(self, state) -> "BlockStackingView":
        """This layout with the cubes and the grip as a live run left them: ``state`` is a
        :attr:`Rollout.state`, ``{"cubes": (4, 7) centre xyz and quaternion wxyz each, "grip": 0 or 1}``.

        Raises:
          InputError: a state of another shape, not finite, or with a cube off the table.
        """
        if state is None:
            return self
        if not isinstance(state, dict) or set(state) != {"cubes", "grip"}:
            raise InputError("state", 'state must be {"cubes": [[x, y, z, qw, qx, qy, qz] x 4], "grip": 0 or 1}, '
                             f"as a live step answers it; got {type(state).__name__} "
                             f"{sorted(state) if isinstance(state, dict) else ''}.")
        try:
            cubes = np.asarray(state["cubes"], np.float64)
            grip = float(state["grip"])
        except (TypeError, ValueError):
            raise InputError("state", "state.cubes must be numbers [[x, y, z, qw, qx, qy, qz] x 4] and "
                             "state.grip a number.") from None
        if cubes.shape != (NUM_BLOCKS, 7) or not np.isfinite(cubes).all() or not np.isfinite(grip):
            raise InputError("state", f"state.cubes must be {NUM_BLOCKS} finite [x, y, z, qw, qx, qy, qz], got shape "
                             f"{cubes.shape}.")
        if (np.abs(cubes[:, :3]) > _STATE_HALF).any():
            raise InputError("state", f"state.cubes puts a cube more than {_STATE_HALF:g} m from the table's centre.")
        view = copy.copy(self)
        view.qpos = self.qpos.copy()
        view.qpos[3:3 + 7 * NUM_BLOCKS] = cubes.ravel()
        view.grip = 1.0 if grip > 0.5 else 0.0
        view.block_pos = cubes[:, :3].copy()
        return view

    def describe(self) -> dict:
        boxes = []
        for k in np.argsort(self.block_pos[:, 2], kind="stable"):   # lower cubes first, so upper ones cover them
            x, y, z = self.block_pos[k]
            level = int(round((z - CUBE_HALF) / (2 * CUBE_HALF))) + 1
            boxes.append({"rect": [(x - CUBE_HALF + VIEW_HALF) * _CM, (VIEW_HALF - y - CUBE_HALF) * _CM,
                                   2 * CUBE_HALF * _CM, 2 * CUBE_HALF * _CM],
                          "color": _hex(BLOCK_COLORS[k]), "label": f"{BLOCK_NAMES[k][0].upper()}{level}"})
        return {
            "name": self.name,
            "title": f"Block stacking (layout {self.layout} of {len(self.layouts)})",
            "size": [2 * VIEW_HALF * _CM, 2 * VIEW_HALF * _CM],
            # view (u, v) = (x, -y) in cm from the top-left corner; z is not drawn.
            "world_to_view": [[_CM, 0.0, 0.0, VIEW_HALF * _CM], [0.0, -_CM, 0.0, VIEW_HALF * _CM]],
            "rects": [],
            "boxes": boxes,
            "cubes": [{"name": n, "pos": np.round(p, 4).tolist(), "color": _hex(c),
                       "clear": bool(c_)} for n, p, c, c_ in
                      zip(BLOCK_NAMES, self.block_pos, BLOCK_COLORS, clear_blocks(self.block_pos))],
            "bounds": [[-REACH, REACH], [-REACH, REACH], list(_Z_LIMITS)],
            "default_start": np.round(self.qpos[0:3], 6).tolist(),
            "horizon": self.horizon,
            "agent_radius": 0.01,
            "kinds": ["none", "sketch"],
            "layouts": len(self.layouts),
            "layout": self.layout,
            "start_dim": self.start_dim,
            "point_dim": self.point_dim,
            # The page's 3-D view: the table (metres, z up), the cubes' size and the gripper's boxes.
            "view3d": {"table_half": VIEW_HALF, "workspace_half": WORKSPACE, "cube_half": CUBE_HALF,
                       "gripper": [{"name": k, "half": list(h), "offset": list(o)}
                                   for k, (h, o) in gripper_boxes().items()]},
        }

    def _state(self, start: np.ndarray) -> np.ndarray:
        q = self.qpos.copy()
        q[0:3] = start
        return q

    def _collision_steps(self, plans: np.ndarray) -> np.ndarray:
        """The collision rule's per-step flags of ``(B, T, 4)`` plans in this layout: ``(B, T)``."""
        plans = np.ascontiguousarray(np.asarray(plans, np.float32))
        cache = self._shared["hits"]
        key = (hashlib.sha1(self.qpos.tobytes()).hexdigest(), plans.shape, hashlib.sha1(plans.tobytes()).hexdigest())
        if key in cache:
            cache.move_to_end(key)
            return cache[key]
        hits = self.world.collision_steps(plans, np.broadcast_to(self.qpos, (len(plans), len(self.qpos))))
        cache[key] = hits
        while len(cache) > _MAX_CACHED:
            cache.popitem(last=False)
        return hits

    def check_start(self, start: np.ndarray) -> None:
        x, y, z = (float(v) for v in start)
        if not (abs(x) <= REACH and abs(y) <= REACH and _Z_LIMITS[0] <= z <= _Z_LIMITS[1]):
            raise InputError("start", f"start ({x:.3f}, {y:.3f}, {z:.3f}) lies outside the workspace "
                             f"(|x|, |y| <= {REACH:g} m, z in [{_Z_LIMITS[0]:g}, {_Z_LIMITS[1]:g}] m).")
        held = np.concatenate([np.asarray(start, np.float64), [0.0]])
        if self._collision_steps(np.broadcast_to(held, (1, self.horizon, 4)))[0].any():
            k = cube_under(start[:2], self.block_pos)
            what = f"the {BLOCK_NAMES[k]} cube" if k >= 0 else "a cube"
            raise InputError("start", f"start ({x:.3f}, {y:.3f}, {z:.3f}) puts the gripper inside {what}; "
                             "click beside the cubes, or above them.")

    def check_points(self, points: np.ndarray, field: str) -> None:
        for n, p in enumerate(points):
            if not (abs(p[0]) <= REACH and abs(p[1]) <= REACH):
                raise InputError(f"{field}[{n}]", f"{field} point {n} ({p[0]:.3f}, {p[1]:.3f}) lies outside the "
                                 f"workspace (|x|, |y| <= {REACH:g} m).")

    def lift(self, kind: str, points: np.ndarray, start: np.ndarray) -> np.ndarray:
        if kind not in ("none", "sketch"):
            raise InputError("kind", f"block stacking is steered by a sketch toward a cube, not a {kind}; "
                             "drag from the gripper to the cube to pick.")
        if kind == "none":
            return np.zeros((0, 3))
        held = self.held
        if held < 0:
            return lift_stroke(points, float(start[2]), self.block_pos)
        # Holding a cube (a live run's place): the stroke ends where the held cube goes.
        return lift_stroke(points, float(start[2]), np.delete(self.block_pos, held, axis=0), holding=True)

    @property
    def held(self) -> int:
        """The cube the closed gripper holds (its centre at the grasp point within the grasp rule's
        tolerance, the nearest of several), or -1."""
        if self.grip <= 0.5:
            return -1
        g, centres = jnp.asarray(self.qpos[0:3], jnp.float32), jnp.asarray(self.block_pos, jnp.float32)
        near = np.asarray(nearest_of(g, centres, at_grasp_point(g, centres)))
        return int(np.argmax(near)) if near.any() else -1

    def _trial(self, start: np.ndarray, sketch: np.ndarray) -> Trial:
        """The person's interaction as a benchmark trial in this layout (what the benchmark reads)."""
        k = cube_under(sketch[-1, :2], self.block_pos) if len(sketch) else -1
        return Trial(qpos=self._state(start).astype(np.float32), grip=self.grip,
                     sketch=np.asarray(sketch, np.float32), intended_block=k,
                     target=self.block_pos[max(k, 0)].astype(np.float32), placement=None, choice="person",
                     cuts=False)

    def observation(self, start: np.ndarray) -> dict:
        return self.task.observation(self._trial(np.asarray(start, np.float64), np.zeros((0, 3))), self.policy)

    def interaction(self, kind: str, points: np.ndarray, method: str):
        if kind == "none":
            return None
        if kind != "sketch":
            raise InputError("kind", f"block stacking is steered by a sketch, not a {kind}.")
        return self.task.interaction(self._trial(self.qpos[0:3], points), method, self.policy)

    def score(self, actions: np.ndarray, kind: str, points: np.ndarray) -> Scored:
        a = np.asarray(actions, np.float64)
        cost = metrics.sample_l2(a, points) if kind == "sketch" else np.zeros(a.shape[0])
        return Scored(cost=np.asarray(cost), collision_steps=self._collision_steps(a))

    def _contact(self, qpos: np.ndarray, held: np.ndarray) -> np.ndarray:
        """The collision rule's contact test on executed configurations ``(K, 31)``: ``(K,)`` bool."""
        return self.world.contacts(qpos, held)

    def rollout(self, start: np.ndarray, plan: np.ndarray) -> Rollout:
        state = self._state(start)
        plan = np.asarray(plan, np.float64)
        rec = self.world.execute(plan[None], state[None], np.array([self.grip]))
        qpos, held = np.asarray(rec["qpos"][0, 1:]), np.asarray(rec["held"][0, 1:])
        target = metrics.targeted_block(plan[None], self.block_pos)[0]
        success = metrics.pick_success(state[None], qpos[-1:], held[-1:], np.array([target]))[0]
        cubes = qpos[:, 3:].reshape(len(qpos), -1, 7)
        state = {"cubes": np.round(cubes[-1], 6).tolist(), "grip": float(plan[-1, 3] > 0.5)}
        return Rollout(path=qpos[:, 0:3], collision_steps=self._contact(qpos, held), success=bool(success),
                       objects=cubes[:, :, 0:3], state=state)

    def _layout_of(self, trial: Trial) -> int:
        """The number of the layout whose cubes stand where ``trial``'s do, or -1."""
        for j, lay in enumerate(self.layouts):
            if np.allclose(lay.qpos[3:], trial.qpos[3:], atol=_SAME_POSE):
                return j
        return -1

    def load_trials(self, path: Path) -> list[tuple]:
        """The benchmark's trial file as ``(gripper xyz, stroke as drawn from above, layout number)``.

        Raises:
          InputError: a trial's cubes match none of the layouts (a replay could not set them).
        """
        out = []
        for i, t in enumerate(load_trials(path)):
            j = self._layout_of(t)
            if j < 0:
                raise InputError("path", f"{path}: trial {i}'s cubes stand in none of the app's layouts "
                                 "(those of the trial file it was started with).")
            out.append((np.asarray(t.gripper_pos, np.float64), np.asarray(t.sketch[:, :2], np.float64), j))
        return out

    def trial_problem(self, start: np.ndarray, sketch: np.ndarray):
        """A pick trial's stroke ends on the cube to pick: None where the drawn stroke's end lies
        over a cube (seen from above), else why not."""
        if len(sketch) == 0 or cube_under(np.asarray(sketch, np.float64)[-1, :2], self.block_pos) < 0:
            return "ends on no cube; a pick trial's stroke ends on the cube to pick."
        return None

    def save_trials(self, path: Path, trials: Sequence[tuple]) -> Path:
        """Writes the person's strokes as the benchmark's pick trials
        (:func:`envs.block_stacking.trials.save_trials`): the layout with the gripper at the start,
        the lifted stroke, and as the intended cube the one under the stroke's end.

        Raises:
          InputError: a stroke ends on no cube (a pick trial names the cube to pick).
        """
        out = []
        for i, (start, sketch, *layout) in enumerate(trials):
            view = self.at_layout(layout[0] if layout else None)
            problem = view.trial_problem(np.asarray(start, np.float64), np.asarray(sketch, np.float64))
            if problem:
                raise InputError(f"trials[{i}].sketch", f"trials[{i}].sketch {problem}")
            lifted = view.lift("sketch", np.asarray(sketch, np.float64), np.asarray(start, np.float64))
            t = view._trial(np.asarray(start, np.float64), lifted)
            out.append(dataclasses.replace(t, cuts=sketch_cuts(lifted, view.block_pos, t.intended_block)))
        save_trials(path, out)
        return Path(path)
