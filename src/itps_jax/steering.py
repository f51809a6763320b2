"""The front door: ``steer(policy, z, method=…)`` runs one of the paper's six methods.

``steer`` validates and reshapes its inputs on the host (a sketch of any length is resampled to
fixed shapes there, so a new sketch never recompiles), then calls one ``jax.jit``-compiled
program: the whole batch, every denoising step and SS's inner MCMC passes. :func:`build_steer`
returns that program's pure function for callers who ``vmap`` it over many trials.

Methods (paper §II-B): ``"rs"`` random sampling, ``"pr"`` post-hoc ranking, ``"op"`` output
perturbation, ``"bi"`` biased initialisation, ``"gd"`` guided diffusion, ``"ss"`` stochastic
sampling. RS, PR and OP work with both policy classes; BI, GD and SS need a diffusion policy.
"""

from __future__ import annotations

import functools
import math
from typing import Callable, Mapping, NamedTuple, Optional, Sequence, Union

import jax
import jax.numpy as jnp
import numpy as np

from itps_jax import objectives as obj
from itps_jax import schedules as sch
from itps_jax.policies.act import ACTPolicy
from itps_jax.policies.diffusion import DiffusionPolicy
from itps_jax.samplers import diffusion as dsamp

__all__ = [
    "Point", "Sketch", "Nudge", "SteerOutput", "METHODS", "DEFAULTS", "steer", "build_steer",
    "prepare_interaction", "Interaction",
]

METHODS = ("rs", "pr", "op", "bi", "gd", "ss")
DIFFUSION_ONLY = ("bi", "gd", "ss")
# The paper's Maze2D settings (§III-A): GD β = 20, SS β = 60 with M = 4, BI from t = 50 with
# noise std 0.5, 10 DDIM steps; OP takes the first 20 sketch points as the correction.
DEFAULTS = dict(gd_guide_ratio=20.0, ss_guide_ratio=60.0, ss_mcmc_steps=4, bi_start=50,
                bi_noise_std=0.5, num_inference_steps=10, op_steps=20)


class Point(NamedTuple):
    """A point to reach, ``(D,)`` in env units (ξ_point, Eq. 1)."""

    point: np.ndarray


class Sketch(NamedTuple):
    """A sketched path, ``(L, D)`` in env units, any L ≥ 1 (ξ_sketch, Eq. 2)."""

    points: np.ndarray


class Nudge(NamedTuple):
    """A physical correction: the next k states, ``(k, D)`` in env units (ξ_nudge, Eq. 3–4)."""

    points: np.ndarray


class SteerOutput(NamedTuple):
    """What :func:`steer` returns.

    Attributes:
      actions: ``(B, T, D)`` executed actions in env units (PR and OP sorted best first).
      cost: ``(B,)`` mean L2 (env units) of each returned trajectory to the interaction
        resampled to T (0 where no interaction was given).
      plan: ``(B, H, D)`` the full normalised sample (the diffusion horizon or ACT chunk).
    """

    actions: jax.Array
    cost: jax.Array
    plan: jax.Array


class Interaction(NamedTuple):
    """An interaction in fixed shapes (env units), as the compiled program takes it."""

    plan_target: jax.Array  # (H, D) target for the alignment gradient, on the plan's steps
    plan_mask: jax.Array  # (H,) which plan steps the objective covers
    action_target: jax.Array  # (T, D) target on the executed actions, for the returned cost
    action_mask: jax.Array  # (T,)
    correction: jax.Array  # (T, D) the correction OP applies (padded)
    correction_len: jax.Array  # () int, k


def _finite_array(x, what: str, ndim: int, dim: int) -> np.ndarray:
    try:
        a = np.asarray(x, dtype=np.float64)
    except (TypeError, ValueError):
        raise TypeError(f"{what} must be numeric, got {type(x).__name__}.") from None
    if a.ndim != ndim:
        shape = "(D,)" if ndim == 1 else "(L, D)"
        raise ValueError(f"{what} must have shape {shape} with D = {dim}, got shape {a.shape}.")
    if a.size == 0:
        raise ValueError(f"{what} is empty; give at least one point.")
    if a.shape[-1] != dim:
        raise ValueError(f"{what} has {a.shape[-1]}-D points but the policy acts in {dim}-D.")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{what} contains NaN or inf; remove or fix those points.")
    return a.astype(np.float32)


def prepare_interaction(policy, z, op_steps: int = DEFAULTS["op_steps"]) -> Interaction:
    """Turns ``Point``/``Sketch``/``Nudge``/None into the fixed-shape :class:`Interaction`."""
    c = policy.config
    dim, horizon, t_len = c.action_dim, policy.horizon, c.n_action_steps
    offset = c.n_obs_steps - 1 if isinstance(policy, DiffusionPolicy) else 0
    zeros = lambda n: np.zeros((n, dim), np.float32)
    plan_t, plan_m, act_t, act_m = zeros(horizon), np.zeros(horizon, bool), zeros(t_len), np.zeros(t_len, bool)
    corr, k = zeros(t_len), 0
    if z is None:
        pass
    elif isinstance(z, Point):
        p = _finite_array(z.point, "Point", 1, dim)
        plan_t[:], act_t[:], plan_m[:], act_m[:] = p, p, True, True
    elif isinstance(z, Sketch):
        s = _finite_array(z.points, "Sketch", 2, dim)
        plan_t, act_t = obj.resample_sketch(s, horizon), obj.resample_sketch(s, t_len)
        plan_m[:], act_m[:] = True, True
        k = min(op_steps, s.shape[0], t_len)
        corr[:k] = s[:k]
    elif isinstance(z, Nudge):
        n = _finite_array(z.points, "Nudge", 2, dim)
        if n.shape[0] > t_len:
            raise ValueError(
                f"Nudge has {n.shape[0]} states but the policy executes {t_len} steps; "
                f"pass at most {t_len} (the correction's first states)."
            )
        k = n.shape[0]
        corr[:k] = n[:k]
        act_t[:k], act_m[:k] = n[:k], True
        kk = min(k, horizon - offset)
        plan_t[offset:offset + kk], plan_m[offset:offset + kk] = n[:kk], True
    else:
        raise TypeError(
            f"z must be itps_jax.Point, Sketch, Nudge or None, got {type(z).__name__}; "
            "wrap raw arrays, e.g. Sketch(np.asarray(points))."
        )
    return Interaction(*(jnp.asarray(a) for a in (plan_t, plan_m, act_t, act_m, corr)), jnp.asarray(k, jnp.int32))


def _default_obs_fn(policy, states):
    """In the maze the state is the observation; as the published OP, the robot is reset to the
    correction's last state and held there, so every observation step sees that state."""
    held = jnp.broadcast_to(states[-1], states.shape)
    return {k: held for k in policy.config.input_keys}


def _masked_cost(traj, target, mask):
    """Mean over masked steps of ‖traj_t − target_t‖₂, ``(B,)``."""
    w = mask.astype(traj.dtype)
    return jnp.sum(obj.safe_norm(traj - target) * w, -1) / jnp.maximum(jnp.sum(w), 1.0)


def build_steer(
    policy,
    method: str = "ss",
    *,
    batch_size: int = 32,
    mcmc_steps: Optional[int] = None,
    num_inference_steps: Optional[int] = None,
    bi_start: int = DEFAULTS["bi_start"],
    bi_noise_std: float = DEFAULTS["bi_noise_std"],
    obs_fn: Optional[Callable] = None,
    unroll: bool = False,
) -> Callable:
    """The pure, un-jitted steering program for fixed static settings.

    Returns ``run(policy, interaction, obs, key, guide_ratio, noise) -> SteerOutput`` where
    ``obs`` holds ``(B, n_obs_steps, dim)`` arrays in env units, ``guide_ratio`` is ``(S,)``
    (one β per visited denoising step) and ``noise`` is None or the replay dict of
    :func:`steer`. Every argument is traced, so it can be ``jax.jit``-ed once and ``jax.vmap``-ed
    over trials (interactions, observations, keys).

    Example:
      >>> run = build_steer(policy, "ss")  # doctest: +SKIP
      >>> out = jax.jit(jax.vmap(run, in_axes=(None, 0, 0, 0, None, None)))(...)  # doctest: +SKIP
    """
    method = _check_method(policy, method)
    m, n_steps, timesteps = _static_steps(policy, method, mcmc_steps, num_inference_steps, bi_start)
    c = policy.config
    b = _check_batch(batch_size)
    obs_fn = obs_fn or functools.partial(_default_obs_fn, policy)

    def sample_plans(pol, inter, obs_norm, key, guide_ratio, noise):
        """(B, H, D) normalised plans for the given observations."""
        h, d = pol.horizon, c.action_dim
        if isinstance(pol, ACTPolicy):
            if noise is not None:
                latent = noise["init"]
            elif c.latent_sampling == "zeros":
                latent = jnp.zeros((b, c.latent_dim))
            else:
                latent = jax.random.normal(key, (b, c.latent_dim))
            return pol.predict(obs_norm, latent)
        k_init, k_mcmc, k_step = jax.random.split(key, 3)
        s = len(timesteps)
        init = noise["init"] if noise is not None else jax.random.normal(k_init, (b, h, d))
        if noise is not None and m > 1:
            mcmc = noise["mcmc"]
        else:
            mcmc = jax.random.normal(k_mcmc, (s, m - 1, b, h, d))
        step_noise = jax.random.normal(k_step, (s, b, h, d)) if c.noise_scheduler_type == "DDPM" else None
        use_grad = method in ("gd", "ss")
        target = pol.normalize_action(inter.plan_target)
        objective = (lambda x: _masked_cost(x, target, inter.plan_mask)) if use_grad else None
        if method == "bi":
            init = dsamp.biased_init(target, init, bi_noise_std)
        plan, _ = dsamp.sample(
            pol.denoiser(pol.global_cond(obs_norm)), objective, pol.schedule, init,
            jnp.asarray(timesteps), guide_ratio, mcmc, c.num_train_timesteps // n_steps,
            scheduler="ddpm" if c.noise_scheduler_type == "DDPM" else "ddim", step_noise=step_noise,
            unroll=unroll,
        )
        return plan

    def run(pol, inter: Interaction, obs, key, guide_ratio, noise=None):
        obs = {k: jnp.broadcast_to(jnp.asarray(obs[k], jnp.float32), (b,) + jnp.shape(obs[k])[-2:])
               for k in c.input_keys}
        guide_ratio = jnp.broadcast_to(jnp.asarray(guide_ratio, jnp.float32), (len(timesteps),))
        if method == "op":
            # The correction's last n_obs_steps states are the new observation (Eq. 4): the
            # policy is sampled again from where the user left the robot.
            k = jnp.maximum(inter.correction_len, 1)
            idx = jnp.clip(k - c.n_obs_steps + jnp.arange(c.n_obs_steps), 0, None)
            new_obs = obs_fn(inter.correction[idx])
            obs = {kk: jnp.broadcast_to(jnp.asarray(new_obs[kk], jnp.float32), obs[kk].shape) for kk in c.input_keys}
        plan = sample_plans(pol, inter, pol.normalize_obs(obs), key, guide_ratio, noise)
        actions = pol.unnormalize_action(pol.action_slice(plan))
        if method == "op":
            t = jnp.arange(actions.shape[1])
            src = jnp.clip(t - inter.correction_len, 0, actions.shape[1] - 1)
            spliced = actions[:, src]
            actions = jnp.where((t < inter.correction_len)[None, :, None], inter.correction[None], spliced)
        cost = _masked_cost(actions, inter.action_target, inter.action_mask)
        if method in ("pr", "op"):
            order = jnp.argsort(cost)
            actions, cost, plan = actions[order], cost[order], plan[order]
        return SteerOutput(actions=actions, cost=cost, plan=plan)

    run.timesteps = timesteps
    run.method = method
    run.mcmc_steps = m
    return run


def _check_method(policy, method) -> str:
    if not isinstance(policy, (DiffusionPolicy, ACTPolicy)):
        raise TypeError(f"policy must be a DiffusionPolicy or ACTPolicy (see load_pretrained), got {type(policy).__name__}.")
    if not isinstance(method, str) or method.lower() not in METHODS:
        raise ValueError(f"Unknown method {method!r}; expected one of {METHODS}.")
    method = method.lower()
    if isinstance(policy, ACTPolicy) and method in DIFFUSION_ONLY:
        raise ValueError(f"Method {method!r} needs a diffusion policy; ACT supports 'rs', 'pr' and 'op'.")
    return method


def _check_batch(batch_size) -> int:
    if isinstance(batch_size, bool) or not isinstance(batch_size, (int, np.integer)) or batch_size < 1:
        raise ValueError(f"batch_size must be an integer >= 1, got {batch_size!r}.")
    return int(batch_size)


def _static_steps(policy, method, mcmc_steps, num_inference_steps, bi_start):
    """(M, N, visited timesteps) as host values: they fix the program's shapes."""
    if mcmc_steps is None:
        mcmc_steps = DEFAULTS["ss_mcmc_steps"] if method == "ss" else 1
    if isinstance(mcmc_steps, bool) or not isinstance(mcmc_steps, (int, np.integer)) or mcmc_steps < 1:
        raise ValueError(f"mcmc_steps must be an integer >= 1, got {mcmc_steps!r}.")
    if mcmc_steps > 1 and method != "ss":
        raise ValueError(f"mcmc_steps={mcmc_steps} applies to method 'ss' only (got method {method!r}).")
    if isinstance(policy, ACTPolicy):
        return 1, 1, np.zeros(1, np.int32)
    c = policy.config
    n = num_inference_steps
    if n is None:
        n = c.num_inference_steps or (
            DEFAULTS["num_inference_steps"] if c.noise_scheduler_type == "DDIM" else c.num_train_timesteps)
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or not 1 <= n <= c.num_train_timesteps:
        raise ValueError(f"num_inference_steps must be an integer in [1, {c.num_train_timesteps}], got {n!r}.")
    ts = sch.inference_timesteps(c.num_train_timesteps, int(n))
    if method == "bi":
        ts = ts[ts <= bi_start]
        if ts.size == 0:
            raise ValueError(f"bi_start={bi_start} leaves no denoising step (timesteps {sch.inference_timesteps(c.num_train_timesteps, int(n)).tolist()}).")
    return int(mcmc_steps), int(n), ts


def _check_obs(policy, obs, batch_size) -> dict:
    c = policy.config
    if not isinstance(obs, Mapping):
        raise TypeError(f"obs must be a dict keyed like the checkpoint's inputs {list(c.input_keys)}, got {type(obs).__name__}.")
    missing = [k for k in c.input_keys if k not in obs]
    if missing:
        raise ValueError(f"obs lacks {missing}; the policy takes {list(c.input_keys)}.")
    out = {}
    for k in c.input_keys:
        a = np.asarray(obs[k], np.float32)
        dim = int(c.input_shapes[k][0])
        want = f"({c.n_obs_steps}, {dim}) or (B, {c.n_obs_steps}, {dim})"
        if a.ndim not in (2, 3) or a.shape[-2:] != (c.n_obs_steps, dim):
            raise ValueError(f"obs[{k!r}] has shape {a.shape}; expected {want}.")
        if a.ndim == 3 and a.shape[0] != batch_size:
            raise ValueError(f"obs[{k!r}] has batch {a.shape[0]} but batch_size is {batch_size}.")
        if not np.all(np.isfinite(a)):
            raise ValueError(f"obs[{k!r}] contains NaN or inf.")
        out[k] = a
    return out


def _guide_schedule(method, guide_ratio, n_visit) -> np.ndarray:
    if guide_ratio is None:
        guide_ratio = {"gd": DEFAULTS["gd_guide_ratio"], "ss": DEFAULTS["ss_guide_ratio"]}.get(method, 0.0)
    g = np.asarray(guide_ratio, np.float32)
    if g.ndim == 0:
        g = np.full(n_visit, g, np.float32)
    if g.shape != (n_visit,):
        raise ValueError(f"guide_ratio must be a scalar or one value per visited denoising step ({n_visit}), got shape {g.shape}.")
    if not np.all(np.isfinite(g)):
        raise ValueError("guide_ratio contains NaN or inf.")
    return g


def _check_noise(policy, noise, b, m, n_visit):
    if noise is None:
        return None
    if not isinstance(noise, Mapping) or "init" not in noise:
        raise ValueError("noise must be a dict with 'init' (and 'mcmc' for method 'ss').")
    c = policy.config
    if isinstance(policy, ACTPolicy):
        shapes = {"init": (b, c.latent_dim)}
    else:
        shapes = {"init": (b, policy.horizon, c.action_dim)}
        if m > 1:
            shapes["mcmc"] = (n_visit, m - 1, b, policy.horizon, c.action_dim)
    out = {}
    for k, shape in shapes.items():
        if k not in noise:
            raise ValueError(f"noise lacks {k!r} of shape {shape}.")
        a = np.asarray(noise[k], np.float32)
        if a.shape != shape:
            raise ValueError(f"noise[{k!r}] has shape {a.shape}, expected {shape}.")
        if not np.all(np.isfinite(a)):
            raise ValueError(f"noise[{k!r}] contains NaN or inf.")
        out[k] = jnp.asarray(a)
    return out


@functools.lru_cache(maxsize=64)
def _compiled(method, b, m, n, bi_start, bi_noise_std, obs_fn):
    """One jitted program per static setting; jit itself retraces per policy structure."""

    def call(policy, inter, obs, key, guide_ratio, noise):
        run = build_steer(policy, method, batch_size=b, mcmc_steps=m, num_inference_steps=n,
                          bi_start=bi_start, bi_noise_std=bi_noise_std, obs_fn=obs_fn)
        return run(policy, inter, obs, key, guide_ratio, noise)

    return jax.jit(call)


def steer(
    policy,
    z=None,
    method: str = "ss",
    *,
    obs: Mapping[str, np.ndarray],
    key: Optional[jax.Array] = None,
    batch_size: int = 32,
    guide_ratio: Union[float, Sequence[float], None] = None,
    mcmc_steps: Optional[int] = None,
    num_inference_steps: Optional[int] = None,
    noise: Optional[Mapping[str, np.ndarray]] = None,
    bi_start: int = DEFAULTS["bi_start"],
    bi_noise_std: float = DEFAULTS["bi_noise_std"],
    op_steps: int = DEFAULTS["op_steps"],
    obs_fn: Optional[Callable] = None,
) -> SteerOutput:
    """Samples a batch of trajectories from a frozen policy, steered toward the interaction z.

    Args:
      policy: a :class:`DiffusionPolicy` or :class:`ACTPolicy` (``load_pretrained``).
      z: ``Point``, ``Sketch``, ``Nudge`` (env units) or None (RS needs none).
      method: one of ``"rs" "pr" "op" "bi" "gd" "ss"``.
      obs: ``{key: (n_obs_steps, dim)}`` shared by the batch or ``(B, n_obs_steps, dim)``, env units.
      key: a ``jax.random`` key (required unless ``noise`` replays every draw).
      batch_size: B, the number of trajectories.
      guide_ratio: β, a scalar or one value per visited denoising step (so β_{i≤I} = 0 is one
        argument). Defaults: GD 20, SS 60; unused by RS, PR, OP and BI.
      mcmc_steps: M, passes per denoising step for SS (default 4).
      num_inference_steps: N, DDIM steps (default: the config's, else 10).
      noise: replay draws ``{"init": (B, H, D), "mcmc": (S, M − 1, B, H, D)}`` (ACT: ``"init"``
        is the latent ``(B, latent_dim)``); replaces draws from ``key``.
      bi_start: BI starts at the first inference timestep ≤ this (50).
      bi_noise_std: BI's initial noise scale (0.5).
      op_steps: for OP with a Sketch, how many leading sketch points form the correction.
      obs_fn: OP only, maps the correction's last ``(n_obs_steps, D)`` states to an obs dict;
        by default every input key sees the last state, held (the maze's state is its
        observation). It is part of the compile cache key: pass the same function object
        each call, not a fresh lambda, or every call recompiles.

    Returns:
      :class:`SteerOutput` with ``actions (B, T, D)``, ``cost (B,)`` and ``plan``.

    Example:
      >>> policy = load_pretrained("maze2d_dp")  # doctest: +SKIP
      >>> out = steer(policy, Sketch(path), "ss", obs={"observation.state": s, "observation.environment_state": s},
      ...             key=jax.random.key(0))  # doctest: +SKIP
    """
    method = _check_method(policy, method)
    b = _check_batch(batch_size)
    m, n, timesteps = _static_steps(policy, method, mcmc_steps, num_inference_steps, bi_start)
    if z is None and method != "rs":
        raise ValueError(f"Method {method!r} steers toward an interaction; pass z=Point(...), Sketch(...) or Nudge(...).")
    if method == "bi" and isinstance(z, Nudge):
        raise ValueError("BI starts from a noised Point or Sketch; a Nudge is applied with method 'op'.")
    if isinstance(op_steps, bool) or not isinstance(op_steps, (int, np.integer)) or op_steps < 1:
        raise ValueError(f"op_steps must be an integer >= 1, got {op_steps!r}.")
    if not (isinstance(bi_noise_std, (int, float)) and math.isfinite(bi_noise_std) and bi_noise_std >= 0):
        raise ValueError(f"bi_noise_std must be a finite number >= 0, got {bi_noise_std!r}.")
    inter = prepare_interaction(policy, z, op_steps)
    obs_arr = _check_obs(policy, obs, b)
    g = _guide_schedule(method, guide_ratio, len(timesteps))
    noise_arr = _check_noise(policy, noise, b, m, len(timesteps))
    if key is None:
        if noise_arr is None:
            raise ValueError("Pass key=jax.random.key(seed) (or replay every draw with noise=...).")
        key = jax.random.key(0)
    fn = _compiled(method, b, m, n, int(bi_start), float(bi_noise_std), obs_fn)
    return fn(policy, inter, obs_arr, key, g, noise_arr)
