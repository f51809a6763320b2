"""The scene contract: what a world under ``envs/<scene>/`` provides to steering, training and
the benchmarks, which are written once over it.

A scene is a folder whose package exposes ``SCENE``, an object with the attributes and methods
of :class:`Scene` (a :class:`typing.Protocol`: no base class to inherit). Gymnax and Brax
register environments by name the same way; MJX's model/data split is kept: the MJX model is
built once (:meth:`Scene.mjx_model`) and every check is a pure function of (model, arrays) that
the caller batches with ``jax.vmap``.

Example:
    >>> scene = load_scene("maze2d")
    >>> scene.action_dim, sorted(scene.policies)
    (2, ['act', 'dp'])
"""

from __future__ import annotations

import importlib
from typing import Any, Callable, Mapping, Protocol, Sequence, runtime_checkable

import numpy as np

__all__ = ["Scene", "SCENES", "load_scene"]

#: Scenes that ship with the project, by name (the folder under ``envs/``).
SCENES = ("maze2d", "block_stacking")


@runtime_checkable
class Scene(Protocol):
    """What a scene provides. Arrays are in env units unless a name says otherwise.

    Attributes:
      name: the folder name, e.g. ``"maze2d"``.
      action_dim: D of the policy's actions (the maze: xy; block stacking: xyz + grip).
      interaction_dim: the dimensions a person's Point/Sketch/Nudge gives (the first
        ``interaction_dim`` action dimensions; ≤ ``action_dim``).
      input_dims: ``{input key: size}`` of what a policy observes (the maze: both keys 2; block
        stacking: gripper xyz + grip 4, the cubes' poses 28); :meth:`observation` fills them.
      policies: ``{role: shipped policy name}`` (roles are table rows, e.g. ``"dp"``, ``"act"``).
      methods: ``{role: methods}`` the benchmark runs for each role.
      paper: the paper's reported numbers, ``{role: {method: {metric: value}}}``.
      metric_rows: ``((key, label), ...)`` the results table shows, in order.
      units: one phrase for the table caption, e.g. ``"L2 in maze units / 9"``.
      bounds: ``(low (D,), high (D,))`` of the action space: the workspace a tiny random test
        policy is normalised to.
      default_trials: the path of the shipped trials.
    """

    name: str
    action_dim: int
    interaction_dim: int
    input_dims: Mapping[str, int]
    policies: Mapping[str, str]
    methods: Mapping[str, Sequence[str]]
    paper: Mapping[str, Mapping[str, Mapping[str, float]]]
    metric_rows: Sequence[tuple[str, str]]
    units: str
    bounds: tuple[np.ndarray, np.ndarray]
    default_trials: Any

    def mjx_model(self) -> Any:
        """The scene's MJX model, built from its MJCF once and cached."""

    def collision(self, mx: Any, plan: Any) -> tuple[Any, Any]:
        """Pure check of one plan ``(T, D)``: ``(per_step (T,), any ())`` booleans; callers vmap it."""

    def load_trials(self, path=None) -> list:
        """The shipped trials (or those at ``path``): each holds a start and an interaction."""

    def synthesize_trials(self, n: int, seed: int = 0) -> list:
        """``n`` new trials from the scene's documented synthetic user."""

    def interaction(self, trial, method: str, policy) -> Any:
        """The ``Point``/``Sketch``/``Nudge`` a method gets for this trial (OP gets a correction)."""

    def observation(self, trial, policy) -> dict:
        """The policy's observation at the trial's start, ``{key: (n_obs_steps, dim)}``."""

    def op_obs_fn(self, policy) -> Callable:
        """OP's observation from the correction's last states (see ``itps_jax.steer``'s obs_fn)."""

    def evaluate(self, method: str, outputs: Mapping[str, np.ndarray], trials: Sequence, seed: int = 0
                 ) -> tuple[dict, dict]:
        """``(summary {metric: float}, per-trial {metric: (N, ...) arrays})`` of a method's outputs.

        ``outputs`` holds ``"actions"`` (N, B, T, D) as steer returns them and
        ``"policy_actions"``, the policy's own samples (OP: without the correction in front).
        Per-trial arrays must include ``"collision"`` (N,) for the paired comparisons.
        """

    def summarize(self, per_trial: Mapping[str, np.ndarray]) -> dict:
        """The summary :meth:`evaluate` gives, from its per-trial metrics (or a subset of trials)."""

    def trial_groups(self, trials: Sequence) -> dict[str, np.ndarray]:
        """Named boolean masks over trials for breakdowns (e.g. sketches that cross a wall)."""

    def draw(self, ax, trial, samples: np.ndarray, collided: np.ndarray, widths: np.ndarray,
             method: str) -> None:
        """Draws the scene, one trial's interaction and a batch of samples on a matplotlib axis."""


def load_scene(name: str) -> Scene:
    """The ``SCENE`` of ``envs/<name>/``, checked against the contract.

    Raises:
      ValueError: for a name that is not a shipped scene.
      TypeError: if the package's ``SCENE`` lacks part of the contract.
    """
    if name not in SCENES:
        raise ValueError(f"unknown scene {name!r}; shipped scenes: {list(SCENES)}")
    scene = importlib.import_module(f"envs.{name}").SCENE
    if not isinstance(scene, Scene):
        missing = [a for a in _members() if not hasattr(scene, a)]
        raise TypeError(f"envs.{name}.SCENE does not satisfy the Scene contract; it lacks {missing}")
    return scene


def _members() -> list[str]:
    return sorted(set(Scene.__annotations__) | {k for k, v in vars(Scene).items()
                                                if callable(v) and not k.startswith("_")})
