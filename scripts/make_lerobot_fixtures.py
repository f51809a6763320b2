"""Small LeRobot 0.4 checkpoints with random weights, and the vectors LeRobot computes with them.

Run with a Python that has ``lerobot==0.4.4`` (CPU torch is enough), e.g.::

    python -m venv /tmp/venv-lerobot && /tmp/venv-lerobot/bin/pip install lerobot==0.4.4
    /tmp/venv-lerobot/bin/python scripts/make_lerobot_fixtures.py            # writes tests/data/lerobot/
    /tmp/venv-lerobot/bin/python scripts/make_lerobot_fixtures.py --check DIR IN.npz OUT.npz

The first form saves each policy with LeRobot's own ``save_pretrained`` and its pre/post-processor
pipelines into ``tests/data/lerobot/<name>/`` and writes ``<name>_vectors.npz`` (plain arrays,
no pickle) with inputs and LeRobot's outputs. ``--check`` loads a folder with LeRobot (as a user
of LeRobot would), runs it on the inputs in ``IN.npz`` and writes its outputs to ``OUT.npz``;
the tests use it to confirm that folders written by itps_jax load in LeRobot.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
from pathlib import Path

import numpy as np
import torch

from lerobot.configs.types import FeatureType, NormalizationMode, PolicyFeature
from lerobot.policies.act.configuration_act import ACTConfig
from lerobot.policies.act.modeling_act import ACTPolicy
from lerobot.policies.act.processor_act import make_act_pre_post_processors
from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig
from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy
from lerobot.policies.diffusion.processor_diffusion import make_diffusion_pre_post_processors
from lerobot.processor import PolicyProcessorPipeline
from lerobot.processor.converters import policy_action_to_transition, transition_to_policy_action

OUT = Path(__file__).resolve().parents[1] / "tests" / "data" / "lerobot"
BATCH = 3
STATE, ENV, ACTION = "observation.state", "observation.environment_state", "action"
M = NormalizationMode


def _features(state_dim, env_dim, action_dim):
    inputs = {STATE: PolicyFeature(FeatureType.STATE, (state_dim,)), ENV: PolicyFeature(FeatureType.ENV, (env_dim,))}
    return inputs, {ACTION: PolicyFeature(FeatureType.ACTION, (action_dim,))}


def _stats(rng, dims):
    """Every statistic LeRobot knows for every feature (the unused ones must not matter)."""
    out = {}
    for key, d in dims.items():
        lo = rng.uniform(-3, 0, d)
        hi = lo + rng.uniform(0.5, 4, d)
        q = np.sort(rng.uniform(lo, hi, (4, d)), axis=0)
        out[key] = {"min": lo, "max": hi, "mean": (lo + hi) / 2 + rng.uniform(-0.2, 0.2, d),
                    "std": rng.uniform(0.3, 2, d), "q01": q[0], "q10": q[1], "q90": q[2], "q99": q[3],
                    "count": np.array([1000])}
        out[key] = {k: torch.as_tensor(v, dtype=torch.float32) for k, v in out[key].items()}
    return out


def _randomise(model, rng):
    """LeRobot's initialisation leaves some weights zero or one; random values test every one."""
    with torch.no_grad():
        for p in model.parameters():
            p.copy_(torch.as_tensor(rng.normal(0, 0.3, tuple(p.shape)), dtype=torch.float32))


DP_CASES = {
    # LeRobot's default mapping: the environment state has no entry, so it is not normalised.
    "dp_default": dict(dims=(2, 2, 2), mapping=None, extra=dict(noise_scheduler_type="DDIM")),
    "dp_modes": dict(dims=(3, 4, 2), mapping={"STATE": M.MEAN_STD, "ENV": M.MIN_MAX, "ACTION": M.QUANTILES},
                     extra=dict(noise_scheduler_type="DDIM", beta_schedule="linear", n_obs_steps=1,
                                clip_sample_range=1.5)),
}
#: LeRobot's final U-Net block normalises with 8 GroupNorm groups whatever n_groups says.
LATER_DP_CASES = {
    "dp_groups4": dict(dims=(2, 2, 2), mapping=None, n_groups=4, extra=dict(noise_scheduler_type="DDIM")),
}
ACT_CASES = {
    # n_vae_encoder_layers differs from n_encoder_layers (the fork would build 1 VAE layer).
    "act_vae": dict(dims=(2, 2, 2), mapping=None, extra=dict(n_encoder_layers=1, n_vae_encoder_layers=2)),
    "act_modes": dict(dims=(3, 2, 4), mapping={"STATE": M.QUANTILE10, "ENV": M.MIN_MAX, "ACTION": M.MEAN_STD},
                      extra=dict(n_encoder_layers=2, n_vae_encoder_layers=1, pre_norm=True,
                                 feedforward_activation="gelu")),
}


def _make(name, case, kind, rng):
    torch.manual_seed(0)
    s, e, a = case["dims"]
    inputs, outputs = _features(s, e, a)
    common = dict(input_features=inputs, output_features=outputs, device="cpu", push_to_hub=False, **case["extra"])
    if case["mapping"] is not None:
        common["normalization_mapping"] = case["mapping"]
    if kind == "dp":
        cfg = DiffusionConfig(horizon=8, n_action_steps=4, down_dims=(16, 32), kernel_size=3,
                              n_groups=case.get("n_groups", 8), diffusion_step_embed_dim=16,
                              num_train_timesteps=50, num_inference_steps=5, **common)
        policy, make = DiffusionPolicy(cfg), make_diffusion_pre_post_processors
    else:
        cfg = ACTConfig(chunk_size=6, n_action_steps=6, dim_model=32, n_heads=4, dim_feedforward=48,
                        latent_dim=8, dropout=0.0, pretrained_backbone_weights=None, **common)
        policy, make = ACTPolicy(cfg), make_act_pre_post_processors
    _randomise(policy, rng)
    pre, post = make(cfg, dataset_stats=_stats(rng, {STATE: s, ENV: e, ACTION: a}))
    folder = OUT / name
    shutil.rmtree(folder, ignore_errors=True)
    policy.save_pretrained(folder)
    pre.save_pretrained(folder)
    post.save_pretrained(folder)
    n_obs = cfg.n_obs_steps
    inputs = {"obs_state": rng.uniform(-3, 3, (BATCH, n_obs, s)), "obs_env": rng.uniform(-3, 3, (BATCH, n_obs, e))}
    if kind == "dp":
        inputs["noise"] = rng.normal(size=(BATCH, cfg.horizon, a))
        inputs["eps_x"] = rng.normal(size=(BATCH, cfg.horizon, a))
        inputs["eps_t"] = rng.integers(0, cfg.num_train_timesteps, BATCH)
    else:
        inputs["vae_action"] = rng.normal(size=(BATCH, cfg.chunk_size, a))
    inputs = {k: v.astype(np.int64 if k == "eps_t" else np.float32) for k, v in inputs.items()}
    out = run(folder, inputs)
    np.savez(OUT / f"{name}_vectors.npz", **inputs, **out)
    print(name, {k: v.shape for k, v in out.items()})


def run(folder: Path, inputs: dict) -> dict:
    """LeRobot's outputs for ``folder`` on ``inputs``, loaded as a LeRobot user loads a policy."""
    kind = json.loads((Path(folder) / "config.json").read_text())["type"]
    policy = (DiffusionPolicy if kind == "diffusion" else ACTPolicy).from_pretrained(folder)
    policy.eval()
    pre = PolicyProcessorPipeline.from_pretrained(folder, config_filename="policy_preprocessor.json")
    post = PolicyProcessorPipeline.from_pretrained(folder, config_filename="policy_postprocessor.json",
                                                   to_transition=policy_action_to_transition,
                                                   to_output=transition_to_policy_action)
    t = {k: torch.as_tensor(v) for k, v in inputs.items()}
    out = {}
    with torch.no_grad():
        if kind == "diffusion":
            batch = pre({STATE: t["obs_state"], ENV: t["obs_env"]})
            out["norm_state"], out["norm_env"] = batch[STATE].numpy(), batch[ENV].numpy()
            cond = policy.diffusion._prepare_global_conditioning(batch)
            out["global_cond"] = cond.numpy()
            out["eps"] = policy.diffusion.unet(t["eps_x"], t["eps_t"], global_cond=cond).numpy()
            plan = policy.diffusion.conditional_sample(t["noise"].shape[0], global_cond=cond, noise=t["noise"])
            out["plan_norm"] = plan.numpy()
            actions = policy.diffusion.generate_actions(batch, noise=t["noise"])
        else:
            batch = pre({STATE: t["obs_state"][:, 0], ENV: t["obs_env"][:, 0]})
            out["norm_state"], out["norm_env"] = batch[STATE].numpy(), batch[ENV].numpy()
            actions = policy.predict_action_chunk(batch)  # eval: the latent is zeros
            out["plan_norm"] = actions.numpy()
            # The VAE encoder (training path): its posterior tests n_vae_encoder_layers' weights.
            policy.model.train()
            vae_batch = dict(batch, action=t["vae_action"],
                             action_is_pad=torch.zeros(t["vae_action"].shape[:2], dtype=torch.bool))
            _, (mu, log_sigma_x2) = policy.model(vae_batch)
            out["vae_mu"], out["vae_log_sigma_x2"] = mu.numpy(), log_sigma_x2.numpy()
        out["actions"] = post(actions).numpy()
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--check", nargs=3, metavar=("FOLDER", "IN_NPZ", "OUT_NPZ"),
                   help="load FOLDER with LeRobot, run it on IN_NPZ, write its outputs to OUT_NPZ")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    if args.check:
        folder, src, dst = args.check
        with np.load(src, allow_pickle=False) as f:
            inputs = dict(f)
        np.savez(dst, **run(Path(folder), inputs))
        return 0
    OUT.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(20)
    for name, case in DP_CASES.items():
        _make(name, case, "dp", rng)
    for name, case in ACT_CASES.items():
        _make(name, case, "act", rng)
    # Added later with its own generator, so the cases above stay as they were made.
    for name, case in LATER_DP_CASES.items():
        _make(name, case, "dp", np.random.default_rng(21))
    return 0


if __name__ == "__main__":
    sys.exit(main())
