"""Maze benchmark pieces: reference metrics, the ITPS trial format, shipped trials, the sweep pipeline."""

import json

import numpy as np

import itps_jax
import pytest

from envs.maze2d import metrics
from envs.maze2d.trials import (DEFAULT_PATH, Trial, gui_to_maze, load_trials, maze_to_gui, save_trials,
                                synthesize_trials)

pytestmark = pytest.mark.slow  # end to end: the sweep

# Row 1 of the maze is "100001000001": cells (1, 1)..(1, 4) are free, (0, *) and (1, 5) are walls.
FREE = (1.0, 1.0)
WALL = (0.0, 1.0)


def _sketch(n, wall_at=()):
    s = np.tile(np.asarray(FREE), (n, 1))
    for i in wall_at:
        s[i] = WALL
    return s


# ---------------------------------------------------------------------------------- metrics


def test_resample_integer_indices():
    s = np.arange(3.0)[:, None] * [1, 1]
    # floor(linspace(0, 2, 5)) = 0 0 1 1 2: repeats points, never interpolates.
    assert itps_jax.objectives.resample_sketch(s, 5)[:, 0].tolist() == [0, 0, 1, 1, 2]
    assert itps_jax.objectives.resample_sketch(np.arange(5.0)[:, None], 3)[:, 0].tolist() == [0, 2, 4]


def test_trial_metrics_hand_computed():
    target = np.array([[3.0, 1.0], [1.0, 2.0]])  # sketch of L = 2 = T
    a = np.array([[[[3.0, 1.0], [1.0, 2.0]],      # exact: L2 0, free
                   [[3.0, 4.0], [1.0, 2.0]],      # 3 off at t=0: L2 (3 + 0) / 2 = 1.5; (3, 4) free
                   [[3.0, 1.0], [0.0, 2.0]]]])    # 1 off at t=1: L2 0.5; (0, 2) is a wall
    per = metrics.trial_metrics(a, [target], "pr")
    np.testing.assert_allclose(per["l2"], [[0.0, 1.5, 0.5]])
    assert per["min_l2"].tolist() == [0.0]
    np.testing.assert_allclose(per["avg_l2"], [2 / 3])
    assert per["collided"].tolist() == [[False, False, True]]
    np.testing.assert_allclose(per["collision"], [1 / 3])
    s = metrics.summarize(per)
    np.testing.assert_allclose([s["min_l2"], s["avg_l2"], s["collision"]], [0.0, 2 / 27, 1 / 3])


def test_rs_min_is_a_seeded_random_sample():
    l2 = np.array([[1.0, 2.0, 3.0, 4.0], [5.0, 6.0, 7.0, 8.0]])
    # default_rng(0).integers(4, size=2) = [3, 2]: the RS "Min" is that sample's L2, not the min.
    assert metrics.min_l2(l2, "rs", seed=0).tolist() == [4.0, 7.0]
    assert metrics.min_l2(l2, "rs", seed=0).tolist() == metrics.min_l2(l2, "rs", seed=0).tolist()
    for m in ("pr", "op", "bi", "gd", "ss"):
        assert metrics.min_l2(l2, m).tolist() == [1.0, 5.0]


def test_grid_rule_rounds_half_to_even_and_walls_outside():
    # 4.5 rounds to 4 (free) under np.round, to 5 (wall) under round-half-up.
    assert metrics.collision_steps(np.array([[1.0, 4.5], [1.0, 4.51], [-3.0, 2.0], [1.0, 1.0], [np.nan, 1.0]])
                                   ).tolist() == [False, True, True, False, True]


def test_grid_rule_agrees_with_envs_grid_collision():
    from envs.maze2d.collision import grid_collision

    pts = np.random.default_rng(0).uniform(-1.5, 12.5, (3, 400, 2)).astype(np.float32)
    pts[0, :50] = np.round(pts[0, :50]) + 0.5  # exact half-way points
    step, traj = grid_collision(pts)
    np.testing.assert_array_equal(metrics.collision_steps(pts), np.asarray(step))
    np.testing.assert_array_equal(metrics.collides(pts), np.asarray(traj))


@pytest.mark.parametrize("wall_at, expected", [((), 20), ((5, 9), 4), ((0,), 0), ((30,), 19), ((20,), 19), ((1,), 0)])
def test_op_start_rule(wall_at, expected):
    # min(first collision, 20) - 1, or 20 if it never collides (so a collision past 20 gives 19).
    s = _sketch(40, wall_at)
    assert metrics.op_start_index(s) == expected
    nudge = metrics.op_nudge(s)
    assert len(nudge.points) == expected + 1
    np.testing.assert_array_equal(nudge.points[-1], s[expected])


def test_op_start_rule_short_sketch_and_max_len():
    assert metrics.op_start_index(_sketch(10)) == 9  # never collides but has no point 20
    s = _sketch(40) + np.arange(40)[:, None] * [0, 0.01]
    nudge = metrics.op_nudge(s, max_len=8)  # keeps the tail so the restart state stays s[20]
    assert len(nudge.points) == 8
    np.testing.assert_allclose(nudge.points[-1], s[20], rtol=1e-6)


# ---------------------------------------------------------------------------------- trial format


def test_pixel_maze_conversion():
    # x = gui_y / 900 * 9 - 0.5, y = gui_x / 1200 * 12 - 0.5
    np.testing.assert_allclose(gui_to_maze([150.0, 150.0]), [1.0, 1.0])
    np.testing.assert_allclose(gui_to_maze([1150.0, 50.0]), [0.0, 11.0])
    np.testing.assert_allclose(gui_to_maze([0.0, 900.0]), [8.5, -0.5])
    xy = np.random.default_rng(0).uniform(0, 9, (20, 2))
    np.testing.assert_allclose(gui_to_maze(maze_to_gui(xy)), xy, atol=1e-12)


def test_trial_file_round_trip(tmp_path):
    rng = np.random.default_rng(1)
    trials = [Trial(start=rng.uniform(1, 7, 2), sketch=rng.uniform(1, 7, (int(rng.integers(1, 50)), 2)))
              for _ in range(5)]
    path = save_trials(tmp_path / "t.jsonl", trials)
    back = load_trials(path)
    assert len(back) == 5
    for a, b in zip(trials, back):
        np.testing.assert_allclose(b.start, a.start, atol=1e-7)
        np.testing.assert_allclose(b.sketch, a.sketch, atol=1e-7)
    # A second trip through the file is exact.
    again = load_trials(save_trials(tmp_path / "u.jsonl", back))
    for a, b in zip(back, again):
        np.testing.assert_array_equal(a.sketch, b.sketch)
    first = json.loads(path.read_text().splitlines()[0])
    np.testing.assert_allclose(first["agent_pos"], maze_to_gui(trials[0].start), atol=1e-6)


def test_loads_published_format_lines(tmp_path):
    lines = [{"trial_idx": 0, "agent_pos": [150, 150], "guide": [[150, 150], [250, 150]],
              "pred_traj": [[[1, 2]]], "collisions": [False]},
             {"trial_idx": 1, "agent_pos": [150, 150], "guide": [], "pred_traj": [], "collisions": []}]
    p = tmp_path / "pub.jsonl"
    p.write_text("\n".join(json.dumps(x) for x in lines) + "\n")
    trials = load_trials(p)  # the empty guide is skipped, as the reference replay does
    assert len(trials) == 1
    np.testing.assert_allclose(trials[0].sketch, [[1.0, 1.0], [1.0, 2.0]])


def test_shipped_trials():
    trials = load_trials(DEFAULT_PATH)
    assert len(trials) == 100
    starts = np.stack([t.start for t in trials])
    assert not metrics.collision_steps(starts).any()
    assert all(30 <= len(t.sketch) <= 80 for t in trials)
    # The file is what the documented generator writes.
    regen = synthesize_trials(100, seed=0)
    for a, b in zip(trials, regen):
        np.testing.assert_allclose(a.sketch, b.sketch, atol=1e-9)
    share = np.mean([metrics.collides(t.sketch[None])[0] for t in trials])
    assert 0.1 < share < 0.9  # a mix of corridor-following and wall-crossing sketches


# ---------------------------------------------------------------------------------- pipeline


def test_quick_sweep_end_to_end_tiny(tmp_path):
    from benchmarks import maze_sweep

    out = tmp_path / "sweep"
    report = maze_sweep.main(["--quick", "--tiny", "--n-trials", "2", "--batch", "4", "--out", str(out)])
    for f in ("table.md", "results.json", "tradeoff.png", "qualitative.png", "beta_sweep.png"):
        assert (out / f).stat().st_size > 0, f
    assert set(report["results"]["dp"]) == {"rs", "pr", "op", "bi", "gd", "ss"}
    assert set(report["results"]["act"]) == {"rs", "pr", "op"}
    for pol in report["results"].values():
        for m, r in pol.items():
            assert 0 <= r["collision"] <= 1 and np.isfinite(r["min_l2"]) and np.isfinite(r["avg_l2"])
            if m != "rs":  # RS's "Min" is a random sample and may exceed the mean
                assert r["min_l2"] <= r["avg_l2"] + 1e-9
    table = (out / "table.md").read_text()
    assert "| DP | Min L2" in table and "(0.10)" in table and "| ACT | Collision" in table
    assert [r["beta"] for r in report["beta_sweep"]["ss"]] == [0.0, 60.0, 150.0]
    assert json.loads((out / "results.json").read_text())["device"]
    assert report["settings"]["quick"] is True


def test_main_job_is_quick_on_a_cpu_and_full_elsewhere():
    from argparse import Namespace

    from benchmarks.sweep import run_mode

    default = Namespace(quick=False, full=False)
    assert run_mode(default, "cpu")[0] is True and "--full" in run_mode(default, "cpu")[1]
    assert run_mode(default, "gpu")[0] is False and "--quick" in run_mode(default, "gpu")[1]
    assert run_mode(Namespace(quick=False, full=True), "cpu")[0] is False
    assert run_mode(Namespace(quick=True, full=False), "gpu")[0] is True
    with pytest.raises(SystemExit):
        run_mode(Namespace(quick=True, full=True), "cpu")


def test_sweep_runs_the_dp_in_the_asked_arithmetic(tmp_path):
    from benchmarks import maze_sweep

    argv = ["--tiny", "--no-sweep", "--n-trials", "1", "--batch", "2", "--act", "none", "--methods", "gd",
            "--out", str(tmp_path)]
    report = maze_sweep.main(argv + ["--dtype", "bfloat16", "--unet-impl", "gemm"])
    assert list(report["results"]) == ["dp"] and list(report["results"]["dp"]) == ["gd"]
    assert report["settings"]["dp_compute_dtype"] == "bfloat16"
    assert report["settings"]["dp_unet_impl"] == "gemm"
    assert all(np.isfinite(r["avg_l2"]) for r in report["results"]["dp"].values())
    assert "DP U-Net gemm/bfloat16" in (tmp_path / "table.md").read_text()
    with pytest.raises(SystemExit):
        maze_sweep.main(argv + ["--unet-impl", "cudnn"])


def test_default_chunk_splits_trials_on_cpus_only():
    from benchmarks.runner import CPU_CHUNK, default_chunk

    assert default_chunk(None, "cpu") == CPU_CHUNK == 10
    assert default_chunk(None, "gpu") == 0  # all trials in one call
    assert default_chunk(0, "cpu") == 0 and default_chunk(5, "gpu") == 5


def test_collision_by_group_splits_trials():
    from benchmarks.sweep import collision_by_group, group_table

    per = {"dp": {"ss": {"collision": np.array([0.5, 0.0, 0.25, 1.0])}}}
    crossing = np.array([True, False, True, False])
    split = collision_by_group(per, {"crossing": crossing, "free": ~crossing})
    assert split == {"dp": {"ss": {"crossing": 0.375, "free": 0.5}}}
    empty = {"crossing": np.zeros(4, bool), "free": np.ones(4, bool)}
    none = collision_by_group(per, empty)["dp"]["ss"]
    assert none["crossing"] is None and none["free"] == pytest.approx(0.4375)
    assert "| DP | SS | - | 0.438 |" in group_table({"dp": {"ss": none}}, empty)


def test_paired_difference():
    from benchmarks.stats import paired_difference
    from benchmarks.sweep import paired_findings, paired_table

    a, b = np.array([0.1, 0.0, 0.3, 0.2]), np.array([0.0, 0.0, 0.1, 0.2])
    r = paired_difference(a, b)
    assert r["mean"] == pytest.approx(0.075) and r["n_trials"] == 4
    # Resampled means of {0.1, 0, 0.2, 0} lie between their min and max, and bracket the mean.
    assert 0.0 <= r["ci95"][0] <= 0.075 <= r["ci95"][1] <= 0.2
    # Identical per-trial rates: no difference and a zero-width interval.
    assert paired_difference(a, a) == {"mean": 0.0, "ci95": [0.0, 0.0], "n_trials": 4}
    from benchmarks.maze2d import TABLE

    per = {"dp": {m: {"collision": a if m == "ss" else b} for m in ("ss", "bi", "rs")}}
    pairs = TABLE.paired_findings
    assert set(paired_findings(per, pairs)) == {"collision"}
    assert set(paired_findings(per, pairs)["collision"]) == {"ss-bi"}  # GD and PR did not run
    table = paired_table(paired_findings(per, pairs), {"collision": "Collision ↓"})
    assert table.startswith("Collision differences on the same trials") and "| SS − BI | +7.50 |" in table
    with pytest.raises(ValueError, match="equal-length"):
        paired_difference(a, b[:3])
