"""Stroke kinds for block-stacking steering (envs.block_stacking.trials) and the benchmark that
compares them (experiments.block_stacking_strokes)."""

import json

import jax
import numpy as np
import pytest

from experiments import block_stacking_strokes as bss
from envs.block_stacking.metrics import SKETCH_STEPS
from envs.block_stacking.planner import plan_episodes, travel_height
from envs.block_stacking.scene import CUBE_HALF
from envs.block_stacking.stacking import SCENE
from envs.block_stacking.trials import (cube_under, draw_reach_stroke, lift_as_reach, lift_linear, pinned_stroke,
                                       reach_stroke, straight_stroke)


def test_reach_stroke_is_the_planners_reach_when_the_move_goes_to_the_table():
    plan = {k: np.asarray(v) for k, v in plan_episodes(jax.random.key(3), 16, 1, style="over").items()}
    to_table = np.flatnonzero(plan["dst_block"][:, 0] < 0)
    assert to_table.size >= 2
    for i in to_table:
        pos, src = plan["block_pos"][i, 0], plan["src"][i, 0]
        s = reach_stroke(plan["gripper_pos"][i], pos[src], pos, "over")
        assert s.shape == (SKETCH_STEPS, 3)
        np.testing.assert_allclose(s, plan["actions"][i, :SKETCH_STEPS, :3], atol=1e-6)


def test_direct_reach_stroke_is_the_direct_planners_reach_and_a_straight_drawing_lifts_to_it():
    plan = {k: np.asarray(v) for k, v in plan_episodes(jax.random.key(3), 16, 2, style="direct").items()}
    from envs.block_stacking.planner import MOVE_STEPS
    bumped = 0
    for i in range(16):
        for m in (0, 1):
            pos, src = plan["block_pos"][i, m], plan["src"][i, m]
            start = plan["gripper_pos"][i] if m == 0 else plan["actions"][i, MOVE_STEPS - 1, :3]
            planned = plan["actions"][i, m * MOVE_STEPS:m * MOVE_STEPS + SKETCH_STEPS, :3]
            s = reach_stroke(start, pos[src], pos, "direct")
            np.testing.assert_allclose(s, planned, atol=1e-5)
            bumped += s[:12, 2].max() > max(start[2], s[11, 2]) + 1e-4
            xy = np.linspace(start[:2], pos[src, :2], 13)
            np.testing.assert_allclose(lift_as_reach(xy, float(start[2]), pos, "direct"), s, atol=1e-5)
    assert bumped >= 1                      # some reaches rise over a stack in the way
    with pytest.raises(ValueError, match="style"):
        reach_stroke(start, pos[src], pos, "sideways")


def test_reach_stroke_travels_above_the_tallest_stack_and_ends_on_the_cube():
    blocks = np.array([[0.1, 0.1, CUBE_HALF], [0.1, 0.1, 3 * CUBE_HALF], [-0.1, 0.0, CUBE_HALF], [0.0, -0.1, CUBE_HALF]])
    s = reach_stroke(np.array([0.0, 0.0, 0.1]), blocks[2], blocks, "over")
    np.testing.assert_allclose(s[-1], blocks[2], atol=1e-6)
    assert s[:, 2].max() == pytest.approx(travel_height(4 * CUBE_HALF), abs=1e-6)   # 4 cm over the 2-cube stack
    np.testing.assert_allclose(s[11], [blocks[2, 0], blocks[2, 1], travel_height(4 * CUBE_HALF)], atol=1e-6)


def test_pinned_and_straight_strokes_end_on_the_points():
    rng = np.random.default_rng(0)
    sketch = rng.normal(0, 0.05, (20, 3))
    a, b = np.array([0.0, 0.0, 0.2]), np.array([0.1, -0.05, 0.025])
    p = pinned_stroke(sketch, a, b)
    np.testing.assert_allclose(p[0], a, atol=1e-6)
    np.testing.assert_allclose(p[-1], b, atol=1e-6)
    # the shape is kept: point-to-point steps change only by the ends' blended offset
    shift = (b - sketch[-1]) - (a - sketch[0])
    np.testing.assert_allclose(np.diff(p, axis=0) - np.diff(sketch, axis=0), np.tile(shift / 19, (19, 1)), atol=1e-6)
    s = straight_stroke(a, b, n=30)
    assert s.shape == (30, 3)
    np.testing.assert_allclose(s[[0, -1]], [a, b], atol=1e-6)
    along = (s - a) @ (b - a) / np.dot(b - a, b - a)
    assert np.all(np.diff(along) >= -1e-6)
    np.testing.assert_allclose(s - a, np.outer(along, b - a), atol=1e-6)  # on the line


def test_hand_traced_reach_follows_the_reach_within_a_hands_error():
    blocks = np.array([[0.1, -0.1, CUBE_HALF], [0.0, 0.1, CUBE_HALF], [-0.1, 0.0, CUBE_HALF], [0.1, 0.1, CUBE_HALF]])
    start = np.array([0.0, 0.0, 0.09])   # below the travel height (11.5 cm over the table)
    exact = reach_stroke(start, blocks[0], blocks, "over")
    for seed in range(10):
        s = draw_reach_stroke(np.random.default_rng(seed), start, blocks[0], blocks, "over")
        assert 16 <= len(s) <= 40
        assert np.linalg.norm(s[0] - start) < 0.05 and np.linalg.norm(s[-1, :2] - blocks[0, :2]) < 0.04
        assert 0.0 <= s[-1, 2] - blocks[0, 2] < 0.03
        # every point lies near the exact reach (bow <= a few cm), and the transfer is high
        d = np.linalg.norm(s[:, None] - exact[None], axis=-1).min(1)
        assert d.max() < 0.15
        assert s[:, 2].max() > exact[:, 2].max() - 0.02
    a = draw_reach_stroke(np.random.default_rng(1), start, blocks[0], blocks)
    b = draw_reach_stroke(np.random.default_rng(1), start, blocks[0], blocks)
    np.testing.assert_array_equal(a, b)


def test_lifting_a_straight_drawing_as_the_reach_gives_the_reach():
    blocks = np.array([[0.1, -0.1, CUBE_HALF], [0.1, -0.1, 3 * CUBE_HALF], [-0.1, 0.0, CUBE_HALF], [0.1, 0.1, CUBE_HALF]])
    start = np.array([-0.05, 0.05, 0.18])
    xy = np.linspace(start[:2], blocks[1, :2], 13)
    lifted = lift_as_reach(xy, float(start[2]), blocks, "over")
    np.testing.assert_allclose(lifted, reach_stroke(start, blocks[1], blocks, "over"), atol=1e-6)   # top of the tower
    # a bowed drawing keeps its path over the table, reaches travel height, ends on the cube under its end
    bow = np.stack([np.linspace(0, 0.1, 30), -0.1 * np.linspace(0, 1, 30) + 0.05 * np.sin(np.linspace(0, np.pi, 30))], -1)
    out = lift_as_reach(bow, 0.2, blocks, "over")
    assert out.shape == (SKETCH_STEPS, 3)
    np.testing.assert_allclose(out[-1], blocks[1], atol=1e-6)
    assert out[11, 2] == pytest.approx(travel_height(4 * CUBE_HALF))
    d = np.linalg.norm(out[:12, None, :2] - bow[None], axis=-1).min(1)
    assert d.max() < 0.005     # the transfer runs along the drawn path
    # no cube under the end: down to a table cube's centre height
    assert lift_as_reach(np.array([[0.0, 0.0], [-0.18, -0.18]]), 0.2, blocks, "over")[-1, 2] == pytest.approx(CUBE_HALF)


def test_linear_lift_and_cube_under():
    blocks = np.array([[0.1, 0, CUBE_HALF], [0.1, 0, 3 * CUBE_HALF], [-0.1, 0, CUBE_HALF], [0, 0.1, CUBE_HALF]])
    assert cube_under(np.array([0.1, 0.0]), blocks) == 1 and cube_under(np.array([0.19, -0.19]), blocks) == -1
    pts = np.array([[0.0, 0.0], [0.03, 0.0], [0.1, 0.0]])
    z = lift_linear(pts, 0.2, blocks)[:, 2]
    np.testing.assert_allclose(z, 0.2 + np.array([0.0, 0.3, 1.0]) * (3 * CUBE_HALF - 0.2))


def test_restroke_replaces_the_stroke_and_rejudges_cuts():
    trials = SCENE.tasks["pick"].load_trials()[:5]
    for kind in bss.STROKES:
        out = bss.restroke(trials, kind)
        assert [t.intended_block for t in out] == [t.intended_block for t in trials]
        for t in out:
            np.testing.assert_allclose(t.sketch[-1], t.target, atol=0.03)
    assert all(not t.cuts for t in bss.restroke(trials, "reach"))  # over the stacks, then down
    a, b = bss.restroke(trials, "reach_hand", seed=1), bss.restroke(trials, "reach_hand", seed=1)
    assert all(np.array_equal(x.sketch, y.sketch) for x, y in zip(a, b))
    assert not np.array_equal(a[0].sketch, bss.restroke(trials, "reach_hand", seed=2)[0].sketch)
    with pytest.raises(ValueError, match="unknown stroke kind"):
        bss.restroke(trials, "wobbly")


def test_without_clip_switches_off_only_the_clip():
    from benchmarks.runner import tiny_policies

    pol = tiny_policies(SCENE, 0)["dp"]
    nc = bss.without_clip(pol)
    assert pol.config.clip_sample and not nc.config.clip_sample
    assert nc.schedule.clip_sample is False and pol.schedule.clip_sample is True
    assert nc.params is pol.params and nc.config.horizon == pol.config.horizon


def test_batch_measures_on_hand_made_batches():
    target = np.array([[2, 2, -1, 0], [1, 1, 1, 1], [3, -1, -1, -1]])
    per = {"target": target, "chosen": np.array([2, 0, 1])}
    m = bss.batch_measures(per, np.array([2, 0, 3]))
    assert m["batch_intended"] == pytest.approx(3 / 12)
    assert m["any_intended"] == pytest.approx(2 / 3)
    assert m["chosen_other"] == pytest.approx(1 / 3)   # trial 1 executes a sample going for cube 1
    assert m["chosen_none"] == pytest.approx(2 / 3)    # trials 0 and 2 execute samples going for none


def test_cli_tiny_run_writes_a_report(tmp_path):
    rep = bss.main(["--tiny", "--n-trials", "3", "--batch", "4", "--steps", "2", "--chunk", "3",
                    "--methods", "pr,ss", "--strokes", "hand,reach", "--clip", "both", "--out", str(tmp_path)])
    saved = json.loads((tmp_path / "strokes.json").read_text())
    assert saved["results"].keys() == {"hand", "reach"} == rep["results"].keys()
    for kind in ("hand", "reach"):
        assert saved["results"][kind].keys() == {"pr", "ss", "pr/noclip", "ss/noclip"}
        ss = saved["results"][kind]["ss"]
        assert "ta_minus_pr" in ss and "ta_minus_pr" not in saved["results"][kind]["pr"]
        assert "ta_minus_pr" in saved["results"][kind]["ss/noclip"]
        for k in ("ta", "cs", "as"):
            assert 0.0 <= ss[k]["rate"] <= 1.0
    assert saved["settings"]["betas"]["ss"] == SCENE.tasks["pick"].guide_ratio["ss"]
    assert "| reach | SS |" in (tmp_path / "strokes.md").read_text()
    with pytest.raises(SystemExit):
        bss.main(["--tiny", "--methods", "pr,xx", "--out", str(tmp_path)])
