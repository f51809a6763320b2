"""The published ITPS implementation's vectors as the oracle (tests/data/reference/README.md)."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import itps_jax as it
from itps_jax import schedules as sch
from conftest import rel_err

OBS_KEYS = ("observation.state", "observation.environment_state")


def test_alphas_cumprod(dp_vectors):
    s = sch.make_schedule(100, "squaredcos_cap_v2")
    assert rel_err(s.alphas_cumprod, dp_vectors["alphas_cumprod"]) <= 1e-6


def test_inference_timesteps(dp_vectors):
    np.testing.assert_array_equal(sch.inference_timesteps(100, 10), dp_vectors["ddim_timesteps"])


def test_ddim_steps(dp_vectors):
    s = sch.make_schedule(100)
    for i, t in enumerate(dp_vectors["ddim_timesteps"]):
        out = sch.ddim_step(s, dp_vectors["ddim_model_output"][i], dp_vectors["ddim_sample"][i], int(t), int(t) - 10)
        assert rel_err(out.prev_sample, dp_vectors["ddim_prev_sample"][i]) <= 1e-5, t
        assert rel_err(out.pred_original_sample, dp_vectors["ddim_pred_original_sample"][i]) <= 1e-5, t


def test_add_noise(dp_vectors):
    s = sch.make_schedule(100)
    out = sch.add_noise(s, dp_vectors["add_noise_x0"], dp_vectors["add_noise_noise"], dp_vectors["add_noise_t"])
    assert rel_err(out, dp_vectors["add_noise_out"]) <= 1e-5


def test_unet_through_policy(dp_policy, dp_vectors):
    v = dp_vectors
    eps = jax.jit(dp_policy.unet.apply)(dp_policy.params, v["unet_x"], v["unet_t"], v["unet_global_cond"])
    assert rel_err(eps, v["unet_eps"]) <= 1e-4


def test_global_cond_order(dp_policy, dp_vectors):
    # [s0, e0, s1, e1]: with distinct state and env-state values the interleaving is visible.
    s = dp_vectors["obs_state"]
    obs = dp_policy.normalize_obs({OBS_KEYS[0]: s, OBS_KEYS[1]: s + 1.0})
    g = np.asarray(dp_policy.global_cond(obs))
    np.testing.assert_allclose(g[:, 0:2], obs[OBS_KEYS[0]][:, 0])
    np.testing.assert_allclose(g[:, 2:4], obs[OBS_KEYS[1]][:, 0])
    np.testing.assert_allclose(g[:, 4:6], obs[OBS_KEYS[0]][:, 1])


def _replay_noise(v, method):
    flat, shapes = v[f"{method}_noise"], v[f"{method}_noise_shapes"]
    size = int(np.prod(shapes[0]))
    noise = {"init": flat[:size].reshape(shapes[0])}
    if len(shapes) > 1:
        noise["mcmc"] = flat[size:].reshape((10, len(shapes[1:]) // 10) + tuple(shapes[1]))
    return noise


# The faster U-Nets must replay the traces too (Pallas runs interpreted on CPU: SS only, ~15 s).
@pytest.mark.parametrize("impl, method", [("reference", m) for m in ("rs", "bi", "gd", "ss")]
                         + [("gemm", "gd"), ("gemm", "ss"), ("pallas", "ss")])
def test_sampler_traces_replay(dp_policy, dp_vectors, impl, method):
    v = dp_vectors
    policy = dataclasses.replace(dp_policy, unet_impl=impl)
    obs = {k: v["obs_state"] for k in OBS_KEYS}
    z = None if method == "rs" else it.Sketch(v["guide"])
    out = it.steer(policy, z, method, obs=obs, batch_size=4, noise=_replay_noise(v, method))
    assert rel_err(out.plan, v[f"{method}_sample_normalized"]) <= 1e-4
    assert rel_err(out.actions, v[f"{method}_actions"]) <= 1e-4


def test_act_inference_replay(act_policy, act_vectors):
    v = act_vectors
    obs = {k: v["obs_state"] for k in OBS_KEYS}
    out = it.steer(act_policy, None, "rs", obs=obs, batch_size=4, noise={"init": v["infer_latent"]})
    assert rel_err(out.actions, v["infer_actions"]) <= 1e-4


@pytest.mark.parametrize("impl", ["reference", "gemm", "pallas"])
def test_bfloat16_unet_stays_close(dp_policy, dp_vectors, impl):
    # bf16 arithmetic (weights cast once per call): ~1e-2 of the float32 reference, not 1e-6.
    v = dp_vectors
    policy = dataclasses.replace(dp_policy, compute_dtype="bfloat16", unet_impl=impl)
    eps = jax.jit(lambda c, x, t: policy.denoiser(c)(x, t))(v["unet_global_cond"], v["unet_x"], v["unet_t"])
    assert eps.dtype == jnp.float32
    err = rel_err(eps, v["unet_eps"])
    assert 1e-5 < err <= 5e-2
