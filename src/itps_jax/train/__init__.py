"""Behaviour-cloning training of diffusion policies and ACT from any scene's demonstrations.

Run as ``python -m itps_jax.train --policy dp --data demos.npz --out runs/dp`` or call
:func:`train`. A dataset is a set of named per-frame arrays (``observation.state``, optional
``observation.environment_state``, ``action``) with ``episode_ends``; a scene converts its own
demonstrations into it (the maze: :func:`envs.maze2d.demos.training_arrays`), and
:func:`fit_to_data` gives a policy config the data's shapes.

Modules, one job each:

* :mod:`~itps_jax.train.config`: :class:`TrainConfig` and the maze recipes :func:`dp_config`,
  :func:`act_config`;
* :mod:`~itps_jax.train.data`: datasets, windows inside episodes, normalisation statistics;
* :mod:`~itps_jax.train.losses`: :func:`dp_loss`, :func:`act_loss`;
* :mod:`~itps_jax.train.optim`: learning-rate schedule, optimiser, EMA;
* :mod:`~itps_jax.train.state`: the packed training state and its checkpoint layout;
* :mod:`~itps_jax.train.checkpoint`: atomic writes, verified checkpoints, the export;
* :mod:`~itps_jax.train.run_folder`: the output folder, its guard, cleanup and log;
* :mod:`~itps_jax.train.loop`: :func:`train`;
* :mod:`~itps_jax.train.cli`: the command line.

Example:
  >>> from itps_jax.scenes import load_scene
  >>> data = load_scene("maze2d").training_arrays(load_demos("demos.npz"))  # doctest: +SKIP  # doctest: +SKIP
  >>> cfg = TrainConfig(policy=fit_to_data(dp_config(), data), steps=200)  # doctest: +SKIP
  >>> policy = train(cfg, data, "runs/dp")  # doctest: +SKIP
"""

from itps_jax.train.checkpoint import export_pretrained, load_checkpoint, save_checkpoint, write_atomic
from itps_jax.train.cli import build_parser, check_compile_cache, config_from_args, load_training_data, main
from itps_jax.train.config import TrainConfig, act_config, dp_config
from itps_jax.train.data import (check_demos, compute_stats, fit_to_data, gather_windows, load_demos, sample_weights,
                                 weighted_starts, window_lengths, window_starts)
from itps_jax.train.loop import train
from itps_jax.train.losses import act_loss, dp_loss, init_variables
from itps_jax.train.optim import ema_decay, lr_at, make_optimizer
from itps_jax.train.run_folder import RunExistsError, plot_losses, read_log, remove_temp_files
from itps_jax.train.state import (ParamLayout, checkpoint_template, init_state, param_layout, state_from_tree,
                                  state_to_tree)

__all__ = [
    "TrainConfig",
    "train",
    "main",
    "dp_config",
    "act_config",
    "fit_to_data",
    "load_demos",
    "load_training_data",
    "check_demos",
    "window_lengths",
    "window_starts",
    "sample_weights",
    "weighted_starts",
    "gather_windows",
    "compute_stats",
    "lr_at",
    "ema_decay",
    "save_checkpoint",
    "load_checkpoint",
    "checkpoint_template",
    "export_pretrained",
    "write_atomic",
    "ParamLayout",
    "param_layout",
    "init_state",
    "init_variables",
    "state_to_tree",
    "state_from_tree",
    "make_optimizer",
    "dp_loss",
    "act_loss",
    "plot_losses",
    "read_log",
    "remove_temp_files",
    "RunExistsError",
    "build_parser",
    "config_from_args",
    "check_compile_cache",
]
