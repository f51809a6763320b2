"""Training a block-stacking DP with the trainer's command line on the shipped small demonstrations,
and steering the exported policy with a 3-D sketch."""

from __future__ import annotations

import json
from pathlib import Path

import jax
import numpy as np
import pytest

import itps_jax
from envs.block_stacking.demos import load_demos, training_arrays
from envs.scene import load_scene
from itps_jax.train import main

DEMOS = Path(__file__).resolve().parents[1] / "envs" / "block_stacking" / "data" / "demos_small.npz"


def test_training_arrays_split_the_saved_layout():
    raw = load_demos(DEMOS)
    arrays = training_arrays(raw)
    assert arrays["observation.state"].shape == (len(raw["observations"]), 4)
    assert arrays["observation.environment_state"].shape == (len(raw["observations"]), 12)
    np.testing.assert_array_equal(arrays["observation.state"], raw["observations"][:, :4])
    np.testing.assert_array_equal(arrays["observation.environment_state"], raw["observations"][:, 4:16])
    whole = training_arrays(raw, env_dim=28)["observation.environment_state"]
    np.testing.assert_array_equal(whole, raw["observations"][:, 4:])
    np.testing.assert_array_equal(arrays["action"], raw["actions"])
    np.testing.assert_array_equal(arrays["episode_ends"], raw["episode_ends"])
    with pytest.raises(KeyError, match="actions"):
        training_arrays({k: v for k, v in raw.items() if k != "actions"})
    with pytest.raises(ValueError, match="observations"):
        training_arrays({**raw, "observations": raw["observations"][:, :30]})


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    out = tmp_path_factory.mktemp("bs") / "run"
    main(["--policy", "dp", "--scene", "block_stacking", "--data", str(DEMOS), "--out", str(out),
          "--steps", "3", "--batch", "8", "--down-dims", "8,16", "--step-embed", "8", "--kernel", "3",
          "--n-groups", "4", "--horizon", "16", "--n-obs-steps", "2", "--n-action-steps", "8",
          "--log-every", "1", "--ckpt-every", "100", "--fast-compile", "--no-progress"])
    return out


def test_cli_trains_and_exports_a_block_stacking_dp(trained):
    losses = [json.loads(line)["loss"] for line in (trained / "log.jsonl").read_text().splitlines()]
    assert len(losses) == 3 and np.isfinite(losses).all()
    policy = itps_jax.load_pretrained(trained / "pretrained_model")
    cfg = policy.config
    assert dict(cfg.input_shapes) == {"observation.state": (4,), "observation.environment_state": (12,)}
    assert cfg.action_dim == 4 and cfg.horizon == 16 and cfg.n_obs_steps == 2


def test_exported_policy_steers_with_a_3d_sketch(trained):
    scene = load_scene("block_stacking")
    policy = itps_jax.load_pretrained(trained / "pretrained_model")
    trial = scene.load_trials()[0]
    out = itps_jax.steer(policy, itps_jax.Sketch(trial.sketch), method="gd",
                         obs=scene.observation(trial, policy), key=jax.random.key(0), batch_size=4,
                         num_inference_steps=3)
    actions = np.asarray(out.actions)
    assert actions.shape == (4, 8, 4) and np.isfinite(actions).all()
