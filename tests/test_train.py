"""Training: window sampling, loss descent, exact resumption, checkpoints and the exported model.

Everything runs on CPU with tiny networks. Runs that share a config share one compiled step (the
compile cache in :mod:`itps_jax.train.loop`), so the diffusion-policy tests compile once in all and the
ACT test once. ``fast_compile`` keeps XLA:CPU compilation to seconds.
"""

from __future__ import annotations

import json
import time

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from safetensors.numpy import load_file

from envs.maze2d.demos import training_arrays
from itps_jax import load_pretrained
from itps_jax.policies import ACTPolicy, DiffusionPolicy
from itps_jax.train import (
    TrainConfig,
    act_config,
    build_parser,
    checkpoint_template,
    compute_stats,
    config_from_args,
    dp_config,
    gather_windows,
    init_state,
    load_checkpoint,
    lr_at,
    ema_decay,
    main,
    param_layout,
    save_checkpoint,
    state_from_tree,
    train,
    sample_weights,
    weighted_starts,
    window_starts,
)
from itps_jax.train.data import data_hash
from walks import random_walks  # tests/walks.py

pytestmark = pytest.mark.slow  # training runs

BATCH = 16
DP_FLAGS = ["--policy", "dp", "--down-dims", "16,32", "--step-embed", "16", "--horizon", "16",
            "--n-action-steps", "15", "--steps", "200", "--batch", str(BATCH), "--lr", "1e-3",
            "--warmup", "10", "--log-every", "5", "--no-progress", "--fast-compile"]


def _dp_cfg(**kw) -> TrainConfig:
    """The API twin of DP_FLAGS."""
    policy = dp_config(down_dims=(16, 32), diffusion_step_embed_dim=16, horizon=16, n_action_steps=15)
    base = dict(policy=policy, steps=200, batch=BATCH, lr=1e-3, warmup_steps=10, log_every=5,
                ckpt_every=10, progress=False, fast_compile=True)
    return TrainConfig(**{**base, **kw})


def _act_cfg(**kw) -> TrainConfig:
    policy = act_config(chunk_size=8, dim_model=32, n_heads=4, dim_feedforward=64, n_encoder_layers=1,
                        n_decoder_layers=1, n_vae_encoder_layers=1, latent_dim=8, dropout=0.1)
    base = dict(policy=policy, steps=200, batch=BATCH, lr=1e-3, log_every=5, ckpt_every=100,
                progress=False, fast_compile=True)
    return TrainConfig(**{**base, **kw})


def _synthetic_demos(seed=0, n_episodes=12) -> dict:
    """Smooth random walks (integrated random velocities), episodes of 30..60 frames."""
    obs, vel, ends = random_walks(seed, n_episodes)
    return {"observations": obs, "velocities": vel, "actions": obs.copy(), "episode_ends": ends}


def _log(path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines()]


def _assert_loss_falls(records):
    losses = np.array([r["loss"] for r in records])
    assert len(losses) >= 40 and np.all(np.isfinite(losses))
    first, last = losses[:20].mean(), losses[-20:].mean()
    assert last < 0.6 * first, (first, last)


@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    """The trainer's arrays, and the maze-layout file they come from (which the CLI converts)."""
    raw = _synthetic_demos()
    path = tmp_path_factory.mktemp("demos") / "demos.npz"
    np.savez(path, **raw)
    return training_arrays(raw), path


@pytest.fixture(scope="module")
def dp_runs(demos, tmp_path_factory):
    """A (CLI): 0 -> 20 in one go (checkpointing at 10 on the way), later resumed to 200.
    B (API): 0 -> 10, stopped ("killed"), then resumed 10 -> 20. All share one compiled step."""
    data, npz = demos
    root = tmp_path_factory.mktemp("dp")
    a, b = root / "a", root / "b"
    argv = DP_FLAGS + ["--data", str(npz), "--out", str(a)]
    t0 = time.perf_counter()
    assert main(argv + ["--stop-at", "20", "--ckpt-every", "10"]) == 0
    compile_and_20 = time.perf_counter() - t0
    a20 = {"ckpt": load_file(next((a / "checkpoint").glob("state-*.safetensors"))),
           "export": load_file(a / "pretrained_model" / "model.safetensors")}
    b10 = train(_dp_cfg(stop_at=10), data, b)
    b20 = train(_dp_cfg(stop_at=20, resume=True), data, b)
    assert main(argv + ["--resume", "--ckpt-every", "100"]) == 0  # run-control flags may change
    rec = {r["step"]: r["time_s"] for r in _log(a / "log.jsonl")}
    rate = 150 / (rec[200] - rec[50])  # blocks well after compilation and the resume
    print(f"\ntiny DP: compile + 20 steps {compile_and_20:.1f} s, {rate:.0f} steps/s (batch {BATCH})")
    return dict(a=a, b=b, a20=a20, b10=b10, b20=b20, data=data, argv=argv)


@pytest.fixture(scope="module")
def act_run(demos, tmp_path_factory):
    data, _ = demos
    out = tmp_path_factory.mktemp("act")
    t0 = time.perf_counter()
    policy = train(_act_cfg(), data, out)
    records = _log(out / "log.jsonl")
    # Steady-state rate: skip the first blocks, which include compilation.
    rate = (records[-1]["step"] - records[1]["step"]) / (records[-1]["time_s"] - records[1]["time_s"])
    print(f"\ntiny ACT: total {time.perf_counter() - t0:.1f} s, {rate:.0f} steps/s (batch {BATCH})")
    return dict(out=out, policy=policy, data=data)


# ------------------------------------------------------------------------------------------------


def test_window_starts_never_cross_episode_ends():
    ends = np.array([10, 13, 40, 41, 60])
    length = 8
    starts = window_starts(ends, length)
    episode = np.searchsorted(ends, np.arange(ends[-1]), side="right")  # episode id per frame
    expected = [s for s in range(ends[-1] - length + 1) if episode[s] == episode[s + length - 1]]
    assert starts.tolist() == expected
    assert window_starts(np.array([5]), 6).size == 0

    # The on-device sampler only ever returns whole windows from those starts.
    frames = np.stack([np.arange(ends[-1]), episode], axis=1).astype(np.float32)
    sample = jax.jit(gather_windows, static_argnums=(3, 4))  # one compile instead of op by op
    win = np.asarray(sample(frames, starts, jax.random.key(0), 512, length))
    assert win.shape == (512, length, 2)
    assert np.all(win[:, :, 1] == win[:, :1, 1])  # one episode per window
    assert np.all(np.diff(win[:, :, 0], axis=1) == 1)  # consecutive frames
    assert set(win[:, 0, 0].astype(int)) <= set(expected)


def test_sample_weights_draw_windows_in_proportion():
    """``sample_weight``: a window is drawn as often as its weight says, weight 0 never."""
    ends = np.array([12, 30])
    length = 4
    starts = window_starts(ends, length)
    weights = np.zeros(30, np.int64)
    weights[starts] = 1
    weights[[0, 20]] = 5          # two heavy starts
    weights[[3, 15]] = 0          # two starts never drawn
    weights[10] = 7               # frame 10 starts no whole window: its weight cannot matter
    data = {"observation.state": np.zeros((30, 1)), "action": np.zeros((30, 1)), "episode_ends": ends,
            "sample_weight": weights}
    table = weighted_starts(starts, sample_weights(data))
    assert sorted(set(table.tolist())) == sorted(set(starts.tolist()) - {3, 15})
    assert (table == 0).sum() == 5 and (table == 20).sum() == 5 and (table == 1).sum() == 1
    frames = np.arange(30, dtype=np.float32)[:, None]
    sample = jax.jit(gather_windows, static_argnums=(3, 4))
    first = np.asarray(sample(frames, table, jax.random.key(1), 20000, length))[:, 0, 0].astype(int)
    freq = np.bincount(first, minlength=30) / first.size
    expected = np.bincount(table, minlength=30) / table.size
    np.testing.assert_allclose(freq, expected, atol=0.01)
    assert freq[3] == 0 and freq[15] == 0
    assert weighted_starts(starts, None) is starts and sample_weights({k: v for k, v in data.items()
                                                                       if k != "sample_weight"}) is None
    # The resume check sees the weights; without any, the hash is the one it always was.
    frames_only = {"observation.state": data["observation.state"].astype(np.float32)}
    assert data_hash(frames_only, ends, weights) != data_hash(frames_only, ends)
    assert data_hash(frames_only, ends, None) == data_hash(frames_only, ends)
    for bad, match in ((weights.astype(float), "integers"), (weights[:-1], r"\(N=30,\)"),
                       (-weights, "non-negative"), (np.zeros(30, np.int64), "positive")):
        with pytest.raises(ValueError, match=match):
            sample_weights({**data, "sample_weight": bad})
    with pytest.raises(ValueError, match="nothing to train on"):
        weighted_starts(starts, np.where(np.isin(np.arange(30), starts), 0, 1))


def test_stats_follow_normalisation_modes(demos):
    data, _ = demos
    x = data["observation.state"]
    dp = compute_stats(data, dp_config())
    assert set(dp) == {"observation.state", "observation.environment_state", "action"}
    np.testing.assert_array_equal(dp["action"]["min"], x.min(0))
    np.testing.assert_array_equal(dp["observation.state"]["max"], x.max(0))
    act = compute_stats(data, act_config())
    np.testing.assert_allclose(act["action"]["mean"], x.mean(0), rtol=1e-5)
    np.testing.assert_allclose(act["observation.environment_state"]["std"], x.std(0), rtol=1e-5)


def test_schedules():
    cfg = _dp_cfg(lr=1e-4, warmup_steps=500, steps=10_000).resolved()
    lr = lambda s: float(lr_at(s, cfg, np))  # noqa: E731
    assert lr(0) == 0.0
    np.testing.assert_allclose(lr(250), 0.5e-4, rtol=1e-6)
    np.testing.assert_allclose(lr(500), 1e-4, rtol=1e-6)
    np.testing.assert_allclose(lr(5250), 0.5e-4, rtol=1e-5)
    assert lr(10_000) == pytest.approx(0.0, abs=1e-12)
    np.testing.assert_allclose(float(lr_at(700, cfg)), lr(700), rtol=1e-6)  # jnp == numpy
    act = TrainConfig(policy=act_config(chunk_size=8, dim_model=32, n_heads=4)).resolved()
    assert (act.lr, act.weight_decay, act.ema, act.lr_schedule) == (1e-5, 1e-4, False, "constant")
    assert float(lr_at(123, act, np)) == pytest.approx(1e-5)
    assert float(ema_decay(1, cfg, np)) == 0.0
    np.testing.assert_allclose(float(ema_decay(2, cfg, np)), 1 - 2 ** -0.75, rtol=1e-6)
    assert float(ema_decay(10**9, cfg, np)) == pytest.approx(0.9999)


def test_dp_loss_falls(dp_runs):
    records = _log(dp_runs["a"] / "log.jsonl")
    assert [r["step"] for r in records] == list(range(5, 201, 5))  # the resume kept the log whole
    assert all(set(r) == {"step", "loss", "lr", "time_s"} for r in records)
    _assert_loss_falls(records)


def test_act_loss_falls(act_run):
    _assert_loss_falls(_log(act_run["out"] / "log.jsonl"))


def test_killed_and_resumed_equals_uninterrupted(dp_runs):
    a20 = dp_runs["a20"]
    b_ckpt = load_file(next((dp_runs["b"] / "checkpoint").glob("state-*.safetensors")))
    assert int(b_ckpt["state/step"]) == 20 and set(b_ckpt) == set(a20["ckpt"])
    assert any("opt_state" in k for k in b_ckpt) and any(k.startswith("state/ema/") for k in b_ckpt)
    for k, v in a20["ckpt"].items():  # params, EMA, optimiser moments and counts, step, key
        np.testing.assert_array_equal(b_ckpt[k], v, err_msg=k)
    b_export = load_file(dp_runs["b"] / "pretrained_model" / "model.safetensors")
    for k, v in a20["export"].items():
        np.testing.assert_array_equal(b_export[k], v, err_msg=k)
    # ...and the resume really continued: step-10 weights differ from step-20 ones.
    leaf = lambda p: np.asarray(jax.tree_util.tree_leaves(p.params)[0])  # noqa: E731
    assert not np.array_equal(leaf(dp_runs["b10"]), leaf(dp_runs["b20"]))


def test_resume_refuses_other_settings(dp_runs):
    with pytest.raises(ValueError, match="lr"):
        train(_dp_cfg(lr=5e-4, resume=True), dp_runs["data"], dp_runs["b"])


def test_checkpoint_round_trip(tmp_path):
    rng = np.random.default_rng(0)
    params = {"dense": {"kernel": np.zeros((2, 3), np.float32), "bias": np.zeros(3, np.float32)},
              "scale": np.zeros(4, np.float32)}
    opt = optax.chain(optax.clip_by_global_norm(1.0), optax.adamw(1e-3))
    # Random contents in optax's own state structure (named tuples, int32 counts), built on the host.
    def fill(s):
        if s.dtype == np.float32:
            return rng.normal(size=s.shape).astype(np.float32)
        return np.full(s.shape, 5, s.dtype)

    state = {"step": np.asarray(7, np.int32), "params": jax.tree_util.tree_map(fill, params),
             "opt_state": jax.tree_util.tree_map(fill, jax.eval_shape(opt.init, params)), "ema": params}
    key = jax.random.key(3)
    save_checkpoint(tmp_path, state, key, {"note": "x"})
    template = jax.eval_shape(lambda: state)
    restored, key2, meta = load_checkpoint(tmp_path, template)
    assert meta["step"] == 7 and meta["note"] == "x"
    assert jax.tree_util.tree_structure(restored) == jax.tree_util.tree_structure(state)
    for x, y in zip(jax.tree_util.tree_leaves(restored), jax.tree_util.tree_leaves(state)):
        np.testing.assert_array_equal(x, y)
        assert np.asarray(x).dtype == np.asarray(y).dtype
    np.testing.assert_array_equal(jax.random.key_data(key2), jax.random.key_data(key))
    # A later checkpoint replaces the earlier one; only one tensor file remains.
    save_checkpoint(tmp_path, {**state, "step": np.asarray(8, np.int32)}, key, {})
    assert [p.name for p in tmp_path.glob("state-*")] == ["state-00000008.safetensors"]
    assert not list(tmp_path.glob(".*tmp"))
    # A template of another structure is refused with the offending names.
    bad = {**template, "params": {**template["params"], "extra": jax.ShapeDtypeStruct((2,), np.float32)}}
    with pytest.raises(ValueError, match="missing params/extra"):
        load_checkpoint(tmp_path, bad)
    (tmp_path / "state-00000008.safetensors").write_bytes(b"\x00garbage")
    with pytest.raises(ValueError, match="not a readable safetensors"):
        load_checkpoint(tmp_path, template)


def test_act_checkpoint_fits_fresh_state(act_run):
    """A real run's checkpoint restores into the freshly initialised optax structure."""
    tree, _, meta = load_checkpoint(act_run["out"] / "checkpoint", checkpoint_template(_act_cfg()))
    assert meta["step"] == 200 and int(tree["step"]) == 200 and "ema" not in tree
    trained = act_run["policy"].params["params"]  # no EMA for ACT: the exported weights are these
    assert jax.tree_util.tree_structure(tree["params"]) == jax.tree_util.tree_structure(trained)
    for x, y in zip(jax.tree_util.tree_leaves(tree["params"]), jax.tree_util.tree_leaves(trained)):
        np.testing.assert_array_equal(x, np.asarray(y))
    # Adam's moments are stored per parameter too, and pack back into the optimiser's layout.
    mu = tree["opt_state"][1][0].mu
    assert jax.tree_util.tree_structure(mu) == jax.tree_util.tree_structure(trained)
    template = jax.device_get(init_state(_act_cfg(), jax.random.key(0))[0])
    packed = state_from_tree(tree, template, param_layout(_act_cfg().policy))
    assert jax.tree_util.tree_structure(packed) == jax.tree_util.tree_structure(template)
    assert packed["params"].shape == (param_layout(_act_cfg().policy).size,)


def _assert_export_matches(loaded, trained):
    """float16 export == float32 weights to float16 precision; statistics exact."""
    assert type(loaded) is type(trained) and loaded.config == trained.config
    got, want = jax.tree_util.tree_leaves(loaded.params), jax.tree_util.tree_leaves(trained.params)
    assert jax.tree_util.tree_structure(loaded.params) == jax.tree_util.tree_structure(trained.params)
    for g, w in zip(got, want):
        np.testing.assert_allclose(np.asarray(g), np.asarray(w), rtol=1e-3, atol=1e-4)
    for k, v in trained.stats.items():
        for s, arr in v.items():
            np.testing.assert_array_equal(np.asarray(loaded.stats[k][s]), np.asarray(arr))


def test_exported_dp_loads(dp_runs):
    out = dp_runs["a"]
    loaded = load_pretrained(out / "pretrained_model")
    assert isinstance(loaded, DiffusionPolicy)
    # The export holds the EMA weights of the final checkpoint.
    tree, _, meta = load_checkpoint(out / "checkpoint", checkpoint_template(_dp_cfg()))
    assert meta["step"] == 200
    stats = jax.tree_util.tree_map(jnp.asarray, compute_stats(dp_runs["data"], loaded.config))
    train_result = DiffusionPolicy(params={"params": tree["ema"]}, stats=stats, config=_dp_cfg().policy)
    _assert_export_matches(loaded, train_result)
    cfg = json.loads((out / "pretrained_model" / "config.json").read_text())
    assert (cfg["noise_scheduler_type"], cfg["num_inference_steps"], cfg["horizon"]) == ("DDIM", 10, 16)
    weights = load_file(out / "pretrained_model" / "model.safetensors")
    assert weights["diffusion.unet.final_conv.1.weight"].dtype == np.float16
    # Same-shaped outputs from the loaded and the trained policy (shapes only: no compilation).
    obs = {k: jnp.zeros((3, 2, 2)) for k in loaded.config.input_keys}
    x = jax.ShapeDtypeStruct((3, 16, 2), jnp.float32)
    def shape(p):
        return jax.eval_shape(lambda x: p.denoiser(p.global_cond(p.normalize_obs(obs)))(x, 50), x)

    assert shape(loaded).shape == shape(train_result).shape == (3, 16, 2)
    np.testing.assert_allclose(loaded.stats["action"]["min"], dp_runs["data"]["action"].min(0))
    assert (out / "loss.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    lines = (out / "command.txt").read_text().splitlines()
    assert len(lines) == 2 and lines[0].startswith("python -m itps_jax.train --policy dp")
    assert "--resume" in lines[1] and "--resume" not in lines[0]
    # The CLI and API configs describe the same arithmetic (so they shared one compiled step).
    cli = config_from_args(build_parser().parse_args(dp_runs["argv"]))
    assert cli.math_key() == _dp_cfg().math_key()


def test_exported_act_loads(act_run):
    loaded = load_pretrained(act_run["out"] / "pretrained_model")
    assert isinstance(loaded, ACTPolicy)
    _assert_export_matches(loaded, act_run["policy"])
    obs = {k: jnp.zeros((3, 1, 2)) for k in loaded.config.input_keys}
    z = jax.ShapeDtypeStruct((3, loaded.config.latent_dim), jnp.float32)
    shape = lambda p: jax.eval_shape(lambda z: p.predict(p.normalize_obs(obs), z), z)  # noqa: E731
    assert shape(loaded).shape == shape(act_run["policy"]).shape == (3, 8, 2)


def test_max_seconds_stops_and_exports(demos, tmp_path):
    data, _ = demos
    policy = train(_dp_cfg(max_seconds=1e-3), data, tmp_path)  # over budget before the first block
    _, _, meta = load_checkpoint(tmp_path / "checkpoint", checkpoint_template(_dp_cfg()))
    assert meta["step"] == 0 and isinstance(policy, DiffusionPolicy)
    assert (tmp_path / "pretrained_model" / "model.safetensors").is_file() and (tmp_path / "loss.png").is_file()


@pytest.mark.skipif(len(jax.devices()) < 2, reason="needs several devices "
                    "(XLA_FLAGS=--xla_force_host_platform_device_count=2)")
def test_batch_is_sharded_over_devices(dp_runs):
    meta = json.loads((dp_runs["a"] / "checkpoint" / "checkpoint.json").read_text())
    assert meta["n_devices"] == len(jax.devices())
    with pytest.raises(ValueError, match="divisible"):
        train(_dp_cfg(batch=len(jax.devices()) + 1), dp_runs["data"], dp_runs["b"] / "odd")


def test_init_from_starts_at_the_given_weights(dp_runs, tmp_path):
    """Fine-tuning: the run starts from the exported weights and keeps their statistics, even on
    data whose own statistics differ; a policy of another shape is refused by name."""
    start = dp_runs["a"] / "pretrained_model"
    init = load_pretrained(start)
    shifted = training_arrays({"observations": dp_runs["data"]["observation.state"] + 1.0,
                               "episode_ends": dp_runs["data"]["episode_ends"]})
    # lr ~0: one step leaves the weights where they started (the EMA mixes two equal vectors).
    tuned = train(_dp_cfg(steps=1, lr=1e-12, warmup_steps=0, init_from=start), shifted, tmp_path / "ft")
    for a, b in zip(jax.tree_util.tree_leaves(tuned.params), jax.tree_util.tree_leaves(init.params)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b, np.float32), rtol=0, atol=1e-6)
    np.testing.assert_array_equal(tuned.stats["action"]["min"], init.stats["action"]["min"])
    assert not np.allclose(init.stats["action"]["min"], shifted["action"].min(0))
    meta = json.loads((tmp_path / "ft" / "checkpoint" / "checkpoint.json").read_text())
    assert meta["train_config_math"]["init_from"] == str(start)
    other = dp_config(down_dims=(16, 64), diffusion_step_embed_dim=16, horizon=16, n_action_steps=15)
    with pytest.raises(ValueError, match="down_dims"):
        train(_dp_cfg(policy=other, init_from=start), dp_runs["data"], tmp_path / "bad")


def test_the_command_line_sets_what_the_unet_predicts():
    argv = ["--policy", "dp", "--data", "d.npz", "--out", "o"]
    assert config_from_args(build_parser().parse_args(argv)).policy.prediction_type == "epsilon"
    clean = config_from_args(build_parser().parse_args(argv + ["--prediction-type", "sample"]))
    assert clean.policy.prediction_type == "sample"
    with pytest.raises(SystemExit):
        build_parser().parse_args(argv + ["--prediction-type", "v_prediction"])


def test_the_command_line_sets_object_tokens_on_the_datas_environment_state():
    argv = ["--policy", "dp", "--data", "d.npz", "--out", "o", "--object-tokens", "4"]
    data = {"observation.state": np.zeros((40, 4), np.float32),
            "observation.environment_state": np.zeros((40, 12), np.float32),
            "action": np.zeros((40, 4), np.float32), "episode_ends": np.array([40])}
    cfg = config_from_args(build_parser().parse_args(argv), data).policy
    assert cfg.object_tokens == 4 and cfg.input_shapes["observation.environment_state"] == (12,)
    assert config_from_args(build_parser().parse_args(argv[:-2]), data).policy.object_tokens == 0
    data["observation.environment_state"] = np.zeros((40, 10), np.float32)  # 10 values: not 4 equal slices
    with pytest.raises(ValueError, match="must divide the environment state"):
        config_from_args(build_parser().parse_args(argv), data)
