"""The sweep's method variants and β schedules, Program's β (scalar or per visited step) against
``itps_jax.steer``, Wilson intervals, and the block-stacking entry end to end."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

import itps_jax
from benchmarks import runner
from benchmarks.stats import wilson_interval
from benchmarks.block_stacking import TABLE as BS_TABLE
from benchmarks.maze2d import TABLE as MAZE_TABLE
from benchmarks.sweep import Table, Variant, paired_findings, proportion_intervals
from itps_jax.scenes import load_scene, task_of
from itps_jax.steering import DEFAULT_GUIDE_RATIO


# --- variants -> β per visited step ----------------------------------------------------------

@pytest.mark.parametrize("variant, n, want", [
    (Variant("gd", 100.0, late_off_share=0.5), 10, [100.0] * 5 + [0.0] * 5),
    (Variant("gd", 100.0, late_off_share=0.5), 100, [100.0] * 50 + [0.0] * 50),  # the paper's N = 100, I = 50
    (Variant("gd", 100.0, late_off_share=0.5), 5, [100.0] * 3 + [0.0] * 2),      # floor(2.5) steps off
    (Variant("gd", 100.0), 10, [100.0] * 10),
    (Variant("ss", 7.5, late_off_share=0.3), 4, [7.5, 7.5, 7.5, 0.0]),
])
def test_variant_guide_ratios(variant, n, want):
    g = variant.guide_ratios(n)
    assert g.dtype == np.float32 and g.tolist() == want


@pytest.mark.parametrize("kwargs", [dict(method="pr", guide_ratio=1.0), dict(method="gd", guide_ratio=-1.0),
                                    dict(method="gd", guide_ratio=1.0, late_off_share=1.0),
                                    dict(method="gd", guide_ratio=float("nan"))])
def test_variant_rejects_what_cannot_run(kwargs):
    with pytest.raises(ValueError):
        Variant(**kwargs)


def test_tables_resolve_their_methods_at_the_tasks_beta():
    pick, sketch = task_of(load_scene("block_stacking")), task_of(load_scene("maze2d"))
    assert BS_TABLE.methods["dp"] == ("rs", "pr", "bi", "gd", "gd25_late0", "gd_late0", "gd_beta100", "gd_clip", "ss")
    # The paper's sampler is block stacking's default (the maze keeps the published maze code's).
    assert BS_TABLE.sampler == ("DDPM", 100) and MAZE_TABLE.sampler == ("DDIM", 10)
    base, beta = BS_TABLE.resolve("gd25_late0", 100, pick.guide_ratio)
    assert base == "gd" and beta.tolist() == [25.0] * 50 + [0.0] * 50
    assert BS_TABLE.resolve("gd", 10, pick.guide_ratio) == ("gd", 25.0)
    assert BS_TABLE.resolve("ss", 10, pick.guide_ratio) == ("ss", 60.0)
    assert BS_TABLE.resolve("rs", 10, pick.guide_ratio) == ("rs", 0.0)
    base, beta = BS_TABLE.resolve("gd_late0", 10, pick.guide_ratio)
    assert base == "gd" and beta.tolist() == [100.0] * 5 + [0.0] * 5
    base, beta = BS_TABLE.resolve("gd_beta100", 10, pick.guide_ratio)
    assert base == "gd" and beta.tolist() == [100.0] * 10
    assert BS_TABLE.base_method("gd_late0") == "gd" and BS_TABLE.base_method("pr") == "pr"
    assert "first 5 of 10 steps" in BS_TABLE.variants["gd_late0"].describe(10)
    # The maze runs the library's defaults and no variants, as before variants existed.
    assert dict(sketch.guide_ratio) == dict(DEFAULT_GUIDE_RATIO) and MAZE_TABLE.variants == {}
    assert sketch.proportion_metrics == {}
    assert MAZE_TABLE.methods == {"act": ("rs", "pr", "op"), "dp": ("rs", "pr", "op", "bi", "gd", "ss")}
    # Every paper column of block stacking is a method it runs.
    assert set(BS_TABLE.paper["dp"]) <= set(BS_TABLE.methods["dp"])


def test_a_table_refuses_an_unknown_method_name_and_a_shadowing_variant():
    with pytest.raises(ValueError, match="gd_typo"):
        Table(methods={"dp": ("rs", "gd_typo")}, paper={}, metric_rows=(), units="")
    with pytest.raises(ValueError, match="shadow"):
        Table(methods={"dp": ("gd",)}, paper={}, metric_rows=(), units="", variants={"gd": Variant("gd", 1.0)})


def test_a_named_trial_file_runs_whole_and_quick_trims_only_the_shipped_trials():
    from argparse import Namespace

    from benchmarks.sweep import run_size

    q = dict(trials=20, sweep_trials=5, beta_grid=(0.0,))
    table = Table(methods={"dp": ("rs",)}, paper={}, metric_rows=(), units="", quick=q)
    ns = lambda **kw: Namespace(**{"n_trials": None, "sweep_trials": None, "trials": None, **kw})  # noqa: E731
    assert run_size(ns(), True, table, 100) == (20, 5)                    # quick, shipped trials
    assert run_size(ns(trials="mine.jsonl"), True, table, 60) == (60, 5)  # quick, a named file: all of it
    assert run_size(ns(trials="mine.jsonl"), False, table, 60) == (60, 60)
    assert run_size(ns(n_trials=8), True, table, 100) == (8, 5)
    assert run_size(ns(n_trials=500), False, table, 100) == (100, 100)
    assert run_size(ns(sweep_trials=3), False, table, 10) == (10, 3)


def test_methods_option_refuses_a_name_that_is_neither_a_method_nor_a_variant(capsys):
    from benchmarks import block_stacking

    with pytest.raises(SystemExit):
        block_stacking.main(["--tiny", "--methods", "gd,gd_clipp", "--out", "/nonexistent/never_written"])
    assert "gd_clipp" in capsys.readouterr().err


# --- Program's β against steer ---------------------------------------------------------------

@pytest.fixture(scope="module")
def gd_program(dp_policy):
    scene = task_of(load_scene("maze2d"))
    trials = scene.load_trials()[:2]
    prog = runner.Program(scene, dp_policy, "gd", trials, batch_size=2, num_inference_steps=4, seed=3,
                          compiler_options=runner.CI_COMPILER_OPTIONS)
    return scene, trials, prog


def _steer(scene, policy, trial, key, beta):
    return itps_jax.steer(policy, scene.interaction(trial, "gd", policy), "gd", obs=scene.observation(trial, policy),
                          key=key, batch_size=2, guide_ratio=beta, num_inference_steps=4).actions


@pytest.mark.parametrize("beta", [20.0, [80.0, 80.0, 0.0, 0.0]])
def test_program_matches_steer_at_a_scalar_or_per_step_beta(gd_program, dp_policy, beta):
    scene, trials, prog = gd_program
    out = prog(beta)["actions"]
    # Same keys and β: the same samples, to the rounding that vmap and -O0 change (~1e-5 here).
    for i, t in enumerate(trials):
        np.testing.assert_allclose(out[i], _steer(scene, dp_policy, t, prog.keys[i], beta), rtol=1e-5, atol=1e-5)
    # One executable serves scalars and schedules alike.
    assert len(prog.executables) == 1


def test_program_beta_schedule_changes_the_samples_and_checks_its_length(gd_program):
    _, _, prog = gd_program
    assert prog.n_visit == 4
    full, late0 = prog(80.0)["actions"], prog([80.0, 80.0, 0.0, 0.0])["actions"]
    assert not np.allclose(full, late0)  # β off for the later steps is not β throughout
    np.testing.assert_array_equal(prog(np.full(4, 80.0))["actions"], full)
    with pytest.raises(ValueError, match="visited denoising step"):
        prog([1.0, 2.0, 3.0])


def test_program_retargeted_to_other_trials_gives_a_new_programs_samples_without_compiling(dp_policy):
    scene = task_of(load_scene("maze2d"))
    trials = scene.load_trials()
    make = lambda ts: runner.Program(scene, dp_policy, "gd", ts, batch_size=2, num_inference_steps=4, seed=3,  # noqa: E731
                                     compiler_options=runner.CI_COMPILER_OPTIONS)
    prog = make(trials[:2])
    first = prog(20.0)["actions"]
    prog.retarget(trials[2:4])
    moved = prog(20.0)["actions"]
    assert len(prog.executables) == 1 and not np.allclose(moved, first)
    np.testing.assert_array_equal(moved, make(trials[2:4])(20.0)["actions"])
    with pytest.raises(ValueError, match="retarget needs 2 trials"):
        prog.retarget(trials[:3])


# --- intervals and paired findings -----------------------------------------------------------

def test_wilson_interval_hand_computed():
    # z = 2, 2 of 4: centre (0.5 + 4/8) / (1 + 4/4) = 0.5; half 2 sqrt(1/16 + 4/64) / 2 = sqrt(2)/4.
    lo, hi = wilson_interval(2, 4, z=2.0)
    assert lo == pytest.approx(0.5 - math.sqrt(2) / 4) and hi == pytest.approx(0.5 + math.sqrt(2) / 4)
    # z = 2, 0 of 4: centre 0.5 / 2 = 0.25, half 2 sqrt(4/64) / 2 = 0.25.
    assert wilson_interval(0, 4, z=2.0) == pytest.approx((0.0, 0.5))
    assert wilson_interval(4, 4, z=2.0) == pytest.approx((0.5, 1.0))
    # z = 1.96: 8 of 10 (p 0.8) is [0.4902, 0.9433]; 83 of 100 [0.7445, 0.8911].
    assert wilson_interval(8, 10) == pytest.approx((0.4902, 0.9433), abs=1e-4)
    assert wilson_interval(83, 100) == pytest.approx((0.7445, 0.8911), abs=1e-4)
    assert wilson_interval(0, 3)[0] == 0.0 and wilson_interval(3, 3)[1] == 1.0
    with pytest.raises(ValueError):
        wilson_interval(5, 4)


def test_intervals_and_paired_findings_from_per_trial_indicators():
    per = {"dp": {"a": {"aligned": np.array([1, 1, 1, 0], bool), "collision": np.array([0.5, 0.0, 0.0, 0.0])},
                  "b": {"aligned": np.array([0, 1, 0, 0], bool), "collision": np.array([0.0, 0.0, 0.0, 0.0])}}}
    ci = proportion_intervals(per["dp"]["a"], {"ta": "aligned"})
    assert ci == {"ta": list(wilson_interval(3, 4))}
    paired = paired_findings(per, (("a", "b", "ta"), ("a", "b", "collision"), ("a", "zz", "ta")), {"ta": "aligned"})
    assert set(paired) == {"ta", "collision"} and set(paired["ta"]) == {"a-b"}  # "zz" did not run
    assert paired["ta"]["a-b"]["mean"] == pytest.approx(0.5)
    assert paired["collision"]["a-b"]["mean"] == pytest.approx(0.125)


def test_outcomes_split_by_a_group_the_ranked_batch_decides():
    from benchmarks.sweep import outcome_group_table, outcomes_by_group

    pick = task_of(load_scene("block_stacking"))
    trials = pick.load_trials()[:3]
    intended = [t.intended_block for t in trials]
    # PR's batch (2 samples each) holds the intended cube in trials 0 and 2, not in trial 1.
    targets = np.array([[intended[0], -1], [(intended[1] + 1) % 4, -1], [-1, intended[2]]])
    groups = pick.trial_groups(trials, {"pr": {"target": targets}})
    assert groups["in_batch"].tolist() == [True, False, True] and groups["not_in_batch"].tolist() == [False, True, False]
    assert "in_batch" not in pick.trial_groups(trials)          # no run, no batch groups
    per = {"dp": {"pr": {"aligned": np.array([1, 0, 0], bool), "success": np.array([1, 1, 0], bool),
                         "as": np.array([1, 0, 0], bool)}}}
    split = outcomes_by_group(per, groups, pick.proportion_metrics)
    assert split["dp"]["pr"]["in_batch"] == {"ta": 0.5, "cs": 0.5, "as": 0.5}
    assert split["dp"]["pr"]["not_in_batch"] == {"ta": 0.0, "cs": 1.0, "as": 0.0}
    assert split["dp"]["pr"]["cuts_cube"] is None or "ta" in split["dp"]["pr"]["cuts_cube"]
    assert "| DP | PR |" in outcome_group_table(split, groups) and "0.50 / 0.50 / 0.50" in outcome_group_table(split, groups)


# --- the entry point ---------------------------------------------------------------------------

def test_block_stacking_entry_runs_every_variant_with_intervals(tmp_path):
    from benchmarks import block_stacking

    scene = task_of(load_scene("block_stacking"))
    # Every variant and the plain GD it varies (RS, BI, gd_clip and SS run in the place and maze
    # sweeps' tests).
    methods = ("pr", "gd", "gd25_late0", "gd_late0", "gd_beta100")
    report = block_stacking.main(["--tiny", "--quick", "--n-trials", "2", "--sweep-trials", "1", "--batch", "4",
                                  "--steps", "2", "--towers", "1", "--methods", ",".join(methods),
                                  "--out", str(tmp_path)])
    saved = json.loads((tmp_path / "results.json").read_text())
    assert saved["device"] and saved["date"] and saved["methods"] == saved["results"]["dp"]
    assert (tmp_path / "qualitative.png").is_file() and (tmp_path / "table.md").is_file()
    assert list(saved["methods"]) == list(methods) and saved["settings"]["task"] == "pick"
    assert saved["settings"]["scheduler"] == "DDPM" and saved["settings"]["num_inference_steps"] == 2
    for m, r in saved["methods"].items():
        assert {"ta", "cs", "as", "af", "ms", "mf", "collision"} <= set(r)
        assert r["as"] + r["af"] + r["ms"] + r["mf"] == pytest.approx(1.0)
        assert set(r["ci95"]) == set(scene.proportion_metrics)
        for k, (lo, hi) in r["ci95"].items():
            assert 0.0 <= lo <= r[k] <= hi <= 1.0 and hi - lo > 0
    assert saved["settings"]["guide_ratios"]["dp"]["gd_late0"] == [100.0, 0.0]
    assert {row["beta"] for row in saved["beta_sweep"]["gd"]} == {0.0, 25.0, 150.0}
    assert set(saved["paired"]) == {"as", "cs", "ta"}          # the collision pair is SS − GD: SS did not run
    table = (tmp_path / "table.md").read_text()
    assert "| Policy | Metric | PR | GD | GD25_LATE0 | GD_LATE0 | GD_BETA100 |" in table
    # Outcomes split by whether PR's batch holds the intended cube, each group's trials counted once.
    split = saved["outcomes_by_group"]["dp"]["pr"]
    assert saved["trial_groups"]["in_batch"] + saved["trial_groups"]["not_in_batch"] == 2
    if saved["trial_groups"]["not_in_batch"]:
        assert split["not_in_batch"]["ta"] == 0.0          # PR cannot align with a cube its batch lacks
    assert "TA / CS / AS by trial group" in table
    r = saved["methods"]["gd_late0"]
    assert f"{r['ta']:.3f} [{r['ci95']['ta'][0]:.2f}, {r['ci95']['ta'][1]:.2f}] (0.83)" in table
    assert "GD_LATE0 = GD β=100 for the first 1 of 2 steps then 0" in table
    assert report["methods"].keys() == saved["methods"].keys()
    # The full-tower run: every method (a variant at its own β), one tower each, in the table.
    assert list(saved["towers"]) == list(methods)
    for m, r in saved["towers"].items():
        lo, hi = r["ci95"]
        assert r["n"] == 1 and 0.0 <= lo <= r["tower"] <= hi <= 1.0
        assert r["pick_intended"] + r["pick_other"] + r["pick_none"] == pytest.approx(1.0)
    assert "Full-tower runs" in table and "| GD_LATE0 |" in table.split("Full-tower runs")[1]
