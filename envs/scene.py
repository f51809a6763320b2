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

import dataclasses
import importlib
import math
from typing import Any, Callable, Mapping, Protocol, Sequence, runtime_checkable

import numpy as np

from itps_jax import METHODS

__all__ = ["Scene", "SCENES", "Variant", "load_scene"]

#: Scenes that ship with the project, by name (the folder under ``envs/``).
SCENES = ("maze2d", "block_stacking")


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

    Attributes:
      name: the folder name, e.g. ``"maze2d"``.
      action_dim: D of the policy's actions (the maze: xy; block stacking: xyz + grip).
      interaction_dim: the dimensions a person's Point/Sketch/Nudge gives (the first
        ``interaction_dim`` action dimensions; ≤ ``action_dim``).
      input_dims: ``{input key: size}`` of what a policy observes (the maze: both keys 2; block
        stacking: gripper xyz + grip 4, the cubes' poses 28); :meth:`observation` fills them.
      policies: ``{role: shipped policy name}`` (roles are table rows, e.g. ``"dp"``, ``"act"``).
      methods: ``{role: methods}`` the benchmark runs for each role: names of
        ``itps_jax.METHODS`` or of ``variants``.
      guide_ratio: ``{method: β}``, the scene's default β for the methods that read it (GD, SS).
      variants: ``{name: Variant}``, the scene's named settings beside the plain methods (e.g.
        block stacking's GD with β off for the later half of the steps); may be empty.
      proportion_metrics: ``{metric key: per-trial key}`` for the summary metrics that are a
        fraction of trials: the metric's per-trial indicator (N,) bool in :meth:`evaluate`'s
        per-trial arrays. These get Wilson score intervals; a metric averaged within a trial
        first (a share of colliding samples) is not one. May be empty.
      paired_findings: ``((method, baseline, metric), ...)``: the paper's findings compared on
        the same trials; ``metric`` is ``"collision"`` or a key of ``proportion_metrics``.
      quick: ``{"trials": int, "sweep_trials": int, "beta_grid": (β, ...)}``, what ``--quick``
        runs (the β grid gets the scene's default β added).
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
    guide_ratio: Mapping[str, float]
    variants: Mapping[str, Variant]
    proportion_metrics: Mapping[str, str]
    paired_findings: Sequence[tuple[str, str, str]]
    quick: Mapping[str, Any]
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
      ValueError: for a name that is not a shipped scene, or a scene whose ``methods`` name
        something that is neither a steering method nor one of its ``variants``.
      TypeError: if the package's ``SCENE`` lacks part of the contract.
    """
    if name not in SCENES:
        raise ValueError(f"unknown scene {name!r}; shipped scenes: {list(SCENES)}")
    scene = importlib.import_module(f"envs.{name}").SCENE
    if not isinstance(scene, Scene):
        missing = [a for a in _members() if not hasattr(scene, a)]
        raise TypeError(f"envs.{name}.SCENE does not satisfy the Scene contract; it lacks {missing}")
    unknown = sorted({m for ms in scene.methods.values() for m in ms} - set(METHODS) - set(scene.variants))
    clash = sorted(set(scene.variants) & set(METHODS))
    if unknown or clash:
        raise ValueError(f"envs.{name}.SCENE: method names {unknown} are neither steering methods nor variants"
                         if unknown else f"envs.{name}.SCENE: variants {clash} shadow steering methods")
    return scene


def _members() -> list[str]:
    return sorted(set(Scene.__annotations__) | {k for k, v in vars(Scene).items()
                                                if callable(v) and not k.startswith("_")})
