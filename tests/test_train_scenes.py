"""Training from any scene's named arrays: the maze's conversion reproduces the trainer that
used positions for everything bit for bit, and a block-stacking-shaped dataset trains too.

The pinned values below were measured by running the trainer as it was before it learnt from
named arrays (positions as state, environment state and action), on the same synthetic maze
demonstrations, seed and tiny configs, on a 2-core CPU with ``fast_compile``.
"""

from __future__ import annotations

import hashlib
import json

import jax
import numpy as np
import pytest
from safetensors.numpy import load_file

from envs.maze2d.demos import load_demos as load_maze_demos
from envs.maze2d.demos import save_demos, training_arrays
from itps_jax import load_pretrained
from itps_jax.policies import ACTPolicy, DiffusionPolicy
from itps_jax.train import (TrainConfig, act_config, compute_stats, dp_config, fit_to_data, gather_windows,
                            load_training_data, main, train, window_starts)
from walks import random_walks  # tests/walks.py

pytestmark = pytest.mark.slow  # training runs

# Measured with the previous trainer (see the module docstring); float.hex of each logged loss.
# The losses were bit-identical on the host that recorded them; XLA's CPU code differs in the last
# bits between CPU models (an AMD EPYC gives the first DP loss 2e-7 lower), so they are compared
# to 1e-5, and the checkpoint's sha256 only where the losses match bit for bit.
OLD = {
    "windows": "39eecfbc62a825a0",
    "dp_min": ([-3.518627405166626, -8.16908073425293], [7.877195835113525, 5.523426532745361]),
    "act_mean_std": ([2.1298933029174805, 1.08644437789917], [2.155500888824463, 2.8827924728393555]),
    "dp_loss": ["0x1.1333540000000p+0", "0x1.477c6c0000000p+0", "0x1.32cf200000000p+0", "0x1.32b4cc0000000p+0"],
    "dp_ckpt_sha256": "4d3586bd765a08007aff76c419316a21aa4fa13fa7887947cea5865d57c03a3a",
    "act_loss": ["0x1.91865e0000000p+3", "0x1.9e025a0000000p+3", "0x1.35df600000000p+3", "0x1.f1bdb80000000p+2"],
    "act_ckpt_sha256": "9c03a40e3c67dc3103d48bc9dea6996e4289243e6bcba7ea17e7ad5030beadd4",
}

DP = dp_config(down_dims=(16, 32), diffusion_step_embed_dim=16, horizon=16, n_action_steps=15)
ACT = act_config(chunk_size=8, dim_model=32, n_heads=4, dim_feedforward=64, n_encoder_layers=1,
                 n_decoder_layers=1, n_vae_encoder_layers=1, latent_dim=8, dropout=0.1)


def maze_layout(seed=0, n_episodes=10) -> dict:
    """Synthetic demonstrations in the maze's saved layout (what ``save_demos`` writes)."""
    obs, vel, ends = random_walks(seed, n_episodes)
    act = np.clip(vel * 3.0, -1, 1).astype(np.float32)
    return {"observations": obs, "velocities": vel, "actions": act, "episode_ends": ends,
            "num_dropped": np.asarray(0, np.int64)}


def _state_sha256(path) -> str:
    tensors = load_file(next(path.glob("state-*.safetensors")))
    h = hashlib.sha256()
    for k in sorted(tensors):
        h.update(k.encode())
        h.update(np.ascontiguousarray(tensors[k]).tobytes())
    return h.hexdigest()


def _losses(out) -> list[float]:
    return [json.loads(line)["loss"] for line in (out / "log.jsonl").read_text().splitlines()]


@pytest.fixture(scope="module")
def maze_data(tmp_path_factory):
    path = tmp_path_factory.mktemp("maze") / "maze2d_demos.npz"
    save_demos(path, maze_layout())
    return training_arrays(load_maze_demos(path)), path


def test_maze_conversion_matches_the_previous_windows_and_stats(maze_data):
    data, path = maze_data
    assert set(data) == {"observation.state", "observation.environment_state", "action", "episode_ends"}
    assert load_training_data(path).keys() == data.keys()  # the CLI converts a maze file the same way
    starts = window_starts(data["episode_ends"], 16)
    sample = jax.jit(gather_windows, static_argnums=(3, 4))
    frames = {k: data[k] for k in ("observation.state", "observation.environment_state", "action")}
    win = jax.device_get(sample(frames, starts, jax.random.key(0), 64, 16))
    for k, w in win.items():
        assert hashlib.sha256(np.ascontiguousarray(w).tobytes()).hexdigest()[:16] == OLD["windows"], k
    dp, act = compute_stats(data, fit_to_data(DP, data)), compute_stats(data, fit_to_data(ACT, data))
    for key in frames:
        assert dp[key]["min"].tolist() == OLD["dp_min"][0] and dp[key]["max"].tolist() == OLD["dp_min"][1]
        assert act[key]["mean"].tolist() == OLD["act_mean_std"][0]
        assert act[key]["std"].tolist() == OLD["act_mean_std"][1]


@pytest.mark.parametrize("name,policy", [("dp", DP), ("act", ACT)])
def test_maze_training_matches_the_previous_trainer_bit_for_bit(maze_data, tmp_path, name, policy):
    data, _ = maze_data
    cfg = TrainConfig(policy=fit_to_data(policy, data), steps=4, batch=16, lr=1e-3, warmup_steps=1,
                      log_every=1, ckpt_every=100, progress=False, fast_compile=True, seed=3)
    assert cfg.policy == policy  # the maze's shapes are the recipes' defaults
    train(cfg, data, tmp_path)
    losses = _losses(tmp_path)
    old = [float.fromhex(x) for x in OLD[f"{name}_loss"]]
    np.testing.assert_allclose(losses, old, rtol=1e-5, atol=0)
    if losses == old:  # the recording host's arithmetic: the weights are bit-identical too
        assert _state_sha256(tmp_path / "checkpoint") == OLD[f"{name}_ckpt_sha256"]


def block_stacking(seed=0, n_episodes=6) -> dict:
    """Random arrays of a block-stacking scene's shapes: state = gripper xyz + grip (4),
    environment state = 4 block poses (position + quaternion, 28), action = xyz + grip (4)."""
    rng = np.random.default_rng(seed)
    lengths = rng.integers(30, 45, n_episodes)
    n = int(lengths.sum())
    # Smooth per-episode signals, so a few steps of training visibly reduce the loss.
    t = np.linspace(0, 1, n)[:, None]
    state = np.concatenate([np.sin(3 * t + rng.normal(size=(1, 3))), (t > 0.5).astype(float)], 1)
    return {"observation.state": state.astype(np.float32),
            "observation.environment_state": (np.cos(2 * t + rng.normal(size=(1, 28)))
                                              + 0.01 * rng.normal(size=(n, 28))).astype(np.float32),
            "action": np.roll(state, -1, 0).astype(np.float32),
            "episode_ends": np.cumsum(lengths).astype(np.int64)}


@pytest.mark.parametrize("kind", ["dp", "act"])
def test_block_stacking_shapes_train_and_export(tmp_path, kind):
    data = block_stacking()
    npz = tmp_path / "blocks.npz"
    np.savez(npz, **data)
    flags = (["--policy", "dp", "--down-dims", "16,32", "--step-embed", "16", "--horizon", "16",
              "--n-action-steps", "15", "--lr", "1e-3", "--warmup", "2"] if kind == "dp" else
             ["--policy", "act", "--dim-model", "32", "--n-heads", "4", "--ff", "64", "--enc-layers", "1",
              "--dec-layers", "1", "--vae-layers", "1", "--latent-dim", "8", "--chunk", "8", "--lr", "1e-3"])
    out = tmp_path / "run"
    assert main(flags + ["--data", str(npz), "--out", str(out), "--steps", "60", "--batch", "16",
                         "--log-every", "5", "--no-progress", "--fast-compile"]) == 0
    losses = np.array(_losses(out))
    assert len(losses) == 12 and np.all(np.isfinite(losses))
    assert losses[-3:].mean() < 0.8 * losses[:3].mean(), losses
    cfg = json.loads((out / "pretrained_model" / "config.json").read_text())  # LeRobot 0.4's layout
    assert {k: f["shape"] for k, f in cfg["input_features"].items()} == {
        "observation.state": [4], "observation.environment_state": [28]}
    assert {k: f["shape"] for k, f in cfg["output_features"].items()} == {"action": [4]}
    loaded = load_pretrained(out / "pretrained_model")
    assert dict(loaded.config.input_shapes) == {"observation.state": (4,), "observation.environment_state": (28,)}
    assert isinstance(loaded, DiffusionPolicy if kind == "dp" else ACTPolicy)
    for key, width in (("observation.state", 4), ("observation.environment_state", 28), ("action", 4)):
        for value in loaded.stats[key].values():
            assert value.shape == (width,), key
    # The statistics are each key's own, not a shared array's.
    mode = "min" if kind == "dp" else "mean"
    np.testing.assert_allclose(loaded.stats["observation.environment_state"][mode],
                               getattr(data["observation.environment_state"], mode)(0), rtol=1e-5)
    # The exported policy predicts 4-D actions from these observations (shapes only, no compile).
    n_obs = loaded.config.n_obs_steps
    obs = {"observation.state": np.zeros((3, n_obs, 4), np.float32),
           "observation.environment_state": np.zeros((3, n_obs, 28), np.float32)}
    if kind == "dp":
        x = jax.ShapeDtypeStruct((3, 16, 4), np.float32)
        pred = jax.eval_shape(lambda x: loaded.denoiser(loaded.global_cond(loaded.normalize_obs(obs)))(x, 50), x)
        assert pred.shape == (3, 16, 4)
    else:
        z = jax.ShapeDtypeStruct((3, loaded.config.latent_dim), np.float32)
        pred = jax.eval_shape(lambda z: loaded.predict(loaded.normalize_obs(obs), z), z)
        assert pred.shape == (3, 8, 4)


def test_policy_that_does_not_fit_the_data_is_refused(tmp_path):
    with pytest.raises(ValueError, match=r"observation.state: policy \(2,\), data \(4,\)"):
        train(TrainConfig(policy=DP, steps=1, batch=4, progress=False), block_stacking(), tmp_path)
