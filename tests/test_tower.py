"""Tests for benchmarks/block_stacking_towers.py: tower starts, the strokes' goals, the protocol with a
scripted sampler (towers stand; a place 3 cm off is scored a failure), a tiny-policy run
(well-formed records, strokes ending at the right cube and place point, one compile per
method whatever β), and the CLI."""

import envs.tabletop  # noqa: F401  (sets the CPU XLA flag before JAX starts)

import json
import subprocess
import sys

import numpy as np
import pytest

import itps_jax
from benchmarks.runner import tiny_policies
from envs.block_stacking.planner import MIN_SEPARATION, minimum_jerk
from envs.block_stacking.scene import CUBE_HALF, GRIPPER_HOME, NUM_BLOCKS
from envs.block_stacking.stacking import SCENE
from envs.block_stacking.trials import clear_blocks
from benchmarks.block_stacking_towers import (MOVES, PICK_OUTCOMES, main, pick_goal, place_goal,
                                              run_towers, tower_protocol, tower_starts)

pytestmark = pytest.mark.slow  # end to end: whole towers in the physics

_N, _B = 2, 4


def _cubes(qpos):
    return qpos[..., 3:3 + 7 * NUM_BLOCKS].reshape(qpos.shape[:-1] + (NUM_BLOCKS, 7))[..., :3]


@pytest.fixture(scope="module")
def policy():
    return tiny_policies(SCENE)["dp"]


@pytest.fixture(scope="module")
def run(policy):
    # A per-step β (one value per visited DDIM step), as a schedule β_{i<I} = 0 is passed.
    beta = np.linspace(30.0, 0.0, 10)
    return run_towers(policy, "ss", guide_ratio=beta, n_towers=_N, seed=3, batch_size=_B)


def test_tower_starts():
    qpos, order = tower_starts(5, seed=1)
    assert qpos.shape == (5, 31) and order.shape == (5, NUM_BLOCKS)
    np.testing.assert_array_equal(qpos[:, :3], np.tile(GRIPPER_HOME, (5, 1)))
    pos = _cubes(qpos)
    np.testing.assert_allclose(pos[..., 2], CUBE_HALF)
    gaps = np.linalg.norm(pos[:, :, None, :2] - pos[:, None, :, :2], axis=-1) + np.eye(NUM_BLOCKS)
    assert (gaps >= MIN_SEPARATION - 1e-6).all()
    assert (np.sort(order, 1) == np.arange(NUM_BLOCKS)).all()
    assert len({tuple(o) for o in order}) > 1                     # orders differ between towers
    # Tower i depends on (seed, i) only.
    q2, o2 = tower_starts(2, seed=1)
    np.testing.assert_array_equal(q2, qpos[:2])
    np.testing.assert_array_equal(o2, order[:2])


def test_goals_on_hand_made_layout():
    pos = np.array([[0.1, 0.0, 0.025], [0.0, 0.1, 0.025], [-0.1, 0.0, 0.075], [0.0, -0.1, 0.025]])
    order = np.array([2, 0, 3, 1])
    np.testing.assert_array_equal(pick_goal(pos, order, 0), pos[0])
    np.testing.assert_array_equal(pick_goal(pos, order, 2), pos[1])
    np.testing.assert_allclose(place_goal(pos, order, 0), pos[2] + [0, 0, 2 * CUBE_HALF])
    np.testing.assert_allclose(place_goal(pos, order, 1), pos[0] + [0, 0, 2 * CUBE_HALF])
    # Batched: one layout and order per tower.
    both = pick_goal(np.stack([pos, pos[::-1]]), np.stack([order, order]), 1)
    np.testing.assert_array_equal(both, [pos[3], pos[::-1][3]])


def test_run_records_are_well_formed(run):
    per_move = ("pick_l2", "place_l2", "pick_replans", "place_replans", "held_after_pick",
                "released", "placed_on_top", "standing_after", "pick_outcome")
    for k in per_move:
        assert run[k].shape == (_N, MOVES), k
    for k in ("pick_goal", "place_goal"):
        assert run[k].shape == (_N, MOVES, 3) and np.isfinite(run[k]).all()
    assert run["tower_standing"].shape == (_N,)
    np.testing.assert_array_equal(run["tower_standing"], run["standing_after"][:, -1])
    assert ((run["held_after_pick"] >= -1) & (run["held_after_pick"] < NUM_BLOCKS)).all()
    assert ((run["pick_replans"] >= 0) & (run["pick_replans"] <= 2)).all()
    # A move that held nothing after its pick used every replan looking for a cube.
    assert (run["pick_replans"][run["held_after_pick"] < 0] == 2).all()
    want = np.where(run["held_after_pick"] == run["order"][:, 1:], "intended",
                    np.where(run["held_after_pick"] >= 0, "other", "none"))
    np.testing.assert_array_equal(run["pick_outcome"], want)
    assert not (run["placed_on_top"] & ~run["released"]).any()
    r = run["rates"]
    for k in ("tower", "placed_on_top", *(f"pick_{o}" for o in PICK_OUTCOMES)):
        assert 0.0 <= r[k] <= 1.0, k
    assert abs(sum(r[f"pick_{o}"] for o in PICK_OUTCOMES) - 1.0) < 1e-9
    assert r["tower"] == run["tower_standing"].mean() and len(r["standing_after_move"]) == MOVES
    assert np.isfinite(run["pick_l2"]).all() and (run["pick_l2"] > 0).all()


def test_strokes_end_at_the_cube_and_the_place_point(run):
    start = _cubes(run["start_qpos"])
    order = run["order"]
    # The first pick aims at the second cube of the order, where it starts.
    np.testing.assert_array_equal(run["pick_goal"][:, 0], start[np.arange(_N), order[:, 1]])
    for kind in ("pick", "place"):
        strokes, goals = run[f"{kind}_stroke"], run[f"{kind}_goal"]
        for i in range(_N):
            for m in range(MOVES):
                s = strokes[i, m][np.isfinite(strokes[i, m]).all(-1)]
                assert 16 <= len(s) <= 40
                off = s[-1] - goals[i, m]
                # The synthetic hand ends ~8 mm off in x, y and up to 2 cm high (trials.draw_stroke).
                assert np.linalg.norm(off[:2]) < 0.04 and -0.01 < off[2] < 0.035, (kind, i, m, off)
    # Every place point is one cube height above a cube centre on or above the table.
    assert (run["place_goal"][..., 2] >= 3 * CUBE_HALF - 0.01).all()
    # The first stroke starts at the gripper's home.
    s0 = run["pick_stroke"][:, 0, 0]
    assert (np.linalg.norm(s0 - np.asarray(GRIPPER_HOME), axis=-1) < 0.05).all()


def test_one_compile_per_method_whatever_beta(policy, run):
    assert run["traces"] == {"steered": 1, "unconditional": 1}
    again = run_towers(policy, "ss", guide_ratio=5.0, n_towers=_N, seed=4, batch_size=_B)
    assert again["traces"] == {"steered": 0, "unconditional": 0}
    assert not np.array_equal(again["order"], run["order"]) or not np.array_equal(
        again["start_qpos"], run["start_qpos"])
    with pytest.raises(ValueError, match="guide_ratio"):
        run_towers(policy, "ss", guide_ratio=np.ones(3), n_towers=1, batch_size=_B)


def test_cli_writes_json(policy, tmp_path):
    path = itps_jax.save_pretrained(policy, tmp_path / "dp")
    main(["--policy", str(path), "--method", "ss", "--n", str(_N), "--batch", str(_B),
          "--guide-ratio", "20", "--out", str(tmp_path / "out")])
    out = json.loads((tmp_path / "out" / "tower_ss.json").read_text())
    assert out["method"] == "ss" and out["n_towers"] == _N and out["guide_ratio"] == 20.0
    assert 0.0 <= out["rates"]["tower"] <= 1.0
    assert len(out["towers"]["order"]) == _N and len(out["towers"]["pick_stroke"][0]) == MOVES
    assert 16 <= len(out["towers"]["pick_stroke"][0][0]) <= 40      # written without its padding
    assert out["device"]["platform"] == "cpu" and out["wall_s"] > 0
    assert not list((tmp_path / "out").glob(".*tmp"))


def test_cli_help():
    res = subprocess.run([sys.executable, "-m", "benchmarks.block_stacking_towers", "--help"],
                         capture_output=True, text=True, timeout=120)
    assert res.returncode == 0 and "--policy" in res.stdout and "--method" in res.stdout


def _segment(a, b, n, grip):
    s = np.asarray(minimum_jerk(n))[:, None]
    return np.concatenate([a + (b - a) * s, np.full((n, 1), grip)], -1)


def _scripted_pick(g, cube):
    """30 steps: 5 cm up (clear of a tower just built), straight to 4 cm over the cube (as a
    stroke runs), down, close."""
    up, hover = g + [0, 0, 0.05], cube + [0, 0, 0.04]
    return np.concatenate([_segment(g, up, 4, 0.0), _segment(up, hover, 14, 0.0),
                           _segment(hover, cube, 6, 0.0), _segment(cube, cube, 2, 0.0),
                           _segment(cube, cube, 4, 1.0)])


def _scripted_place(g, goal):
    """30 steps: up clear of the tower, over the place point, down, open, back up."""
    travel = goal[2] + 0.06
    up, over, retreat = np.r_[g[:2], travel], np.r_[goal[:2], travel], goal + [0, 0, 0.08]
    return np.concatenate([_segment(g, up, 5, 1.0), _segment(up, over, 12, 1.0),
                           _segment(over, goal, 6, 1.0), _segment(goal, goal, 2, 1.0),
                           _segment(goal, goal, 2, 0.0), _segment(goal, retreat, 3, 0.0)])


def _scripted_samples(obs, strokes, key):
    """A scripted stand-in for a policy: one sample per clear cube, picking it up (open gripper)
    or putting the held cube on it (closed), so the stroke has to choose which."""
    out = []
    for o in np.asarray(obs)[:, -1]:
        g, closed, cubes = o[:3], o[3] > 0.5, o[4:16].reshape(NUM_BLOCKS, 3)
        held = np.argmin(np.linalg.norm(cubes - g, axis=-1)) if closed else -1
        clear = [k for k in np.flatnonzero(clear_blocks(cubes)) if k != held]
        if closed:
            samples = [_scripted_place(g, cubes[k] + [0, 0, 2 * CUBE_HALF]) for k in clear]
        else:
            samples = [_scripted_pick(g, cubes[k]) for k in clear]
        out.append(samples + samples[:1] * (NUM_BLOCKS - len(samples)))
    return np.asarray(out)


def test_protocol_with_a_scripted_sampler_builds_the_towers():
    """With a sampler that has the right move among its samples, closest-to-the-stroke picks it
    each time and the protocol's goals, execution and scoring give standing towers."""
    hold = lambda obs, key: np.repeat(np.asarray(obs)[:, -1:, :4], 30, axis=1)  # noqa: E731
    out = tower_protocol(_scripted_samples, hold, n_action_steps=30, n_towers=3, seed=0)
    assert (out["pick_outcome"] == "intended").all()
    assert (out["pick_replans"] == 0).all() and (out["place_replans"] == 0).all()
    assert out["released"].all() and out["placed_on_top"].all()
    assert out["standing_after"].all() and out["rates"]["tower"] == 1.0
    # Missing the place point by a cube width topples nothing into order: scored as a failure.
    off = lambda obs, strokes, key: _shifted(_scripted_samples(obs, strokes, key), obs)  # noqa: E731
    bad = tower_protocol(off, hold, n_action_steps=30, n_towers=1, seed=0)
    assert not bad["placed_on_top"][:, 0].any() and bad["rates"]["tower"] == 0.0


def _shifted(samples, obs):
    """Place samples moved 3 cm sideways from their 6th step on (pick samples unchanged)."""
    closed = np.asarray(obs)[:, -1, 3] > 0.5
    out = samples.copy()
    out[closed, :, 5:, 0] += 0.03
    return out


def test_a_hand_tracing_the_demonstrated_motion_builds_the_towers_too():
    """stroke="reach_hand": each stroke goes over at the travel height, then down onto its goal
    (the held cube left out of the stacks' height); the scripted sampler's towers still stand."""
    hold = lambda obs, key: np.repeat(np.asarray(obs)[:, -1:, :4], 30, axis=1)  # noqa: E731
    out = tower_protocol(_scripted_samples, hold, n_action_steps=30, n_towers=2, seed=0, stroke="reach_hand")
    assert out["rates"]["tower"] == 1.0 and (out["pick_outcome"] == "intended").all()
    for kind in ("pick", "place"):
        for i in range(2):
            for m in range(MOVES):
                s = out[f"{kind}_stroke"][i, m]
                s = s[np.isfinite(s).all(-1)]
                goal = out[f"{kind}_goal"][i, m]
                assert 16 <= len(s) <= 40 and np.linalg.norm(s[-1, :2] - goal[:2]) < 0.04
                # the transfer runs above the goal's height by the travel clearance, less a hand's error
                assert s[:, 2].max() > goal[2] + CUBE_HALF + 0.02
    with pytest.raises(ValueError, match="stroke must be one of"):
        tower_protocol(_scripted_samples, hold, n_action_steps=30, n_towers=1, stroke="wobbly")
