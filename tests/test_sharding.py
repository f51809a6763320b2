"""Multi-device runs match one device: the sharded maze sweep and data-parallel training.

XLA:CPU shows several devices only if ``--xla_force_host_platform_device_count`` is set before
JAX is imported, so the comparison runs in a subprocess with 4 host devices, against the same
programs restricted to the first of them. The subprocess prints one JSON line of max differences.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
N_DEVICES = 4

SCRIPT = r"""
import json, sys, tempfile
from pathlib import Path

import jax
import numpy as np

import itps_jax
from benchmarks import runner
from itps_jax.steering import default_guide_ratio
from envs.maze2d import SCENE
from envs.maze2d.demos import training_arrays
from envs.maze2d.trials import load_trials
from itps_jax.train import TrainConfig, checkpoint_template, dp_config, load_checkpoint, train

n_dev = int(sys.argv[1])
devs = jax.devices()
assert len(devs) == n_dev, devs
report = {"n_devices": len(devs)}

def max_diff(a, b, scaled=False):
    # max |a - b| over all leaves; scaled: max |a - b| / (1 + |b|) (allclose with atol = rtol).
    la, lb = jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)
    assert len(la) == len(lb) and len(la) > 0
    out = 0.0
    for x, y in zip(la, lb):
        x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
        assert x.shape == y.shape
        out = max(out, float(np.max(np.abs(x - y) / ((1.0 + np.abs(y)) if scaled else 1.0))))
    return out

# (a) Sweep: 5 trials (not a multiple of 4: padded to 8), batch 2, on 4 devices and on 1 (all 5
# trials in one call, as before sharding; and in calls of 2, the per-device shape of the 4-device run).
policy = itps_jax.load_pretrained(Path("tests/data/reference/dp_small"))
trials = load_trials()[:5]
outs = {}
for name, d, chunk in (("multi", devs, 0), ("single", devs[:1], 0), ("single_chunk2", devs[:1], 2)):
    prog = runner.Program(SCENE.tasks["sketch"], policy, "gd", trials, batch_size=2, num_inference_steps=4, seed=0, chunk=chunk,
                          compiler_options=runner.CI_COMPILER_OPTIONS, devices=d)
    outs[name] = prog(default_guide_ratio("gd"))
    report[f"sweep_{name}_call_sizes"] = sorted(prog.executables)
    args = prog.args(np.minimum(np.arange(prog.padded(5)), 4), 0.0)
    report[f"sweep_{name}_input_devices"] = len(args[1].plan_target.sharding.device_set)
assert outs["multi"]["actions"].shape == outs["single"]["actions"].shape == (5, 2, 63, 2)
assert all(np.isfinite(v).all() for v in outs["multi"].values())
report["sweep_max_diff"] = max_diff(outs["multi"], outs["single"])
report["sweep_max_scaled_diff"] = max_diff(outs["multi"], outs["single"], scaled=True)
report["sweep_same_shape_max_diff"] = max_diff(outs["multi"], outs["single_chunk2"])

# (b) Training: the tiny DP config of tests/test_train.py, global batch 16, 6 steps.
rng = np.random.default_rng(0)
obs, ends = [], []
for _ in range(8):
    n = int(rng.integers(30, 61))
    v = np.cumsum(rng.normal(0.0, 0.02, (n, 2)), axis=0) + rng.normal(0.0, 0.1, 2)
    obs.append(rng.uniform(1.0, 4.0, 2) + np.cumsum(v, axis=0))
data = training_arrays({"observations": np.concatenate(obs).astype(np.float32),
                       "episode_ends": np.cumsum([len(o) for o in obs]).astype(np.int64)})
cfg = TrainConfig(policy=dp_config(down_dims=(16, 32), diffusion_step_embed_dim=16, horizon=16, n_action_steps=15),
                  steps=6, batch=16, lr=1e-3, warmup_steps=2, log_every=3, ckpt_every=100, seed=0,
                  progress=False, fast_compile=True)
trained, raw = {}, {}
with tempfile.TemporaryDirectory() as tmp:
    for name, d in (("multi", devs), ("single", devs[:1])):
        out = Path(tmp) / name
        trained[name] = train(cfg, data, out, devices=d)
        tree, _, meta = load_checkpoint(out / "checkpoint", checkpoint_template(cfg))
        assert meta["step"] == 6 and meta["n_devices"] == len(d), meta
        raw[name] = tree["params"]
        report[f"train_{name}_loss"] = [json.loads(l)["loss"] for l in (out / "log.jsonl").read_text().splitlines()]
report["train_params_max_diff"] = max_diff(raw["multi"], raw["single"])
report["train_ema_max_diff"] = max_diff(trained["multi"].params, trained["single"].params)
report["train_params_max_abs"] = max(float(np.max(np.abs(x))) for x in jax.tree_util.tree_leaves(raw["single"]))
print("RESULT " + json.dumps(report))
"""


def test_multi_device_matches_single_device():
    env = {**os.environ, "JAX_PLATFORMS": "cpu",
           "XLA_FLAGS": f"{os.environ.get('XLA_FLAGS', '')} --xla_force_host_platform_device_count={N_DEVICES}".strip(),
           "PYTHONPATH": os.pathsep.join(p for p in (str(ROOT), os.environ.get("PYTHONPATH")) if p)}
    proc = subprocess.run([sys.executable, "-c", SCRIPT, str(N_DEVICES)], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stdout[-4000:] + proc.stderr[-4000:]
    lines = [line for line in proc.stdout.splitlines() if line.startswith("RESULT ")]
    assert lines, proc.stdout[-4000:] + proc.stderr[-4000:]
    r = json.loads(lines[-1][len("RESULT "):])
    print(r)
    assert r["n_devices"] == N_DEVICES
    # 5 trials run as one call of 8 (3 padded copies) sharded over 4 devices; one device: 5, unsharded.
    assert r["sweep_multi_call_sizes"] == [8] and r["sweep_multi_input_devices"] == N_DEVICES
    assert r["sweep_single_call_sizes"] == [5] and r["sweep_single_input_devices"] == 1
    # Sharding itself changes nothing: one device running the same per-call shape (2 trials)
    # gives the same numbers (measured bit-identical on XLA:CPU).
    assert r["sweep_same_shape_max_diff"] <= 1e-6
    # Against the unsharded 5-trial call, XLA:CPU rounds a vmap of width 5 and one of width 2
    # differently (measured ~8e-6 on actions of magnitude ~10), so compare as allclose with
    # rtol = atol = 1e-5.
    assert r["sweep_max_scaled_diff"] <= 1e-5
    assert len(r["train_multi_loss"]) == len(r["train_single_loss"]) == 2
    assert max(abs(a - b) for a, b in zip(r["train_multi_loss"], r["train_single_loss"])) <= 1e-5
    assert r["train_params_max_diff"] <= 1e-5
    assert r["train_ema_max_diff"] <= 1e-5
