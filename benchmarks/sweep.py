"""The steering sweep, written once over the scene contract: every policy x method on a scene's
trials, scored by the scene's metrics, beside the paper's numbers, with a β sweep.

Each role's policy (``scene.policies``) x method (``scene.methods``) samples a batch of 32 per
trial with 10 DDIM steps, GD and SS at the library's default β (``itps_jax.DEFAULTS``); all
trials of a method run in one compiled program (:class:`benchmarks.runner.Program`), split into
``--chunk`` trials per call. ``python -m benchmarks.<scene>_sweep`` is a thin entry per scene.

Which run is the default depends on the device JAX sees: on a CPU the quick run (20 trials, a
three-point β sweep on 5 of them: minutes on 2 cores), elsewhere the full one (every trial, the
whole β grid). ``--full`` / ``--quick`` choose explicitly; the choice is printed.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path
from typing import Optional, Sequence

import numpy as np
from tqdm import tqdm

import itps_jax
from itps_jax.policies.unet import IMPLS
from itps_jax.steering import DEFAULT_GUIDE_RATIO
from benchmarks import plots
from benchmarks.runner import (CI_COMPILER_OPTIONS, Program, default_chunk, device_info, load_policies,
                               tiny_policies, write_text)
from benchmarks.stats import paired_difference
from envs.scene import load_scene

__all__ = [
    "DEFAULT_BETA", "BETA_GRID", "QUICK_BETA_GRID", "PAIRED_FINDINGS", "QUICK_TRIALS", "QUICK_SWEEP_TRIALS",
    "collision_by_group", "group_table", "paired_findings", "paired_table", "markdown_table", "run_mode",
    "build_parser", "main",
]

#: The guide ratios the sweep runs GD and SS at: the library's defaults (the paper's, §III-A).
DEFAULT_BETA = DEFAULT_GUIDE_RATIO
BETA_GRID = (0.0, 5.0, 10.0, 20.0, 40.0, 60.0, 100.0, 150.0)
QUICK_BETA_GRID = (0.0, 150.0)  # plus the default β, reused from the main run
QUICK_TRIALS, QUICK_SWEEP_TRIALS = 20, 5
#: The paper's collision findings as (method, baseline) pairs: "SS collides no more than GD and BI".
PAIRED_FINDINGS = (("ss", "bi"), ("ss", "gd"), ("pr", "rs"))


def collision_by_group(per: dict, groups: dict) -> dict:
    """Collision rate per role x method over each named trial group (``None`` for an empty one):
    e.g. tells a sketch that leads into walls from a policy that leaves its manifold."""
    def mean(x):
        return float(np.mean(x)) if x.size else None

    return {p: {m: {g: mean(r["collision"][mask]) for g, mask in groups.items()} for m, r in d.items()}
            for p, d in per.items()}


def group_table(by_group: dict, groups: dict) -> str:
    """Markdown for :func:`collision_by_group`."""
    fmt = lambda v: "-" if v is None else f"{v:.3f}"  # noqa: E731
    names = list(groups)
    lines = ["Collision by trial group: " + ", ".join(f"{g} ({int(groups[g].sum())} trials)" for g in names) + ".",
             "", "| Policy | Method | " + " | ".join(names) + " |", "|---|---|" + "---|" * len(names)]
    for p, d in by_group.items():
        for m, r in d.items():
            lines.append(f"| {p.upper()} | {m.upper()} | " + " | ".join(fmt(r[g]) for g in names) + " |")
    return "\n".join(lines) + "\n"


def paired_findings(per: dict, role: str = "dp") -> dict:
    """:func:`benchmarks.stats.paired_difference` of collision for each pair in
    :data:`PAIRED_FINDINGS` that ``role`` ran."""
    runs = per.get(role, {})
    return {f"{m}-{b}": paired_difference(runs[m]["collision"], runs[b]["collision"])
            for m, b in PAIRED_FINDINGS if m in runs and b in runs}


def paired_table(paired: dict) -> str:
    """Markdown for :func:`paired_findings` (percentage points)."""
    lines = ["Collision differences on the same trials (DP; percentage points, 95% paired bootstrap "
             "over trials):", "", "| Pair | Difference | 95% interval |", "|---|---|---|"]
    for k, r in paired.items():
        lo, hi = r["ci95"]
        lines.append(f"| {k.upper().replace('-', ' − ')} | {100 * r['mean']:+.2f} | "
                     f"[{100 * lo:+.2f}, {100 * hi:+.2f}] |")
    return "\n".join(lines) + "\n"


def markdown_table(scene, results: dict, caption: str = "") -> str:
    """Rows: each role x metric of ``scene.metric_rows``; columns: methods; cells ``ours (paper)``."""
    methods = list(dict.fromkeys(m for ms in scene.methods.values() for m in ms))
    lines = ["| Policy | Metric | " + " | ".join(m.upper() for m in methods) + " |",
             "|---|---|" + "---|" * len(methods)]
    for role in scene.methods:
        if role not in results:
            continue
        for key, label in scene.metric_rows:
            cells = []
            for m in methods:
                r, p = results[role].get(m), scene.paper.get(role, {}).get(m)
                ours = f"{r[key]:.3f}" if r else "-"
                cells.append(f"{ours} ({p[key]:.2f})" if p and key in p else ours)
            lines.append(f"| {role.upper()} | {label} | " + " | ".join(cells) + " |")
    return (caption + "\n\n" if caption else "") + "\n".join(lines) + "\n"


def run_mode(args: argparse.Namespace, platform: str) -> tuple[bool, str]:
    """``(quick, why)``: ``--quick``/``--full`` as given, else quick on a CPU and full elsewhere."""
    if args.quick and args.full:
        raise SystemExit("--quick and --full exclude each other")
    if args.quick or args.full:
        return bool(args.quick), "as asked"
    if platform == "cpu":
        return True, "the default on a CPU; --full runs every trial and the whole β grid, about half an hour on 2 cores"
    return False, f"the default on a {platform.upper()}; --quick runs 20 trials"


def build_parser(scene, prog: Optional[str] = None) -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog=prog or f"python -m benchmarks.sweep {scene.name}",
                                 description=f"{scene.name}: steering sweep, every policy x method, beside the paper.")
    mode = ap.add_argument_group("run size (default: --quick on a CPU, --full elsewhere)")
    mode.add_argument("--quick", action="store_true",
                      help=f"{QUICK_TRIALS} trials, 3-point β sweep on {QUICK_SWEEP_TRIALS} trials")
    mode.add_argument("--full", action="store_true", help="every trial, the whole β grid")
    ap.add_argument("--out", type=Path, default=Path(f"results/{scene.name}_sweep"))
    for role, name in scene.policies.items():
        ap.add_argument(f"--{role}", default=name, help="shipped name or pretrained_model folder ('none' skips)")
    ap.add_argument("--trials", type=Path, default=None, help="trial file (default: the scene's shipped trials)")
    ap.add_argument("--n-trials", type=int, default=None, help="first N trials (default: all; quick: 20)")
    ap.add_argument("--sweep-trials", type=int, default=None, help="trials in the β sweep (default: all; quick: 5)")
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument("--steps", type=int, default=10, help="DDIM steps")
    ap.add_argument("--chunk", type=int, default=None,
                    help="trials per compiled call (0: all at once; default: 10 on a CPU, else all)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--no-sweep", action="store_true", help="skip the β sweep")
    ap.add_argument("--dtype", default="float32", choices=("float32", "bfloat16"),
                    help="the DP's U-Net arithmetic (DiffusionPolicy.compute_dtype)")
    ap.add_argument("--unet-impl", default="reference", choices=IMPLS,
                    help="the DP's U-Net implementation (DiffusionPolicy.unet_impl); on a CPU with bf16 "
                         "matrix units, --unet-impl gemm --dtype bfloat16 is the fast pair")
    ap.add_argument("--tiny", action="store_true", help=argparse.SUPPRESS)  # CI: tiny random policies
    return ap


def main(scene_name: str, argv: Optional[Sequence[str]] = None, prog: Optional[str] = None) -> dict:
    """The sweep on scene ``scene_name``; returns the report it also writes to ``results.json``.

    ``prog`` names the command in ``--help`` (a scene's entry module passes its own).
    """
    scene = load_scene(scene_name)
    args = build_parser(scene, prog).parse_args(argv)
    t_start = time.perf_counter()
    info = device_info()
    quick, why = run_mode(args, info["platform"])
    args.out.mkdir(parents=True, exist_ok=True)
    policies = (tiny_policies(scene, args.seed) if args.tiny
                else load_policies({role: getattr(args, role) for role in scene.policies}))
    if "dp" in policies:
        policies["dp"] = dataclasses.replace(policies["dp"], compute_dtype=args.dtype, unet_impl=args.unet_impl)
    trials = scene.load_trials(args.trials)
    n = args.n_trials or (QUICK_TRIALS if quick else len(trials))
    trials = trials[:n]
    n_sweep = min(args.sweep_trials or (QUICK_SWEEP_TRIALS if quick else n), n)
    chunk = default_chunk(args.chunk, info["platform"])
    print(f"{'quick' if quick else 'full'} run: {why}.\ndevice: {info['device']} ({info['platform']}) "
          f"x {info['n_devices']} (trials sharded); {len(trials)} trials x batch {args.batch}")

    results, per, samples, timing, programs = {}, {}, {}, {}, {}
    for role, policy in policies.items():
        results[role], per[role], samples[role], timing[role] = {}, {}, {}, {}
        for m in scene.methods[role]:
            prog = Program(scene, policy, m, trials, args.batch, args.steps, args.seed, chunk,
                           compiler_options=CI_COMPILER_OPTIONS if args.tiny else None)
            programs[role, m] = prog
            t0 = time.perf_counter()
            prog.compiled(min(prog.chunk, n))
            t1 = time.perf_counter()
            out = prog(DEFAULT_BETA.get(m, 0.0), desc=f"{role}/{m}")
            t2 = time.perf_counter()
            summary, per[role][m] = scene.evaluate(m, out, trials, args.seed)
            summary["non_finite"] = float(1.0 - np.mean(np.isfinite(out["actions"]).all(axis=(-2, -1))))
            results[role][m] = summary
            timing[role][m] = {"compile_s": round(t1 - t0, 3), "run_s": round(t2 - t1, 3)}
            samples[role][m] = out["policy_actions"] if m == "op" else out["actions"]

    sweep, sweep_timing = {}, {}
    if "dp" in policies and not args.no_sweep:
        grid = sorted(set(QUICK_BETA_GRID if quick else BETA_GRID))
        for m in ("gd", "ss"):
            rows, t0 = [], time.perf_counter()
            betas = sorted(set(grid) | {DEFAULT_BETA[m]})
            for beta in tqdm(betas, desc=f"dp/{m} β sweep ({n_sweep} trials)", unit="β"):
                if beta == DEFAULT_BETA[m]:  # the main run's trials already hold this point
                    sub = {k: v[:n_sweep] for k, v in per["dp"][m].items()}
                    summary = scene.summarize(sub)
                else:
                    out = programs["dp", m](beta, n=n_sweep)
                    summary, _ = scene.evaluate(m, out, trials[:n_sweep], args.seed)
                rows.append({"beta": beta, **{k: v for k, v in summary.items() if not isinstance(v, dict)}})
            sweep[m], sweep_timing[m] = rows, round(time.perf_counter() - t0, 3)

    caption = (f"{scene.name} steering: ours (paper). {len(trials)} trials x {args.batch} samples, "
               f"{args.steps} DDIM steps, GD β={DEFAULT_BETA['gd']:g}, SS β={DEFAULT_BETA['ss']:g} M=4; "
               f"{scene.units}; DP U-Net {args.unet_impl}/{args.dtype}; device {info['device']}.")
    groups = scene.trial_groups(trials)
    by_group = collision_by_group(per, groups)
    paired = paired_findings(per)
    table = markdown_table(scene, results, caption) + "\n" + group_table(by_group, groups)
    if paired:
        table += "\n" + paired_table(paired)
    plots.plot_tradeoff(results, scene.paper, scene.metric_rows, scene.units, args.out / "tradeoff.png")
    plots.plot_qualitative(scene, samples, trials, per, args.out / "qualitative.png")
    if sweep:
        plots.plot_beta_sweep(sweep, scene.metric_rows, scene.units, args.out / "beta_sweep.png")
    wall = time.perf_counter() - t_start
    report = {
        **info,
        "scene": scene.name,
        "settings": {"trials": str(args.trials or scene.default_trials), "n_trials": len(trials),
                     "batch_size": args.batch, "num_inference_steps": args.steps, "beta": DEFAULT_BETA,
                     "ss_mcmc_steps": itps_jax.DEFAULTS["ss_mcmc_steps"], "op_steps": itps_jax.DEFAULTS["op_steps"],
                     "seed": args.seed, "chunk": min(chunk or len(trials), len(trials)), "quick": quick,
                     "tiny": args.tiny, "sweep_trials": n_sweep, "dp_compute_dtype": args.dtype,
                     "dp_unet_impl": args.unet_impl,
                     "policies": {k: (("tiny" if args.tiny else getattr(args, k)), type(p).__name__,
                                      dict(horizon=p.horizon, T=p.config.n_action_steps))
                                  for k, p in policies.items()}},
        "results": results, "paper": scene.paper,
        "beta_sweep": sweep, "timing": timing, "beta_sweep_s": sweep_timing, "wall_s": round(wall, 3),
        "trial_groups": {g: int(mask.sum()) for g, mask in groups.items()},
        "collision_by_group": by_group,
        "paired_collision": paired,
        "per_trial_collision": {p: {m: [round(float(x), 6) for x in r["collision"]] for m, r in d.items()}
                                for p, d in per.items()},
    }
    write_text(args.out / "table.md", table)
    write_text(args.out / "results.json", json.dumps(report, indent=2) + "\n")
    print(table)
    print(f"wall {wall:.1f} s; wrote {args.out}/table.md, results.json and PNGs")
    return report



if __name__ == "__main__":
    import sys

    from envs.scene import SCENES

    if len(sys.argv) < 2 or sys.argv[1] not in SCENES:
        sys.exit(f"usage: python -m benchmarks.sweep SCENE [options]; SCENE is one of {list(SCENES)} "
                 "(python -m benchmarks.sweep SCENE --help lists the options)")
    main(sys.argv[1], sys.argv[2:])
