"""The FastAPI app: JSON endpoints over a scene, and the static canvas page.

Every request is validated here before anything reaches JAX, and every refusal is a JSON body
``{"error": message, "field": name}`` that the page shows in its status line. The event loop never
calls into the scene's view (whose checks may run compiled collision checks): steering and play
run on the :class:`~itps_jax.app.worker.LatestWins` thread, validation and trial files on a small
thread pool, one view call at a time; the event loop only awaits their futures.

What is refused before any endpoint runs (see :func:`create_app`): a ``Host`` header that does
not name the address the app serves (421: DNS rebinding), an ``Origin`` header of another origin
(403: a page of another site), a POST that is not ``Content-Type: application/json`` (415: a
form or ``text/plain`` post needs no CORS preflight), and a body over :data:`MAX_BODY_BYTES`
(413, by its ``Content-Length`` before it is read, or as soon as a streamed body passes it).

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
import concurrent.futures
import contextlib
import ipaddress
import json
import math
import re
import socket
import threading
import time
from pathlib import Path
from typing import Callable, Optional, Sequence

import numpy as np
from fastapi import FastAPI, Request
from fastapi.responses import FileResponse, JSONResponse
from fastapi.staticfiles import StaticFiles
from starlette.datastructures import Headers
from starlette.exceptions import HTTPException as StarletteHTTPException

from itps_jax.app.engine import SteerRequest, Steerer
from itps_jax.app.view import KINDS, InputError, View
from itps_jax.app.worker import LatestWins, Superseded
from itps_jax.checkpoints import atomic_write_bytes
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
# Deepest nesting a request body may have (a save's body, trials, trial, sketch, point: 5).
_MAX_DEPTH = 16
_LOOPBACK_NAMES = frozenset({"localhost", "127.0.0.1", "::1"})
# A Host header or an Origin's authority: a name or an address, and a port.
_AUTHORITY = re.compile(r"^(?:\[([0-9A-Fa-f:.]+)\]|([A-Za-z0-9.-]+))(?::([0-9]{1,5}))?$")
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


def _placed_start(body, scene: View) -> tuple:
    """``(layout, the scene at it, start)`` of a request body (``/api/steer``, ``/api/play``,
    ``/api/live``): a JSON object naming a layout the scene has, optionally the ``state`` its
    objects are in (a live run's, :meth:`View.at_state`), and a start the scene allows; raises
    :class:`InputError`."""
    if not isinstance(body, dict):
        raise InputError("body", f"the request body must be a JSON object, got {_type(body)}.")
    layout = body.get("layout")
    here = scene.at_layout(layout).at_state(body.get("state"))
    start = _vector(body.get("start"), "start", here.start_dim)
    here.check_start(start)
    return layout, here, start


def parse_drawing(body, scene: View, kinds: Sequence[str] = KINDS) -> tuple:
    """``(layout, the scene at it, start, kind, drawn, lifted)`` of a request body that draws
    (``/api/steer``, ``/api/live``, ``/api/lift``): a placed start (:func:`_placed_start`), a
    ``kind`` of ``kinds`` and its points as drawn, checked and lifted by the scene; raises
    :class:`InputError`."""
    layout, scene, start = _placed_start(body, scene)
    kind = body.get("kind", "sketch")
    if kind not in kinds:
        raise InputError("kind", f"kind must be one of {list(kinds)}, got {kind!r}.")
    points = _points(body.get("points", []), "points", scene.point_dim)
    lo, hi = _MIN_POINTS[kind]
    if not lo <= len(points) <= hi:
        raise InputError("points", f"got {len(points)} point(s): {_HINT[kind]}")
    scene.check_points(points, kind)
    return layout, scene, start, kind, points, scene.lift(kind, points, start)


def parse_steer(body, scene: View, methods: Sequence[str]) -> SteerRequest:
    """Validates a ``/api/steer`` body into a :class:`SteerRequest`; raises :class:`InputError`."""
    layout, scene, start, kind, drawn, points = parse_drawing(body, scene)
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
        seed=_integer(body.get("seed", 0), "seed", 0, 2**31 - 1), layout=layout, state=body.get("state"),
        drawn=drawn)


def resolve_trials_path(path, dirs: Sequence[Path], suffix: str = ".jsonl") -> Path:
    """The trial file ``path`` names, refusing anything outside ``dirs``.

    A relative path is looked up in each folder in turn; symbolic links are resolved before the
    check, so a link out of a folder is refused too.

    Raises:
      InputError: status 403 outside the folders, 404 when missing, 400 for a bad name.
    """
    if not isinstance(path, str) or not path.strip():
        raise InputError("path", f"path must be a non-empty string, got {_type(path)}.")
    if "\x00" in path:
        raise InputError("path", f"path {path[:100]!r} holds a NUL byte; no file name does.")
    p = Path(path)
    if p.suffix != suffix:
        raise InputError("path", f"{path[:100]!r} is not a {suffix} trial file.")
    roots = [Path(d).resolve() for d in dirs]
    candidates = [p] if p.is_absolute() else [r / p for r in roots]
    inside = []
    try:
        for c in candidates:
            r = c.resolve()
            if any(r.is_relative_to(root) for root in roots):
                inside.append(r)
        if not inside:
            raise InputError("path", f"refused: {path!r} is outside the trial folders {[str(r) for r in roots]}.", 403)
        for r in inside:
            if r.is_file():
                return r
    except OSError as e:  # a name too long for the file system, a loop of links
        raise InputError("path", f"cannot look up {path[:100]!r}: {e.strerror or e}.") from None
    raise InputError("path", f"no trial file {path!r} in {[str(r) for r in roots]}.", 404)


class _NotFinite(ValueError):
    """A number in a trial file that no float holds (strict JSON has none)."""


def _refuse_constant(name: str):
    raise _NotFinite(f"{name} is not a number")


def _finite_float(s: str) -> float:
    v = float(s)
    if not math.isfinite(v):
        raise _NotFinite(f"{s[:20]}{'...' if len(s) > 20 else ''} is too large for a float")
    return v


def _finite_int(s: str) -> int:
    v = int(s)
    try:
        float(v)
    except OverflowError:
        raise _NotFinite(f"{s[:20]}... is too large for a float") from None
    return v


def _check_trial_file(path: Path) -> None:
    """Refuses, naming the line, a JSON-lines trial file with a number no float holds (NaN,
    Infinity, 1e999) or nesting that overflows the parser: a scene's reader would pass NaN on,
    or fail with a 500. A line that is not JSON at all is left for the scene's reader to name."""
    if path.suffix != ".jsonl":
        return
    for n, line in enumerate(path.read_text(errors="replace").splitlines(), 1):
        if not line.strip():
            continue
        try:
            json.loads(line, parse_constant=_refuse_constant, parse_float=_finite_float, parse_int=_finite_int)
        except RecursionError:
            raise InputError("path", f"{path.name}: line {n} is nested too deeply to be a trial.") from None
        except _NotFinite as e:
            raise InputError("path", f"{path.name}: line {n}: {e}; a trial holds finite numbers.") from None
        except ValueError:
            pass


def _finite_trials(trials: Sequence[tuple], path: Path) -> None:
    """Refuses trials that a scene's reader returned with a non-finite start or sketch."""
    for i, t in enumerate(trials):
        for what, a in (("start", t[0]), ("sketch", t[1])):
            a = np.asarray(a, np.float64)
            if not np.isfinite(a).all():
                raise InputError("path", f"{path.name}: trial {i}'s {what} holds {a[~np.isfinite(a)].flat[0]}; "
                                 "a trial holds finite numbers.")


def _depth(value) -> int:
    """How deeply ``value`` nests lists and objects, counted without recursion."""
    deepest, stack = 0, [(value, 1)]
    while stack:
        v, d = stack.pop()
        if isinstance(v, (list, dict)):
            deepest = max(deepest, d)
            if d > _MAX_DEPTH:
                break
            stack.extend((x, d + 1) for x in (v.values() if isinstance(v, dict) else v))
    return deepest


async def _json_body(request: Request):
    """The request's JSON, read as a stream and refused (413) once past :data:`MAX_BODY_BYTES`."""
    declared = request.headers.get("content-length")
    if declared is not None:
        if not (declared.isascii() and declared.isdigit()):
            raise InputError("body", f"Content-Length {declared[:40]!r} is not a byte count.")
        if int(declared) > MAX_BODY_BYTES:
            raise InputError("body", f"the request body is {declared} bytes; the limit is {MAX_BODY_BYTES}.", 413)
    chunks, size = [], 0
    async for chunk in request.stream():
        size += len(chunk)
        if size > MAX_BODY_BYTES:
            raise InputError("body", f"the request body is over the limit of {MAX_BODY_BYTES} bytes.", 413)
        chunks.append(chunk)
    too_deep = InputError("body", f"the request body nests lists or objects more than {_MAX_DEPTH} deep.")
    try:
        body = json.loads(b"".join(chunks))
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise InputError("body", f"the request body is not JSON ({e}).") from None
    except RecursionError:
        raise too_deep from None
    if _depth(body) > _MAX_DEPTH:
        raise too_deep
    return body


def _trial_list(value, scene: View, lock: threading.Lock, methods: Sequence[str] = ()) -> tuple[list, list]:
    """The trials of a save request as the scene's ``(start, sketch[, layout])`` and their ``steer``
    records (None where a trial has none)."""
    if not isinstance(value, list) or not value:
        raise InputError("trials", f"trials must be a non-empty list of {{start, sketch}}, got {_type(value)}.")
    if len(value) > MAX_TRIALS:
        raise InputError("trials", f"{len(value)} trials; the limit is {MAX_TRIALS}.")
    out, records = [], []
    for i, t in enumerate(value):
        if not isinstance(t, dict):
            raise InputError(f"trials[{i}]", f"trials[{i}] must be an object {{start, sketch}}, got {_type(t)}.")
        layout = t.get("layout")
        # One trial at a time, so that a steer waiting for the view runs between a long save's trials.
        with lock:
            here = scene.at_layout(layout)
            start = _vector(t.get("start"), f"trials[{i}].start", here.start_dim)
            here.check_start(start)
            sketch = _points(t.get("sketch"), f"trials[{i}].sketch", here.point_dim)
            if len(sketch) < 2:
                raise InputError(f"trials[{i}].sketch",
                                 f"trials[{i}].sketch has {len(sketch)} point(s); {_HINT['sketch']}")
            here.check_points(sketch, f"trials[{i}].sketch")
        out.append((start, sketch) if layout is None else (start, sketch, layout))
        records.append(steer_record(t.get("steer"), f"trials[{i}].steer", methods))
    return out, records


#: What a recorded trial's ``steer`` record holds: the settings it was steered with, and its result.
_STEER_FIELDS = ("method", "guide_ratio", "mcmc_steps", "batch_size", "seed", "result")
_RESULT_FIELDS = ("mean_cost", "min_cost", "collision_rate")


def steer_record(value, field: str, methods: Sequence[str]) -> Optional[dict]:
    """A trial's ``steer`` record (None stays None), validated: ``{method, guide_ratio (None: the
    scene's), mcmc_steps, batch_size, seed, result: {mean_cost, min_cost, collision_rate}}``, what a
    replay needs to steer the trial again as it was and what it gave then. Raises :class:`InputError`."""
    if value is None:
        return None
    if not isinstance(value, dict) or set(value) - set(_STEER_FIELDS) or "method" not in value:
        raise InputError(field, f"{field} must be an object with method and any of {list(_STEER_FIELDS[1:])}, "
                         f"got {_type(value)} {sorted(value) if isinstance(value, dict) else ''}.")
    method = value["method"]
    if method not in methods:
        raise InputError(f"{field}.method", f"{field}.method must be one of {list(methods)}, got {method!r}.")
    out = {"method": method}
    beta = value.get("guide_ratio")
    out["guide_ratio"] = None if beta is None else _number(beta, f"{field}.guide_ratio")
    if out["guide_ratio"] is not None and not 0 <= out["guide_ratio"] <= 1000:
        raise InputError(f"{field}.guide_ratio", f"{field}.guide_ratio = {beta} is out of range; give 0 to 1000.")
    out["mcmc_steps"] = _integer(value.get("mcmc_steps", DEFAULTS["ss_mcmc_steps"]), f"{field}.mcmc_steps", 1, MAX_MCMC)
    out["batch_size"] = _integer(value.get("batch_size", 32), f"{field}.batch_size", 1, MAX_BATCH)
    out["seed"] = _integer(value.get("seed", 0), f"{field}.seed", 0, 2**31 - 1)
    result = value.get("result")
    if result is not None:
        if not isinstance(result, dict) or set(result) - set(_RESULT_FIELDS):
            raise InputError(f"{field}.result", f"{field}.result must be an object with any of {list(_RESULT_FIELDS)}.")
        out["result"] = {k: _number(v, f"{field}.result.{k}") for k, v in result.items()}
    return out


def steer_sidecar(path: Path) -> Path:
    """Where the ``steer`` records of the trial file ``path`` are kept: ``<path>.steer.json``, beside it
    (the trial file itself stays in the scene's published format)."""
    return path.with_name(path.name + ".steer.json")


def _hostnames(host: str) -> tuple[frozenset, bool]:
    """The names a Host header may give for an app listening on ``host``, and whether any
    address literal may be given (listening on every interface, whose addresses are not known
    here; a literal cannot be rebound to another machine as a DNS name can)."""
    name = host.strip("[]").lower()
    try:
        ip = ipaddress.ip_address(name)
    except ValueError:
        ip = None
    if name == "localhost" or (ip is not None and ip.is_loopback):
        return _LOOPBACK_NAMES | {name}, False
    if ip is not None and ip.is_unspecified:
        return _LOOPBACK_NAMES | {socket.gethostname().lower()}, True
    return frozenset({name}), False


class _Guard:
    """ASGI middleware answering only requests meant for this app from its own page.

    Refuses a ``Host`` that names another address (421), an ``Origin`` other than the app's own
    (403) and a POST whose ``Content-Type`` is not ``application/json`` (415), before any route.
    """

    def __init__(self, app, host: str, port: int):
        self.app, self.port = app, int(port)
        self.names, self.any_ip = _hostnames(host)

    def _ours(self, authority: str) -> bool:
        m = _AUTHORITY.match(authority)
        if m is None:
            return False
        name, port = (m[1] or m[2]).lower(), int(m[3]) if m[3] else 80
        if port != self.port:
            return False
        if name in self.names:
            return True
        if not self.any_ip:
            return False
        try:
            ipaddress.ip_address(name)
        except ValueError:
            return False
        return True

    def refusal(self, method: str, headers: Headers) -> Optional[tuple]:
        host = headers.get("host", "")
        if not self._ours(host):
            return 421, "host", (f"refused: the Host header {host[:100]!r} does not name this app's address "
                                 f"(port {self.port}); open the address the app printed.")
        origin = headers.get("origin")
        if origin is not None and not (origin.startswith("http://") and self._ours(origin[len("http://"):])):
            return 403, "origin", (f"refused: a request from the origin {origin[:100]!r}; the app answers "
                                   "only its own page.")
        if method == "POST":
            media = headers.get("content-type", "").split(";")[0].strip().lower()
            if media != "application/json":
                return 415, "content-type", (f"refused: a POST body must be Content-Type application/json, got "
                                             f"{media[:100] or 'none'!r}.")
        return None

    async def __call__(self, scope, receive, send):
        if scope["type"] == "http":
            refused = self.refusal(scope["method"], Headers(scope=scope))
            if refused is not None:
                status, field, message = refused
                await JSONResponse({"error": message, "field": field}, status_code=status)(scope, receive, send)
                return
        await self.app(scope, receive, send)


def create_app(scene: View, trials_dirs: Sequence[Path], precompile: Sequence[str] = (),
               batch_size: int = 32, log: Optional[Callable[[str], None]] = None, *,
               host: str = "127.0.0.1", port: int = 8000) -> FastAPI:
    """The app for one scene.

    Args:
      scene: the scene's view, holding the policy.
      trials_dirs: folders trial files may be read from; new files go to the first (created).
      precompile: methods compiled at startup, on the worker, before any request (``"all"``
        for every method); the rest compile on first use.
      batch_size: B of the precompiled programs.
      log: progress messages (default ``print``).
      host, port: the address the server listens on. A request is answered only if its ``Host``
        header names it (for a loopback address: ``localhost``, ``127.0.0.1`` or ``[::1]``; for
        ``0.0.0.0`` or ``::``: any address literal, or this machine's name) with this port, and
        its ``Origin`` header, where it has one, is ``http://`` and such an address.

    Example:
      >>> app = create_app(load_view("maze2d"), [Path("trials")], port=8000)  # doctest: +SKIP
    """
    dirs = [Path(d) for d in trials_dirs]
    if not dirs:
        raise ValueError("give at least one trials folder.")
    dirs[0].mkdir(parents=True, exist_ok=True)
    steerer = Steerer(scene, log=log)
    worker = LatestWins()
    # The views cache compiled checks and their results without locks: one thread at a time
    # calls into the view, the worker's steering and the pool's checks alike. (Warming up only
    # compiles the policy's programs, so it runs without the lock and a check need not wait for it.)
    view_lock = threading.Lock()
    checks = concurrent.futures.ThreadPoolExecutor(max_workers=4, thread_name_prefix="itps-app-check")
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
        checks.shutdown(wait=False, cancel_futures=True)

    app = FastAPI(title="itps_jax steering", lifespan=lifespan, docs_url=None, redoc_url=None, openapi_url=None)
    app.add_middleware(_Guard, host=host, port=port)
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

    def locked(fn, *args):
        with view_lock:
            return fn(*args)

    async def off_loop(fn, *args):
        """``fn(*args)`` on the check pool: the event loop goes on answering meanwhile."""
        return await asyncio.wrap_future(checks.submit(fn, *args))

    async def on_worker(lane: str, fn, *args):
        future = worker.submit(lane, lambda: locked(fn, *args))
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
        c = steerer.compiling
        compiling = None if c is None else {**{k: c[k] for k in ("method", "batch_size", "mcmc_steps")},
                                            "seconds": round(time.time() - c["since"], 1)}
        return {"generation": worker.generation, "running": worker.running, "waiting": worker.waiting(),
                "completed": worker.completed, "compiled": steerer.compiled(), "compiling": compiling}

    @app.post("/api/steer")
    async def steer(request: Request):
        req = await off_loop(locked, parse_steer, await _json_body(request), scene, steerer.methods)
        return await on_worker("steer", steerer.steer, req)

    def parse_play(body) -> tuple:
        layout, here, start = _placed_start(body, scene)
        plan = _points(body.get("plan"), "plan", int(scene.policy.config.action_dim))
        if not 1 <= len(plan) <= 4 * scene.describe()["horizon"]:
            raise InputError("plan", f"plan has {len(plan)} waypoints; give 1 to {4 * scene.describe()['horizon']}.")
        here.check_points(plan, "plan")
        return start, plan, layout, body.get("state")

    def lift(body) -> dict:
        *_, kind, _, lifted = parse_drawing(body, scene, tuple(k for k in KINDS if k != "none"))
        return {"kind": kind, "points": np.round(lifted, 4).tolist()}

    @app.post("/api/lift")
    async def lift_drawing(request: Request):
        """The drawing as the scene lifts it (:meth:`View.lift`), without steering: the page shows
        a stroke in 3-D while it is drawn."""
        return await off_loop(locked, lift, await _json_body(request))

    def parse_live(body) -> tuple:
        req = parse_steer(body, scene, steerer.methods)
        horizon = int(scene.describe()["horizon"])
        return req, _integer(body.get("steps", horizon), "steps", 1, horizon)

    @app.post("/api/live")
    async def live(request: Request):
        """One step of a live run (:meth:`Steerer.live`): steer, execute the first ``steps`` actions."""
        req, steps = await off_loop(locked, parse_live, await _json_body(request))
        return await on_worker("steer", steerer.live, req, steps)

    @app.post("/api/play")
    async def play(request: Request):
        start, plan, layout, state = await off_loop(locked, parse_play, await _json_body(request))
        return await on_worker("play", steerer.play, start, plan, layout, state)

    @app.get("/api/trials")
    async def list_trials():
        files = sorted({str(p.relative_to(d)) for d in dirs if d.is_dir() for p in d.glob(f"*{scene.trial_suffix}")})
        return {"dirs": [str(d.resolve()) for d in dirs], "files": files}

    def load(body) -> dict:
        path = resolve_trials_path(body.get("path") if isinstance(body, dict) else None, dirs, scene.trial_suffix)
        _check_trial_file(path)
        try:
            trials = locked(scene.load_trials, path)
        except InputError:
            raise
        except ValueError as e:  # the reader's refusal, naming the file and line
            raise InputError("path", str(e)) from None
        except (OverflowError, TypeError, RecursionError) as e:  # the reader's crash on a malformed file
            raise InputError("path", f"{path}: not a trial file ({type(e).__name__}: {e}).") from None
        _finite_trials(trials, path)
        records = _load_records(path, len(trials))
        return {"path": str(path), "trials": [{"start": np.asarray(t[0]).tolist(), "sketch": np.asarray(t[1]).tolist(),
                                               **({"layout": int(t[2])} if len(t) > 2 else {}),
                                               **({"steer": r} if r is not None else {})}
                                              for t, r in zip(trials, records)]}

    def _load_records(path: Path, n: int) -> list:
        """The trial file's ``steer`` records (:func:`steer_sidecar`), validated; None each without them."""
        side = steer_sidecar(path)
        if not side.is_file():
            return [None] * n
        try:
            data = json.loads(side.read_text(errors="replace"), parse_constant=_refuse_constant,
                              parse_float=_finite_float, parse_int=_finite_int)
        except (ValueError, RecursionError) as e:
            raise InputError("path", f"{side}: not a steer record file ({e}).") from None
        records = data.get("trials") if isinstance(data, dict) else None
        if not isinstance(records, list) or len(records) != n:
            raise InputError("path", f"{side} holds {len(records) if isinstance(records, list) else 'no'} steer records "
                             f"for {n} trials; remove it or save the trials again.")
        return [steer_record(r, f"{side.name} trials[{i}]", steerer.methods) for i, r in enumerate(records)]

    @app.post("/api/trials/load")
    async def load_trials(request: Request):
        return await off_loop(load, await _json_body(request))

    def save(body) -> dict:
        if not isinstance(body, dict):
            raise InputError("body", f"the request body must be a JSON object, got {_type(body)}.")
        name = body.get("name")
        if not isinstance(name, str) or not _TRIAL_NAME.match(name) or ".." in name:
            raise InputError("name", f"name must be a plain file name such as 'my_trials{scene.trial_suffix}' "
                             f"(letters, digits, '.', '_', '-'), got {name!r}.")
        if not name.endswith(scene.trial_suffix):
            name += scene.trial_suffix
        trials, records = _trial_list(body.get("trials"), scene, view_lock, steerer.methods)
        path = dirs[0] / name
        if path.exists() and body.get("overwrite") is not True:
            raise InputError("name", f"{name} exists in {dirs[0]}; pass overwrite to replace it.", 409)
        locked(scene.save_trials, path, trials)
        side = steer_sidecar(path)
        if any(r is not None for r in records):
            atomic_write_bytes(side, (json.dumps({"trials": records}, indent=1) + "\n").encode())
        elif side.exists():
            side.unlink()                      # an older file's records belong to other trials
        return {"path": str(path.resolve()), "count": len(trials),
                "steer_records": sum(r is not None for r in records)}

    @app.post("/api/trials/save")
    async def save_trials(request: Request):
        return await off_loop(save, await _json_body(request))

    return app
