"""DiffusionConfig.object_tokens: the U-Net attending to per-object slices of the observation."""

from __future__ import annotations

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import itps_jax
from itps_jax.policies.configs import config_from_dict, config_to_dict
from itps_jax.policies.unet import OBJECT_TOKENS, params_from_state_dict, params_to_state_dict

STATE, ENV = "observation.state", "observation.environment_state"


def _config(tokens=3, **kw):
    return itps_jax.DiffusionConfig(
        horizon=8, n_action_steps=7, down_dims=(8, 16), kernel_size=3, n_groups=4, diffusion_step_embed_dim=8,
        noise_scheduler_type="DDIM", num_inference_steps=4, object_tokens=tokens,
        input_shapes={STATE: (4,), ENV: (9,)}, input_normalization_modes={STATE: "min_max", ENV: "min_max"},
        output_shapes={"action": (4,)}, **kw)


def _policy(tokens=3, seed=0):
    cfg = _config(tokens)
    shell = itps_jax.DiffusionPolicy(params=None, stats=None, config=cfg)
    variables = shell.unet.init(jax.random.key(seed), jnp.zeros((1, 8, 4)), jnp.zeros((1,), jnp.int32),
                                jnp.zeros((1, cfg.global_cond_dim)))
    rng = np.random.default_rng(seed)
    # Non-zero everywhere, so that every path (attention included) moves the output.
    variables = jax.tree.map(lambda p: jnp.asarray(rng.normal(0.0, 0.3, p.shape), p.dtype), variables)
    stats = {STATE: {"min": -np.ones(4), "max": np.ones(4)}, ENV: {"min": -np.ones(9), "max": np.ones(9)},
             "action": {"min": -np.ones(4), "max": np.ones(4)}}
    stats = jax.tree.map(lambda a: jnp.asarray(a, jnp.float32), stats)
    return itps_jax.DiffusionPolicy(params=variables, stats=stats, config=cfg)


def _inputs(seed=1, batch=2):
    rng = np.random.default_rng(seed)
    x = jnp.asarray(rng.normal(size=(batch, 8, 4)), jnp.float32)
    cond = jnp.asarray(rng.normal(size=(batch, 2 * 13)), jnp.float32)  # [s0 (4), e0 (9), s1, e1]
    return x, jnp.full((batch,), 30), cond


def test_tokens_must_split_the_environment_state_evenly():
    with pytest.raises(ValueError, match="object_tokens .4. must divide the environment state's size .9."):
        _config(4)
    with pytest.raises(ValueError, match="object_tokens"):
        itps_jax.DiffusionConfig(object_tokens=2, input_shapes={STATE: (4,)},
                                 input_normalization_modes={STATE: "min_max"})


def test_precomputed_conditioning_gives_the_same_eps():
    p = _policy()
    x, t, cond = _inputs()
    # Compiled, as the sampler runs them.
    direct = jax.jit(lambda params: p.unet.apply(params, x, t, cond))(p.params)
    films = jax.jit(lambda params: p.unet.apply(params, t, cond, method=type(p.unet).conditioning))(p.params)
    assert films[OBJECT_TOKENS].shape == (2, 3, 64)
    from_films = jax.jit(lambda params, films: p.unet.apply(params, x, films=films))(p.params, films)
    np.testing.assert_allclose(np.asarray(from_films), np.asarray(direct), atol=1e-6)
    with pytest.raises(ValueError, match="object_tokens"):
        p.unet.apply(p.params, x, films={k: v for k, v in films.items() if k != OBJECT_TOKENS})


def test_each_token_is_one_objects_slice_at_every_observed_step():
    p = _policy()
    _, _, cond = _inputs()
    split = np.asarray(p.unet.apply(p.params, cond, method=type(p.unet).split_objects))
    c = np.asarray(cond).reshape(2, 2, 13)  # (batch, observed step, state 4 + env 9)
    assert split.shape == (2, 3, 6)
    for k in range(3):  # object k: env dims 3k..3k+2 of step 0, then of step 1; no state
        np.testing.assert_array_equal(split[:, k], np.concatenate([c[:, 0, 4 + 3 * k:7 + 3 * k],
                                                                   c[:, 1, 4 + 3 * k:7 + 3 * k]], -1))


def test_attention_changes_the_prediction_and_lerobot_weights_without_it_are_refused():
    with_tokens, plain = _policy(3), _policy(0)
    x, t, cond = _inputs()
    names = set(params_to_state_dict(with_tokens.params, with_tokens.unet))
    extra = sorted(names - set(params_to_state_dict(plain.params, plain.unet)))
    assert any("mid_attention" in k for k in extra) and any("up_attention" in k for k in extra)
    assert any("object_encoder" in k for k in extra)
    sd = params_to_state_dict(with_tokens.params, with_tokens.unet)
    back = params_from_state_dict(sd, with_tokens.unet)
    np.testing.assert_array_equal(np.asarray(with_tokens.unet.apply(back, x, t, cond)),
                                  np.asarray(with_tokens.unet.apply(with_tokens.params, x, t, cond)))
    # A LeRobot U-Net's weights (no attention) do not load into an object-token config.
    lerobot_sd = {k: v for k, v in sd.items() if k not in extra}
    with pytest.raises(ValueError, match="missing key: diffusion.unet.mid_attention"):
        params_from_state_dict(lerobot_sd, with_tokens.unet)
    # Zeroing the attention's output projections changes the prediction: the tokens are read.
    zeroed = jax.tree_util.tree_map_with_path(
        lambda path, v: jnp.zeros_like(v) if "attention" in str(path[1]) and "out" in str(path) else v,
        with_tokens.params)
    assert not np.allclose(np.asarray(with_tokens.unet.apply(zeroed, x, t, cond)),
                           np.asarray(with_tokens.unet.apply(with_tokens.params, x, t, cond)))


@pytest.mark.parametrize("layout", ["lerobot", "fork"])
def test_config_json_keeps_the_tokens_and_a_plain_dp_writes_no_such_key(layout):
    d = config_to_dict(_config(3), layout)
    assert d["object_tokens"] == 3
    assert config_from_dict(json.loads(json.dumps(d)), layout).object_tokens == 3
    assert "object_tokens" not in config_to_dict(_config(0), layout)  # LeRobot's parser refuses unknown keys


def test_save_load_and_steer(tmp_path):
    p = _policy()
    folder = itps_jax.save_pretrained(p, tmp_path / "dp")
    q = itps_jax.load_pretrained(folder)
    assert q.config.object_tokens == 3
    obs = {STATE: np.zeros((2, 4), np.float32), ENV: np.linspace(-0.5, 0.5, 18, dtype=np.float32).reshape(2, 9)}
    for method in ("rs", "ss"):
        a = itps_jax.steer(p, None if method == "rs" else itps_jax.Point(np.zeros(4, np.float32)), method, obs=obs,
                           key=jax.random.key(0), batch_size=3).actions
        b = itps_jax.steer(q, None if method == "rs" else itps_jax.Point(np.zeros(4, np.float32)), method, obs=obs,
                           key=jax.random.key(0), batch_size=3).actions
        assert a.shape == (3, 7, 4) and np.isfinite(np.asarray(a)).all()
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=1e-5)
