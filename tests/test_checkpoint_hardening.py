"""Hostile and careless checkpoint folders: refused at load, with the field or key named."""

import dataclasses
import json
import os
import shutil
import struct
from pathlib import Path

import numpy as np
import pytest
from safetensors.numpy import load_file, save_file

import itps_jax as it
import itps_jax.checkpoints as ckpt

REF = Path(__file__).parent / "data" / "reference"
LR = Path(__file__).parent / "data" / "lerobot"


def _copy(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst)
    return dst


def _edit_config(folder: Path, **changes):
    cfg = json.loads((folder / "config.json").read_text())
    for k, v in changes.items():
        if v is _DELETE:
            del cfg[k]
        else:
            cfg[k] = v
    (folder / "config.json").write_text(json.dumps(cfg))


_DELETE = object()


# --- configs: type and bounds checked at load, the field named ------------------------------

@pytest.mark.parametrize("field, value", [
    ("num_train_timesteps", 1_000_000_000),
    ("down_dims", [1_000_000_000, 64, 128]),
    ("horizon", 2 ** 30),
    ("horizon", -64),
    ("horizon", "64"),
    ("kernel_size", 0),
    ("n_groups", 0),
    ("input_shapes", [["observation.state", [2]]]),
    ("num_inference_steps", 10.5),
    ("clip_sample", "yes"),
    ("beta_end", float("nan")),
])
def test_bad_fork_config_value_names_field(tmp_path, field, value):
    folder = _copy(REF / "dp_small", tmp_path / "dp")
    _edit_config(folder, **{field: value})
    with pytest.raises(ValueError, match=rf"DiffusionConfig\.{field} must be"):
        it.load_pretrained(folder)


@pytest.mark.parametrize("field, value", [
    ("n_heads", 0), ("dim_model", 10 ** 9), ("chunk_size", "6"), ("n_vae_encoder_layers", -1), ("dropout", 1.5),
])
def test_bad_lerobot_act_config_value_names_field(tmp_path, field, value):
    folder = _copy(LR / "act_vae", tmp_path / "act")
    _edit_config(folder, **{field: value})
    with pytest.raises(ValueError, match=rf"ACTConfig\.{field} must be"):
        it.load_pretrained(folder)


@pytest.mark.parametrize("src", [REF / "dp_small", LR / "dp_default"])
def test_missing_noise_scheduler_type_is_an_error(tmp_path, src):
    # LeRobot would take its dataclass default (DDPM) in either layout; a DDIM policy would then
    # sample with the wrong scheduler, so the key must be written out.
    folder = _copy(src, tmp_path / "dp")
    _edit_config(folder, noise_scheduler_type=_DELETE)
    with pytest.raises(ValueError, match="noise_scheduler_type"):
        it.load_pretrained(folder)


@pytest.mark.parametrize("src, key, value, match", [
    (REF / "dp_small", "use_ema_sampling", True, "use_ema_sampling"),          # unknown key
    (LR / "dp_default", "unet_variant", "wide", "unet_variant"),                # unknown key
    (LR / "act_vae", "temporal_ensemble_coeff", 0.01, "temporal_ensemble_coeff"),  # changes actions
    (REF / "act_small", "temporal_ensemble_momentum", 0.5, "temporal_ensemble_momentum"),
    (LR / "dp_default", "use_peft", True, "use_peft"),
    (LR / "dp_default", "normalization_mapping", {"STATE": "ROBUST", "ACTION": "MIN_MAX"}, "ROBUST"),
])
def test_unimplemented_keys_are_refused_by_name(tmp_path, src, key, value, match):
    folder = _copy(src, tmp_path / "p")
    _edit_config(folder, **{key: value})
    with pytest.raises(ValueError, match=match):
        it.load_pretrained(folder)


def test_image_feature_is_refused(tmp_path):
    folder = _copy(LR / "dp_default", tmp_path / "p")
    cfg = json.loads((folder / "config.json").read_text())
    cfg["input_features"]["observation.image"] = {"type": "VISUAL", "shape": [3, 96, 96]}
    (folder / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(ValueError, match=r"observation\.image.*VISUAL"):
        it.load_pretrained(folder)


# --- processor pipelines ---------------------------------------------------------------------

def _edit_pipeline(folder: Path, name: str, edit):
    path = folder / name
    raw = json.loads(path.read_text())
    edit(raw)
    path.write_text(json.dumps(raw))


def test_unknown_processor_step_is_refused(tmp_path):
    folder = _copy(LR / "dp_default", tmp_path / "p")
    _edit_pipeline(folder, "policy_preprocessor.json",
                   lambda r: r["steps"].insert(0, {"registry_name": "delta_action_processor", "config": {}}))
    with pytest.raises(ValueError, match="delta_action_processor"):
        it.load_pretrained(folder)


def test_processor_norm_map_must_agree_with_config(tmp_path):
    folder = _copy(LR / "dp_default", tmp_path / "p")
    _edit_pipeline(folder, "policy_postprocessor.json",
                   lambda r: r["steps"][0]["config"]["norm_map"].update(ACTION="MEAN_STD"))
    with pytest.raises(ValueError, match="norm_map.*ACTION"):
        it.load_pretrained(folder)


def test_processor_must_list_every_feature(tmp_path):
    # LeRobot's normaliser passes a feature it does not list through unchanged.
    folder = _copy(LR / "dp_default", tmp_path / "p")
    _edit_pipeline(folder, "policy_preprocessor.json",
                   lambda r: r["steps"][3]["config"]["features"].pop("observation.state"))
    with pytest.raises(ValueError, match=r"lists features.*observation\.state"):
        it.load_pretrained(folder)


def test_statistics_are_found_through_the_pipeline_json(tmp_path):
    folder = _copy(LR / "dp_default", tmp_path / "p")
    old = "policy_postprocessor_step_0_unnormalizer_processor.safetensors"
    (folder / old).rename(folder / "stats_renamed.safetensors")
    _edit_pipeline(folder, "policy_postprocessor.json",
                   lambda r: r["steps"][0].update(state_file="stats_renamed.safetensors"))
    a, b = it.load_pretrained(LR / "dp_default"), it.load_pretrained(folder)
    np.testing.assert_array_equal(np.asarray(a.stats["action"]["max"]), np.asarray(b.stats["action"]["max"]))


def test_state_file_cannot_leave_the_folder(tmp_path):
    folder = _copy(LR / "dp_default", tmp_path / "p")
    _edit_pipeline(folder, "policy_postprocessor.json",
                   lambda r: r["steps"][0].update(state_file="../elsewhere.safetensors"))
    with pytest.raises(ValueError, match="state_file"):
        it.load_pretrained(folder)


def test_missing_statistic_is_refused_not_passed_through(tmp_path):
    # LeRobot passes a feature through unnormalised when its statistics are absent.
    folder = _copy(LR / "dp_default", tmp_path / "p")
    f = folder / "policy_preprocessor_step_3_normalizer_processor.safetensors"
    state = load_file(f)
    del state["observation.state.max"]
    save_file(state, f)
    with pytest.raises(ValueError, match=r"observation\.state\.max"):
        it.load_pretrained(folder)


# --- names and paths -------------------------------------------------------------------------

def test_working_directory_folder_does_not_shadow_shipped_policy(tmp_path, monkeypatch):
    shutil.copytree(REF / "act_small", tmp_path / "maze2d_dp")
    monkeypatch.chdir(tmp_path)
    assert isinstance(it.load_pretrained("maze2d_dp"), it.DiffusionPolicy)  # the shipped one
    # The local folder is one explicit path away.
    assert isinstance(it.load_pretrained("./maze2d_dp"), it.ACTPolicy)
    assert isinstance(it.load_pretrained(Path("maze2d_dp")), it.ACTPolicy)


def test_name_cannot_escape_the_weights_folder(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(FileNotFoundError, match="path"):
        it.load_pretrained("maze2d_dp/../maze2d_act")
    with pytest.raises(FileNotFoundError, match="No shipped policy named 'maze2d'"):
        it.load_pretrained("maze2d")


# --- weights files: header checked first -----------------------------------------------------

def test_oversized_weights_refused_from_header_alone(tmp_path, monkeypatch):
    folder = _copy(REF / "dp_small", tmp_path / "dp")
    state = load_file(folder / "model.safetensors")
    state["junk"] = np.zeros(4_000_000, np.float32)  # more values than the network has
    save_file(state, folder / "model.safetensors")

    def no_read(*a, **k):
        raise AssertionError("the file was read before its header was checked")

    monkeypatch.setattr(ckpt, "st_load", no_read)
    with pytest.raises(ValueError, match="header describes"):
        it.load_pretrained(folder)


def test_integer_weights_refused_by_dtype(tmp_path):
    folder = _copy(REF / "dp_small", tmp_path / "dp")
    state = load_file(folder / "model.safetensors")
    key = "diffusion.unet.final_conv.1.bias"
    state[key] = state[key].astype(np.int64)
    save_file(state, folder / "model.safetensors")
    with pytest.raises(ValueError, match="final_conv.1.bias.*dtype"):
        it.load_pretrained(folder)


def test_header_length_beyond_file_refused(tmp_path):
    folder = _copy(REF / "dp_small", tmp_path / "dp")
    data = (folder / "model.safetensors").read_bytes()
    (folder / "model.safetensors").write_bytes(struct.pack("<Q", 10 ** 12) + data[8:])
    with pytest.raises(ValueError, match="header length"):
        it.load_pretrained(folder)


# --- writing ---------------------------------------------------------------------------------

@pytest.mark.parametrize("layout", ["lerobot", "fork"])
def test_saved_files_have_ordinary_permissions(tmp_path, layout):
    policy = it.load_pretrained(REF / "dp_small")
    old = os.umask(0o022)
    try:
        it.save_pretrained(policy, tmp_path / "out", layout=layout)
    finally:
        os.umask(old)
    files = list((tmp_path / "out").iterdir())
    assert files and all((f.stat().st_mode & 0o777) == 0o644 for f in files), [oct(f.stat().st_mode) for f in files]
    assert not [f for f in files if f.name.endswith(".tmp")]


def test_fork_layout_refuses_what_it_cannot_express(tmp_path):
    with pytest.raises(ValueError, match="min_max and mean_std"):
        it.save_pretrained(it.load_pretrained(LR / "dp_default"), tmp_path / "a", layout="fork")
    act = it.load_pretrained(REF / "act_small")  # mean-std everywhere, 2 encoder layers
    act = dataclasses.replace(act, config=dataclasses.replace(act.config, n_vae_encoder_layers=1))
    with pytest.raises(ValueError, match="n_vae_encoder_layers"):
        it.save_pretrained(act, tmp_path / "b", layout="fork")
    assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists()


def test_fork_layout_round_trip_of_lerobot_policy(tmp_path):
    # A mean-std/min-max ACT with equal layer counts moves from LeRobot's layout to the fork's.
    policy = it.load_pretrained(REF / "act_small")
    it.save_pretrained(policy, tmp_path / "lr")
    back = it.load_pretrained(tmp_path / "lr")
    it.save_pretrained(back, tmp_path / "fork", layout="fork")
    want = json.loads((REF / "act_small" / "config.json").read_text())
    assert want.pop("temporal_ensemble_momentum") is None  # inert, and not a LeRobot 0.4 key
    assert json.loads((tmp_path / "fork" / "config.json").read_text()) == want
    assert back.config.latent_sampling == policy.config.latent_sampling == "normal"


def test_non_finite_weights_are_refused_at_load(tmp_path):
    folder = _copy(REF / "dp_small", tmp_path / "p")
    weights = load_file(folder / "model.safetensors")
    name = sorted(k for k in weights if k.endswith("weight"))[0]
    weights[name] = weights[name].copy()
    weights[name].flat[0] = np.nan
    save_file(weights, folder / "model.safetensors", metadata={"format": "pt"})
    with pytest.raises(ValueError, match="NaN or inf"):
        it.load_pretrained(folder)
