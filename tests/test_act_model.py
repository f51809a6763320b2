"""ACTModel against the published ITPS/LeRobot ACT (reference vectors in tests/data/reference)."""

from __future__ import annotations

import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from safetensors.numpy import load_file

from itps_jax.policies.act_model import (
    ACTModel,
    kl_divergence,
    params_from_state_dict,
    params_to_state_dict,
    sinusoidal_pos_embedding,
)

REF = Path(__file__).parent / "data" / "reference"
TOL = 1e-4


def rel_err(out, ref) -> float:
    out, ref = np.asarray(out, np.float64), np.asarray(ref, np.float64)
    return float(np.linalg.norm(out - ref) / np.linalg.norm(ref))


@pytest.fixture(scope="module")
def state_dict():
    return load_file(str(REF / "act_small" / "model.safetensors"))


@pytest.fixture(scope="module")
def vectors():
    return dict(np.load(REF / "act_small_vectors.npz"))


@pytest.fixture(scope="module")
def model():
    cfg = json.loads((REF / "act_small" / "config.json").read_text())
    return ACTModel(
        state_dim=cfg["input_shapes"]["observation.state"][0],
        env_state_dim=cfg["input_shapes"]["observation.environment_state"][0],
        action_dim=cfg["output_shapes"]["action"][0],
        chunk_size=cfg["chunk_size"],
        dim_model=cfg["dim_model"],
        n_heads=cfg["n_heads"],
        dim_feedforward=cfg["dim_feedforward"],
        feedforward_activation=cfg["feedforward_activation"],
        n_encoder_layers=cfg["n_encoder_layers"],
        n_decoder_layers=cfg["n_decoder_layers"],
        n_vae_encoder_layers=cfg["n_vae_encoder_layers"],
        latent_dim=cfg["latent_dim"],
        use_vae=cfg["use_vae"],
        pre_norm=cfg["pre_norm"],
        dropout=cfg["dropout"],
    )


@pytest.fixture(scope="module")
def variables(state_dict, model):
    return params_from_state_dict(state_dict, model)


def test_inference_matches_reference(state_dict, vectors, model, variables):
    def normalise(x, key):
        buf = f"normalize_inputs.buffer_{key}"
        return (x - state_dict[buf + ".mean"]) / (state_dict[buf + ".std"] + 1e-8)

    obs = vectors["obs_state"][:, 0]  # n_obs_steps == 1: the time axis is squeezed away
    state = normalise(obs, "observation_state")
    env_state = normalise(obs, "observation_environment_state")

    actions, (mu, log_sigma_x2) = jax.jit(model.apply)(
        variables, state, env_state, vectors["infer_latent"]
    )
    actions = (
        np.asarray(actions) * state_dict["unnormalize_outputs.buffer_action.std"]
        + state_dict["unnormalize_outputs.buffer_action.mean"]
    )
    assert mu is None and log_sigma_x2 is None
    assert actions.shape == vectors["infer_actions"].shape
    assert rel_err(actions, vectors["infer_actions"]) <= TOL


def test_training_vae_path_matches_reference(vectors, model, variables):
    apply = jax.jit(lambda v, s, e, a, pad, noise: model.apply(v, s, e, None, a, pad, noise))
    actions_hat, (mu, log_sigma_x2) = apply(
        variables,
        vectors["train_observation_state"],
        vectors["train_observation_environment_state"],
        vectors["train_action"],
        vectors["train_action_is_pad"],
        vectors["train_latent_noise"],
    )
    assert vectors["train_action_is_pad"].any()  # the key-padding mask is exercised
    assert rel_err(actions_hat, vectors["train_actions_hat"]) <= TOL
    assert rel_err(mu, vectors["train_mu"]) <= TOL
    assert rel_err(log_sigma_x2, vectors["train_log_sigma_x2"]) <= TOL

    mu_r, ls_r = vectors["train_mu"].astype(np.float64), vectors["train_log_sigma_x2"]
    kl_ref = (-0.5 * (1 + ls_r - mu_r**2 - np.exp(ls_r))).sum(-1).mean()
    np.testing.assert_allclose(float(kl_divergence(mu, log_sigma_x2)), kl_ref, rtol=1e-4)


def test_state_dict_round_trip_is_exact(state_dict, model, variables):
    back = params_to_state_dict(variables, model)
    expected = {k: v for k, v in state_dict.items() if k.startswith("model.")}
    assert set(back) == set(expected)
    for key, value in expected.items():
        assert back[key].shape == value.shape, key
        np.testing.assert_array_equal(back[key], value, err_msg=key)


def test_bad_state_dict_names_the_key(state_dict, model):
    missing = dict(state_dict)
    del missing["model.decoder.layers.0.norm3.bias"]
    with pytest.raises(ValueError, match=r"model\.decoder\.layers\.0\.norm3\.bias"):
        params_from_state_dict(missing, model)

    wrong = dict(state_dict)
    wrong["model.encoder.layers.1.self_attn.in_proj_weight"] = np.zeros((64, 64), np.float32)
    with pytest.raises(ValueError, match=r"model\.encoder\.layers\.1\.self_attn\.in_proj_weight"):
        params_from_state_dict(wrong, model)

    extra = dict(state_dict)
    extra["model.encoder.norm.weight"] = np.ones(64, np.float32)  # only exists with pre_norm
    with pytest.raises(ValueError, match=r"unexpected keys: model\.encoder\.norm\.weight"):
        params_from_state_dict(extra, model)


def test_generated_sinusoid_table_equals_buffer(state_dict, model):
    stored = state_dict["model.vae_encoder_pos_enc"]
    generated = sinusoidal_pos_embedding(model.chunk_size + 2, model.dim_model)[None]
    np.testing.assert_array_equal(generated, stored)


def test_random_init_runs_under_jit():
    # Pre-norm here so that branch (and its extra final encoder norms) is exercised too. Dropout is
    # left out and an "rbg" key is used because XLA's CPU compile of many threefry draws (one per
    # parameter or dropout mask) would dominate this file's runtime.
    model = ACTModel(
        state_dim=3, env_state_dim=2, action_dim=4, chunk_size=5, dim_model=16, n_heads=2,
        dim_feedforward=24, feedforward_activation="relu", n_encoder_layers=1, n_decoder_layers=1,
        n_vae_encoder_layers=1, latent_dim=6, use_vae=True, pre_norm=True, dropout=0.0,
    )  # fmt: skip
    b = 2
    rng = np.random.default_rng(0)
    state, env = rng.normal(size=(b, 3)), rng.normal(size=(b, 2))
    noise, action = rng.normal(size=(b, 6)), rng.normal(size=(b, 5, 4))
    is_pad = np.zeros((b, 5), bool)
    is_pad[0, 3:] = True

    init = jax.jit(lambda key: model.init_with_output(key, state, env, None, action, is_pad, noise))
    (actions, (mu, ls)), v = init(jax.random.key(0, impl="rbg"))
    assert actions.shape == (b, 5, 4) and mu.shape == ls.shape == (b, 6)
    assert all(bool(jnp.isfinite(x).all()) for x in (actions, mu, ls))
    np.testing.assert_array_equal(
        v["buffers"]["vae_encoder_pos_enc"], sinusoidal_pos_embedding(7, 16)[None]
    )
    sd = params_to_state_dict(v, model)
    assert "model.encoder.norm.weight" in sd  # pre-norm adds the final encoder norm
    assert "model.vae_encoder.norm.weight" in sd
    restored = params_from_state_dict(sd, model)
    jax.tree_util.tree_map(np.testing.assert_array_equal, restored, jax.device_get(v))


def test_without_environment_state_the_token_is_dropped(model, variables):
    small = model.clone(env_state_dim=0)
    sd = params_to_state_dict(variables, model)
    del sd["model.encoder_env_state_input_proj.weight"]
    del sd["model.encoder_env_state_input_proj.bias"]
    pos_key = "model.encoder_1d_feature_pos_embed.weight"
    sd[pos_key] = sd[pos_key][:2]  # tokens are [latent, state] only
    v = params_from_state_dict(sd, small)
    out = jax.eval_shape(
        lambda v, s, z: small.apply(v, s, None, z), v, np.zeros((1, 2)), np.zeros((1, 8))
    )
    assert out[0].shape == (1, model.chunk_size, 2)
