"""The command line: ``python -m itps_jax.train --policy dp --data demos.npz --out runs/dp``.

``--data`` is an ``.npz`` in the trainer's layout (``observation.state``, optional
``observation.environment_state``, ``action``, ``episode_ends``; see :mod:`itps_jax.train.data`)
or a scene's own demonstration file, which the scene registered as ``--scene`` converts to those
named arrays (:meth:`itps_jax.scenes.Scene.training_arrays`; the maze's by default). The policy's input and output shapes are taken from the data.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import shlex
import stat
import sys
from pathlib import Path
from typing import Mapping, Optional, Sequence

import jax
import numpy as np

from itps_jax.policies.configs import STATE_KEY
from itps_jax.scenes import load_scene
from itps_jax.schedules import PREDICTION_TYPES
from itps_jax.train.checkpoint import write_atomic
from itps_jax.train.config import TrainConfig, act_config, dp_config
from itps_jax.train.data import fit_to_data, load_demos
from itps_jax.train.loop import train
from itps_jax.train.run_folder import RunExistsError, prepare_out

__all__ = ["build_parser", "config_from_args", "load_training_data", "check_compile_cache", "main"]


def _int_list(text: str) -> tuple[int, ...]:
    try:
        return tuple(int(v) for v in text.split(",") if v.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers, got {text!r}") from None


def build_parser() -> argparse.ArgumentParser:
    """The ``python -m itps_jax.train`` argument parser."""
    p = argparse.ArgumentParser(
        prog="python -m itps_jax.train",
        description="Train a diffusion policy or ACT on demonstrations (npz) and export it.")
    p.add_argument("--policy", choices=("dp", "act"), required=True)
    p.add_argument("--data", type=Path, required=True,
                   help="npz with observation.state, [observation.environment_state], action and "
                        "episode_ends, or a scene's demonstration file (see --scene)")
    p.add_argument("--scene", default="maze2d",
                   help="registered scene whose training_arrays converts --data when it is not in "
                        "the trainer's layout (default: maze2d)")
    p.add_argument("--out", type=Path, required=True, help="output folder")
    run = p.add_argument_group("run")
    run.add_argument("--steps", type=int, default=20_000)
    run.add_argument("--batch", type=int, default=256)
    run.add_argument("--lr", type=float, default=None, help="peak lr (DP 1e-4, ACT 1e-5)")
    run.add_argument("--warmup", type=int, default=None, help="warm-up steps (DP 500, ACT 0)")
    run.add_argument("--lr-schedule", choices=("cosine", "constant"), default=None,
                     help="after warm-up (DP cosine, ACT constant)")
    run.add_argument("--weight-decay", type=float, default=None, help="(DP 1e-6, ACT 1e-4)")
    run.add_argument("--seed", type=int, default=0)
    run.add_argument("--ckpt-every", type=int, default=1000)
    run.add_argument("--log-every", type=int, default=100)
    run.add_argument("--ema", action=argparse.BooleanOptionalAction, default=None,
                     help="EMA of the weights, exported (default: on for DP, off for ACT)")
    run.add_argument("--max-seconds", type=float, default=None,
                     help="wall-clock budget from the start of training; stop, checkpoint and export "
                          "before exceeding it")
    run.add_argument("--stop-at", type=int, default=None, help="stop (checkpoint+export) at this step")
    start = run.add_mutually_exclusive_group()
    start.add_argument("--resume", action="store_true", help="continue from out/checkpoint if present")
    start.add_argument("--overwrite", action="store_true",
                       help="start over in an --out that already holds a run, deleting it")
    run.add_argument("--init-from", default=None,
                     help="start from these weights (a pretrained_model folder or shipped name, e.g. "
                          "maze2d_dp) and keep their normalisation statistics: fine-tuning")
    run.add_argument("--no-progress", action="store_true", help="no progress bar")
    run.add_argument("--fast-compile", action="store_true",
                     help="XLA backend optimisation off (CPU smoke runs: compiles faster, runs slower)")
    run.add_argument("--compile-cache", type=Path, default=None,
                     help="JAX persistent compilation cache folder (owned by you, writable by nobody "
                          "else): a resumed invocation that finds it skips recompiling the train step")
    dp = p.add_argument_group("diffusion policy")
    dp.add_argument("--down-dims", type=_int_list, default=(64, 128, 256))
    dp.add_argument("--step-embed", type=int, default=128)
    dp.add_argument("--kernel", type=int, default=5)
    dp.add_argument("--n-groups", type=int, default=8)
    dp.add_argument("--horizon", type=int, default=64)
    dp.add_argument("--n-obs-steps", type=int, default=2)
    dp.add_argument("--n-action-steps", type=int, default=None, help="DP 63, ACT = --chunk")
    dp.add_argument("--num-inference-steps", type=int, default=10)
    dp.add_argument("--prediction-type", choices=PREDICTION_TYPES, default="epsilon",
                    help="what the U-Net predicts: the noise (the ITPS and LeRobot default) or the clean plan")
    dp.add_argument("--object-tokens", type=int, default=0,
                    help="split the environment state into this many per-object tokens the U-Net attends to "
                         "(an itps_jax extension that LeRobot cannot load; 0: LeRobot's U-Net)")
    act = p.add_argument_group("ACT")
    act.add_argument("--dim-model", type=int, default=512)
    act.add_argument("--n-heads", type=int, default=8)
    act.add_argument("--ff", type=int, default=3200)
    act.add_argument("--enc-layers", type=int, default=4)
    act.add_argument("--dec-layers", type=int, default=1)
    act.add_argument("--vae-layers", type=int, default=4)
    act.add_argument("--latent-dim", type=int, default=32)
    act.add_argument("--chunk", type=int, default=100)
    act.add_argument("--kl-weight", type=float, default=10.0)
    act.add_argument("--dropout", type=float, default=0.1)
    return p


def config_from_args(args: argparse.Namespace, data: Optional[Mapping[str, np.ndarray]] = None) -> TrainConfig:
    """The :class:`TrainConfig` a parsed command line describes.

    With ``data``, the policy's input and output shapes are the data's
    (:func:`itps_jax.train.fit_to_data`); without, the maze's.
    """
    if args.policy == "dp":
        policy = dp_config(
            down_dims=args.down_dims, diffusion_step_embed_dim=args.step_embed, kernel_size=args.kernel,
            n_groups=args.n_groups, horizon=args.horizon, n_obs_steps=args.n_obs_steps,
            n_action_steps=63 if args.n_action_steps is None else args.n_action_steps,
            num_inference_steps=args.num_inference_steps, prediction_type=args.prediction_type)
    else:
        policy = act_config(
            chunk_size=args.chunk, n_action_steps=args.n_action_steps, dim_model=args.dim_model,
            n_heads=args.n_heads, dim_feedforward=args.ff, n_encoder_layers=args.enc_layers,
            n_decoder_layers=args.dec_layers, n_vae_encoder_layers=args.vae_layers,
            latent_dim=args.latent_dim, kl_weight=args.kl_weight, dropout=args.dropout)
    if data is not None:
        policy = fit_to_data(policy, data)
    if args.policy == "dp" and args.object_tokens:  # after the shapes: the tokens split the data's env state
        policy = dataclasses.replace(policy, object_tokens=args.object_tokens)
    return TrainConfig(
        policy=policy, steps=args.steps, batch=args.batch, lr=args.lr, warmup_steps=args.warmup,
        lr_schedule=args.lr_schedule, weight_decay=args.weight_decay, ema=args.ema, seed=args.seed,
        ckpt_every=args.ckpt_every, log_every=args.log_every, max_seconds=args.max_seconds,
        stop_at=args.stop_at, resume=args.resume, overwrite=args.overwrite, progress=not args.no_progress,
        fast_compile=args.fast_compile, init_from=args.init_from)


def load_training_data(path, scene: str = "maze2d") -> dict[str, np.ndarray]:
    """An ``.npz`` of demonstrations in the trainer's layout.

    A file already in that layout (it has ``observation.state``) is returned as read; any other
    is converted by the registered scene ``scene`` (:meth:`itps_jax.scenes.Scene.training_arrays`).

    Raises:
      FileNotFoundError, IsADirectoryError, ValueError: ``path`` is not a whole ``.npz`` of arrays
        (:func:`itps_jax.train.load_demos`, naming the file).
      ValueError: no scene is registered as ``scene``.
    """
    data = load_demos(path)
    if STATE_KEY in data:
        return data
    return load_scene(scene).training_arrays(data)


def check_compile_cache(path) -> Path:
    """Creates (mode 0700) or checks a persistent compilation cache folder.

    JAX loads compiled executables from that folder and runs them, so whoever can write there can
    run code as this process: the folder must be owned by the current user and writable by
    nobody else.

    Raises:
      PermissionError: the folder is owned by another user or writable by group or others.
      NotADirectoryError: the path exists and is not a folder.
    """
    path = Path(path)
    if not path.exists():
        path.mkdir(mode=0o700, parents=True)
    if not path.is_dir():
        raise NotADirectoryError(f"--compile-cache {path} is not a folder.")
    st = os.stat(path)
    if st.st_uid != os.geteuid():
        raise PermissionError(
            f"--compile-cache {path} is owned by uid {st.st_uid}, not you (uid {os.geteuid()}): JAX would run "
            "compiled code that another user can place there. Use a folder of your own.")
    if st.st_mode & (stat.S_IWGRP | stat.S_IWOTH):
        raise PermissionError(
            f"--compile-cache {path} is writable by {'group and others' if st.st_mode & stat.S_IWOTH else 'its group'} "
            f"(mode {stat.S_IMODE(st.st_mode):o}): JAX would run compiled code that they can place there. "
            f"Use `chmod go-w {path}` or another folder.")
    return path


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Entry point of ``python -m itps_jax.train``; returns the exit status."""
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        data = load_training_data(args.data, args.scene)
        cfg = config_from_args(args, data)
        if args.compile_cache is not None:
            check_compile_cache(args.compile_cache)
        # Before command.txt is touched: a refused start leaves the earlier run as it was.
        prepare_out(args.out, args.resume, args.overwrite)
    # OSError: a missing or unreadable --data, a folder as --data, an --out that cannot be made.
    except (TypeError, ValueError, KeyError, OSError, RunExistsError) as e:
        parser.error(str(e))
    if args.compile_cache is not None:
        # Process-wide by nature; set before anything compiles.
        jax.config.update("jax_compilation_cache_dir", str(args.compile_cache))
    command = shlex.join(["python", "-m", "itps_jax.train", *argv]) + "\n"
    cmd_path = args.out / "command.txt"
    # A resumed run appends its command, so the file lists every invocation that built the model.
    previous = cmd_path.read_text() if args.resume and cmd_path.is_file() else ""
    write_atomic(cmd_path, (previous + command).encode())
    train(cfg, data, args.out)
    print(f"Exported {args.out / 'pretrained_model'}")
    return 0
