"""The scene contract and its registry: how the app, the trainer and the benchmarks find a scene.

The library knows no scene. A scene is a package outside it (the project's live in ``envs/``)
that exposes one object implementing :class:`Scene`, registered by name under the Python entry
point group ``itps_jax.scenes`` (a line of ``pyproject.toml``)::

    [project.entry-points."itps_jax.scenes"]
    maze2d = "envs.maze2d:SCENE"

Everything above the library finds scenes through :func:`load_scene` and :func:`scene_names`
alone, so a new scene is a new package and one registry line; no code here imports it.

Example:
    >>> scene = load_scene("block_stacking")  # doctest: +SKIP
    >>> scene.world.action_dim, list(scene.tasks), task_of(scene).name  # doctest: +SKIP
    (4, ['pick', 'place'], 'pick')
"""

from __future__ import annotations

import functools
from importlib import metadata
from typing import Any, Callable, Mapping, Optional, Protocol, Sequence, runtime_checkable

import numpy as np

__all__ = ["ENTRY_POINT_GROUP", "Scene", "Task", "World", "load_scene", "scene_names", "task_of"]

#: The entry point group scenes register under.
ENTRY_POINT_GROUP = "itps_jax.scenes"


@runtime_checkable
class World(Protocol):
    """A scene's physics: what exists and moves, independent of what anyone asks of it.

    Attributes:
      action_dim: D of the actions the world executes (the maze: xy; block stacking: xyz + grip).
      bounds: ``(low (D,), high (D,))`` of the action space.
    """

    action_dim: int
    bounds: tuple[np.ndarray, np.ndarray]

    def mjx_model(self) -> Any:
        """The world's MJX model, built from its MJCF once and cached."""

    def collision(self, model: Any, state: Any, plan: Any) -> tuple[Any, Any]:
        """Pure check of one plan ``(T, D)`` in a trial's ``state`` (None for a world whose
        obstacles never move): ``(per_step (T,), any ())`` booleans; callers vmap it."""

    def execute(self, plans: np.ndarray, states: np.ndarray, **kwargs) -> dict:
        """Runs one plan per state ``(N, T, D)`` in the physics; ``{name: (N, T + 1, ...)}`` of
        what happened (at least ``"qpos"``)."""


@runtime_checkable
class Task(Protocol):
    """What is asked of a world: trials, the synthetic user, what a policy observes, the
    interaction a method gets and how its outcome is scored.

    Attributes:
      name: the task's name within its scene, e.g. ``"pick"``.
      interaction_dim: the dimensions a person's Point/Sketch/Nudge gives (the first
        ``interaction_dim`` action dimensions; ≤ the world's ``action_dim``).
      input_dims: ``{input key: size}`` of what a policy observes; :meth:`observation` fills them.
      guide_ratio: ``{method: β}``, the task's default β for the methods that read it (GD, SS):
        the benchmarks and the steering page both take β from here
        (:func:`itps_jax.steering.default_guide_ratio`).
      proportion_metrics: ``{metric key: per-trial key}`` for the summary metrics that are a
        fraction of trials (their per-trial indicator in :meth:`evaluate`'s arrays); may be empty.
      default_trials: the path of the shipped trials.
    """

    name: str
    interaction_dim: int
    input_dims: Mapping[str, int]
    guide_ratio: Mapping[str, float]
    proportion_metrics: Mapping[str, str]
    default_trials: Any

    def load_trials(self, path=None) -> list:
        """The shipped trials (or those at ``path``): each holds a start and an interaction.
        Raises ValueError for a file holding another task's trials."""

    def synthesize_trials(self, n: int, seed: int = 0) -> list:
        """``n`` new trials from the task's documented synthetic user."""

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
        Per-trial arrays must include ``"collision"`` (N,) and ``"collided"`` (N, B).
        """

    def summarize(self, per_trial: Mapping[str, np.ndarray]) -> dict:
        """The summary :meth:`evaluate` gives, from its per-trial metrics (or a subset of trials)."""

    def trial_groups(self, trials: Sequence, runs: Optional[Mapping[str, Mapping]] = None) -> dict[str, np.ndarray]:
        """Named boolean masks over trials for breakdowns (e.g. sketches that cross a wall).

        ``runs``, where given, is the DP's per-trial :meth:`evaluate` arrays by method name: a
        task may add groups that depend on what a method's batch held (block stacking: whether
        the batch PR ranks holds a sample for the intended cube)."""


@runtime_checkable
class Scene(Protocol):
    """What a scene provides, split by concern as MuJoCo Playground splits an environment from
    its training settings:

    * **World** (:attr:`world`, a :class:`World`): the MJX model, the collision check, execution.
    * **Tasks** (:attr:`tasks`, each a :class:`Task`): what is asked of the world — one scene may
      hold several (block stacking: ``"pick"`` and ``"place"``); the first is the default
      (:func:`task_of`).
    * **View**: :meth:`view`, what the steering page draws and how a drawing becomes a task's
      interaction (:class:`itps_jax.app.View`); :meth:`draw` for figures.
    * **Demonstrations**: :meth:`training_arrays`, the named arrays the trainer takes.

    What a benchmark reproduces of the paper (its methods, variants, table numbers, rows, units,
    findings and run sizes) is the benchmark's, not the scene's (``benchmarks.sweep.Table``).

    Attributes:
      name: the registry name, e.g. ``"maze2d"``.
      world: the scene's :class:`World`.
      tasks: ``{name: Task}``, in order; the first is the default.
      policies: ``{role: shipped policy name}`` (roles are table rows, e.g. ``"dp"``, ``"act"``).
    """

    name: str
    world: World
    tasks: Mapping[str, Task]
    policies: Mapping[str, str]

    def draw(self, ax, trial, samples: np.ndarray, collided: np.ndarray, widths: np.ndarray,
             method: str) -> None:
        """Draws the world, one trial's interaction and a batch of samples on a matplotlib axis."""

    def view(self, policy=None, **options) -> Any:
        """The steering page's view of the scene (an :class:`itps_jax.app.View`) over ``policy``
        (default: the scene's shipped DP)."""

    def training_arrays(self, demos: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
        """The trainer's named arrays (``observation.*``, ``action``, ``episode_ends``, optional
        ``sample_weight``) from the scene's saved demonstrations."""


def task_of(scene: Scene, name: Optional[str] = None) -> Task:
    """The task ``name`` of ``scene`` (default: its first).

    Raises:
      ValueError: for a name the scene has no task under (the message lists those it has).
    """
    if name is None:
        return next(iter(scene.tasks.values()))
    if name not in scene.tasks:
        raise ValueError(f"scene {scene.name!r} has no task {name!r}; its tasks: {list(scene.tasks)}")
    return scene.tasks[name]


@functools.lru_cache(maxsize=1)
def _entry_points() -> dict:
    return {ep.name: ep for ep in metadata.entry_points(group=ENTRY_POINT_GROUP)}


def scene_names() -> tuple[str, ...]:
    """The registered scenes' names, sorted."""
    return tuple(sorted(_entry_points()))


def load_scene(name: str) -> Scene:
    """The scene registered as ``name``, checked against the contract.

    Raises:
      ValueError: for a name no scene is registered under (the message lists those that are).
      TypeError: if the registered object, its world or one of its tasks lacks part of the contract.
    """
    eps = _entry_points()
    if not isinstance(name, str) or name not in eps:
        raise ValueError(f"unknown scene {name!r}; registered scenes: {list(scene_names())} "
                         f"(entry point group {ENTRY_POINT_GROUP!r}; reinstall the package after adding one)")
    scene = eps[name].load()
    where = eps[name].value
    _check(Scene, scene, f"scene {name!r} ({where})")
    _check(World, scene.world, f"scene {name!r}'s world")
    if not scene.tasks:
        raise TypeError(f"scene {name!r} ({where}) has no task")
    for key, task in scene.tasks.items():
        _check(Task, task, f"scene {name!r}'s task {key!r}")
    return scene


def _check(protocol, obj, what: str) -> None:
    if not isinstance(obj, protocol):
        missing = [a for a in _members(protocol) if not hasattr(obj, a)]
        raise TypeError(f"{what} does not satisfy the {protocol.__name__} contract; it lacks {missing}")


def _members(protocol) -> list[str]:
    return sorted(set(protocol.__annotations__) | {k for k, v in vars(protocol).items()
                                                   if callable(v) and not k.startswith("_")})
