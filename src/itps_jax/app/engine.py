"""Steering for the app: the library's compiled program (:func:`itps_jax.program.cached_program`)
per (method, batch, M), reused by every interaction; a request is one trial of it.

Programs are compiled lazily, the first time a setting is asked for, or ahead of time with
:meth:`Steerer.warm` (the CLI's ``--precompile``); each compile is printed with its duration.
Everything here runs on the worker thread (:mod:`itps_jax.app.worker`), never on the server's
event loop.
"""

from __future__ import annotations

import collections
import json
import time
from typing import Callable, NamedTuple, Optional

import jax
import numpy as np

import itps_jax
from itps_jax.program import MAX_CACHED, actions_output, cached_program, stack_trials
from itps_jax.steering import DEFAULTS, METHOD_TABLE
from itps_jax.app.view import InputError, View

__all__ = ["SteerRequest", "Steerer", "GUIDED"]

#: The methods that read β.
GUIDED = tuple(m for m, spec in METHOD_TABLE.items() if spec.guide)
_MAX_UNCONDITIONAL = 16


class SteerRequest(NamedTuple):
    """A validated interaction, in scene units.

    Attributes:
      start: ``(D,)`` the agent's state.
      kind: ``"none"``, ``"sketch"``, ``"point"`` or ``"correction"``.
      points: ``(L, D)`` what was drawn (``(0, D)`` for none).
      methods: the methods to run, in display order.
      guide_ratio: β for GD and SS, or None for the scene's (:attr:`View.guide_ratio`).
      mcmc_steps: M for SS.
      batch_size: B.
      seed: the sampling key's seed (every method sees the same key).
      layout: the scene's layout number (None: its default; :meth:`View.at_layout`).
      state: the scene's movable objects (None: as the layout has them; :meth:`View.at_state`).
      drawn: the points as drawn, before :meth:`View.lift` (None: ``points``, as drawn).
    """

    start: np.ndarray
    kind: str
    points: np.ndarray
    methods: tuple
    guide_ratio: Optional[float]
    mcmc_steps: int
    batch_size: int
    seed: int
    layout: Optional[int] = None
    state: Optional[dict] = None
    drawn: Optional[np.ndarray] = None


def _lists(a, decimals: int = 4):
    return np.round(np.asarray(a, np.float64), decimals).tolist()


class Steerer:
    """Runs steering requests for one scene's policy.

    Args:
      scene: the scene's view (its ``policy`` is steered).
      log: where compile progress goes (default ``print``, flushed).
    """

    def __init__(self, scene: View, log: Optional[Callable[[str], None]] = None):
        self.scene, self.policy = scene, scene.policy
        self.log = log or (lambda msg: print(msg, flush=True))
        diffusion = isinstance(self.policy, itps_jax.DiffusionPolicy)
        self.methods = tuple(itps_jax.METHODS) if diffusion else ("rs", "pr", "op")
        self._settings: "collections.OrderedDict[tuple, None]" = collections.OrderedDict()
        self._unconditional: "collections.OrderedDict[tuple, np.ndarray]" = collections.OrderedDict()
        #: The setting being compiled now (``{method, batch_size, mcmc_steps, since}``, ``since`` a
        #: :func:`time.time`), or None: the page shows it while a first use waits on the compile.
        self.compiling: Optional[dict] = None

    def compiled(self) -> list[dict]:
        """The settings compiled so far."""
        return [{"method": m, "batch_size": b, "mcmc_steps": k} for m, b, k in self._settings]

    def _program(self, method: str, b: int, m: int):
        """The compiled program of a setting, and its compile seconds if this call compiled it."""
        key = (method, b, m if METHOD_TABLE[method].mcmc else 1)
        prog = cached_program(self.policy, method, batch_size=b, mcmc_steps=key[2], output=actions_output,
                              obs_fn=self.scene.op_obs_fn() if method == "op" else None)
        self._settings[key] = None
        self._settings.move_to_end(key)
        while len(self._settings) > MAX_CACHED:
            self._settings.popitem(last=False)
        if 1 in prog.executables:
            return prog, None
        start = np.asarray(self.scene.describe()["default_start"], np.float32)
        t0 = time.perf_counter()
        self.compiling = {"method": method, "batch_size": b, "mcmc_steps": key[2], "since": time.time()}
        self.log(f"compiling {method} (B={b}{', M=' + str(key[2]) if METHOD_TABLE[method].mcmc else ''}) ...")
        try:
            prog.compiled(*prog.place(self.policy, *self._one(itps_jax.prepare_interaction(self.policy, None),
                                                                self.scene.observation(start), 0),
                                      prog.guide_ratios(0.0)))
        finally:
            self.compiling = None
        seconds = time.perf_counter() - t0
        self.log(f"compiled {method} in {seconds:.1f} s")
        return prog, seconds

    @staticmethod
    def _one(inter, obs, seed: int) -> tuple:
        """One request as a program's single trial: ``(interactions, observations, keys)`` with N = 1."""
        return stack_trials([inter]), stack_trials([obs]), jax.random.key(seed)[None]

    def warm(self, method: str, batch_size: int = 32, mcmc_steps: int = DEFAULTS["ss_mcmc_steps"]) -> float:
        """Compiles a setting ahead of its first use; returns the compile seconds (0 if cached)."""
        return self._program(method, batch_size, mcmc_steps)[1] or 0.0

    def _scene(self, req: SteerRequest) -> View:
        """The scene as the request has it: its layout, and its objects where a live run left them."""
        return self.scene.at_layout(req.layout).at_state(req.state)

    def _run(self, method: str, req: SteerRequest, z):
        prog, compile_s = self._program(method, req.batch_size, req.mcmc_steps)
        inter = itps_jax.prepare_interaction(self.policy, z)
        g = prog.guide_ratios(req.guide_ratio if method in GUIDED else 0.0, self.scene.guide_ratio)
        beta = float(g[0])
        obs = self._scene(req).observation(req.start)
        t0 = time.perf_counter()
        out = prog(self.policy, *self._one(inter, obs, req.seed), g)
        actions = np.asarray(out[0], np.float64)
        return actions, (time.perf_counter() - t0) * 1e3, compile_s, beta

    @staticmethod
    def _unconditional_key(req: SteerRequest) -> tuple:
        state = None if req.state is None else json.dumps(req.state, sort_keys=True)
        return (tuple(np.round(req.start, 6)), req.batch_size, req.seed, req.layout, state)

    def _unconditional_actions(self, req: SteerRequest) -> np.ndarray:
        key = self._unconditional_key(req)
        if key not in self._unconditional:
            self._remember_unconditional(req, self._run("rs", req, None)[0])
        return self._unconditional[key]

    def _remember_unconditional(self, req: SteerRequest, actions: np.ndarray) -> None:
        self._unconditional[self._unconditional_key(req)] = actions
        while len(self._unconditional) > _MAX_UNCONDITIONAL:
            self._unconditional.popitem(last=False)

    def _summary(self, scene, actions, kind, points) -> dict:
        s = scene.score(actions, kind, points)
        hit = s.collision_steps.any(-1)
        # Best-ranked plan: collision-free first, then the lowest cost.
        best = int(np.lexsort((s.cost, hit))[0])
        return {"cost": _lists(s.cost), "mean_cost": float(s.cost.mean()), "min_cost": float(s.cost.min()),
                "collided": hit.tolist(), "collision_rate": float(hit.mean()),
                "collision_steps": [np.flatnonzero(r).tolist() for r in s.collision_steps], "best": best}

    def steer(self, req: SteerRequest) -> dict:
        """Runs every requested method on the request; the JSON the page draws."""
        for m in req.methods:
            if m not in self.methods:
                raise InputError("method", f"method {m!r} is not available for this policy; choose one of {list(self.methods)}.")
        if req.kind == "none" and any(m != "rs" for m in req.methods):
            raise InputError("kind", "only 'rs' samples without an interaction; draw a sketch, click a point "
                             "or drag a correction to steer.")
        scene = self._scene(req)
        zs = {m: scene.interaction(req.kind, req.points, m) for m in req.methods}
        results = {}
        for m in req.methods:
            actions, latency_ms, compile_s, beta = self._run(m, req, zs[m])
            if m == "rs":   # RS ignores the interaction: its batch is the unconditional one
                self._remember_unconditional(req, actions)
            results[m] = {"actions": _lists(actions), "latency_ms": latency_ms, "compile_s": compile_s,
                          "guide_ratio": beta if m in GUIDED else None,
                          "mcmc_steps": req.mcmc_steps if METHOD_TABLE[m].mcmc else None,
                          **self._summary(scene, actions, req.kind, req.points)}
            z = zs[m]
            if isinstance(z, itps_jax.Nudge):
                results[m]["correction"] = _lists(z.points)
        out = {"kind": req.kind, "start": _lists(req.start), "points": _lists(req.points), "methods": results}
        if req.kind == "sketch":    # whether the page may record it as a trial, and why not
            out["trial_problem"] = scene.trial_problem(req.start, req.drawn if req.drawn is not None else req.points)
        if req.layout is not None:
            out["layout"] = req.layout
        if req.kind != "none":
            u = self._summary(scene, self._unconditional_actions(req), req.kind, req.points)
            out["unconditional"] = {"mean_cost": u["mean_cost"], "min_cost": u["min_cost"],
                                    "collision_rate": u["collision_rate"]}
        return out

    def play(self, start: np.ndarray, plan: np.ndarray, layout: Optional[int] = None, state=None) -> dict:
        """Rolls ``plan`` out from ``start`` in the scene's physics (in its layout ``layout``, its
        objects as ``state`` has them)."""
        t0 = time.perf_counter()
        r = self.scene.at_layout(layout).at_state(state).rollout(start, plan)
        return self._played(r, plan, t0)

    @staticmethod
    def _played(r, plan: np.ndarray, t0: float) -> dict:
        # How far the executed states fell from the plan's waypoints (a plan into a wall is cut
        # short there: no collision, but a large error).
        plan = np.asarray(plan, np.float64)
        dim = r.path.shape[-1]
        err = np.linalg.norm(np.asarray(r.path, np.float64) - plan[: len(r.path), :dim], axis=-1)
        out = {"path": _lists(r.path), "collision_steps": np.flatnonzero(r.collision_steps).tolist(),
               "collided": bool(r.collision_steps.any()), "latency_ms": (time.perf_counter() - t0) * 1e3,
               "tracking": {"mean": float(err.mean()), "max": float(err.max())}}
        if r.success is not None:
            out["success"] = bool(r.success)
        if r.objects is not None:
            out["objects"] = _lists(r.objects)
        if r.state is not None:
            out["state"] = r.state
        return out

    def live(self, req: SteerRequest, steps: int) -> dict:
        """One step of a live run: steers one plan from the request's state (its one method; RS
        without an interaction), executes its best-ranked plan's first ``steps`` actions in the
        scene's physics, and answers both, with where the run now stands (``start``, ``state``)
        for the next step. The page calls it again and again: a live run replanning every
        ``steps`` control steps, steered by whatever was drawn last."""
        if len(req.methods) != 1:
            raise InputError("method", "a live run steers with one method at a time; choose one, not 'all'.")
        t0 = time.perf_counter()
        steered = self.steer(req)
        r = steered["methods"][req.methods[0]]
        plan = np.asarray(r["actions"][r["best"]], np.float64)[:steps]
        t1 = time.perf_counter()
        played = self._played(self._scene(req).rollout(req.start, plan), plan, t1)
        return {**steered, "played": played, "plan": _lists(plan), "next_start": played["path"][-1],
                "step_ms": (time.perf_counter() - t0) * 1e3}
