"""Hostile and careless checkpoint folders: refused at load, with the field or key named."""

import dataclasses
import json
import os
import shutil
import stat
import struct
import threading
from pathlib import Path

import jax
import numpy as np
import pytest
from safetensors.numpy import load_file, save_file

import itps_jax as it
import itps_jax.checkpoints as ckpt

REF = Path(__file__).parent / "data" / "reference"
LR = Path(__file__).parent / "data" / "lerobot"
SHIPPED = Path(it.__file__).parent / "weights"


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


def _assert_same_policy(a, b):
    for x, y in zip(jax.tree_util.tree_leaves((a.params, a.stats)), jax.tree_util.tree_leaves((b.params, b.stats))):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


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

def test_bare_name_that_is_also_a_local_folder_is_refused_as_ambiguous(tmp_path, monkeypatch):
    # Either choice would silently give someone the wrong weights: the shipped policy to whoever
    # saved "./maze2d_dp", or a stray local folder to whoever asked for the shipped one.
    shutil.copytree(REF / "act_small", tmp_path / "maze2d_dp")
    monkeypatch.chdir(tmp_path)
    with pytest.raises(ValueError, match=r"'maze2d_dp' is ambiguous.*\./maze2d_dp"):
        it.load_pretrained("maze2d_dp")
    # Each is one explicit path away.
    assert isinstance(it.load_pretrained("./maze2d_dp"), it.ACTPolicy)
    assert isinstance(it.load_pretrained(Path("maze2d_dp")), it.ACTPolicy)
    assert isinstance(it.load_pretrained(SHIPPED / "maze2d_dp"), it.DiffusionPolicy)


def test_save_refuses_a_bare_shipped_name(tmp_path, monkeypatch):
    # save_pretrained(p, "block_stacking_dp") would write ./block_stacking_dp, which the same
    # string cannot load back: a bare name is a shipped policy.
    policy = it.load_pretrained(REF / "dp_small")
    monkeypatch.chdir(tmp_path)
    with pytest.raises(ValueError, match=r"'block_stacking_dp' is a shipped policy's name.*\./block_stacking_dp"):
        it.save_pretrained(policy, "block_stacking_dp")
    assert not list(tmp_path.iterdir())
    it.save_pretrained(policy, "./block_stacking_dp")
    back = it.load_pretrained("./block_stacking_dp")
    assert back.config == policy.config
    _assert_same_policy(back, policy)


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


def test_float64_weight_beyond_float32_range_is_refused(tmp_path):
    # 1e300 is finite as stored (F64) and inf in float32, the dtype the network computes with.
    folder = _copy(REF / "dp_small", tmp_path / "p")
    weights = load_file(folder / "model.safetensors")
    name = "diffusion.unet.final_conv.1.bias"
    weights[name] = weights[name].astype(np.float64)
    weights[name][0] = 1e300
    save_file(weights, folder / "model.safetensors", metadata={"format": "pt"})
    with pytest.raises(ValueError, match=r"final_conv\.1\.bias.*float32"):
        it.load_pretrained(folder)


# --- files that are not regular files --------------------------------------------------------

def _load_within(folder: Path, seconds: float = 20.0):
    """Loads ``folder`` in a thread; fails (rather than hangs) if the load blocks."""
    result = {}

    def target():
        try:
            result["policy"] = it.load_pretrained(folder)
        except BaseException as e:  # noqa: BLE001  (handed to the test thread)
            result["error"] = e

    t = threading.Thread(target=target, daemon=True)
    t.start()
    t.join(seconds)
    if t.is_alive():
        for fifo in (f for f in folder.iterdir() if f.is_fifo()):
            fd = os.open(fifo, os.O_WRONLY | os.O_NONBLOCK)  # a writer's EOF frees the blocked reader
            os.close(fd)
        t.join(seconds)
        pytest.fail(f"load_pretrained({folder}) blocked for {seconds} s")
    if "error" in result:
        raise result["error"]
    return result["policy"]


@pytest.mark.skipif(not hasattr(os, "mkfifo"), reason="named pipes are POSIX")
@pytest.mark.parametrize("name", [
    "policy_postprocessor_step_0_unnormalizer_processor.safetensors",  # a state_file: read blocks
    "policy_preprocessor.json",
    "itps_jax.json",  # optional, so a pipe there was skipped without a word
])
def test_named_pipe_in_folder_is_refused_not_waited_on(tmp_path, name):
    folder = _copy(LR / "dp_default", tmp_path / "p")
    (folder / name).unlink(missing_ok=True)
    os.mkfifo(folder / name)
    with pytest.raises(ValueError, match=rf"{name}.*not a regular file"):
        _load_within(folder)


# --- all-or-nothing saves --------------------------------------------------------------------

def _other_policy(policy):
    """``policy`` with every weight and statistic changed, so a mix of the two shows."""
    bump = lambda x: x * 0.5 + 0.25  # noqa: E731
    return dataclasses.replace(policy, params=jax.tree_util.tree_map(bump, policy.params),
                               stats=jax.tree_util.tree_map(bump, policy.stats))


@pytest.mark.parametrize("layout", ["lerobot", "fork"])
def test_interrupted_save_leaves_the_old_checkpoint(tmp_path, monkeypatch, layout):
    old = it.load_pretrained(REF / "dp_small")
    dest = tmp_path / "out"
    it.save_pretrained(old, dest, layout=layout)
    before = {f.name: f.read_bytes() for f in dest.iterdir()}
    calls = []
    write = ckpt.atomic_write_bytes

    def full_disk(path, data):
        calls.append(path)
        if len(calls) == 2:
            raise OSError(28, "No space left on device", str(path))
        write(path, data)

    monkeypatch.setattr(ckpt, "atomic_write_bytes", full_disk)
    with pytest.raises(OSError, match="No space left"):
        it.save_pretrained(_other_policy(old), dest, layout=layout)
    assert {f.name: f.read_bytes() for f in dest.iterdir()} == before
    _assert_same_policy(it.load_pretrained(dest), old)
    assert [f.name for f in tmp_path.iterdir()] == ["out"]


def test_save_over_a_folder_replaces_its_checkpoint_and_keeps_other_files(tmp_path):
    policy = it.load_pretrained(REF / "dp_small")
    dest = tmp_path / "out"
    it.save_pretrained(policy, dest)  # LeRobot layout: processor files and itps_jax.json
    (dest / "README.md").write_text("notes\n")
    new = _other_policy(policy)
    it.save_pretrained(new, dest, layout="fork")
    # No processor file of the earlier save is left to be read with the new weights.
    assert sorted(f.name for f in dest.iterdir()) == ["README.md", "config.json", "model.safetensors"]
    assert (dest / "README.md").read_text() == "notes\n"
    _assert_same_policy(it.load_pretrained(dest), new)
    assert [f.name for f in tmp_path.iterdir()] == ["out"]


def test_save_expands_home_as_load_does(tmp_path, monkeypatch):
    # Without it "~/p" is written to ./~/p and load_pretrained("~/p") reads whatever is in $HOME/p.
    policy = it.load_pretrained(REF / "dp_small")
    (tmp_path / "home").mkdir()
    (tmp_path / "work").mkdir()
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    monkeypatch.chdir(tmp_path / "work")
    it.save_pretrained(policy, "~/p")
    assert (tmp_path / "home" / "p" / "config.json").is_file() and not list((tmp_path / "work").iterdir())
    _assert_same_policy(it.load_pretrained("~/p"), policy)


def test_replacing_a_private_folder_keeps_its_mode(tmp_path):
    policy = it.load_pretrained(REF / "dp_small")
    dest = tmp_path / "out"
    dest.mkdir(mode=0o700)
    os.chmod(dest, 0o700)
    it.save_pretrained(policy, dest)
    it.save_pretrained(_other_policy(policy), dest)
    assert stat.S_IMODE(dest.stat().st_mode) == 0o700
