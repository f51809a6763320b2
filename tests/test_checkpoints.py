"""pretrained_model folders: round trips and clear errors for broken files."""

import json
import shutil

import numpy as np
import pytest
from safetensors.numpy import load_file, save_file

import itps_jax as it
from itps_jax.checkpoints import policy_state_dict


@pytest.mark.parametrize("name", ["dp_small", "act_small"])
def test_round_trip_reproduces_reference_file(ref_dir, tmp_path, name):
    policy = it.load_pretrained(ref_dir / name)
    it.save_pretrained(policy, tmp_path / name, layout="fork")
    original, written = load_file(ref_dir / name / "model.safetensors"), load_file(tmp_path / name / "model.safetensors")
    assert set(original) == set(written)
    for k in original:
        np.testing.assert_array_equal(original[k], written[k], err_msg=k)
    again = it.load_pretrained(tmp_path / name)
    assert again.config == policy.config
    assert json.loads((tmp_path / name / "config.json").read_text()) == json.loads((ref_dir / name / "config.json").read_text())


def test_fp16_storage_loads(ref_dir, tmp_path):
    policy = it.load_pretrained(ref_dir / "dp_small")
    it.save_pretrained(policy, tmp_path / "p", dtype=np.float16)
    back = it.load_pretrained(tmp_path / "p")
    a, b = policy_state_dict(policy), policy_state_dict(back)
    for k in a:
        np.testing.assert_allclose(a[k], b[k], rtol=2e-3, atol=1e-4, err_msg=k)


@pytest.fixture
def copy_dp(ref_dir, tmp_path):
    dst = tmp_path / "dp"
    shutil.copytree(ref_dir / "dp_small", dst)
    return dst


def test_missing_folder(tmp_path):
    with pytest.raises(FileNotFoundError, match="no shipped policy"):
        it.load_pretrained(tmp_path / "nope")


def test_corrupt_config(copy_dp):
    (copy_dp / "config.json").write_text("{not json")
    with pytest.raises(ValueError, match="not valid JSON"):
        it.load_pretrained(copy_dp)


def test_bad_config_field(copy_dp):
    cfg = json.loads((copy_dp / "config.json").read_text())
    cfg["horizon"] = 63
    (copy_dp / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(ValueError, match="horizon"):
        it.load_pretrained(copy_dp)


def test_truncated_weights(copy_dp):
    data = (copy_dp / "model.safetensors").read_bytes()
    (copy_dp / "model.safetensors").write_bytes(data[: len(data) // 2])
    with pytest.raises(ValueError, match="truncated or corrupt"):
        it.load_pretrained(copy_dp)


def test_shape_mismatch_names_key(copy_dp):
    state = load_file(copy_dp / "model.safetensors")
    key = "diffusion.unet.final_conv.1.weight"
    state[key] = np.zeros((3, 32, 1), np.float32)
    save_file(state, copy_dp / "model.safetensors")
    with pytest.raises(ValueError, match="final_conv.1.weight"):
        it.load_pretrained(copy_dp)


def test_missing_normalisation_buffer(copy_dp):
    state = load_file(copy_dp / "model.safetensors")
    del state["unnormalize_outputs.buffer_action.max"]
    save_file(state, copy_dp / "model.safetensors")
    with pytest.raises(ValueError, match="unnormalize_outputs.buffer_action.max"):
        it.load_pretrained(copy_dp)


def test_infinite_buffer_rejected(copy_dp):
    state = load_file(copy_dp / "model.safetensors")
    state["normalize_inputs.buffer_observation_state.min"] = np.full(2, np.inf, np.float32)
    save_file(state, copy_dp / "model.safetensors")
    with pytest.raises(ValueError, match="non-finite"):
        it.load_pretrained(copy_dp)


@pytest.mark.parametrize("name,kind,horizon", [("maze2d_dp", it.DiffusionPolicy, 64), ("maze2d_act", it.ACTPolicy, 100)])
def test_shipped_weights_load_by_name(name, kind, horizon):
    assert name in it.shipped_policies()
    policy = it.load_pretrained(name)
    assert isinstance(policy, kind) and policy.horizon == horizon
    # Trained on the maze: the action range spans the free cells (rows 1..7, columns 1..10).
    lo, hi = (np.asarray(policy.stats["action"][k]) for k in (("min", "max") if kind is it.DiffusionPolicy else ("mean", "std")))
    if kind is it.DiffusionPolicy:
        assert np.all(lo > 0.4) and np.all(lo < 1.5) and hi[0] > 6.5 and hi[1] > 9.5
    else:
        assert 3 < lo[0] < 5 and 4 < lo[1] < 7 and np.all(hi > 1)
