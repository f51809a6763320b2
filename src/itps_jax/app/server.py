"""The FastAPI app: JSON endpoints over a scene, and the static canvas page.

Every request is validated here before anything reaches JAX, and every refusal is a JSON body
``{"error": message, "field": name}`` that the page shows in its status line. JAX calls run on
the :class:`~itps_jax.app.worker.LatestWins` thread; the event loop only awaits their futures.

Endpoints:
  ``GET /api/scene[?layout=N]``: the scene to draw (in layout N), the methods and the defaults.
  ``GET /api/status``: generations, waiting and compiled programs.
  ``POST /api/steer``: ``{start, kind, points, method | "all", guide_ratio, mcmc_steps,
  batch_size, seed}`` -> per-method trajectories, costs, collisions and latency.
  ``POST /api/play``: ``{start, plan}`` -> the plan rolled out in the scene's physics.
  ``GET /api/trials``, ``POST /api/trials/load`` ``{path}``, ``POST /api/trials/save``
  ``{name, trials, overwrite}``: trial files, only inside the folders the app was given.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import math
import re
from pathlib import Path
from typing import Callable, Optional, Sequence

import numpy as np
from fastapi import FastAPI, Request
from fastapi.responses import FileResponse, JSONResponse
from fastapi.staticfiles import StaticFiles
from starlette.exceptions import HTTPException as StarletteHTTPException

from itps_jax.app.engine import SteerRequest, Steerer
from itps_jax.app.view import KINDS, InputError, View
from itps_jax.app.worker import LatestWins, Superseded
from itps_jax.steering import DEFAULTS

__all__ = ["create_app", "parse_steer", "resolve_trials_path", "MAX_POINTS", "MAX_BATCH", "MAX_MCMC",
           "MAX_BODY_BYTES"]

STATIC = Path(__file__).parent / "static"
#: Most points one drawing may have (a 10 s freehand drag at 60 Hz is 600).
MAX_POINTS = 2000
#: Largest batch B and SS pass count M (each value compiles its own program).
MAX_BATCH, MAX_MCMC = 256, 16
MAX_BODY_BYTES = 2 << 20
MAX_TRIALS = 1000
_TRIAL_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,99}$")


def _type(v) -> str:
    return "null" if v is None else {bool: "a boolean", str: "a string", list: "a list", dict: "an object"}.get(
        type(v), type(v).__name__)


def _number(v, field: str) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise InputError(field, f"{field} must be a number, got {_type(v)}.")
    if not math.isfinite(v):
        raise InputError(field, f"{field} is {v}; give a finite number.")
    return float(v)


def _integer(v, field: str, lo: int, hi: int) -> int:
    if isinstance(v, bool) or not isinstance(v, int):
        raise InputError(field, f"{field} must be an integer, got {_type(v)}.")
    if not lo <= v <= hi:
        raise InputError(field, f"{field} = {v} is out of range; give {lo} to {hi}.")
    return v


def _vector(v, field: str, dim: int) -> np.ndarray:
    if not isinstance(v, list) or len(v) != dim:
        raise InputError(field, f"{field} must be a list of {dim} numbers, got {_type(v)}"
                         f"{' of length ' + str(len(v)) if isinstance(v, list) else ''}.")
    return np.asarray([_number(x, f"{field}[{i}]") for i, x in enumerate(v)], np.float64)


def _points(v, field: str, dim: int) -> np.ndarray:
    if not isinstance(v, list):
        raise InputError(field, f"{field} must be a list of [x, y] points, got {_type(v)}.")
    if len(v) > MAX_POINTS:
        raise InputError(field, f"{field} has {len(v)} points; the limit is {MAX_POINTS}. Draw a shorter stroke.")
    return np.asarray([_vector(p, f"{field}[{i}]", dim) for i, p in enumerate(v)], np.float64).reshape(-1, dim)


_MIN_POINTS = {"none": (0, 0), "sketch": (2, MAX_POINTS), "point": (1, 1), "correction": (2, MAX_POINTS)}
_HINT = {"sketch": "a sketch needs at least 2 points: drag to draw one (a click is a point).",
         "point": "a point is exactly one [x, y]; drag to draw a sketch.",
         "correction": "a correction needs at least 2 points: shift-drag from the agent.",
         "none": "unconditional sampling takes no points; set kind to sketch, point or correction."}


def parse_steer(body, scene: View, methods: Sequence[str]) -> SteerRequest:
    """Validates a ``/api/steer`` body into a :class:`SteerRequest`; raises :class:`InputError`."""
    if not isinstance(body, dict):
        raise InputError("body", f"the request body must be a JSON object, got {_type(body)}.")
    layout = body.get("layout")
    scene = scene.at_layout(layout)
    start = _vector(body.get("start"), "start", scene.start_dim)
    scene.check_start(start)
    kind = body.get("kind", "sketch")
    if kind not in KINDS:
        raise InputError("kind", f"kind must be one of {list(KINDS)}, got {kind!r}.")
    points = _points(body.get("points", []), "points", scene.point_dim)
    lo, hi = _MIN_POINTS[kind]
    if not lo <= len(points) <= hi:
        raise InputError("points", f"got {len(points)} point(s): {_HINT[kind]}")
    scene.check_points(points, kind)
    points = scene.lift(kind, points, start)
    method = body.get("method", "ss")
    if not isinstance(method, str):
        raise InputError("method", f"method must be a string, got {_type(method)}.")
    method = method.lower()
    if method == "all":
        chosen = ("rs",) if kind == "none" else tuple(methods)
        if kind == "correction":
            chosen = tuple(m for m in chosen if m != "bi")
    elif method in methods:
        chosen = (method,)
    else:
        raise InputError("method", f"unknown method {method!r}; choose one of {list(methods) + ['all']}.")
    beta = body.get("guide_ratio")
    if beta is not None:
        beta = _number(beta, "guide_ratio")
        if not 0 <= beta <= 1000:
            raise InputError("guide_ratio", f"guide_ratio = {beta} is out of range; give 0 to 1000.")
    return SteerRequest(
        start=start, kind=kind, points=points, methods=chosen, guide_ratio=beta,
        mcmc_steps=_integer(body.get("mcmc_steps", DEFAULTS["ss_mcmc_steps"]), "mcmc_steps", 1, MAX_MCMC),
        batch_size=_integer(body.get("batch_size", 32), "batch_size", 1, MAX_BATCH),
        seed=_integer(body.get("seed", 0), "seed", 0, 2**31 - 1), layout=layout)


def resolve_trials_path(path, dirs: Sequence[Path], suffix: str = ".jsonl") -> Path:
    """The trial file ``path`` names, refusing anything outside ``dirs``.

    A relative path is looked up in each folder in turn; symbolic links are resolved before the
    check, so a link out of a folder is refused too.

    Raises:
      InputError: status 403 outside the folders, 404 when missing, 400 for a bad name.
    """
    if not isinstance(path, str) or not path.strip():
        raise InputError("path", f"path must be a non-empty string, got {_type(path)}.")
    p = Path(path)
    if p.suffix != suffix:
        raise InputError("path", f"{path!r} is not a {suffix} trial file.")
    roots = [Path(d).resolve() for d in dirs]
    candidates = [p] if p.is_absolute() else [r / p for r in roots]
    inside = []
    for c in candidates:
        r = c.resolve()
        if any(r.is_relative_to(root) for root in roots):
            inside.append(r)
    if not inside:
        raise InputError("path", f"refused: {path!r} is outside the trial folders {[str(r) for r in roots]}.", 403)
    for r in inside:
        if r.is_file():
            return r
    raise InputError("path", f"no trial file {path!r} in {[str(r) for r in roots]}.", 404)


async def _json_body(request: Request):
    raw = await request.body()
    if len(raw) > MAX_BODY_BYTES:
        raise InputError("body", f"the request body is {len(raw)} bytes; the limit is {MAX_BODY_BYTES}.", 413)
    try:
        return json.loads(raw)
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise InputError("body", f"the request body is not JSON ({e}).") from None


def _trial_list(value, scene: View) -> list:
    if not isinstance(value, list) or not value:
        raise InputError("trials", f"trials must be a non-empty list of {{start, sketch}}, got {_type(value)}.")
    if len(value) > MAX_TRIALS:
        raise InputError("trials", f"{len(value)} trials; the limit is {MAX_TRIALS}.")
    out = []
    for i, t in enumerate(value):
        if not isinstance(t, dict):
            raise InputError(f"trials[{i}]", f"trials[{i}] must be an object {{start, sketch}}, got {_type(t)}.")
        layout = t.get("layout")
        here = scene.at_layout(layout)
        start = _vector(t.get("start"), f"trials[{i}].start", here.start_dim)
        here.check_start(start)
        sketch = _points(t.get("sketch"), f"trials[{i}].sketch", here.point_dim)
        if len(sketch) < 2:
            raise InputError(f"trials[{i}].sketch", f"trials[{i}].sketch has {len(sketch)} point(s); {_HINT['sketch']}")
        here.check_points(sketch, f"trials[{i}].sketch")
        out.append((start, sketch) if layout is None else (start, sketch, layout))
    return out


def create_app(scene: View, trials_dirs: Sequence[Path], precompile: Sequence[str] = (),
               batch_size: int = 32, log: Optional[Callable[[str], None]] = None) -> FastAPI:
    """The app for one scene.

    Args:
      scene: the scene's view, holding the policy.
      trials_dirs: folders trial files may be read from; new files go to the first (created).
      precompile: methods compiled at startup, on the worker, before any request (``"all"``
        for every method); the rest compile on first use.
      batch_size: B of the precompiled programs.
      log: progress messages (default ``print``).

    Example:
      >>> app = create_app(load_view("maze2d"), [Path("trials")])  # doctest: +SKIP
    """
    dirs = [Path(d) for d in trials_dirs]
    if not dirs:
        raise ValueError("give at least one trials folder.")
    dirs[0].mkdir(parents=True, exist_ok=True)
    steerer = Steerer(scene, log=log)
    worker = LatestWins()
    warm = tuple(steerer.methods) if "all" in precompile else tuple(precompile)
    for m in warm:
        if m not in steerer.methods:
            raise ValueError(f"cannot precompile {m!r}; the policy supports {list(steerer.methods)}.")

    @contextlib.asynccontextmanager
    async def lifespan(_app):
        for m in warm:
            worker.submit(f"warm:{m}", lambda m=m: steerer.warm(m, batch_size))
        yield
        worker.close(wait=False)

    app = FastAPI(title="itps_jax steering", lifespan=lifespan)
    app.state.steerer, app.state.worker, app.state.trials_dirs = steerer, worker, dirs

    @app.exception_handler(InputError)
    async def _input_error(_request, e: InputError):
        return JSONResponse({"error": str(e), "field": e.field}, status_code=e.status)

    @app.exception_handler(StarletteHTTPException)
    async def _http_error(_request, e):
        return JSONResponse({"error": str(e.detail), "field": None}, status_code=e.status_code)

    @app.exception_handler(Exception)
    async def _internal(_request, e: Exception):
        return JSONResponse({"error": f"internal error ({type(e).__name__}: {e})", "field": None}, status_code=500)

    async def on_worker(lane: str, fn):
        future = worker.submit(lane, fn)
        try:
            return {"generation": future.generation, **(await asyncio.wrap_future(future))}
        except Superseded as e:
            return JSONResponse({"error": str(e), "superseded": True, "generation": e.generation, "by": e.by,
                                 "field": None}, status_code=409)
        except (ValueError, TypeError) as e:
            # The library's own checks (a shape, a method that needs a diffusion policy).
            if isinstance(e, InputError):
                raise
            raise InputError("request", str(e)) from None

    @app.get("/", include_in_schema=False)
    async def index():
        return FileResponse(STATIC / "index.html")

    app.mount("/static", StaticFiles(directory=STATIC), name="static")

    @app.get("/api/scene")
    async def scene_info(request: Request):
        raw, layout = request.query_params.get("layout"), None
        if raw is not None:
            try:
                layout = int(raw)
            except ValueError:
                raise InputError("layout", f"layout must be an integer, got {raw!r}.") from None
        return {**scene.at_layout(layout).describe(), "methods": list(steerer.methods), "defaults": {
            "batch_size": batch_size, "mcmc_steps": DEFAULTS["ss_mcmc_steps"], "guide_ratio": None,
            "guide_ratios": dict(scene.guide_ratio), "seed": 0},
            "limits": {"max_points": MAX_POINTS, "max_batch": MAX_BATCH, "max_mcmc": MAX_MCMC}}

    @app.get("/api/status")
    async def status():
        return {"generation": worker.generation, "running": worker.running, "waiting": worker.waiting(),
                "completed": worker.completed, "compiled": steerer.compiled()}

    @app.post("/api/steer")
    async def steer(request: Request):
        req = parse_steer(await _json_body(request), scene, steerer.methods)
        return await on_worker("steer", lambda: steerer.steer(req))

    @app.post("/api/play")
    async def play(request: Request):
        body = await _json_body(request)
        if not isinstance(body, dict):
            raise InputError("body", f"the request body must be a JSON object, got {_type(body)}.")
        layout = body.get("layout")
        here = scene.at_layout(layout)
        start = _vector(body.get("start"), "start", here.start_dim)
        here.check_start(start)
        plan = _points(body.get("plan"), "plan", int(scene.policy.config.action_dim))
        if not 1 <= len(plan) <= 4 * scene.describe()["horizon"]:
            raise InputError("plan", f"plan has {len(plan)} waypoints; give 1 to {4 * scene.describe()['horizon']}.")
        here.check_points(plan, "plan")
        return await on_worker("play", lambda: steerer.play(start, plan, layout))

    @app.get("/api/trials")
    async def list_trials():
        files = sorted({str(p.relative_to(d)) for d in dirs if d.is_dir() for p in d.glob(f"*{scene.trial_suffix}")})
        return {"dirs": [str(d.resolve()) for d in dirs], "files": files}

    @app.post("/api/trials/load")
    async def load_trials(request: Request):
        body = await _json_body(request)
        path = resolve_trials_path(body.get("path") if isinstance(body, dict) else None, dirs, scene.trial_suffix)
        try:
            trials = scene.load_trials(path)
        except ValueError as e:
            raise InputError("path", str(e)) from None
        return {"path": str(path), "trials": [{"start": np.asarray(t[0]).tolist(), "sketch": np.asarray(t[1]).tolist(),
                                               **({"layout": int(t[2])} if len(t) > 2 else {})} for t in trials]}

    @app.post("/api/trials/save")
    async def save_trials(request: Request):
        body = await _json_body(request)
        if not isinstance(body, dict):
            raise InputError("body", f"the request body must be a JSON object, got {_type(body)}.")
        name = body.get("name")
        if not isinstance(name, str) or not _TRIAL_NAME.match(name) or ".." in name:
            raise InputError("name", f"name must be a plain file name such as 'my_trials{scene.trial_suffix}' "
                             f"(letters, digits, '.', '_', '-'), got {name!r}.")
        if not name.endswith(scene.trial_suffix):
            name += scene.trial_suffix
        trials = _trial_list(body.get("trials"), scene)
        path = dirs[0] / name
        if path.exists() and body.get("overwrite") is not True:
            raise InputError("name", f"{name} exists in {dirs[0]}; pass overwrite to replace it.", 409)
        scene.save_trials(path, trials)
        return {"path": str(path.resolve()), "count": len(trials)}

    return app
