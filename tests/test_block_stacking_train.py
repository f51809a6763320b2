"""Training a block-stacking DP with the trainer's command line on the shipped small demonstrations,
and steering the exported policy with a 3-D sketch."""

from __future__ import annotations

import json
from pathlib import Path

import jax
import numpy as np
import pytest

import itps_jax
from envs.block_stacking.demos import DECISION_WEIGHT, decision_frames, load_demos, training_arrays
from envs.block_stacking.planner import MOVE_SEGMENTS, MOVE_STEPS
from itps_jax.scenes import load_scene
from itps_jax.train import main

pytestmark = pytest.mark.slow  # training runs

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
    assert "sample_weight" not in training_arrays(raw, decision_weight=1)
    with pytest.raises(KeyError, match="actions"):
        training_arrays({k: v for k, v in raw.items() if k != "actions"})
    with pytest.raises(ValueError, match="decision_weight"):
        training_arrays(raw, decision_weight=0)
    with pytest.raises(ValueError, match="observations"):
        training_arrays({**raw, "observations": raw["observations"][:, :30]})


def test_decision_frames_are_where_the_motion_does_not_tell():
    """Decision frames: from a release until 3 steps into the next transfer to a cube, and from a
    grasp until 3 steps into the transfer to the destination; weighted in the training arrays."""
    raw = load_demos(DEMOS)
    ends = raw["episode_ends"]
    mask = decision_frames(ends)
    first = mask[:ends[0]]
    assert first.size % MOVE_STEPS == 0 and first.sum() == 24 * (first.size // MOVE_STEPS)
    begin = {name: sum(n for _, n, _ in MOVE_SEGMENTS[:i]) for i, (name, _, _) in enumerate(MOVE_SEGMENTS)}
    assert first[0:3].all() and not first[3]                                  # from rest, 3 steps
    assert first[begin["close"]:begin["to_target"] + 3].all() and not first[begin["to_target"] + 3]
    assert not first[begin["descend"]:begin["close"]].any()                   # above the cube: it shows
    assert first[begin["open"]:MOVE_STEPS].all() and not first[begin["open"] - 1]
    # Every episode starts with a decision (the episodes are whole moves).
    starts = np.concatenate([[0], ends[:-1]])
    assert mask[starts].all()
    # The physics confirms the rule: when the last marked window of a transfer is observed, the
    # gripper has covered at most an eighth of the transfer's horizontal distance.
    obs = raw["observations"]
    for seg in ("to_source", "to_target"):
        t0 = starts[:, None] + MOVE_STEPS * np.arange(len(raw["src"][0]))[None] + begin[seg]
        t0 = t0.ravel()
        seen = np.linalg.norm(obs[t0 + 3, :2] - obs[t0, :2], axis=1)
        whole = np.linalg.norm(obs[t0 + 13, :2] - obs[t0, :2], axis=1)
        long = whole > 0.02
        assert long.sum() > 50 and (seen[long] / whole[long]).max() < 1 / 8
    weights = training_arrays(raw)["sample_weight"]
    np.testing.assert_array_equal(weights, np.where(mask, DECISION_WEIGHT, 1))
    with pytest.raises(ValueError, match="whole moves"):
        decision_frames(np.array([MOVE_STEPS + 1]))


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
    trial = scene.tasks["pick"].load_trials()[0]
    out = itps_jax.steer(policy, itps_jax.Sketch(trial.sketch), method="gd",
                         obs=scene.tasks["pick"].observation(trial, policy), key=jax.random.key(0), batch_size=4,
                         num_inference_steps=3)
    actions = np.asarray(out.actions)
    assert actions.shape == (4, 8, 4) and np.isfinite(actions).all()


def test_folding_the_quaternion_inputs_keeps_the_policy_for_upright_cubes():
    """scripts/fold_block_stacking_inputs.py: a DP observing centres and quaternions (28) becomes
    one observing centres (12) that acts the same when the cubes are upright."""
    import importlib.util
    import types

    import jax

    from benchmarks.runner import tiny_policies

    path = Path(__file__).resolve().parents[1] / "scripts" / "fold_block_stacking_inputs.py"
    spec = importlib.util.spec_from_file_location("fold_block_stacking_inputs", path)
    fold_mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(fold_mod)
    scene = load_scene("block_stacking")
    wide = types.SimpleNamespace(world=scene.world, policies=scene.policies, tasks={"pick": types.SimpleNamespace(
        input_dims={"observation.state": 4, "observation.environment_state": 28})})
    old = tiny_policies(wide, seed=3)["dp"]
    new = fold_mod.fold(old)
    assert dict(new.config.input_shapes)["observation.environment_state"] == (12,)
    rng = np.random.default_rng(0)
    centres = rng.uniform(-0.15, 0.15, (2, 12)).astype(np.float32)
    upright = np.tile(np.tile([1.0, 0.0, 0.0, 0.0], 4), (2, 1)).astype(np.float32)
    state = rng.uniform(-0.1, 0.2, (2, 4)).astype(np.float32)
    kw = dict(method="rs", key=jax.random.key(0), batch_size=3, num_inference_steps=4)
    a = itps_jax.steer(old, None, obs={"observation.state": state,
                                       "observation.environment_state": np.concatenate([centres, upright], -1)}, **kw)
    b = itps_jax.steer(new, None, obs={"observation.state": state, "observation.environment_state": centres}, **kw)
    np.testing.assert_allclose(np.asarray(b.actions), np.asarray(a.actions), atol=1e-5)
    # Tilted cubes are what the folded policy no longer sees: the original's outputs change.
    tilted = upright.copy()
    tilted[:, 1] = 0.5
    c = itps_jax.steer(old, None, obs={"observation.state": state,
                                       "observation.environment_state": np.concatenate([centres, tilted], -1)}, **kw)
    assert np.abs(np.asarray(c.actions) - np.asarray(a.actions)).max() > 1e-4
    with pytest.raises(ValueError, match="centres and quaternions"):
        fold_mod.fold(new)
