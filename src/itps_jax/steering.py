"""The front door: ``steer(policy, z, method=…)`` runs one of the paper's six methods.

``steer`` validates and reshapes its inputs on the host (a sketch of any length is resampled to
fixed shapes there, so a new sketch never recompiles), then calls one ``jax.jit``-compiled
program: the whole batch, every denoising step and SS's inner MCMC passes. :func:`build_steer`
returns that program's pure function for callers who ``vmap`` it over many trials.

Methods (paper §II-B): ``"rs"`` random sampling, ``"pr"`` post-hoc ranking, ``"op"`` output
perturbation, ``"bi"`` biased initialisation, ``"gd"`` guided diffusion, ``"ss"`` stochastic
sampling. RS, PR and OP work with both policy classes; BI, GD and SS need a diffusion policy.

Beyond the paper, :data:`METHOD_TABLE` holds ``"gd_clip"``: GD whose DDIM steps take the direction
term from the ε re-derived from the clipped x̂₀ (diffusers' ``use_clipped_model_output``), so
that the x̂₀ clip cannot cut the guidance out of x̂₀ while the unclipped β∇ξ still pushes the
direction term. It takes GD's β; under DDPM, and without ``clip_sample``, it is GD. :data:`METHODS`
stays the paper's six (what the scenes, benchmarks and app run); ``steer`` takes every row.
"""

from __future__ import annotations

import functools
import math
import warnings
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
    "Point", "Sketch", "Nudge", "SteerOutput", "SteerInfo", "Method", "METHOD_TABLE", "METHODS", "DEFAULTS",
    "DEFAULT_GUIDE_RATIO", "steer", "build_steer",
    "prepare_interaction", "Interaction", "held_obs_fn", "default_guide_ratio", "guide_schedule",
]

class Method(NamedTuple):
    """What a steering method does with an interaction: one row of :data:`METHOD_TABLE`.

    :func:`build_steer` is one program that reads these flags; a method is its row.

    Attributes:
      guide: the alignment gradient steers every visited denoising step, scaled by β (GD, SS).
      mcmc: SS's annealed MCMC: M passes per denoising step.
      bias: the sample starts from the noised interaction, from ``bi_start`` on (BI).
      splice: the correction is executed first and the policy re-observed after it (OP).
      rank: the batch is returned sorted by cost, best first (PR, OP).
      diffusion_only: it needs a diffusion policy (it acts on the denoising loop).
      needs_z: it needs an interaction (RS samples unconditionally).
      clipped_eps: each DDIM step's direction term uses the ε re-derived from the clipped x̂₀
        instead of the guided ε itself (``schedules.ddim_step(clipped_eps=True)``; GD_CLIP). No
        effect under DDPM or without the schedule's ``clip_sample``.
      variant_of: None for the paper's methods (:data:`METHODS`) and the library's own; for a
        library variant, the paper method it varies, whose default β it takes (:func:`default_guide_ratio`).
      resample: the batch is a set of particles, resampled after every denoising step by the
        objective of its clean estimates, β the potential's scale (SMC; no gradient guidance).
      own_beta: a library method's default β where no table names it (SMC's λ), else None.
    """

    guide: bool = False
    mcmc: bool = False
    bias: bool = False
    splice: bool = False
    rank: bool = False
    diffusion_only: bool = False
    needs_z: bool = True
    clipped_eps: bool = False
    variant_of: Optional[str] = None
    resample: bool = False
    own_beta: Optional[float] = None


#: Every method :func:`steer` takes: the paper's six (§II-B), in its order, then the library's
#: variants of them.
METHOD_TABLE = {
    "rs": Method(needs_z=False),
    "pr": Method(rank=True),
    "op": Method(splice=True, rank=True),
    "bi": Method(bias=True, diffusion_only=True),
    "gd": Method(guide=True, diffusion_only=True),
    "ss": Method(guide=True, mcmc=True, diffusion_only=True),
    # GD with the DDIM direction term re-derived from the clipped x̂₀ (clip-correct GD).
    "gd_clip": Method(guide=True, diffusion_only=True, clipped_eps=True, variant_of="gd"),
    # Sequential Monte Carlo / Feynman–Kac steering: unguided sampling, particles resampled by ξ.
    # Its λ defaults to SS's β, untuned.
    "smc": Method(resample=True, diffusion_only=True, own_beta=60.0),
}
#: The paper's six methods, in its order: what the scenes, the benchmarks and the app run.
METHODS = ("rs", "pr", "op", "bi", "gd", "ss")
DIFFUSION_ONLY = tuple(k for k, v in METHOD_TABLE.items() if v.diffusion_only)
# The paper's Maze2D settings (§III-A): GD β = 20, SS β = 60 with M = 4, BI from t = 50 with
# noise std 0.5, 10 DDIM steps; OP takes (at most) the first 20 sketch points as the correction.
DEFAULTS = dict(gd_guide_ratio=20.0, ss_guide_ratio=60.0, ss_mcmc_steps=4, bi_start=50,
                bi_noise_std=0.5, num_inference_steps=10, op_steps=20)
#: The default β by paper method, for those that guide (the others take none); a variant takes
#: its paper method's (:func:`default_guide_ratio`).
DEFAULT_GUIDE_RATIO = {"gd": DEFAULTS["gd_guide_ratio"], "ss": DEFAULTS["ss_guide_ratio"]}


class Point(NamedTuple):
    """A point to reach, ``(D,)`` in env units (ξ_point, Eq. 1).

    D may be smaller than the action's: the point then constrains the first D action dimensions
    (e.g. the xyz of an xyz + grip action). The same holds for :class:`Sketch` and :class:`Nudge`.
    """

    point: np.ndarray


class Sketch(NamedTuple):
    """A sketched path, ``(L, D)`` in env units, any L ≥ 1 (ξ_sketch, Eq. 2).

    ``steps``: how many executed steps, from the first, the path spans (at most the policy's
    n_action_steps); the steps after it are left free
    (:func:`itps_jax.objectives.sketch_targets`): a stroke to a grasp spans the reach only.
    Default None: the path spans the whole plan (the paper's rule).
    """

    points: np.ndarray
    steps: Optional[int] = None


class Nudge(NamedTuple):
    """A physical correction: the next k states, ``(k, D)`` in env units (ξ_nudge, Eq. 3–4)."""

    points: np.ndarray


class SteerInfo(NamedTuple):
    """Diagnostics of one steering call (returned, never carried; BlackJAX's state/info split).

    Attributes:
      step_cost: ``(S, B)`` the alignment cost ξ of each sample entering each visited denoising
        step's last pass (normalised space; 0 without guidance; ACT: one row of zeros).
      clip_fraction: ``(S,)`` share of x̂₀ entries the schedule's clip bound touched per step.
      finite: ``(B,)`` whether each returned trajectory is finite. A non-finite one has cost
        ``inf`` and is ranked last by PR and OP, never first.
    """

    step_cost: jax.Array
    clip_fraction: jax.Array
    finite: jax.Array


class SteerOutput(NamedTuple):
    """What :func:`steer` returns.

    Attributes:
      actions: ``(B, T, D)`` executed actions in env units (PR and OP sorted best first).
      cost: ``(B,)`` mean L2 (env units) of each returned trajectory to the interaction
        resampled to T (0 where no interaction was given), or the user's ``objective`` of the
        plan when one was given; ``inf`` for a non-finite trajectory.
      plan: ``(B, H, D)`` the full normalised sample (the diffusion horizon or ACT chunk).
      info: per-step diagnostics, :class:`SteerInfo`.
    """

    actions: jax.Array
    cost: jax.Array
    plan: jax.Array
    info: SteerInfo


class Interaction(NamedTuple):
    """An interaction in fixed shapes (env units), as the compiled program takes it."""

    plan_target: jax.Array  # (H, D) target for the alignment gradient, on the plan's steps
    plan_mask: jax.Array  # (H,) which plan steps the objective covers
    action_target: jax.Array  # (T, D) target on the executed actions, for the returned cost
    action_mask: jax.Array  # (T,)
    correction: jax.Array  # (T, D) the correction OP applies (padded; only its `dims` are given)
    correction_len: jax.Array  # () int, k
    dims: jax.Array  # (D,) bool, the action dimensions the interaction constrains (gives)


def _float32(x, what: str) -> np.ndarray:
    """``x`` as the float32 array the program computes with; refuses what is not real numbers.

    Checked after the cast, in the dtype the program sees: 1e39 is finite in float64 but inf
    in float32.
    """
    try:
        a = np.asarray(x)
    except (TypeError, ValueError):
        raise TypeError(f"{what} must be numeric, got {type(x).__name__}.") from None
    if a.dtype.kind == "c":
        raise TypeError(f"{what} is complex; pass real coordinates.")
    if a.dtype.kind not in "biuf":
        raise TypeError(f"{what} must hold real numbers, got dtype {a.dtype} ({type(x).__name__}).")
    with np.errstate(over="ignore"):
        a = a.astype(np.float32)
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{what} contains NaN or inf (in float32, whose largest value is 3.4e38); "
                         "remove or fix those values.")
    return a


def _finite_array(x, what: str, ndim: int, dim: int) -> np.ndarray:
    a = _float32(x, what)
    if a.ndim != ndim:
        shape = "(D,)" if ndim == 1 else "(L, D)"
        raise ValueError(f"{what} must have shape {shape} with D <= {dim}, got shape {a.shape}.")
    if a.size == 0:
        raise ValueError(f"{what} is empty; give at least one point.")
    if not 1 <= a.shape[-1] <= dim:
        raise ValueError(f"{what} has {a.shape[-1]}-D points but the policy acts in {dim}-D "
                         f"(an interaction constrains the first D <= {dim} action dimensions).")
    return a


def prepare_interaction(policy, z, op_steps: int = DEFAULTS["op_steps"]) -> Interaction:
    """Turns ``Point``/``Sketch``/``Nudge``/None into the fixed-shape :class:`Interaction`.

    An interaction of D' < D dimensions covers the first D' action dimensions (padded with
    zeros, masked out of every cost; ``dims`` says which are given, and OP keeps the observed
    values of the others, see :func:`steer`). The correction OP applies: a Nudge's states, a
    Sketch's first ``op_steps`` points, a Point as one state (the robot moved there); None gives
    none.
    """
    c = policy.config
    dim, horizon, t_len = c.action_dim, policy.horizon, c.n_action_steps
    offset = c.n_obs_steps - 1 if isinstance(policy, DiffusionPolicy) else 0
    zeros = lambda n: np.zeros((n, dim), np.float32)
    plan_t, plan_m, act_t, act_m = zeros(horizon), np.zeros(horizon, bool), zeros(t_len), np.zeros(t_len, bool)
    corr, k, dims = zeros(t_len), 0, np.ones(dim, bool)

    def padded(a):  # (..., D') -> (..., D)
        out = np.zeros(a.shape[:-1] + (dim,), np.float32)
        out[..., :a.shape[-1]] = a
        dims[a.shape[-1]:] = False
        return out

    if z is None:
        pass
    elif isinstance(z, Point):
        p = padded(_finite_array(z.point, "Point", 1, dim))
        plan_t[:], act_t[:], plan_m[:], act_m[:] = p, p, True, True
        corr[0], k = p, 1
    elif isinstance(z, Sketch):
        s = padded(_finite_array(z.points, "Sketch", 2, dim))
        if z.steps is not None and not 1 <= int(z.steps) <= t_len:
            raise ValueError(f"Sketch.steps must be in [1, n_action_steps={t_len}], got {z.steps}.")
        plan_t, plan_m = obj.sketch_targets(s, horizon, z.steps, offset)
        act_t, act_m = obj.sketch_targets(s, t_len, z.steps)
        k = min(op_steps, s.shape[0], t_len)
        corr[:k] = s[:k]
    elif isinstance(z, Nudge):
        n = padded(_finite_array(z.points, "Nudge", 2, dim))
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
    arrays = (plan_t, plan_m, act_t, act_m, corr)
    return Interaction(*(jnp.asarray(a) for a in arrays), jnp.asarray(k, jnp.int32), jnp.asarray(dims))


def _observed_action_key(policy) -> Optional[str]:
    """The input key whose value is the action's state (same dimension), or None.

    ``"observation.state"`` when it is action-shaped, else the first action-shaped input key.
    OP reads the last observed value of the dimensions an interaction does not give from it.
    """
    c = policy.config
    shaped = [k for k in c.input_keys if int(c.input_shapes[k][0]) == c.action_dim]
    if "observation.state" in shaped:
        return "observation.state"
    return shaped[0] if shaped else None


def held_obs_fn(policy) -> Callable:
    """OP's default observation: the robot reset to the correction's last state and held there.

    Returns ``obs_fn(states (n_obs_steps, D), obs) -> {key: (n_obs_steps, dim)}`` giving every
    input key the last state, repeated (the published OP; right where the state is the
    observation, as in the maze); ``obs``, the observation before the correction, is not needed:
    a dimension the correction does not give already holds its observed value in ``states``.
    A policy whose inputs are not action-shaped needs its scene's ``obs_fn``.

    Raises:
      ValueError: if an input key's dimension differs from the action's.
    """
    c = policy.config
    wrong = {k: int(c.input_shapes[k][0]) for k in c.input_keys if int(c.input_shapes[k][0]) != c.action_dim}
    if wrong:
        raise ValueError(f"OP's default observation repeats the corrected action state, but inputs {wrong} "
                         f"are not {c.action_dim}-D like the action; pass obs_fn= (a scene's op_obs_fn).")

    def obs_fn(states, obs=None):
        held = jnp.broadcast_to(states[-1], states.shape)
        return {k: held for k in c.input_keys}

    return obs_fn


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
    objective: Optional[Callable] = None,
) -> Callable:
    """The pure, un-jitted steering program for fixed static settings.

    Returns ``run(policy, interaction, obs, key, guide_ratio, noise) -> SteerOutput`` where
    ``obs`` holds ``(B, n_obs_steps, dim)`` arrays in env units, ``guide_ratio`` is ``(S,)``
    (one β per visited denoising step) and ``noise`` is None or the replay dict of
    :func:`steer`. Every argument is traced, so it can be ``jax.jit``-ed once and ``jax.vmap``-ed
    over trials (interactions, observations, keys). ``obs_fn`` and ``objective`` are as in
    :func:`steer`.

    Example:
      >>> run = build_steer(policy, "ss")  # doctest: +SKIP
      >>> out = jax.jit(jax.vmap(run, in_axes=(None, 0, 0, 0, None, None)))(...)  # doctest: +SKIP
    """
    method = _check_method(policy, method)
    spec = METHOD_TABLE[method]
    m, n_steps, timesteps = _static_steps(policy, method, mcmc_steps, num_inference_steps, bi_start)
    c = policy.config
    b = _check_batch(batch_size)
    if objective is not None and not callable(objective):
        raise TypeError(f"objective must be a function cost(plan (B, H, D)) -> (B,), got {type(objective).__name__}.")
    if spec.splice and obs_fn is None:
        obs_fn = held_obs_fn(policy)
    s_len = len(timesteps)

    user_cost = None if objective is None else _checked_objective(objective)
    held_key = _observed_action_key(policy) if spec.splice else None

    def alignment(pol, inter):
        """ξ(plan) on the normalised plan: the user's objective, else the interaction's L2."""
        if user_cost is not None:
            return user_cost
        return obj.correction(pol.normalize_action(inter.plan_target), inter.plan_mask, inter.dims)

    def sample_plans(pol, inter, obs_norm, key, guide_ratio, noise):
        """(B, H, D) normalised plans for the given observations, and their StepInfo."""
        h, d = pol.horizon, c.action_dim
        if isinstance(pol, ACTPolicy):
            if noise is not None:
                latent = noise["init"]
            elif c.latent_sampling == "zeros":
                latent = jnp.zeros((b, c.latent_dim))
            else:
                latent = jax.random.normal(key, (b, c.latent_dim))
            return pol.predict(obs_norm, latent), dsamp.StepInfo(jnp.zeros((1, b)), jnp.zeros(1))
        k_init, k_mcmc, k_step = jax.random.split(key, 3)
        init = noise["init"] if noise is not None else jax.random.normal(k_init, (b, h, d))
        if noise is not None and m > 1:
            mcmc = noise["mcmc"]
        else:
            mcmc = jax.random.normal(k_mcmc, (s_len, m - 1, b, h, d))
        step_noise = jax.random.normal(k_step, (s_len, b, h, d)) if c.noise_scheduler_type == "DDPM" else None
        guided = alignment(pol, inter) if spec.guide else None
        fk = {}
        if spec.resample:  # drawn apart from the other draws, which stay the key's as for every method
            fk = dict(potential=alignment(pol, inter), potential_scale=guide_ratio,
                      resample_u=jax.random.uniform(jax.random.fold_in(key, 3), (s_len,)))
        if spec.bias:
            # Dimensions the interaction leaves free (a grip) start from plain noise.
            biased = dsamp.biased_init(pol.normalize_action(inter.plan_target), init, bi_noise_std)
            init = jnp.where(inter.dims, biased, init)
        return dsamp.sample(
            pol.denoiser(pol.global_cond(obs_norm)), guided, pol.schedule, init,
            jnp.asarray(timesteps), guide_ratio, mcmc, c.num_train_timesteps // n_steps,
            scheduler="ddpm" if c.noise_scheduler_type == "DDPM" else "ddim", step_noise=step_noise,
            clipped_eps=spec.clipped_eps, **fk,
        )

    def run(pol, inter: Interaction, obs, key, guide_ratio, noise=None):
        if spec.splice:
            # The last observed state, (D,) for an observation the batch shares, else (B, D).
            held = (jnp.asarray(obs[held_key], jnp.float32)[..., -1, :] if held_key is not None
                    else jnp.full((c.action_dim,), jnp.nan, jnp.float32))
        obs = {k: jnp.broadcast_to(jnp.asarray(obs[k], jnp.float32), (b,) + jnp.shape(obs[k])[-2:])
               for k in c.input_keys}
        guide_ratio = jnp.broadcast_to(jnp.asarray(guide_ratio, jnp.float32), (s_len,))
        if spec.splice:
            # The correction's last n_obs_steps states are the new observation (Eq. 4): the
            # policy is sampled again from where the user left the robot. Without a correction
            # (k = 0) the robot stays where the observation has it.
            k = jnp.maximum(inter.correction_len, 1)
            idx = jnp.clip(k - c.n_obs_steps + jnp.arange(c.n_obs_steps), 0, None)
            # A dimension the correction does not give (a grip under an xyz nudge) stays at its
            # last observed value; with no action-shaped input nothing observed it: NaN, so an
            # obs_fn that reads it fails loudly rather than observing a made-up 0. The select
            # keeps a full-dimensional correction's states bit for bit, and states the batch
            # shares stay unbatched, as the published OP's (XLA then computes them alike).
            states = jnp.where(inter.dims, inter.correction[idx], held[..., None, :])
            # Each batch row's observation goes in too: what the correction does not move (a
            # scene's objects) stays as that row observed it.
            if states.ndim == 2:
                new_obs = jax.vmap(lambda o: obs_fn(states, o))(obs)
            else:
                new_obs = jax.vmap(obs_fn)(states, obs)
            moved = inter.correction_len > 0
            obs = {kk: jnp.where(moved, jnp.asarray(new_obs[kk], jnp.float32), obs[kk]) for kk in c.input_keys}
        plan, steps = sample_plans(pol, inter, pol.normalize_obs(obs), key, guide_ratio, noise)
        actions = pol.unnormalize_action(pol.action_slice(plan))
        if spec.splice:
            t = jnp.arange(actions.shape[1])
            src = jnp.clip(t - inter.correction_len, 0, actions.shape[1] - 1)
            spliced = actions[:, src]
            # The corrected steps command what the restart observation says: the given dims
            # from the correction, the others held at the observed value (a grip keeps
            # holding), or without one the policy's first action from the restart state.
            free = held if held_key is not None else actions[:, 0]
            corrected = jnp.where(inter.dims, inter.correction, free[..., None, :])
            actions = jnp.where((t < inter.correction_len)[None, :, None], corrected, spliced)
        if user_cost is not None:
            cost = user_cost(plan)
        else:
            cost = obj.mean_l2(actions, inter.action_target, inter.action_mask, inter.dims)
        # A NaN/inf action makes its cost NaN/inf, so the plan and the cost tell it (no extra pass
        # over the actions, which would change how XLA fuses their unnormalisation).
        finite = jnp.all(jnp.isfinite(plan), axis=(1, 2)) & jnp.isfinite(cost)
        cost = jnp.where(finite, cost, jnp.inf)  # a diverged plan is never ranked first
        if spec.rank:
            order = jnp.argsort(cost)
            actions, cost, plan, finite = actions[order], cost[order], plan[order], finite[order]
            steps = steps._replace(cost=steps.cost[:, order])
        info = SteerInfo(step_cost=steps.cost, clip_fraction=steps.clip_fraction, finite=finite)
        return SteerOutput(actions=actions, cost=cost, plan=plan, info=info)

    run.timesteps = timesteps
    run.method = method
    run.mcmc_steps = m
    return run


def _checked_objective(objective: Callable) -> Callable:
    """``objective`` with its output checked when traced: a real float cost per trajectory.

    A scalar for the batch would give every trajectory one cost (PR ranks nothing, guidance is
    scaled by 1/B); a ``(B, 1)`` or ``(B, H)`` cost would broadcast the ranking into the batch.
    """

    def cost(plan):
        out = objective(plan)
        want = tuple(plan.shape[:1])
        if not isinstance(out, (jax.Array, np.ndarray, np.generic, float, int)):
            raise TypeError(f"objective must return a {want} array of costs, one per trajectory of the "
                            f"{tuple(plan.shape)} plan; it returned a {type(out).__name__}.")
        shape, dtype = tuple(np.shape(out)), jnp.result_type(out)
        if shape != want:
            hint = (" (a scalar for the whole batch: reduce over the plan's steps and dimensions only, "
                    "axis=(-2, -1))" if shape == () else "")
            raise ValueError(f"objective returned shape {shape} for a plan of shape {tuple(plan.shape)}; it "
                             f"must return one cost per trajectory, shape {want}{hint}.")
        if not jnp.issubdtype(dtype, jnp.floating):
            kind = "complex" if jnp.issubdtype(dtype, jnp.complexfloating) else dtype.name
            raise TypeError(f"objective returned {kind} costs (dtype {dtype.name}); it must return real "
                            f"floating-point costs, shape {want}, to rank and differentiate.")
        return out

    return cost


def _check_method(policy, method) -> str:
    if not isinstance(policy, (DiffusionPolicy, ACTPolicy)):
        raise TypeError(f"policy must be a DiffusionPolicy or ACTPolicy (see load_pretrained), got {type(policy).__name__}.")
    if not isinstance(method, str) or method.lower() not in METHOD_TABLE:
        raise ValueError(f"Unknown method {method!r}; expected one of {tuple(METHOD_TABLE)}.")
    method = method.lower()
    if isinstance(policy, ACTPolicy) and METHOD_TABLE[method].diffusion_only:
        raise ValueError(f"Method {method!r} needs a diffusion policy; ACT supports 'rs', 'pr' and 'op'.")
    return method


def _check_batch(batch_size) -> int:
    if isinstance(batch_size, bool) or not isinstance(batch_size, (int, np.integer)) or batch_size < 1:
        raise ValueError(f"batch_size must be an integer >= 1, got {batch_size!r}.")
    return int(batch_size)


def _static_steps(policy, method, mcmc_steps, num_inference_steps, bi_start):
    """(M, N, visited timesteps) as host values: they fix the program's shapes."""
    spec = METHOD_TABLE[method]
    if mcmc_steps is None:
        mcmc_steps = DEFAULTS["ss_mcmc_steps"] if spec.mcmc else 1
    if isinstance(mcmc_steps, bool) or not isinstance(mcmc_steps, (int, np.integer)) or mcmc_steps < 1:
        raise ValueError(f"mcmc_steps must be an integer >= 1, got {mcmc_steps!r}.")
    if mcmc_steps > 1 and not spec.mcmc:
        raise ValueError(f"mcmc_steps={mcmc_steps} applies to method 'ss' only (got method {method!r}).")
    if isinstance(policy, ACTPolicy):
        if num_inference_steps is not None:
            raise ValueError("num_inference_steps applies to diffusion policies; ACT predicts its chunk in one pass.")
        return 1, None, np.zeros(1, np.int32)
    c = policy.config
    n = num_inference_steps
    if n is None:
        n = c.num_inference_steps or (
            DEFAULTS["num_inference_steps"] if c.noise_scheduler_type == "DDIM" else c.num_train_timesteps)
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or not 1 <= n <= c.num_train_timesteps:
        raise ValueError(f"num_inference_steps must be an integer in [1, {c.num_train_timesteps}], got {n!r}.")
    ts = sch.inference_timesteps(c.num_train_timesteps, int(n))
    if spec.bias:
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
    extra = [k for k in obs if k not in c.input_keys]
    if extra:
        raise ValueError(f"obs has keys {extra} the policy does not take; it takes {list(c.input_keys)}.")
    for k in c.input_keys:
        a = _float32(obs[k], f"obs[{k!r}]")
        dim = int(c.input_shapes[k][0])
        want = f"({c.n_obs_steps}, {dim}) or (B, {c.n_obs_steps}, {dim})"
        if a.ndim not in (2, 3) or a.shape[-2:] != (c.n_obs_steps, dim):
            raise ValueError(f"obs[{k!r}] has shape {a.shape}; expected {want}.")
        if a.ndim == 3 and a.shape[0] != batch_size:
            raise ValueError(f"obs[{k!r}] has batch {a.shape[0]} but batch_size is {batch_size}.")
        out[k] = a
    return out


def default_guide_ratio(method: str, defaults: Optional[Mapping[str, float]] = None) -> float:
    """The one rule for a method's β when none is given: ``defaults[method]`` (a scene's
    ``guide_ratio``, as the benchmarks and the steering page pass it), else the library's
    :data:`DEFAULT_GUIDE_RATIO` when ``defaults`` is None; a variant without an entry of its own
    (``"gd_clip"``) takes its paper method's (:attr:`Method.variant_of`: GD's); a library method
    no table names takes its own (:attr:`Method.own_beta`: SMC's λ); 0 for a method without an
    entry (the methods that do not guide)."""
    table = DEFAULT_GUIDE_RATIO if defaults is None else defaults
    if method not in table and method in METHOD_TABLE:
        method = METHOD_TABLE[method].variant_of or method
    # A library method no table names (``"smc"``) carries its own (Method.own_beta).
    own = METHOD_TABLE[method].own_beta if method in METHOD_TABLE else None
    return float(table.get(method, 0.0 if own is None else own))


def guide_schedule(method: str, guide_ratio, n_visit: int,
                   defaults: Optional[Mapping[str, float]] = None) -> np.ndarray:
    """β as a steering program takes it: ``(n_visit,)`` float32, one value per visited step.

    ``None`` is the method's default (:func:`default_guide_ratio` of ``defaults``, a scene's
    ``guide_ratio``; 0 for methods that do not guide); a scalar is repeated; a schedule must have one finite value per visited step.

    Raises:
      ValueError: a schedule of another length, or a non-finite value. TypeError: not numbers.
    """
    if guide_ratio is None:
        guide_ratio = default_guide_ratio(method, defaults)
    g = _float32(guide_ratio, "guide_ratio")
    if g.ndim == 0:
        g = np.full(n_visit, g, np.float32)
    if g.shape != (n_visit,):
        raise ValueError(f"guide_ratio must be a scalar or one value per visited denoising step ({n_visit}), got shape {g.shape}.")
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
    extra = [k for k in noise if k not in shapes]
    if extra:
        raise ValueError(f"noise has keys {extra} this call does not draw; it takes {sorted(shapes)} "
                         f"with shapes {shapes}.")
    out = {}
    for k, shape in shapes.items():
        if k not in noise:
            raise ValueError(f"noise lacks {k!r} of shape {shape}.")
        a = _float32(noise[k], f"noise[{k!r}]")
        if a.shape != shape:
            raise ValueError(f"noise[{k!r}] has shape {a.shape}, expected {shape}.")
        out[k] = jnp.asarray(a)
    return out


@functools.lru_cache(maxsize=64)
def _compiled(method, b, m, n, bi_start, bi_noise_std, obs_fn, objective):
    """One jitted program per static setting; jit itself retraces per policy structure."""

    def call(policy, inter, obs, key, guide_ratio, noise):
        run = build_steer(policy, method, batch_size=b, mcmc_steps=m, num_inference_steps=n,
                          bi_start=bi_start, bi_noise_std=bi_noise_std, obs_fn=obs_fn, objective=objective)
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
    objective: Optional[Callable] = None,
) -> SteerOutput:
    """Samples a batch of trajectories from a frozen policy, steered toward the interaction z.

    OP with an interaction of fewer dimensions than the action (an xyz Nudge of an xyz + grip
    robot, a 1-D Nudge in the maze): the user moved only what they gave, so the other
    dimensions keep their last observed value, read from the action-shaped input
    (``observation.state`` where it is, else the first input of the action's dimension), in
    the corrected steps and in the states ``obs_fn`` gets: a held cube stays held, the maze
    agent stays on its row, and the policy is sampled again from exactly the state the
    corrected steps end in. Where no input is action-shaped nothing observed them: the
    corrected steps take the policy's first action from the restart state, and ``obs_fn`` gets
    NaN there (it should read them from its ``obs``). A full-dimensional interaction is the
    published OP, bit for bit.

    Args:
      policy: a :class:`DiffusionPolicy` or :class:`ACTPolicy` (``load_pretrained``).
      z: ``Point``, ``Sketch``, ``Nudge`` (env units) or None (RS needs none).
      method: one of ``"rs" "pr" "op" "bi" "gd" "ss"`` (the paper's, :data:`METHODS`) or
        ``"gd_clip"`` (GD whose DDIM direction term follows the clipped x̂₀; :data:`METHOD_TABLE`).
      obs: ``{key: (n_obs_steps, dim)}`` shared by the batch or ``(B, n_obs_steps, dim)``, env units.
      key: a ``jax.random`` key (required unless ``noise`` replays every draw).
      batch_size: B, the number of trajectories.
      guide_ratio: β, a scalar or one value per visited denoising step (so β_{i≤I} = 0 is one
        argument). Defaults: GD (and GD_CLIP) 20, SS 60; unused by RS, PR, OP and BI.
      mcmc_steps: M, passes per denoising step for SS (default 4).
      num_inference_steps: N, DDIM steps (default: the config's, else 10).
      noise: replay draws ``{"init": (B, H, D), "mcmc": (S, M − 1, B, H, D)}`` (ACT: ``"init"``
        is the latent ``(B, latent_dim)``); replaces draws from ``key``.
      bi_start: BI starts at the first inference timestep ≤ this (50).
      bi_noise_std: BI's initial noise scale (0.5).
      op_steps: for OP with a Sketch, how many leading sketch points form the correction.
      obs_fn: OP only, ``obs_fn(states, obs)`` maps the correction's last ``(n_obs_steps, D)``
        states and one sample's observation before it (``{key: (n_obs_steps, dim)}``, env units)
        to the observation after it;
        by default every input key sees the last state, held (the maze's state is its
        observation; :func:`held_obs_fn`). It is part of the compile cache key: pass the same
        function object each call, not a fresh lambda, or every call recompiles.
      objective: any cost ``ξ(plan (B, H, D)) -> (B,)`` of the normalised plan (e.g. built
        from :mod:`itps_jax.objectives` and added up with ``objectives.combine``), real floats,
        one per trajectory (another shape or dtype raises). It replaces the interaction's L2
        for GD/SS guidance, PR/OP ranking and the returned ``cost`` (BI still starts from z; OP
        still applies z's correction). Part of the compile cache key, like ``obs_fn``: it is
        traced once per compiled program, so any value it reads from outside itself (a
        global, a list, an object's attribute) is frozen at the first call, and changing that
        value later silently changes nothing. Build a new function for a new value instead
        (``objectives.point(new_goal)``, or ``functools.partial(cost, goal=jnp.asarray(g))``
        each time; each new function compiles once). The same holds for ``obs_fn``.

    Returns:
      :class:`SteerOutput` with ``actions (B, T, D)``, ``cost (B,)``, ``plan`` and ``info``.

    Raises:
      FloatingPointError: if every returned trajectory is non-finite (NaN or inf; e.g. an
        enormous β or observation) or has a non-finite cost; the message says which (a finite
        plan with a NaN cost is the objective's). When only some are, they get cost ``inf``,
        are ranked last, are marked in ``info.finite``, and a ``RuntimeWarning`` says how many.
      ValueError, TypeError: an ``objective`` whose output is not ``(B,)`` real floats.

    Example:
      >>> policy = load_pretrained("maze2d_dp")  # doctest: +SKIP
      >>> out = steer(policy, Sketch(path), "ss", obs={"observation.state": s, "observation.environment_state": s},
      ...             key=jax.random.key(0))  # doctest: +SKIP
    """
    method = _check_method(policy, method)
    spec = METHOD_TABLE[method]
    b = _check_batch(batch_size)
    m, n, timesteps = _static_steps(policy, method, mcmc_steps, num_inference_steps, bi_start)
    # An objective stands in for z where the method only ranks or guides by a cost.
    by_cost = (spec.rank or spec.guide or spec.resample) and not (spec.splice or spec.bias)
    if z is None and spec.needs_z and not (objective is not None and by_cost):
        raise ValueError(f"Method {method!r} steers toward an interaction; pass z=Point(...), Sketch(...) or Nudge(...)"
                         + (" (or objective=, for PR, GD, SS and SMC)." if not spec.splice else "."))
    if spec.bias and isinstance(z, Nudge):
        raise ValueError("BI starts from a noised Point or Sketch; a Nudge is applied with method 'op'.")
    if isinstance(op_steps, bool) or not isinstance(op_steps, (int, np.integer)) or op_steps < 1:
        raise ValueError(f"op_steps must be an integer >= 1, got {op_steps!r}.")
    if not (isinstance(bi_noise_std, (int, float)) and math.isfinite(bi_noise_std) and bi_noise_std >= 0):
        raise ValueError(f"bi_noise_std must be a finite number >= 0, got {bi_noise_std!r}.")
    inter = prepare_interaction(policy, z, op_steps)
    obs_arr = _check_obs(policy, obs, b)
    g = guide_schedule(method, guide_ratio, len(timesteps))
    noise_arr = _check_noise(policy, noise, b, m, len(timesteps))
    if key is None:
        if noise_arr is None:
            raise ValueError("Pass key=jax.random.key(seed) (or replay every draw with noise=...).")
        key = jax.random.key(0)
    fn = _compiled(method, b, m, n, int(bi_start), float(bi_noise_std), obs_fn, objective)
    out = fn(policy, inter, obs_arr, key, g, noise_arr)
    finite = np.asarray(out.info.finite)
    n_bad = int(b - np.count_nonzero(finite))
    if n_bad:
        # A trajectory is bad through its plan or its cost: say which, not the sampler for both.
        plan_ok = np.isfinite(np.asarray(out.plan)).all(axis=(1, 2))
        n_plan, n_cost = int(np.count_nonzero(~plan_ok)), int(np.count_nonzero(plan_ok & ~finite))
        what = ("the objective returned it" if objective is not None
                else "the actions or their mean L2 to the interaction overflowed float32")
        plans = (f"{n_plan} with a NaN or inf plan: the policy's weights, the observation or guide_ratio (β) "
                 "drove the sampler out of range")
        if spec.splice and not bool(np.all(np.asarray(inter.dims))):
            plans += (" (for OP with fewer dimensions than the action, also the observation obs_fn "
                      "returned: it gets NaN for the dimensions the interaction does not give when no "
                      "input is action-shaped)")
        costs = f"{n_cost} with a finite plan but a NaN or inf cost: {what}"
        why = "; ".join(([plans] if n_plan else []) + ([costs] if n_cost else []))
        if n_bad == b:
            raise FloatingPointError(f"all {b} steered trajectories are NaN or inf ({why}); nothing can be ranked.")
        warnings.warn(f"{n_bad} of {b} steered trajectories are NaN or inf ({why}); they have cost inf, are "
                      "ranked last and are marked in info.finite.", RuntimeWarning, stacklevel=2)
    return out
