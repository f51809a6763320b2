"""Block stacking sketch steering: the paper's Table "Block Stacking Results" (§IV-B) and a β sweep.

The block-stacking instance of the scene-generic sweep (:mod:`benchmarks.sweep`): every trial
is a 3-D sketch toward the cube the synthetic user wants picked next
(``envs/block_stacking/data/trials.jsonl`` unless ``--trials``). The DP runs RS, PR, BI, GD at
the paper's β = 25, the table's two GD columns (``gd_late0``: β = 100 for the first half of the
denoising steps and 0 after; ``gd_beta100``: β = 100 throughout) and SS at β = 60 with M = 4,
32 samples each with 10 DDIM steps; the sample closest to the sketch is executed in C MuJoCo
and scored as TA/CS/AS/AF/MS/MF with 95% Wilson intervals, beside the collision rate
(:mod:`envs.block_stacking.metrics`).

Usage::

    python -m benchmarks.block_stacking [--quick | --full] [--out results/block_stacking]
        [--dp block_stacking_dp] [--trials path]

On a CPU the default is ``--quick`` (20 trials, a three-point β sweep on 5 of them); elsewhere
``--full``. Writes ``table.md``, ``results.json`` (with ``"methods"``: the DP's results by
method, beside ``"device"`` and ``"date"``), ``tradeoff.png``, ``qualitative.png`` and
``beta_sweep.png`` to ``--out``.
"""

from __future__ import annotations

from pathlib import Path

from benchmarks import sweep

__all__ = ["DEFAULT_OUT", "main"]

DEFAULT_OUT = Path("results/block_stacking")


def main(argv=None) -> dict:
    """``python -m benchmarks.block_stacking``: :func:`benchmarks.sweep.main` on block stacking.

    Returns the sweep's report (also in ``--out``/``results.json``).
    """
    report = sweep.main("block_stacking", argv, prog="python -m benchmarks.block_stacking", out=DEFAULT_OUT)
    # Hook: a block-stacking-only run (the full four-cube tower) goes here, adding its results to
    # ``report`` and rewriting results.json atomically (benchmarks.runner.write_text).
    return report


if __name__ == "__main__":
    main()
