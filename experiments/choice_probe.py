"""Can a diffusion policy learn to choose among the objects it observes? A synthetic probe.

The block-stacking DP must pick one of several cubes from rest and reach it, reading the cubes'
positions from its observation. This probe isolates that skill from everything else in the
scene: every episode starts with the gripper at rest above the table, ``--cubes`` points are
drawn uniformly on the table, one of them (uniformly) is the goal, and the demonstrated action
is a minimum-jerk reach from the gripper to it. The policy observes the gripper (4 values) and
the points (3 per point, as the block-stacking DP observes the cubes' centres).

After training (the library's trainer, the block-stacking DP's U-Net unless told otherwise), the
policy samples ``--batch`` plans from each of ``--n-states`` new layouts. The probe reports the
share of plans ending within :data:`RADIUS` of a point (``hit``), beside the share a plan that
ignores the layout would get (``chance``: uniform end points, Monte Carlo), the mean distance
from each plan's end to the nearest point, and how many distinct points a state's plans reach.

With one point the task is a regression; with several the policy must also choose, which is
what the block-stacking DP did not learn (``docs/block_stacking.md``).

``--oracle`` trains nothing: it samples the same measures from the task's exact denoiser
(:func:`oracle_denoiser`, the posterior mean over the demonstrations' windows for the layout)
through the library's reverse loop, with the schedule, sampler settings and normalisation a
trained probe policy would have. Where a trained policy falls short of it, the denoiser was not
learned; the sampler is not at fault.

Usage::

    python -m experiments.choice_probe --cubes 4 --steps 3000 --lr 1e-3 [--prediction-type sample]
        [--out results/choice_probe]
    python -m experiments.choice_probe --cubes 4 --oracle

Writes ``probe.json`` (the measures, the device, the training command's settings) to ``--out``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

import itps_jax
from benchmarks.runner import device_info, write_text
from envs.block_stacking.metrics import TARGET_RADIUS
from envs.block_stacking.scene import GRIPPER_HOME
from itps_jax.samplers import sample
from itps_jax.schedules import PREDICTION_TYPES, inference_timesteps
from itps_jax.train import TrainConfig, compute_stats, dp_config, fit_to_data, train, window_starts

__all__ = ["HOME", "RADIUS", "chance_hit", "evaluate", "make_dataset", "oracle_denoiser", "oracle_policy", "main"]

#: Where every episode starts (m): the block-stacking gripper's home, above the table's centre.
HOME = GRIPPER_HOME
#: Half the side (m) of the square the points are drawn in, and their height.
_HALF, _Z = 0.18, 0.025
#: A plan "reaches" a point when it ends within this horizontal distance (m) of it: the radius
#: within which the block-stacking metrics count a cube as targeted.
RADIUS = TARGET_RADIUS
_HORIZON = 32


def _layouts(rng: np.random.Generator, n: int, cubes: int) -> np.ndarray:
    xy = rng.uniform(-_HALF, _HALF, (n, cubes, 2))
    return np.concatenate([xy, np.full((n, cubes, 1), _Z)], -1)


def _reaches(goals: np.ndarray) -> np.ndarray:
    """``(G, _HORIZON + 2, 4)`` actions: a minimum-jerk reach from :data:`HOME` to each goal, held."""
    length = _HORIZON + 2
    s = np.linspace(0.0, 1.0, _HORIZON)
    profile = np.concatenate([10 * s**3 - 15 * s**4 + 6 * s**5, np.ones(length - _HORIZON)])
    home = np.asarray(HOME)
    path = home + (goals - home)[:, None, :] * profile[None, :, None]
    return np.concatenate([path, np.zeros((len(goals), length, 1))], -1)


def make_dataset(cubes: int, episodes: int, seed: int = 0) -> dict[str, np.ndarray]:
    """The trainer's arrays: ``episodes`` episodes of ``_HORIZON + 2`` frames each.

    Each episode holds the gripper at :data:`HOME` (state: xyz and an open grip), a layout of
    ``cubes`` points (environment state) and a minimum-jerk reach to one of them (action: xyz
    and grip 0), held at the goal after ``_HORIZON`` steps.
    """
    if cubes < 1 or episodes < 1:
        raise ValueError(f"cubes and episodes must be at least 1, got {cubes} and {episodes}")
    rng = np.random.default_rng(seed)
    length = _HORIZON + 2
    layouts = _layouts(rng, episodes, cubes)                                     # (E, K, 3)
    goal = layouts[np.arange(episodes), rng.integers(0, cubes, episodes)]       # (E, 3)
    n = episodes * length
    return {
        "observation.state": np.tile(np.r_[np.asarray(HOME), 0.0], (n, 1)).astype(np.float32),
        "observation.environment_state": np.repeat(layouts.reshape(episodes, -1), length, 0).astype(np.float32),
        "action": _reaches(goal).reshape(n, 4).astype(np.float32),
        "episode_ends": np.arange(1, episodes + 1, dtype=np.int64) * length,
    }


def chance_hit(cubes: int, n: int = 200_000, seed: int = 0) -> float:
    """Share of uniform end points within :data:`RADIUS` of a random layout's nearest point."""
    rng = np.random.default_rng(seed)
    pts = rng.uniform(-_HALF, _HALF, (n, 1, 2))
    d = np.linalg.norm(pts - _layouts(rng, n, cubes)[..., :2], axis=-1).min(-1)
    return float((d <= RADIUS).mean())


def oracle_denoiser(policy, layout: np.ndarray):
    """The exact ε(x, t) of the probe's data for one ``layout`` ``(K, 3)``, in ``policy``'s space.

    Given the observation, a training target is one of the demonstrations' windows for this
    layout: a reach to one of its points, starting at any frame the trainer may start a window
    at (:func:`itps_jax.train.window_starts`), all equally likely. Its posterior mean given the
    noised plan ``x`` at step ``t`` is a softmax over those windows, which this returns as the ε
    it implies under ``policy.schedule``. Only ``policy``'s config and statistics are used.
    """
    c = policy.config
    reach = _reaches(np.asarray(layout, np.float64))                          # (K, L, 4)
    starts = window_starts(np.array([reach.shape[1]]), c.horizon)
    idx = starts[:, None] + np.arange(c.horizon)[None, :]                     # (S, H)
    windows = reach[:, idx].reshape(-1, c.horizon, reach.shape[-1])           # (K*S, H, 4)
    plans = jnp.asarray(policy.normalize_action(jnp.asarray(windows, jnp.float32)))
    abar = policy.schedule.alphas_cumprod

    def eps(x, t):
        a = abar[t]
        d2 = jnp.sum((x[:, None] - jnp.sqrt(a) * plans[None]) ** 2, axis=(-1, -2))       # (B, K*S)
        x0 = jnp.einsum("bn,nhd->bhd", jax.nn.softmax(-d2 / (2.0 * (1.0 - a)), axis=-1), plans)
        return (x - jnp.sqrt(a) * x0) / jnp.sqrt(1.0 - a)

    return eps


def oracle_policy(config, data: dict[str, np.ndarray]):
    """A weightless :class:`itps_jax.DiffusionPolicy` carrying ``config`` and ``data``'s statistics.

    It is what :func:`oracle_denoiser` and :func:`evaluate` read (config, schedule, normalisation);
    it has no network, so only ``evaluate(..., oracle=True)`` can sample from it.
    """
    return itps_jax.DiffusionPolicy(params=None, stats=compute_stats(data, config), config=config)


def _oracle_plans(policy, layout: np.ndarray, key: jax.Array, batch: int) -> np.ndarray:
    c = policy.config
    ts = inference_timesteps(c.num_train_timesteps, c.num_inference_steps)
    n = len(ts)
    shape = (batch, c.horizon, c.action_dim)
    x, _ = sample(oracle_denoiser(policy, layout), None, policy.schedule, jax.random.normal(key, shape),
                  jnp.asarray(ts), jnp.zeros(n), jnp.zeros((n, 0) + shape), c.num_train_timesteps // c.num_inference_steps)
    return np.asarray(policy.action_slice(policy.unnormalize_action(x)))


def evaluate(policy, cubes: int, n_states: int, batch: int, seed: int = 1, oracle: bool = False) -> dict:
    """The probe's measures for ``policy`` on ``n_states`` new layouts (see the module docstring).

    With ``oracle``, the plans come from :func:`oracle_denoiser` instead of ``policy``'s U-Net
    (the same DDIM loop as ``steer``'s RS, without the network).
    """
    rng = np.random.default_rng(seed)
    state = np.tile(np.r_[np.asarray(HOME), 0.0], (policy.config.n_obs_steps, 1)).astype(np.float32)
    hit, dist, distinct = [], [], []
    for i, layout in enumerate(_layouts(rng, n_states, cubes)):
        key = jax.random.key(seed * 100_003 + i)
        obs = {"observation.state": state,
               "observation.environment_state": np.tile(layout.reshape(-1), (policy.config.n_obs_steps, 1)).astype(np.float32)}
        if oracle:
            plans = _oracle_plans(policy, layout, key, batch)
        else:
            plans = np.asarray(itps_jax.steer(policy, None, "rs", obs=obs, key=key, batch_size=batch).actions)
        d = np.linalg.norm(plans[:, -1, None, :2] - layout[None, :, :2], axis=-1)   # (B, K)
        near = d.min(1) <= RADIUS
        hit.append(near.mean())
        dist.append(d.min(1).mean())
        distinct.append(len(set(d.argmin(1)[near].tolist())))
    return {"hit": float(np.mean(hit)), "chance": chance_hit(cubes), "mean_end_distance_m": float(np.mean(dist)),
            "distinct_points_reached": float(np.mean(distinct))}


def main(argv=None) -> dict:
    """CLI entry point; returns what it writes to ``probe.json``."""
    ap = argparse.ArgumentParser(prog="python -m experiments.choice_probe", description=__doc__.splitlines()[0])
    ap.add_argument("--cubes", type=int, default=4)
    ap.add_argument("--episodes", type=int, default=2048)
    ap.add_argument("--steps", type=int, default=3000)
    ap.add_argument("--batch", type=int, default=64, help="training batch")
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument("--prediction-type", choices=PREDICTION_TYPES, default="epsilon")
    ap.add_argument("--down-dims", default="32,64,128")
    ap.add_argument("--step-embed", type=int, default=64)
    ap.add_argument("--n-groups", type=int, default=8)
    ap.add_argument("--object-tokens", action="store_true",
                    help="the U-Net also attends to the points as per-object tokens (DiffusionConfig.object_tokens)")
    ap.add_argument("--n-states", type=int, default=12)
    ap.add_argument("--samples", type=int, default=32, help="plans per evaluation state")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=Path("results/choice_probe"))
    ap.add_argument("--oracle", action="store_true",
                    help="train nothing; sample the task's exact denoiser through the same reverse loop")
    ap.add_argument("--fast-compile", action="store_true", help=argparse.SUPPRESS)  # CI
    args = ap.parse_args(argv)

    t0 = time.perf_counter()
    data = make_dataset(args.cubes, args.episodes, args.seed)
    dp = dp_config(down_dims=tuple(int(d) for d in args.down_dims.split(",")), diffusion_step_embed_dim=args.step_embed,
                   kernel_size=5, n_groups=args.n_groups, horizon=_HORIZON, n_obs_steps=2, n_action_steps=30,
                   num_inference_steps=10, prediction_type=args.prediction_type)
    dp = fit_to_data(dp, data)
    if args.object_tokens:
        dp = dataclasses.replace(dp, object_tokens=args.cubes)
    settings = {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()}
    if args.oracle:
        policy = oracle_policy(dp, data)
        report = {**device_info(), "settings": settings,
                  "results": evaluate(policy, args.cubes, args.n_states, args.samples, args.seed + 1, oracle=True)}
    else:
        cfg = TrainConfig(policy=dp, steps=args.steps, batch=args.batch, lr=args.lr, seed=args.seed,
                          log_every=max(1, args.steps // 10), ckpt_every=10 * args.steps, overwrite=True,
                          progress=False, fast_compile=args.fast_compile)
        policy = train(cfg, data, args.out / "run")
        t_train = time.perf_counter() - t0
        log = [json.loads(line) for line in (args.out / "run" / "log.jsonl").read_text().splitlines()]
        report = {**device_info(), "settings": settings, "final_loss": log[-1]["loss"], "train_s": round(t_train, 1),
                  "results": evaluate(policy, args.cubes, args.n_states, args.samples, args.seed + 1)}
    args.out.mkdir(parents=True, exist_ok=True)
    write_text(args.out / "probe.json", json.dumps(report, indent=2) + "\n")
    print(json.dumps(report["results"]))
    return report


if __name__ == "__main__":
    main()
