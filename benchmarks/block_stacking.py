"""Block stacking sketch steering: the paper's Table "Block Stacking Results" (§IV-B) and a β sweep.

The block-stacking instance of the scene-generic sweep (:mod:`benchmarks.sweep`): every trial
is a 3-D sketch toward the cube the synthetic user wants picked next (the pick task's shipped
trials unless ``--trials``), or, with ``--task place``, the cube the held one should go on. The DP
samples as the paper's author configured it, DDPM with N = 100 steps and the x̂₀ clip
(``--scheduler DDIM``, ``--steps`` for the others), and runs RS, PR, BI, GD at the paper's text's
β = 25, GD with β = 25 and with β = 100 switched off for the last half of the steps
(``gd25_late0``, ``gd_late0``: the paper's "β_{i≤50} = 0"), GD at β = 100 throughout
(``gd_beta100``, the table's other column), the clip-correct GD (``gd_clip``, β = 25) and SS at
β = 60 with M = 4, 32 samples each (``--methods`` picks a subset or others); the sample closest to
the sketch (RS: an unranked one) is executed in C MuJoCo and scored as TA/CS/AS/AF/MS/MF with 95%
Wilson intervals, beside the collision rate (:mod:`envs.block_stacking.metrics`), and again split
by trial group: whether the batch PR ranks holds a sample for the intended cube (``in_batch``),
and whether the stroke passes through another cube (``cuts_cube``). A stroke is matched, in
steering and in ranking alike, against the reach to the grasp (the first 22 executed steps,
``--span reach``, the default) or, ``--span plan``, resampled over the whole executed plan as the
paper's Eq. 2 does.

Usage::

    python -m benchmarks.block_stacking [--quick | --full] [--out results/block_stacking]
        [--dp block_stacking_dp] [--task pick|place] [--trials path] [--methods a,b]
        [--steps N] [--scheduler DDIM|DDPM] [--towers N] [--stroke hand|reach_hand] [--span reach|plan]

Then the full-tower run (:mod:`benchmarks.block_stacking_towers`): every method builds ``--towers``
four-cube towers (2 quick, 50 full) in a random chosen order, one steered pick and place per
move, executed in C MuJoCo; the rate of towers that stand in order, with its interval.

On a CPU the default is ``--quick`` (8 trials, a three-point β sweep on 4 of them: fewer trials,
not fewer denoising steps); elsewhere ``--full``. Writes ``table.md``, ``results.json`` (with
``"methods"``: the DP's results by method, beside ``"device"`` and ``"date"``), ``tradeoff.png``,
``qualitative.png`` and ``beta_sweep.png`` to ``--out``.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from benchmarks import sweep
from benchmarks.stats import wilson_interval
from benchmarks.block_stacking_towers import STROKES, run_towers
from envs.block_stacking.metrics import SKETCH_STEPS, SPANS

__all__ = ["DEFAULT_OUT", "TABLE", "TOWERS_FULL", "TOWERS_QUICK", "main", "tower_table", "towers"]


def _paper(ta, cs, as_, af, ms, mf):
    return {"ta": ta, "cs": cs, "as": as_, "af": af, "ms": ms, "mf": mf}


#: The paper's Table "Block Stacking Results" (fractions). Its text says GD ran at β = 25 for
#: every step, its table shows GD with β_{i<50} = 0 and with β = 100; the table is kept. Its
#: findings: switching GD off late keeps aligned success (and SS is compared to it); aggressive
#: GD aligns better than PR but succeeds less.
#:
#: The table's two GD columns are variants. ``gd_late0`` is "β_{i<50} = 0": on for the first
#: half of the visited steps (i = N..51 of the paper's N = 100; 5 of our 10 DDIM steps), off
#: after. The paper does not state that variant's β while on; we take 100, the other column's,
#: so that ``gd_late0`` vs ``gd_beta100`` differ in the schedule alone.
TABLE = sweep.Table(
    methods={"dp": ("rs", "pr", "bi", "gd", "gd25_late0", "gd_late0", "gd_beta100", "gd_clip", "ss")},
    variants={"gd_late0": sweep.Variant("gd", 100.0, late_off_share=0.5), "gd_beta100": sweep.Variant("gd", 100.0),
              "gd25_late0": sweep.Variant("gd", 25.0, late_off_share=0.5)},
    paper={"dp": {"pr": _paper(0.33, 1.00, 0.33, 0.00, 0.67, 0.00),
                  "gd_late0": _paper(0.83, 0.84, 0.67, 0.16, 0.17, 0.00),
                  "gd_beta100": _paper(0.86, 0.15, 0.15, 0.71, 0.00, 0.14)}},
    metric_rows=(("ta", "TA ↑"), ("cs", "CS ↑"), ("as", "AS ↑"), ("af", "AF"), ("ms", "MS"),
                 ("mf", "MF ↓"), ("collision", "Collision ↓")),
    units="fractions of trials (collision: of samples)",
    paired_findings=(("gd_late0", "gd_beta100", "as"), ("gd_late0", "gd_beta100", "cs"),
                     ("ss", "gd_late0", "as"), ("gd_beta100", "pr", "ta"), ("gd_beta100", "pr", "cs"),
                     ("gd", "pr", "ta"), ("ss", "gd", "collision")),
    # --quick takes fewer trials rather than fewer denoising steps.
    quick={"trials": 8, "sweep_trials": 4, "beta_grid": (0.0, 150.0)},
    sampler=("DDPM", 100),
)

DEFAULT_OUT = Path("results/block_stacking")
#: Full-tower runs per method: ``--quick`` and ``--full`` (``--towers`` overrides).
TOWERS_QUICK, TOWERS_FULL = 2, 50


def _add_arguments(ap: argparse.ArgumentParser) -> None:
    g = ap.add_argument_group("full-tower run (benchmarks.block_stacking_towers)")
    g.add_argument("--towers", type=int, default=None,
                   help=f"towers per method (default: {TOWERS_QUICK} quick, {TOWERS_FULL} full; 0 skips)")
    g.add_argument("--stroke", choices=STROKES, default="hand",
                   help="the user's strokes: the trials' hand (default) or traced along the demonstrated motion")
    ap.add_argument("--span", choices=SPANS, default="reach",
                    help="what a stroke is matched against, in steering and ranking: the reach to the grasp "
                         f"(reach, the first {SKETCH_STEPS} executed steps; default) or the whole plan (plan, the paper's Eq. 2)")


def _configure_task(args, task):
    return task.with_span(args.span), {"span": args.span}


def towers(methods, policy, guide_ratios: dict, n_towers: int, seed: int = 0, batch_size: int = 32,
           num_inference_steps: int = 10, stroke: str = "hand") -> dict:
    """The full-tower run of each method name (a variant runs its base method at its β).

    Args:
        methods: method names of the table (``TABLE.methods["dp"]``) or its variants.
        policy: the block-stacking DP.
        guide_ratios: ``{name: β}`` as the sweep resolved them (scalar or one per visited step).
        n_towers: towers per method (the same layouts, orders and strokes for every method).
        stroke: how the user draws (:func:`benchmarks.block_stacking_towers.run_towers`).

    Returns:
        ``{name: {"tower": rate, "ci95": [lo, hi], "n": towers, ...the run's other rates...,
        "wall_s": s}}``.
    """
    out = {}
    for m in methods:
        t0 = time.perf_counter()
        run = run_towers(policy, TABLE.base_method(m), guide_ratios[m], n_towers=n_towers, seed=seed,
                         batch_size=batch_size,
                         num_inference_steps=num_inference_steps, stroke=stroke)
        standing = np.asarray(run["tower_standing"], bool)
        rates = dict(run["rates"])
        rates["ci95"] = list(wilson_interval(int(standing.sum()), standing.size))
        rates["n"] = int(standing.size)
        rates["wall_s"] = round(time.perf_counter() - t0, 3)
        out[m] = rates
        print(f"towers {m}: {int(standing.sum())} of {standing.size} stand in the chosen order")
    return out


def tower_table(results: dict) -> str:
    """Markdown of :func:`towers`: tower success with its interval, and how the moves went."""
    lines = ["Full-tower runs: four cubes stacked in a random chosen order by three steered moves "
             "(protocol: benchmarks/block_stacking_towers.py); rates over towers [95% Wilson] and over moves.", "",
             "| Method | Tower stands | Pick: intended | Pick: other | Pick: none | Placed on top | "
             "Standing after moves 1 / 2 / 3 |", "|---|---|---|---|---|---|---|"]
    for m, r in results.items():
        lo, hi = r["ci95"]
        after = " / ".join(f"{x:.2f}" for x in r["standing_after_move"])
        lines.append(f"| {m.upper()} | {r['tower']:.2f} [{lo:.2f}, {hi:.2f}] ({r['n']}) | {r['pick_intended']:.2f} | "
                     f"{r['pick_other']:.2f} | {r['pick_none']:.2f} | {r['placed_on_top']:.2f} | {after} |")
    return "\n".join(lines) + "\n"


def _tower_run(args, report, policies, quick):
    n = args.towers if args.towers is not None else (TOWERS_QUICK if quick else TOWERS_FULL)
    if n <= 0 or "dp" not in policies:
        return {}, ""
    ratios = report["settings"]["guide_ratios"]["dp"]                # the methods this run ran (--methods)
    res = towers(list(ratios), policies["dp"], ratios, n,
                 seed=args.seed, batch_size=args.batch, num_inference_steps=args.steps, stroke=args.stroke)
    return {"towers": res}, tower_table(res)


def main(argv=None) -> dict:
    """``python -m benchmarks.block_stacking``: :func:`benchmarks.sweep.main` on block stacking,
    then the full-tower run of every method.

    Returns the report (also in ``--out``/``results.json``).
    """
    return sweep.main("block_stacking", argv, prog="python -m benchmarks.block_stacking", out=DEFAULT_OUT,
                      add_arguments=_add_arguments, extra_run=_tower_run, table=TABLE,
                      configure_task=_configure_task)


if __name__ == "__main__":
    main()
