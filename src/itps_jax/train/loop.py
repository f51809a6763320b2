"""The training loop: :func:`train` runs a :class:`TrainConfig` on a dataset and exports it.

Design for speed on an accelerator: the dataset lives on the device, windows are gathered inside
the compiled step (one jitted function, state buffers donated), and steps are dispatched
asynchronously with the loss summed on the device, so the host waits for the device only once
every ``log_every`` steps. (A ``lax.fori_loop`` over steps was measured 2-3x slower per step on
XLA:CPU, so the loop stays in Python.) The batch is sharded over all ``jax.devices()`` (or the
``devices`` given to :func:`train`) along a ``"batch"`` mesh axis; parameters are replicated.

Determinism: step ``s`` draws its batch and noise from ``fold_in(key, s)``, so a run that is killed
and resumed from its checkpoint ends bit-for-bit where an uninterrupted run ends (on the same
device count and backend).
"""

from __future__ import annotations

import functools
import json
import math
import sys
import time
import warnings
from pathlib import Path
from typing import Any, Mapping, Optional, Sequence

import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from itps_jax.checkpoints import load_pretrained
from itps_jax.train.checkpoint import CKPT_META, export_pretrained, load_checkpoint, read_index, save_checkpoint
from itps_jax.train.config import TrainConfig, compiler_options
from itps_jax.train.data import (check_demos, compute_stats, data_hash, gather_windows, sample_weights, weighted_starts,
                                 window_lengths, window_starts)
from itps_jax.train.losses import Policy, loss_fn, make_policy
from itps_jax.train.optim import ema_decay, lr_at, make_optimizer
from itps_jax.train.run_folder import CKPT_DIR, EXPORT_DIR, LOG_NAME, plot_losses, prepare_out, truncate_log
from itps_jax.train.state import init_state, param_layout, place, state_from_tree, state_to_tree

__all__ = ["train"]


def _mesh(devices: Sequence[jax.Device]) -> Mesh:
    """1-D ``"batch"`` mesh over ``devices``."""
    return Mesh(np.asarray(devices), ("batch",))


def _differing_keys(a: Mapping[str, Any], b: Mapping[str, Any]) -> list[str]:
    """Sorted keys whose values differ between two JSON-ready dicts, compared as JSON reads them
    back (tuples as lists), so a dict read from a file compares equal to the one that wrote it."""
    a, b = json.loads(json.dumps(a)), json.loads(json.dumps(b))
    return sorted(k for k in set(a) | set(b) if a.get(k) != b.get(k))


def _init_policy(cfg: TrainConfig) -> Optional[Policy]:
    """The policy ``cfg.init_from`` names, checked against ``cfg.policy`` (None without one)."""
    if cfg.init_from is None:
        return None
    policy = load_pretrained(cfg.init_from)
    want = {"type": cfg.kind, **cfg.policy.to_dict()}
    have = {"type": policy.config.policy_type, **policy.config.to_dict()}
    diff = _differing_keys(want, have)
    if diff:
        raise ValueError(f"init_from={cfg.init_from!r} has a different policy config: {diff} "
                         f"(this run {[want.get(k) for k in diff]}, the weights {[have.get(k) for k in diff]}).")
    return policy


def _check_resume(meta: Mapping[str, Any], cfg: TrainConfig, digest: str, n_dev: int) -> None:
    """Refuses to continue a checkpoint whose arithmetic differs from this run's."""
    diff = _differing_keys(meta.get("train_config_math", {}), cfg.math_key().to_dict())
    if diff:
        raise ValueError(f"--resume: the checkpoint was trained with different settings: {diff}. "
                         "Pass the original flags (see command.txt) or use a new --out.")
    if meta.get("data_sha256") != digest:
        raise ValueError("--resume: the demonstration data differ from the checkpoint's.")
    if meta.get("n_devices") != n_dev:
        warnings.warn(f"Resuming a {meta.get('n_devices')}-device checkpoint on {n_dev} devices: "
                      "training continues, but not bit-identically to an uninterrupted run.")


def _check_shapes(cfg: TrainConfig, frames: Mapping[str, np.ndarray]) -> None:
    """The policy's inputs and output must be the dataset's keys, with its widths."""
    c = cfg.policy
    want = {**{k: tuple(c.input_shapes[k]) for k in c.input_keys}, **{k: tuple(v) for k, v in c.output_shapes.items()}}
    have = {k: (int(v.shape[1]),) for k, v in frames.items()}
    bad = [f"{k}: policy {want.get(k)}, data {have.get(k)}" for k in sorted(set(want) | set(have))
           if want.get(k) != have.get(k)]
    if bad:
        raise ValueError("The policy config does not fit the data (build it with fit_to_data(config, data)): "
                         + "; ".join(bad) + ".")


def _device_dataset(cfg: TrainConfig, data: Mapping[str, np.ndarray], sharding, stats=None):
    """Validates the demonstrations; returns ``(on-device dataset, host stats, data hash)``.

    ``stats`` (a fine-tuned policy's) replace the statistics of ``data`` when given."""
    frames, ends = check_demos(data)
    _check_shapes(cfg, frames)
    length = max(window_lengths(cfg.policy))
    starts = window_starts(ends, length)
    if starts.size == 0:
        raise ValueError(f"No episode is at least {length} frames long; nothing to train on.")
    weights = sample_weights(data)
    starts = weighted_starts(starts, weights)
    if stats is None:
        stats = compute_stats(frames, cfg.policy)
    dataset = place({"frames": frames, "starts": starts, "stats": stats}, sharding)
    return dataset, stats, data_hash(frames, ends, weights)


@functools.lru_cache(maxsize=16)
def _compiled_step(cfg: TrainConfig, devices: tuple):
    """The jitted ``step(state, loss_sum, consts, data, key) -> (state, loss_sum + loss)``.

    One optimiser step: draw the batch on the device, differentiate the loss, update the
    parameters and the EMA. ``state`` and ``loss_sum`` are donated, so the update happens in
    place on accelerators; the loss accumulates on the device and is read once per log block.
    Cached on the config's arithmetic (:meth:`TrainConfig.arith_key`) and the devices (a tuple,
    which is also the mesh), so repeated :func:`train` calls in one process (resume, tests)
    compile once.
    """
    mesh = _mesh(devices)
    repl = NamedSharding(mesh, PartitionSpec())
    by_batch = NamedSharding(mesh, PartitionSpec("batch"))
    optimizer = make_optimizer(cfg)
    layout = param_layout(cfg.policy)
    loss_of = loss_fn(cfg.policy)
    length = max(window_lengths(cfg.policy))

    def shard(x):
        # Per-sample arrays split over the devices; XLA then all-reduces the gradient.
        return jax.lax.with_sharding_constraint(x, by_batch)

    def step(state, loss_sum, consts, data, base_key):
        key = jax.random.fold_in(base_key, state["step"])
        k_batch, k_loss = jax.random.split(key)
        window = jax.tree_util.tree_map(
            shard, gather_windows(data["frames"], data["starts"], k_batch, cfg.batch, length))

        def objective(params):
            policy = make_policy(cfg.policy, {"params": layout.unravel(params), **consts}, data["stats"])
            return loss_of(policy, window, k_loss, shard)

        loss, grads = jax.value_and_grad(objective)(state["params"])
        updates, opt_state = optimizer.update(grads, state["opt_state"], state["params"])
        params = optax.apply_updates(state["params"], updates)
        new = {"step": state["step"] + 1, "params": params, "opt_state": opt_state}
        if "ema" in state:
            d = ema_decay(new["step"], cfg)
            new["ema"] = d * state["ema"] + (1.0 - d) * params
        return new, loss_sum + loss

    return jax.jit(step, in_shardings=repl, out_shardings=repl, donate_argnums=(0, 1),
                   compiler_options=compiler_options(cfg))


def _start_state(cfg: TrainConfig, out: Path, digest: str, n_dev: int, init: Optional[Policy] = None):
    """``(state, consts, base_key, prior_time)``: fresh (from ``init``'s weights when given), or
    restored from ``out/checkpoint``."""
    ckpt_dir, log_path = out / CKPT_DIR, out / LOG_NAME
    resuming = cfg.resume and (ckpt_dir / CKPT_META).is_file()
    if resuming:  # refuse a mismatched run before spending time on compilation
        _check_resume(read_index(ckpt_dir), cfg, digest, n_dev)
    base_key = jax.random.key(cfg.seed)
    state, consts = init_state(cfg, jax.random.fold_in(base_key, 0))
    if resuming:
        # Restoring into the fresh structure keeps optax's state types (named tuples) intact.
        template, layout = jax.device_get(state), param_layout(cfg.policy)
        tree, base_key, meta = load_checkpoint(ckpt_dir, state_to_tree(template, layout))
        state = state_from_tree(tree, template, layout)
        return state, consts, base_key, truncate_log(log_path, meta["step"])
    if cfg.resume:
        print(f"No checkpoint in {ckpt_dir}; starting from scratch.", file=sys.stderr)
    if init is not None:
        weights = jax.tree_util.tree_map(lambda x: jnp.asarray(x, jnp.float32), init.params["params"])
        params = param_layout(cfg.policy).ravel(weights)
        state = {**state, "params": params, **({"ema": params} if "ema" in state else {})}
    log_path.unlink(missing_ok=True)
    return state, consts, base_key, 0.0


def train(cfg: TrainConfig, data: Mapping[str, np.ndarray], out,
          devices: Optional[Sequence[jax.Device]] = None) -> Policy:
    """Trains a policy on demonstrations and exports it.

    Args:
      cfg: the run's :class:`TrainConfig`; its policy's shapes must fit ``data``
        (:func:`itps_jax.train.fit_to_data`).
      data: ``observation.state`` (N, d_s), optionally ``observation.environment_state``
        (N, d_e), ``action`` (N, d_a) and ``episode_ends`` (E,); other keys are ignored.
      out: output folder (layout in :mod:`itps_jax.train.run_folder`). A folder that already
        holds a run is refused unless ``cfg.resume`` or ``cfg.overwrite``.
      devices: the devices the batch is split over (default: all of ``jax.devices()``); e.g.
        ``jax.devices()[:1]`` trains on one device of a multi-device host. Not part of the
        config: the device count is recorded in the checkpoint (``n_devices``) instead.

    Returns:
      The trained float32 policy (EMA weights when ``cfg.ema``) with the data's statistics; the
      same weights are written in float16 to ``out/pretrained_model``.

    Example:
      >>> from itps_jax.scenes import load_scene
      >>> data = load_scene("maze2d").training_arrays(load_demos("demos.npz"))  # doctest: +SKIP
      >>> policy = fit_to_data(dp_config(down_dims=(16, 32), horizon=16, n_action_steps=15), data)
      >>> policy = train(TrainConfig(policy=policy, steps=200, batch=64), data, "runs/dp")  # doctest: +SKIP
    """
    t_start = time.monotonic()
    cfg, out = cfg.resolved(), Path(out)
    devices = tuple(jax.devices() if devices is None else devices)
    if not devices or len(set(devices)) != len(devices):
        raise ValueError(f"devices must be a non-empty sequence of distinct devices, got {devices}.")
    if cfg.batch % len(devices):
        raise ValueError(f"batch ({cfg.batch}) must be divisible by the number of devices ({len(devices)}).")
    repl = NamedSharding(_mesh(devices), PartitionSpec())
    init = _init_policy(cfg)
    init_stats = None if init is None else jax.tree_util.tree_map(np.asarray, init.stats)
    dataset, stats, digest = _device_dataset(cfg, data, repl, init_stats)
    # After the inputs are checked: a bad call must not delete the run --overwrite replaces.
    prepare_out(out, cfg.resume, cfg.overwrite)
    state, consts, base_key, prior_time = _start_state(cfg, out, digest, len(devices), init)
    state, consts = place(state, repl), place(consts, repl)
    # The batch stream uses a key independent of the one that initialised the network.
    loop_key = jax.device_put(jax.random.fold_in(base_key, 1), repl)
    meta = {"train_config": cfg.to_dict(), "train_config_math": cfg.math_key().to_dict(),
            "data_sha256": digest, "n_devices": len(devices), "backend": jax.default_backend()}

    def checkpoint(s):
        tree = state_to_tree(jax.device_get(s), param_layout(cfg.policy))
        save_checkpoint(out / CKPT_DIR, tree, base_key, meta)

    step_fn = _compiled_step(cfg.arith_key(), devices)
    clock = lambda: prior_time + time.monotonic() - t_start  # noqa: E731
    with warnings.catch_warnings():
        # CPU cannot donate buffers; that costs memory there, not correctness.
        warnings.filterwarnings("ignore", message="Some donated buffers were not usable")
        state = _loop(cfg, step_fn, state, (consts, dataset, loop_key), out / LOG_NAME,
                      checkpoint, clock, t_start, repl)
    checkpoint(state)
    policy = _export_policy(cfg, state, consts, stats)
    export_pretrained(policy, out / EXPORT_DIR, dtype=np.float16)
    plot_losses(out / LOG_NAME, out / "loss.png")
    return policy


def _export_policy(cfg: TrainConfig, state: dict, consts: dict, stats: dict) -> Policy:
    packed = jax.device_get(state["ema"] if "ema" in state else state["params"])
    variables = {"params": param_layout(cfg.policy).unravel(packed), **jax.device_get(consts)}
    variables = jax.tree_util.tree_map(jnp.asarray, variables)
    return make_policy(cfg.policy, variables, jax.tree_util.tree_map(jnp.asarray, stats))


def _next_stop(step: int, cfg: TrainConfig, end: int) -> int:
    """The next step at which to log, checkpoint or stop."""
    nxt = lambda every: (step // every + 1) * every  # noqa: E731
    return min(nxt(cfg.log_every), nxt(cfg.ckpt_every), end)


def _loop(cfg: TrainConfig, step_fn, state, args, log_path: Path, checkpoint, clock, t_start, sharding):
    """Runs steps until ``stop_at``/``steps`` or the time budget; logs and checkpoints on the way.

    Steps are dispatched asynchronously; the host waits for the device only when it reads the
    block's summed loss, once per ``log_every`` steps (and at checkpoints). ``sharding`` is the
    replicated sharding of the run's mesh (it places each block's loss accumulator).
    """
    step = int(jax.device_get(state["step"]))
    end = cfg.stop_at if cfg.stop_at is not None else cfg.steps
    sec_per_step, compiled = None, False
    bar = _progress(cfg, step)

    def over_budget(ahead: int) -> bool:
        if cfg.max_seconds is None:
            return False
        projected = time.monotonic() - t_start + ahead * (sec_per_step or 0.0)
        return projected > cfg.max_seconds

    try:
        with open(log_path, "a") as log:
            while step < end:
                n = _next_stop(step, cfg, end) - step
                # Stop before a block that would overrun the budget, not only after one.
                if over_budget(n):
                    print(f"Wall-clock budget reached at step {step}.", file=sys.stderr)
                    break
                t0 = time.monotonic()
                loss_sum = jax.device_put(np.zeros((), np.float32), sharding)
                for _ in range(n):
                    state, loss_sum = step_fn(state, loss_sum, *args)
                loss = float(loss_sum) / n  # the one host sync per block
                step += n
                # The first block includes compilation; later ones estimate the step time.
                sec_per_step = (time.monotonic() - t0) / n if compiled else None
                compiled = True
                record = {"step": step, "loss": loss, "lr": float(lr_at(step - 1, cfg, np)),
                          "time_s": round(clock(), 3)}
                log.write(json.dumps(record) + "\n")
                log.flush()
                bar.update(n)
                bar.set_postfix(loss=f"{loss:.4g}", lr=f"{record['lr']:.2e}")
                if not math.isfinite(loss):
                    raise FloatingPointError(f"Training loss is {loss} at step {step}.")
                if step % cfg.ckpt_every == 0 and step < end:
                    checkpoint(state)
    finally:
        bar.close()
    return state


def _progress(cfg: TrainConfig, initial: int):
    from tqdm.auto import tqdm

    return tqdm(total=cfg.steps, initial=initial, disable=not cfg.progress, dynamic_ncols=True,
                desc=f"train {cfg.kind}", unit="step")
