"""The scene contract and its registry: how the app, the trainer and the benchmarks find a scene.

The library knows no scene. A scene is a package outside it (the project's live in ``envs/``)
that exposes one object implementing :class:`Scene`, registered by name under the Python entry
point group ``itps_jax.scenes`` (a line of ``pyproject.toml``)::

    [project.entry-points."itps_jax.scenes"]
    maze2d = "envs.maze2d:SCENE"

Everything above the library finds scenes through :func:`load_scene` and :func:`scene_names`
alone, so a new scene is a new package and one registry line; no code here imports it.

Example:
    >>> scene = load_scene("maze2d")  # doctest: +SKIP
    >>> scene.action_dim, sorted(scene.policies)  # doctest: +SKIP
    (2, ['act', 'dp'])
"""

from __future__ import annotations

import dataclasses
import functools
import math
from importlib import metadata
from typing import Any, Callable, Mapping, Protocol, Sequence, runtime_checkable

import numpy as np

__all__ = ["ENTRY_POINT_GROUP", "Scene", "Variant", "load_scene", "scene_names"]

#: The entry point group scenes register under.
ENTRY_POINT_GROUP = "itps_jax.scenes"


@dataclasses.dataclass(frozen=True)
class Variant:
    """A named steering setting a scene benchmarks beside its plain methods: a base method and
    its guide ratio β, optionally switched off for the last share of the visited denoising steps.

    The paper's β_{i≤I} = 0 (§IV-B) with N = 100, I = 50 keeps β on for i = N..51 (the high-noise
    first half) and off for i = 50..1; ``late_off_share = 0.5`` says the same for any N: the last
    ``floor(0.5 · S)`` of the S visited steps have β = 0 (with 10 DDIM steps, the last 5).

    Attributes:
      method: the steering method it runs (``"gd"`` or ``"ss"``: the methods that read β).
      guide_ratio: β while guidance is on.
      late_off_share: share in [0, 1) of the visited steps, counted from the last, with β = 0.

    Example:
        >>> Variant("gd", 100.0, late_off_share=0.5).guide_ratios(4).tolist()
        [100.0, 100.0, 0.0, 0.0]
    """

    method: str
    guide_ratio: float
    late_off_share: float = 0.0

    def __post_init__(self):
        if self.method not in ("gd", "ss"):
            raise ValueError(f"a variant steers with a method that reads β ('gd' or 'ss'), got {self.method!r}")
        if not math.isfinite(self.guide_ratio) or self.guide_ratio < 0:
            raise ValueError(f"guide_ratio must be finite and >= 0, got {self.guide_ratio!r}")
        if not 0.0 <= self.late_off_share < 1.0:
            raise ValueError(f"late_off_share must lie in [0, 1), got {self.late_off_share!r}")

    def n_off(self, n_visit: int) -> int:
        """How many of ``n_visit`` visited steps, counted from the last, run with β = 0."""
        return math.floor(self.late_off_share * n_visit)

    def guide_ratios(self, n_visit: int) -> np.ndarray:
        """The per-visited-step β ``(n_visit,)`` float32, in the order the sampler visits them
        (highest noise first), as ``itps_jax.steer``'s ``guide_ratio`` takes it."""
        if n_visit < 1:
            raise ValueError(f"need at least one visited step, got {n_visit}")
        g = np.full(n_visit, self.guide_ratio, np.float32)
        g[n_visit - self.n_off(n_visit):] = 0.0
        return g

    def describe(self, n_visit: int) -> str:
        """One phrase for a table caption, e.g. ``"GD β=100 for the first 5 of 10 steps then 0"``."""
        off = self.n_off(n_visit)
        head = f"{self.method.upper()} β={self.guide_ratio:g}"
        return f"{head} for the first {n_visit - off} of {n_visit} steps then 0" if off else head


@runtime_checkable
class Scene(Protocol):
    """What a scene provides. Arrays are in env units unless a name says otherwise.

    The members fall in four parts:

    * **World**: :meth:`mjx_model` (built once) and :meth:`collision`, the scene's physical
      check of plans.
    * **Task**: trials and the synthetic user (:meth:`load_trials`, :meth:`synthesize_trials`),
      what a policy observes (:meth:`observation`, :meth:`op_obs_fn`), the interaction a method
      gets (:meth:`interaction`), and the metrics (:meth:`evaluate`, :meth:`summarize`,
      :meth:`trial_groups`), with the default β of the methods that guide (``guide_ratio``).
    * **View**: :meth:`view`, what the steering page draws and how a drawing becomes the
      scene's interaction (:class:`itps_jax.app.View`); :meth:`draw` for figures.
    * **Demonstrations**: :meth:`training_arrays`, the named arrays the trainer takes.

    What a benchmark reproduces of the paper (its table's numbers, rows, units, findings and run
    sizes) is the benchmark's, not the scene's (``benchmarks.sweep.Table``).

    Attributes:
      name: the registry name, e.g. ``"maze2d"``.
      action_dim: D of the policy's actions (the maze: xy; block stacking: xyz + grip).
      interaction_dim: the dimensions a person's Point/Sketch/Nudge gives (the first
        ``interaction_dim`` action dimensions; ≤ ``action_dim``).
      input_dims: ``{input key: size}`` of what a policy observes; :meth:`observation` fills them.
      policies: ``{role: shipped policy name}`` (roles are table rows, e.g. ``"dp"``, ``"act"``).
      methods: ``{role: methods}`` the benchmark runs for each role: names of
        ``itps_jax.METHODS`` or of ``variants``.
      guide_ratio: ``{method: β}``, the scene's default β for the methods that read it (GD, SS);
        the benchmarks and the steering page both take β from here.
      variants: ``{name: Variant}``, the scene's named settings beside the plain methods; may be empty.
      proportion_metrics: ``{metric key: per-trial key}`` for the summary metrics that are a
        fraction of trials (their per-trial indicator in :meth:`evaluate`'s arrays); may be empty.
      bounds: ``(low (D,), high (D,))`` of the action space.
      default_trials: the path of the shipped trials.
    """

    name: str
    action_dim: int
    interaction_dim: int
    input_dims: Mapping[str, int]
    policies: Mapping[str, str]
    methods: Mapping[str, Sequence[str]]
    guide_ratio: Mapping[str, float]
    variants: Mapping[str, Variant]
    proportion_metrics: Mapping[str, str]
    bounds: tuple[np.ndarray, np.ndarray]
    default_trials: Any

    def mjx_model(self) -> Any:
        """The scene's MJX model, built from its MJCF once and cached."""

    def collision(self, mx: Any, state: Any, plan: Any) -> tuple[Any, Any]:
        """Pure check of one plan ``(T, D)`` in a trial's ``state`` (None for a scene whose
        obstacles never move): ``(per_step (T,), any ())`` booleans; callers vmap it."""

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

    def view(self, policy=None, **options) -> Any:
        """The steering page's view of the scene (an :class:`itps_jax.app.View`) over ``policy``
        (default: the scene's shipped DP)."""

    def training_arrays(self, demos: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
        """The trainer's named arrays (``observation.*``, ``action``, ``episode_ends``, optional
        ``sample_weight``) from the scene's saved demonstrations."""


@functools.lru_cache(maxsize=1)
def _entry_points() -> dict:
    return {ep.name: ep for ep in metadata.entry_points(group=ENTRY_POINT_GROUP)}


def scene_names() -> tuple[str, ...]:
    """The registered scenes' names, sorted."""
    return tuple(sorted(_entry_points()))


def load_scene(name: str) -> Scene:
    """The scene registered as ``name``, checked against the contract.

    Raises:
      ValueError: for a name no scene is registered under (the message lists those that are),
        or a scene whose ``methods`` name something that is neither a steering method nor one of
        its ``variants``.
      TypeError: if the registered object lacks part of the contract.
    """
    from itps_jax.steering import METHODS

    eps = _entry_points()
    if not isinstance(name, str) or name not in eps:
        raise ValueError(f"unknown scene {name!r}; registered scenes: {list(scene_names())} "
                         f"(entry point group {ENTRY_POINT_GROUP!r}; reinstall the package after adding one)")
    scene = eps[name].load()
    if not isinstance(scene, Scene):
        missing = [a for a in _members() if not hasattr(scene, a)]
        raise TypeError(f"scene {name!r} ({eps[name].value}) does not satisfy the Scene contract; it lacks {missing}")
    unknown = sorted({m for ms in scene.methods.values() for m in ms} - set(METHODS) - set(scene.variants))
    clash = sorted(set(scene.variants) & set(METHODS))
    if unknown or clash:
        raise ValueError(f"scene {name!r}: method names {unknown} are neither steering methods nor variants"
                         if unknown else f"scene {name!r}: variants {clash} shadow steering methods")
    return scene


def _members() -> list[str]:
    return sorted(set(Scene.__annotations__) | {k for k, v in vars(Scene).items()
                                                if callable(v) and not k.startswith("_")})
