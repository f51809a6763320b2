"""A careless or hostile user's ways of losing a run: starting over it, a torn log line, files of
killed writes, unreadable exports, a flipped bit in a checkpoint, a shared compile cache.

One tiny diffusion-policy run (0 -> 4 of 8 steps, checkpoints at 2 and 4) is made once; each test
works on a copy of its folder, so the compiled step is shared.
"""

from __future__ import annotations

import json
import os
import shutil
import stat

import numpy as np
import pytest

from envs.maze2d.demos import training_arrays
from itps_jax.train import (RunExistsError, TrainConfig, check_compile_cache, checkpoint_template, dp_config,
                            load_checkpoint, main, read_log, train)

pytestmark = pytest.mark.slow  # training runs

POLICY = dp_config(down_dims=(16, 32), diffusion_step_embed_dim=16, horizon=16, n_action_steps=15)
FLAGS = ["--policy", "dp", "--down-dims", "16,32", "--step-embed", "16", "--horizon", "16",
         "--n-action-steps", "15", "--steps", "8", "--batch", "8", "--lr", "1e-3", "--warmup", "1",
         "--log-every", "2", "--ckpt-every", "2", "--no-progress", "--fast-compile"]


def _cfg(**kw) -> TrainConfig:
    """The API twin of FLAGS."""
    base = dict(policy=POLICY, steps=8, batch=8, lr=1e-3, warmup_steps=1, log_every=2, ckpt_every=2,
                progress=False, fast_compile=True)
    return TrainConfig(**{**base, **kw})


def _demos(seed=0) -> dict:
    rng = np.random.default_rng(seed)
    lengths = rng.integers(20, 40, 6)
    pos = np.cumsum(rng.normal(0, 0.05, (int(lengths.sum()), 2)), 0).astype(np.float32)
    return {"observations": pos, "episode_ends": np.cumsum(lengths).astype(np.int64)}


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    root = tmp_path_factory.mktemp("run")
    npz = root / "demos.npz"
    np.savez(npz, **_demos())
    out = root / "base"
    assert main(FLAGS + ["--data", str(npz), "--out", str(out), "--stop-at", "4"]) == 0
    return dict(out=out, npz=npz, data=training_arrays(_demos()))


@pytest.fixture
def copy(run, tmp_path):
    dst = tmp_path / "out"
    shutil.copytree(run["out"], dst)
    return dst


def _snapshot(out) -> dict:
    return {str(p.relative_to(out)): p.read_bytes() for p in sorted(out.rglob("*")) if p.is_file()}


def test_refuses_to_start_over_an_existing_run(run, copy, capsys):
    before = _snapshot(copy)
    with pytest.raises(RunExistsError, match="--resume.*--overwrite"):
        train(_cfg(), run["data"], copy)
    with pytest.raises(SystemExit) as exc:
        main(FLAGS + ["--data", str(run["npz"]), "--out", str(copy)])
    assert exc.value.code == 2 and "already holds a training run" in capsys.readouterr().err
    assert _snapshot(copy) == before  # nothing touched, command.txt included
    # --overwrite starts over deliberately: a fresh log and checkpoint, the old ones gone.
    assert main(FLAGS + ["--data", str(run["npz"]), "--out", str(copy), "--overwrite", "--stop-at", "2"]) == 0
    assert [r["step"] for r in read_log(copy / "log.jsonl")] == [2]
    assert json.loads((copy / "checkpoint" / "checkpoint.json").read_text())["step"] == 2
    assert (copy / "command.txt").read_text().count("\n") == 1
    with pytest.raises(SystemExit):
        main(FLAGS + ["--data", str(run["npz"]), "--out", str(copy), "--overwrite", "--resume"])


def test_torn_last_log_line_is_dropped_on_resume(run, copy):
    with open(copy / "log.jsonl", "a") as f:
        f.write('{"step": 6, "loss": 0.')  # a kill in the middle of a write
    with pytest.warns(UserWarning, match="torn last line"):
        train(_cfg(resume=True, stop_at=6), run["data"], copy)
    records = [json.loads(line) for line in (copy / "log.jsonl").read_text().splitlines()]
    assert [r["step"] for r in records] == [2, 4, 6]


def test_damaged_log_line_other_than_the_last_is_an_error(tmp_path):
    (tmp_path / "log.jsonl").write_text('{"step": 2}\n{"st\n{"step": 4}\n')
    with pytest.raises(ValueError, match="line 2"):
        read_log(tmp_path / "log.jsonl")


def test_files_of_killed_writes_are_removed_at_the_next_start(run, copy):
    left = [copy / "checkpoint" / ".state-00000006.safetensors.k2j4x.tmp",
            copy / "checkpoint" / "state-00000006.safetensors",  # written, but its index never was
            copy / ".log.jsonl.a81b.tmp", copy / "pretrained_model" / ".model.safetensors.zz.tmp"]
    for p in left:
        p.write_bytes(b"partial")
    keep = copy / "notes.tmp"  # not a name the trainer writes
    keep.write_text("mine")
    with pytest.warns(UserWarning, match="interrupted writes"):
        train(_cfg(resume=True, stop_at=4), run["data"], copy)
    assert not any(p.exists() for p in left) and keep.exists()
    assert sorted(p.name for p in (copy / "checkpoint").iterdir()) == ["checkpoint.json", "state-00000004.safetensors"]


def test_exported_and_checkpoint_files_have_normal_permissions(run, tmp_path):
    old = os.umask(0o022)
    try:
        train(_cfg(stop_at=2), run["data"], tmp_path / "out")
    finally:
        os.umask(old)
    out = tmp_path / "out"
    for rel in ("pretrained_model/model.safetensors", "pretrained_model/config.json", "checkpoint/checkpoint.json",
                "checkpoint/state-00000002.safetensors", "log.jsonl", "loss.png"):
        assert stat.S_IMODE((out / rel).stat().st_mode) == 0o644, rel


def test_flipped_bit_in_a_checkpoint_is_an_error_naming_the_file(run, copy):
    path = copy / "checkpoint" / "state-00000004.safetensors"
    blob = bytearray(path.read_bytes())
    start = 8 + int.from_bytes(blob[:8], "little")  # safetensors: u64 header length, header, data
    blob[(start + len(blob)) // 2] ^= 0x10  # a weight in the middle of the data: the file still parses
    path.write_bytes(bytes(blob))
    with pytest.raises(ValueError, match=r"state-00000004\.safetensors is corrupt: its sha256"):
        load_checkpoint(copy / "checkpoint", checkpoint_template(_cfg()))
    with pytest.raises(ValueError, match=r"state-00000004\.safetensors is corrupt"):
        train(_cfg(resume=True, stop_at=6), run["data"], copy)
    meta = json.loads((copy / "checkpoint" / "checkpoint.json").read_text())
    assert set(meta["sha256"]) == {"state-00000004.safetensors"}


def test_compile_cache_must_be_private(run, tmp_path, capsys):
    shared = tmp_path / "shared"
    shared.mkdir()
    os.chmod(shared, 0o777)
    with pytest.raises(PermissionError, match="writable by group and others"):
        check_compile_cache(shared)
    os.chmod(shared, 0o775)
    with pytest.raises(PermissionError, match="writable by its group"):
        check_compile_cache(shared)
    with pytest.raises(SystemExit) as exc:
        main(FLAGS + ["--data", str(run["npz"]), "--out", str(tmp_path / "o"), "--compile-cache", str(shared)])
    assert exc.value.code == 2 and "writable by its group" in capsys.readouterr().err
    assert not (tmp_path / "o" / "command.txt").exists()
    os.chmod(shared, 0o755)
    assert check_compile_cache(shared) == shared
    fresh = check_compile_cache(tmp_path / "new" / "cache")
    assert stat.S_IMODE(fresh.stat().st_mode) & 0o077 == 0


@pytest.mark.skipif(os.geteuid() != 0, reason="giving a folder to another user needs root")
def test_compile_cache_of_another_user_is_refused(tmp_path):
    other = tmp_path / "other"
    other.mkdir(mode=0o700)
    os.chown(other, 65534, 65534)
    with pytest.raises(PermissionError, match="owned by uid 65534"):
        check_compile_cache(other)
