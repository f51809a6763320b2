"""What steering a block-stacking pick depends on: the stroke the user draws.

The shipped trials (:mod:`envs.block_stacking.trials`: the same states and intended cubes) are
steered with their stroke replaced by one of four kinds, from a hand's to the demonstrations' own:

* ``hand``: the shipped stroke (the synthetic user's: bowed, offset, ending a little high, with tremor);
* ``pinned``: the same curve with its ends moved exactly onto the gripper and the grasp point
  (:func:`~envs.block_stacking.trials.pinned_stroke`): the offsets removed, the shape kept;
* ``straight``: a straight line from the gripper to the grasp point at minimum-jerk pace
  (:func:`~envs.block_stacking.trials.straight_stroke`);
* ``reach``: the demonstrated reach, over at travel height and straight down, one point per
  control step (:func:`~envs.block_stacking.trials.reach_stroke`): a stroke on the policy's
  manifold;
* ``reach_hand``: that reach traced by hand, with the hand stroke's imprecision (ends off by
  ~1 cm, a sideways bow, uneven speed, tremor: :func:`~envs.block_stacking.trials.draw_reach_stroke`):
  the stroke of a user who draws the motion the samples showed them;
* ``lift_linear`` / ``lift_reach``: the hand stroke seen from above (its ``x, y``) and lifted
  back to 3-D as a top-down drawing is: by height falling linearly in arc length to the grasp
  (:func:`~envs.block_stacking.trials.lift_linear`), or at the demonstrated reach's height and
  pace, over and then down (:func:`~envs.block_stacking.trials.lift_as_reach`).

Every method (names of the scene, variants included, at the scene's β) runs on every kind, as
the steering benchmark runs it (:class:`benchmarks.runner.Program`, the sample closest to the
stroke executed in C MuJoCo: :meth:`envs.block_stacking.tasks.StackingTask.evaluate`). Beside
TA, CS and AS with 95% Wilson intervals it reports what the batch does: Min L2 (m), the share of
the batch's samples that go for the intended cube, the share of trials with at least one such
sample, and where the executed sample goes when it misses (another cube, or none); and each
method's TA minus PR's on the same trials and strokes (paired bootstrap, percentage points).

``--clip off`` (or ``both``) also runs every method with the policy's x̂₀ clip switched off
(``clip_sample = False``; the shipped DP clips x̂₀ to the normalised range [-1, 1], as LeRobot's
default does). Guidance adds β∇ξ to ε inside each DDIM step (Algorithm 1, as published): the
step's x̂₀ moves downhill by β∇ξ·√(1 − ᾱ)/√ᾱ, which at the first, noisiest steps is thousands of
times ∇ξ and so is cut back by the clip, while the step's noise-direction term moves the sample
uphill by β∇ξ·√(1 − ᾱ_prev), unclipped. The rows named ``METHOD/noclip`` show what the clip costs.

Usage::

    python -m experiments.block_stacking_strokes [--methods pr,gd,ss] [--strokes hand,pinned,...]
        [--n-trials 100] [--clip on|off|both] [--out results/block_stacking_strokes]

Writes ``strokes.json`` and ``strokes.md`` to ``--out``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

import numpy as np

from benchmarks.block_stacking import TABLE
from benchmarks.runner import CI_COMPILER_OPTIONS, Program, device_info, load_policies, tiny_policies, write_text
from benchmarks.stats import paired_difference, wilson_interval
from envs.block_stacking.stacking import SCENE
from envs.block_stacking.trials import (Trial, draw_reach_stroke, lift_as_reach, lift_linear, pinned_stroke,
                                       reach_stacks, reach_stroke, sketch_cuts, straight_stroke)

__all__ = ["STROKES", "batch_measures", "main", "restroke", "without_clip"]

#: Stroke kinds: ``name -> stroke(trial, rng) (L, 3)``.
STROKES = {
    "hand": lambda t, rng: np.asarray(t.sketch, np.float32),
    "pinned": lambda t, rng: pinned_stroke(t.sketch, t.gripper_pos, t.target),
    "straight": lambda t, rng: straight_stroke(t.gripper_pos, t.target),
    "reach": lambda t, rng: reach_stroke(t.gripper_pos, t.target, _stacks(t)),
    "reach_hand": lambda t, rng: draw_reach_stroke(rng, t.gripper_pos, t.target, _stacks(t)),
    "lift_linear": lambda t, rng: lift_linear(t.sketch[:, :2], float(t.gripper_pos[2]), t.block_pos),
    "lift_reach": lambda t, rng: lift_as_reach(t.sketch[:, :2], float(t.gripper_pos[2]), t.block_pos),
}


def _stacks(t: Trial) -> np.ndarray:
    """What a reach in trial ``t`` travels over: all cubes for a pick; for a place, the standing
    ones and the place point (:func:`envs.block_stacking.trials.reach_stacks`)."""
    return t.block_pos if t.placement is None else reach_stacks(t.block_pos, t.held, t.target)


def restroke(trials, kind: str, seed: int = 0) -> list[Trial]:
    """The trials with their stroke replaced by :data:`STROKES` ``[kind]`` (``cuts`` re-judged);
    ``seed`` seeds the hand of the drawn kinds (one generator over the trials, in order).

    Raises:
      ValueError: for an unknown kind.
    """
    if kind not in STROKES:
        raise ValueError(f"unknown stroke kind {kind!r}; expected one of {sorted(STROKES)}")
    if kind.startswith("lift_") and any(t.placement is not None for t in trials):
        raise ValueError(f"stroke kind {kind!r} lifts a drawing onto a cube to pick; it has no rule for place trials")
    rng, out = np.random.default_rng([seed, 2]), []
    for t in trials:
        s = STROKES[kind](t, rng)
        out.append(dataclasses.replace(t, sketch=s, cuts=sketch_cuts(s, t.block_pos, t.intended_block)))
    return out


def batch_measures(per: dict, intended: np.ndarray) -> dict:
    """What the batch did, from :meth:`~envs.block_stacking.tasks.StackingTask.evaluate`'s per-trial arrays.

    Args:
        per: with ``target`` ``(N, B)`` (the cube each sample goes for, -1 none) and ``chosen`` ``(N,)``.
        intended: ``(N,)`` the intended cubes.

    Returns:
        ``batch_intended`` (share of all samples going for the intended cube), ``any_intended``
        (share of trials with one such sample at least), ``chosen_other`` / ``chosen_none``
        (share of trials whose executed sample goes for another cube / for none).
    """
    target, intended = np.asarray(per["target"]), np.asarray(intended)
    chosen = target[np.arange(len(target)), np.asarray(per["chosen"])]
    hit = target == intended[:, None]
    return {"batch_intended": float(hit.mean()), "any_intended": float(hit.any(1).mean()),
            "chosen_other": float(((chosen >= 0) & (chosen != intended)).mean()),
            "chosen_none": float((chosen < 0).mean())}


def without_clip(policy):
    """The same DP with its x̂₀ clip switched off (``config.clip_sample = False``)."""
    return dataclasses.replace(policy, config=dataclasses.replace(policy.config, clip_sample=False))


def _rate(x) -> dict:
    x = np.asarray(x, bool)
    return {"rate": float(x.mean()), "ci95": list(wilson_interval(int(x.sum()), int(x.size)))}


def _table(report: dict) -> str:
    r, s = report["results"], report["settings"]
    lines = [f"Block-stacking steering by stroke kind: {s['n_trials']} trials, batch {s['batch']}, "
             f"{s['steps']} DDIM steps, β {s['betas']}; device {report['device']}, {report['date'][:10]}. "
             "TA/CS/AS [95% Wilson]; 'batch → intended': share of all samples going for the intended cube; "
             "'any': trials with one at least; 'miss: other / none': where the executed sample goes when "
             "it misses; ΔTA vs PR: paired with the shipped (clipped) PR where it ran, else PR/noclip, points [95%].", "",
             "| Stroke | Method | TA | CS | AS | Min L2 (m) | batch → intended | any | miss: other / none | ΔTA vs PR |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    ci = lambda d: f"{d['rate']:.2f} [{d['ci95'][0]:.2f}, {d['ci95'][1]:.2f}]"  # noqa: E731
    for kind, by_m in r.items():
        for m, x in by_m.items():
            d = x.get("ta_minus_pr")
            dta = "-" if d is None else f"{100 * d['mean']:+.0f} [{100 * d['ci95'][0]:+.0f}, {100 * d['ci95'][1]:+.0f}]"
            lines.append(f"| {kind} | {m.upper()} | {ci(x['ta'])} | {ci(x['cs'])} | {ci(x['as'])} | {x['min_l2']:.3f} | "
                         f"{x['batch_intended']:.2f} | {x['any_intended']:.2f} | "
                         f"{x['chosen_other']:.2f} / {x['chosen_none']:.2f} | {dta} |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> dict:
    """CLI entry point; returns the report written as ``strokes.json``."""
    ap = argparse.ArgumentParser(prog="python -m experiments.block_stacking_strokes", description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("results/block_stacking_strokes"))
    ap.add_argument("--dp", default=SCENE.policies["dp"], help="shipped name or pretrained_model folder")
    ap.add_argument("--task", choices=list(SCENE.tasks), default="pick", help="whose trials (default: %(default)s)")
    ap.add_argument("--trials", type=Path, default=None, help="trial file (default: the task's shipped trials)")
    ap.add_argument("--n-trials", type=int, default=None, help="first N trials (default: all)")
    ap.add_argument("--methods", default="pr,gd,ss", help="comma-separated method names of the scene")
    ap.add_argument("--strokes", default=",".join(STROKES), help="comma-separated stroke kinds")
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument("--steps", type=int, default=10, help="DDIM steps")
    ap.add_argument("--chunk", type=int, default=25, help="trials per compiled call")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--clip", default="on", choices=("on", "off", "both"),
                    help="the policy's x̂₀ clip as shipped (on), switched off (off: rows METHOD/noclip), or both")
    ap.add_argument("--tiny", action="store_true", help=argparse.SUPPRESS)  # CI: a tiny random policy
    args = ap.parse_args(argv)
    methods = [m for m in args.methods.split(",") if m]
    kinds = [k for k in args.strokes.split(",") if k]
    known = TABLE.methods["dp"]
    bad = [m for m in methods if m not in known] + [k for k in kinds if k not in STROKES]
    if bad or not methods or not kinds:
        ap.error(f"unknown or missing names {bad}: methods from {list(known)}, strokes from {list(STROKES)}")

    t_start = time.perf_counter()
    policy = tiny_policies(SCENE, args.seed)["dp"] if args.tiny else load_policies({"dp": args.dp})["dp"]
    variants = ([("", policy)] if args.clip != "off" else []) + ([("/noclip", without_clip(policy))] if args.clip != "on" else [])
    task = SCENE.tasks[args.task]
    trials = task.load_trials(args.trials)[:args.n_trials]
    intended = np.array([t.intended_block for t in trials])
    options = CI_COMPILER_OPTIONS if args.tiny else None
    results, betas, programs = {}, {}, {}
    for kind in kinds:
        stroked = restroke(trials, kind, args.seed)
        for prog in programs.values():   # one compiled program per method and clip, for every kind
            prog.retarget(stroked)
        per_by_m = {}
        for suffix, pol in variants:
            for m in methods:
                base, name = TABLE.base_method(m), m + suffix
                if (base, suffix) not in programs:
                    programs[base, suffix] = Program(task, pol, base, stroked, args.batch, args.steps, args.seed,
                                                     chunk=args.chunk, compiler_options=options)
                prog = programs[base, suffix]
                _, beta = TABLE.resolve(m, prog.n_visit, task.guide_ratio)
                betas[m] = beta if np.isscalar(beta) else [float(b) for b in np.ravel(beta)]
                summary, per = task.evaluate(base, prog(beta), stroked)
                per_by_m[name] = per
                results.setdefault(kind, {})[name] = {
                    "ta": _rate(per["aligned"]), "cs": _rate(per["success"]), "as": _rate(per["as"]),
                    "min_l2": summary["min_l2"], "collision": summary["collision"], **batch_measures(per, intended)}
                print(f"{kind} {name}: TA {summary['ta']:.2f} CS {summary['cs']:.2f} AS {summary['as']:.2f} "
                      f"min L2 {summary['min_l2']:.3f}", flush=True)
        ref = next((n for n in ("pr", "pr/noclip") if n in per_by_m), None)
        if ref is not None:
            for name in per_by_m:
                if name != ref:
                    results[kind][name]["ta_minus_pr"] = paired_difference(
                        np.asarray(per_by_m[name]["aligned"], np.float64), np.asarray(per_by_m[ref]["aligned"], np.float64))
    report = {**device_info(), "policy": "tiny" if args.tiny else str(args.dp),
              "settings": {"n_trials": len(trials), "batch": args.batch, "steps": args.steps, "seed": args.seed,
                           "methods": methods, "strokes": kinds, "betas": betas, "clip": args.clip},
              "results": results, "wall_s": round(time.perf_counter() - t_start, 3)}
    table = _table(report)
    args.out.mkdir(parents=True, exist_ok=True)
    write_text(args.out / "strokes.md", table)
    write_text(args.out / "strokes.json", json.dumps(report, indent=2) + "\n")
    print(table)
    return report


if __name__ == "__main__":
    main()
