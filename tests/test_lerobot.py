"""LeRobot 0.4 checkpoints: made by LeRobot itself (scripts/make_lerobot_fixtures.py), replayed here.

The folders in tests/data/lerobot/ were written by LeRobot 0.4.4's ``save_pretrained`` and its
processor pipelines with random weights and statistics; the ``*_vectors.npz`` beside them hold
LeRobot's outputs. No torch is needed, except by the round-trip test, which runs LeRobot from
``$LEROBOT_PYTHON``, this Python if it has lerobot, or /work/venv-lerobot, and is skipped
without any of them.
"""

import importlib.util
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import itps_jax as it
from tests.conftest import rel_err

DATA = Path(__file__).parent / "data" / "lerobot"
SCRIPT = Path(__file__).parents[1] / "scripts" / "make_lerobot_fixtures.py"
STATE, ENV = "observation.state", "observation.environment_state"
DP_CASES, ACT_CASES = ["dp_default", "dp_modes", "dp_groups4"], ["act_vae", "act_modes"]
TOL = 1e-4


def _vectors(name):
    with np.load(DATA / f"{name}_vectors.npz", allow_pickle=False) as f:
        return dict(f)


def _obs(v):
    return {STATE: v["obs_state"], ENV: v["obs_env"]}


def _dp_outputs(policy, v):
    obs = policy.normalize_obs(_obs(v))
    cond = policy.global_cond(obs)
    eps = policy.unet.apply(policy.params, v["eps_x"], v["eps_t"].astype(np.int32), cond)
    out = it.steer(policy, None, "rs", obs=_obs(v), batch_size=len(v["noise"]), noise={"init": v["noise"]})
    return dict(norm_state=obs[STATE], norm_env=obs[ENV], global_cond=cond, eps=eps, plan_norm=out.plan,
                actions=out.actions)


def _act_outputs(policy, v, latent=None):
    obs = policy.normalize_obs(_obs(v))
    b = len(v["obs_state"])
    noise = None if latent is None else {"init": latent}
    out = it.steer(policy, None, "rs", obs=_obs(v), batch_size=b, noise=noise, key=jax.random.key(0))
    # The VAE encoder's posterior, as LeRobot's training path computes it (vae_action is normalised).
    _, (mu, log_sigma_x2) = policy.model.apply(
        policy.params, obs[STATE][:, -1], obs[ENV][:, -1], None, action=v["vae_action"],
        latent_noise=jnp.zeros((b, policy.config.latent_dim)))
    return dict(norm_state=obs[STATE][:, -1], norm_env=obs[ENV][:, -1], plan_norm=out.plan, actions=out.actions,
                vae_mu=mu, vae_log_sigma_x2=log_sigma_x2)


def _assert_matches(got, want):
    for k, ref in want.items():
        assert np.all(np.isfinite(ref)), k
        assert rel_err(got[k], ref) <= TOL, (k, rel_err(got[k], ref))


@pytest.mark.parametrize("name", DP_CASES)
def test_lerobot_dp_reproduces_lerobot(name):
    policy = it.load_pretrained(DATA / name)
    v = _vectors(name)
    _assert_matches(_dp_outputs(policy, v), {k: v[k] for k in
                    ("norm_state", "norm_env", "global_cond", "eps", "plan_norm", "actions")})


def test_lerobot_default_mapping_leaves_env_state_unnormalised():
    # LeRobot's default normalization_mapping has no ENV entry: identity, not min-max.
    policy = it.load_pretrained(DATA / "dp_default")
    assert policy.config.input_normalization_modes == {STATE: "min_max", ENV: "identity"}
    assert policy.stats[ENV] == {}
    v = _vectors("dp_default")
    np.testing.assert_array_equal(np.asarray(policy.normalize_obs(_obs(v))[ENV]), v["obs_env"])


@pytest.mark.parametrize("name", ACT_CASES)
def test_lerobot_act_reproduces_lerobot(name):
    policy = it.load_pretrained(DATA / name)
    cfg = json.loads((DATA / name / "config.json").read_text())
    assert policy.config.n_vae_encoder_layers == cfg["n_vae_encoder_layers"] != cfg["n_encoder_layers"]
    # LeRobot's select_action uses a zero latent; that is this layout's default.
    assert policy.config.latent_sampling == "zeros"
    v = _vectors(name)
    _assert_matches(_act_outputs(policy, v), {k: v[k] for k in
                    ("norm_state", "norm_env", "plan_norm", "actions", "vae_mu", "vae_log_sigma_x2")})


def test_act_latent_is_one_argument_away():
    zeros = it.load_pretrained(DATA / "act_vae")
    normal = it.load_pretrained(DATA / "act_vae", latent_sampling="normal")
    assert normal.config.latent_sampling == "normal"
    v = _vectors("act_vae")
    obs = {k: np.repeat(x[:1], 3, axis=0) for k, x in _obs(v).items()}  # one observation, batch of 3
    key = jax.random.PRNGKey(0)
    a = it.steer(zeros, None, "rs", obs=obs, batch_size=3, key=key).plan
    b = it.steer(normal, None, "rs", obs=obs, batch_size=3, key=key).plan
    # LeRobot's one chunk, repeated (zero latent), against a diverse batch (sampled latents).
    assert rel_err(a, np.repeat(v["plan_norm"][:1], 3, axis=0)) <= TOL
    assert not np.allclose(b[0], b[1], atol=1e-3)
    assert it.load_pretrained(Path("tests/data/reference/act_small")).config.latent_sampling == "normal"


@pytest.mark.parametrize("name", DP_CASES + ACT_CASES)
def test_lerobot_layout_round_trip(tmp_path, name):
    policy = it.load_pretrained(DATA / name)
    it.save_pretrained(policy, tmp_path / name)
    back = it.load_pretrained(tmp_path / name)
    assert back.config == policy.config
    for a, b in zip(jax.tree_util.tree_leaves((policy.params, policy.stats)),
                    jax.tree_util.tree_leaves((back.params, back.stats))):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    # What LeRobot wrote and what itps_jax writes carry the same config and processor steps.
    for f in ("config.json", "policy_preprocessor.json", "policy_postprocessor.json"):
        ours, theirs = (json.loads((d / f).read_text()) for d in (tmp_path / name, DATA / name))
        assert ours == theirs, f


def _lerobot_python():
    """$LEROBOT_PYTHON, else this Python if it has lerobot, else the venv the script's doc names."""
    if os.environ.get("LEROBOT_PYTHON"):
        return shutil.which(os.environ["LEROBOT_PYTHON"])
    if importlib.util.find_spec("lerobot") is not None:
        return sys.executable
    return shutil.which("/work/venv-lerobot/bin/python")


@pytest.mark.skipif(_lerobot_python() is None, reason="no Python with lerobot (set LEROBOT_PYTHON)")
@pytest.mark.parametrize("name", ["dp_modes", "act_modes"])
def test_lerobot_reads_what_itps_jax_writes(tmp_path, name):
    policy = it.load_pretrained(DATA / name)
    # Perturb the weights and statistics so a folder that LeRobot read as its fixture would differ.
    policy = jax.tree_util.tree_map(lambda x: x * 1.1, policy)
    it.save_pretrained(policy, tmp_path / "saved")
    v = _vectors(name)
    inputs = {k: v[k] for k in ("obs_state", "obs_env", "noise", "eps_x", "eps_t", "vae_action") if k in v}
    np.savez(tmp_path / "in.npz", **inputs)
    subprocess.run([_lerobot_python(), str(SCRIPT), "--check", str(tmp_path / "saved"), str(tmp_path / "in.npz"),
                    str(tmp_path / "out.npz")], check=True, capture_output=True, timeout=300)
    with np.load(tmp_path / "out.npz", allow_pickle=False) as f:
        lerobot_out = dict(f)
    ours = (_dp_outputs if name.startswith("dp") else _act_outputs)(policy, v)
    assert rel_err(lerobot_out["actions"], v["actions"]) > 1e-3  # not the fixture's numbers
    _assert_matches(ours, lerobot_out)
