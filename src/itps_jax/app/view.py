"""What the app needs from a scene: its view.

The server and the page are written once over :class:`View`; each scene implements it in its
own package and hands it out through the scene contract (:meth:`itps_jax.scenes.Scene.view`),
found by name in the registry (:func:`itps_jax.scenes.load_scene`). A view describes the scene to
the page in view units (``describe``), validates what a person drew, turns it into a steering
interaction, scores a batch of trajectories, rolls a plan out in its physics and reads and
writes its trial files.

Three members have defaults that fit a scene whose agent state, drawing and action share one
space (the maze): ``start_dim`` and ``point_dim`` (the action's size), ``lift`` (a drawing is
already in scene units) and ``at_layout`` (one fixed layout). A scene drawn in a 2-D view of a
3-D world (block stacking, seen from above) overrides them: the page draws ``point_dim = 2``
points, the view lifts them to 3-D, and the request names one of the scene's layouts.
"""

from __future__ import annotations

import abc
from pathlib import Path
from typing import NamedTuple, Optional, Sequence

import numpy as np

__all__ = ["InputError", "Rollout", "Scored", "View", "load_view"]

#: Interaction kinds a person can draw.
KINDS = ("none", "sketch", "point", "correction")


class InputError(ValueError):
    """A request the app refuses, with the message the page shows.

    Attributes:
      field: the request field at fault (``"start"``, ``"points[3]"`` …).
      status: the HTTP status to answer with.
    """

    def __init__(self, field: str, message: str, status: int = 400):
        super().__init__(message)
        self.field, self.status = field, status


class Scored(NamedTuple):
    """A batch scored against an interaction, in scene units.

    Attributes:
      cost: ``(B,)`` mean distance of each trajectory to the interaction (0 without one).
      collision_steps: ``(B, T)`` bool, which states collide.
    """

    cost: np.ndarray
    collision_steps: np.ndarray


class Rollout(NamedTuple):
    """A plan executed in the scene's physics.

    Attributes:
      path: ``(K, D)`` the agent's states, one per plan waypoint.
      collision_steps: ``(K,)`` bool.
      success: whether the execution met the scene's success rule (None: the scene has none).
      objects: ``(K, N, D)`` the scene's movable objects after each waypoint (None: it has none).
      state: the scene's movable state after the last waypoint, JSON-able, for :meth:`View.at_state`
        (None: it has none). A live run (``/api/live``) plans its next step from it.
    """

    path: np.ndarray
    collision_steps: np.ndarray
    success: Optional[bool] = None
    objects: Optional[np.ndarray] = None
    state: Optional[dict] = None


class View(abc.ABC):
    """One scene as the app sees it. All arrays are host numpy in scene units.

    Attributes:
      name: the ``--scene`` name.
      policy: the policy the app steers.
      guide_ratio: the β by method a request without one runs at.
    """

    name: str
    policy: object

    @property
    def guide_ratio(self) -> dict:
        """``{method: β}`` the page steers with when a request gives none: the scene's
        (:attr:`itps_jax.scenes.Scene.guide_ratio`, what its benchmark runs); by default the
        library's (:data:`itps_jax.steering.DEFAULT_GUIDE_RATIO`)."""
        from itps_jax.steering import DEFAULT_GUIDE_RATIO

        return dict(DEFAULT_GUIDE_RATIO)

    def op_obs_fn(self):
        """OP's observation after a correction (``itps_jax.steer``'s ``obs_fn``): the scene's
        (:meth:`itps_jax.scenes.Scene.op_obs_fn`). None, the default, is the library's: every
        input sees the corrected state, held (right where the state is the observation). The
        app builds OP's program once with it, so return the same function on every call."""
        return None

    @abc.abstractmethod
    def describe(self) -> dict:
        """JSON for the page: ``size`` (view width, height), ``world_to_view`` (2 x (D + 1) affine
        from scene to view units, D = ``start_dim``), ``rects`` (obstacles ``[u, v, w, h]`` in view
        units), ``bounds`` (per scene axis ``[lo, hi]``), ``default_start`` and ``horizon``
        (executed steps). Optional: ``boxes`` (``{rect, color, label}`` objects drawn in colour),
        ``kinds`` (the interaction kinds it takes), ``layouts`` and ``layout`` (how many, which);
        ``view3d`` draws the scene in 3-D instead of the 2-D canvas, with ``cubes`` (``{pos,
        color}`` in scene units): ``{table_half, workspace_half, cube_half, gripper: [{name, half,
        offset}]}`` (metres, z up; the gripper's boxes around its grasp point)."""

    @property
    def start_dim(self) -> int:
        """Size of the agent state a person sets (default: the action's)."""
        return int(self.policy.config.action_dim)

    @property
    def point_dim(self) -> int:
        """Size of one drawn point as the page sends it (default: the action's)."""
        return int(self.policy.config.action_dim)

    def lift(self, kind: str, points: np.ndarray, start: np.ndarray) -> np.ndarray:
        """The drawing ``(L, point_dim)`` in scene units, after :meth:`check_points` (default: as drawn)."""
        return points

    def at_layout(self, layout) -> "View":
        """The scene with its layout number ``layout`` (the request's ``layout``; None: the default).

        Raises:
          InputError: the scene has no such layout (by default it has one, and takes no number).
        """
        if layout is not None:
            raise InputError("layout", f"the {self.name} scene has one layout; leave layout out.")
        return self

    def at_state(self, state) -> "View":
        """The scene with its movable objects as ``state`` left them (a :attr:`Rollout.state`, sent
        back by the page during a live run; None: as the layout has them).

        Raises:
          InputError: a state the scene cannot take (by default it has no movable objects).
        """
        if state is not None:
            raise InputError("state", f"the {self.name} scene has no movable objects; leave state out.")
        return self

    @abc.abstractmethod
    def check_start(self, start: np.ndarray) -> None:
        """Raises :class:`InputError` unless ``start`` (D,) is a valid agent state."""

    @abc.abstractmethod
    def check_points(self, points: np.ndarray, field: str) -> None:
        """Raises :class:`InputError` unless every point of ``(L, D)`` lies in the scene."""

    @abc.abstractmethod
    def observation(self, start: np.ndarray) -> dict:
        """The policy's observation dict for an agent at rest at ``start``."""

    @abc.abstractmethod
    def interaction(self, kind: str, points: np.ndarray, method: str):
        """The ``itps_jax`` interaction (``Sketch``/``Point``/``Nudge``/None) for a drawing."""

    @abc.abstractmethod
    def score(self, actions: np.ndarray, kind: str, points: np.ndarray) -> Scored:
        """Cost and collisions of ``(B, T, D)`` actions against the drawing."""

    @abc.abstractmethod
    def rollout(self, start: np.ndarray, plan: np.ndarray) -> Rollout:
        """Executes ``plan`` ``(T, D)`` from ``start`` in the scene's physics."""

    def trial_problem(self, start: np.ndarray, sketch: np.ndarray) -> Optional[str]:
        """Why a drawn sketch ``(L, point_dim)`` from ``start`` cannot be saved as one of the
        scene's trials, or None when it can (the rule :meth:`save_trials` refuses by; default: any
        sketch can). The page records a sketch only when it can be saved."""
        return None

    @abc.abstractmethod
    def load_trials(self, path: Path) -> list[tuple]:
        """Reads a trial file of the scene's published format as ``[(start, sketch)]``, as drawn
        (``point_dim`` points); a scene with layouts adds each trial's layout number: ``(start,
        sketch, layout)``."""

    @abc.abstractmethod
    def save_trials(self, path: Path, trials: Sequence[tuple]) -> Path:
        """Writes ``[(start, sketch)]`` (sketches as drawn; ``(start, sketch, layout)`` where the
        request named a layout) atomically in the scene's published trial format."""

    #: File name pattern of the scene's trial files.
    trial_suffix = ".jsonl"


def load_view(name: str, **options) -> View:
    """The view of the scene registered as ``name`` (:func:`itps_jax.scenes.load_scene`).

    ``options`` go to the scene's :meth:`~itps_jax.scenes.Scene.view` (``policy=``, and what the
    scene takes besides, e.g. block stacking's ``trials_path``).

    Raises:
      ValueError: no scene is registered as ``name``.
      TypeError: the scene's view is not a :class:`View`.
    """
    from itps_jax.scenes import load_scene

    view = load_scene(name).view(**options)
    if not isinstance(view, View):
        raise TypeError(f"scene {name!r} returned a {type(view).__name__} as its view, not an itps_jax.app.View")
    return view
