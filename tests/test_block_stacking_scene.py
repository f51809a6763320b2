"""Block stacking behind the scene contract: trials, the synthetic user, the paper's metrics on
hand-made cases, OP's observation, and physical pick outcomes (C MuJoCo) scored end to end."""

from __future__ import annotations

import json

import jax.numpy as jnp
import numpy as np
import pytest

from envs.block_stacking import metrics
from envs.block_stacking.planner import minimum_jerk
from envs.block_stacking.trials import (CUTTING_PATH, MIXED_PATH, P_CUT, Trial, choose_cube, clear_blocks, load_trials, save_trials, sketch_cuts,
                                       synthesize_trials)
from itps_jax.scenes import Scene, Task, World, load_scene, scene_names


@pytest.fixture(scope="module")
def scene():
    return load_scene("block_stacking")


@pytest.fixture(scope="module")
def pick(scene):
    return scene.tasks["pick"]


@pytest.fixture(scope="module")
def trials(pick):
    return pick.load_trials()


# --- contract and trials ---------------------------------------------------------------------

def test_scene_satisfies_the_contract(scene):
    assert "block_stacking" in scene_names() and isinstance(scene, Scene) and isinstance(scene.world, World)
    assert list(scene.tasks) == ["pick", "place"] and all(isinstance(t, Task) for t in scene.tasks.values())
    # Pick and place are two tasks of one world.
    assert all(t.world is scene.world for t in scene.tasks.values())
    assert (scene.world.action_dim, scene.tasks["pick"].interaction_dim) == (4, 3)
    assert scene.policies == {"dp": "block_stacking_dp"}
    lo, hi = scene.world.bounds
    assert lo.shape == hi.shape == (4,) and (lo < hi).all()


def test_each_task_refuses_the_other_tasks_trials(scene):
    pick, place = scene.tasks["pick"], scene.tasks["place"]
    with pytest.raises(ValueError, match="are place trials, not pick trials.*--task place"):
        pick.load_trials(place.default_trials)
    with pytest.raises(ValueError, match="are pick trials, not place trials.*--task pick"):
        place.load_trials(pick.default_trials)
    assert all(t.placement is not None for t in place.load_trials())


def test_shipped_trials_pick_a_clear_cube_with_a_3d_stroke(trials):
    # The paper's protocol (the default), its cutting stress set and the earlier set.
    sets = {"paper": (trials, "least_visited"), "cutting": (load_trials(CUTTING_PATH), "least_visited"),
            "mixed": (load_trials(MIXED_PATH), "missed_by_samples")}
    for name, (shipped, choice) in sets.items():
        assert len(shipped) == 100, name
        for t in shipped:
            assert t.qpos.shape == (31,) and t.sketch.ndim == 2 and t.sketch.shape[1] == 3
            assert clear_blocks(t.block_pos)[t.intended_block]
            assert t.choice == choice and t.placement is None
            np.testing.assert_allclose(t.target, t.block_pos[t.intended_block])
            # The stroke runs from near the gripper to near the cube (the user's imprecision is cm).
            assert np.linalg.norm(t.sketch[0] - t.gripper_pos) < 0.06
            assert np.linalg.norm(t.sketch[-1] - t.target) < 0.06
            assert t.cuts == sketch_cuts(t.sketch, t.block_pos, t.intended_block)
        # Partial towers appear, and the user asks for every cube.
        assert any((~clear_blocks(t.block_pos)).any() for t in shipped)
        assert len({t.intended_block for t in shipped}) == 4
    # The stress set has the paper set's states and nearly all its asks (the user's generator breaks
    # ties among unvisited cubes after drawing differently), every stroke drawn through another cube.
    paper, cutting, mixed = (sets[k][0] for k in ("paper", "cutting", "mixed"))
    np.testing.assert_array_equal(np.stack([t.qpos for t in cutting]), np.stack([t.qpos for t in paper]))
    assert sum(a.intended_block == b.intended_block for a, b in zip(cutting, paper)) >= 90
    assert sum(t.cuts for t in cutting) > 80 and sum(t.cuts for t in paper) < 20
    assert 0 < sum(t.cuts for t in mixed) < len(mixed)


def test_trials_reproduce_from_the_seed_and_round_trip(tmp_path, trials):
    # The shipped trials' user watched the shipped DP's 32 unconditional samples (seed 0): 100 DDPM
    # steps for the paper's protocol, 10 DDIM steps for the earlier set.
    import itps_jax

    dp, pick = itps_jax.load_pretrained("block_stacking_dp"), load_scene("block_stacking").tasks["pick"]
    paper = synthesize_trials(1, seed=0, samples_fn=pick.samples_fn(dp, 32, 0, 100, "DDPM"))
    again = synthesize_trials(5, seed=0, samples_fn=pick.samples_fn(dp, 32, 0), rule="miss_share", p_cut=P_CUT)
    for made, shipped in ((paper, trials), (again, load_trials(MIXED_PATH))):
        for a, b in zip(made, shipped):
            np.testing.assert_allclose(a.sketch, b.sketch, atol=1e-6)
            assert a.intended_block == b.intended_block and a.choice == b.choice
    path = tmp_path / "t.jsonl"
    save_trials(path, again)
    back = load_trials(path)
    assert [t.intended_block for t in back] == [t.intended_block for t in again]
    np.testing.assert_allclose(back[3].qpos, again[3].qpos, atol=1e-6)
    assert not list(tmp_path.glob(".*tmp"))            # the atomic write left no temp file
    path.write_text(json.dumps({"qpos": [0.0] * 5}) + "\n")
    with pytest.raises(ValueError, match="t.jsonl:1"):
        load_trials(path)


def test_clear_blocks_and_cuts_on_a_hand_made_tower():
    pos = np.array([[0.0, 0.0, 0.025], [0.001, 0.0, 0.075], [0.1, 0.1, 0.025], [-0.1, 0.1, 0.025]])
    assert clear_blocks(pos).tolist() == [False, True, True, True]
    through = np.array([[0.1, 0.0, 0.2], [0.1, 0.1, 0.03], [0.1, 0.2, 0.2]])
    assert sketch_cuts(through, pos, intended=3) and not sketch_cuts(through, pos, intended=2)


def _samples_for(blocks, ks, t_len=8):
    """Fake samples (len(ks), T, 4) that close the gripper on cube ks[i]."""
    out = np.zeros((len(ks), t_len, 4), np.float32)
    for i, k in enumerate(ks):
        out[i, :, :3] = blocks[k]
        out[i, t_len // 2:, 3] = 1.0
    return out


def test_synthetic_user_prefers_the_cube_the_samples_miss():
    seen = []

    def samples_fn(qpos, grip):
        blocks = qpos[3:].reshape(4, 7)[:, :3]
        clear = np.flatnonzero(clear_blocks(blocks))
        seen.append(clear)
        # Every clear cube but the last is the target of many samples; the last of none.
        return _samples_for(blocks, [k for k in clear[:-1] for _ in range(8)] or [clear[0]])

    for rule, choice in (("least_visited", "least_visited"), ("miss_share", "missed_by_samples")):
        seen.clear()
        out = synthesize_trials(12, seed=3, samples_fn=samples_fn, rule=rule)
        for t, clear in zip(out, seen):
            assert t.choice == choice
            if len(clear) > 1:
                assert t.intended_block == clear[-1]


def test_the_papers_rule_asks_for_the_cube_a_hand_made_batch_goes_for_least():
    rng = np.random.default_rng(0)
    clear = np.array([0, 1, 3])
    # 20 samples for cube 0, 9 for 1, 3 for 3 (and some for none): the user asks for 3.
    batch = np.array([0] * 20 + [1] * 9 + [3] * 3 + [-1] * 4)
    assert choose_cube(rng, clear, batch, "least_visited") == (3, "least_visited")
    # The earlier rule takes any cube at most a quarter of the batch goes for: 1 or 3.
    assert {choose_cube(np.random.default_rng(s), clear, batch, "miss_share")[0] for s in range(40)} == {1, 3}
    # Two cubes the batch never goes for: either, never a visited one.
    picks = {choose_cube(np.random.default_rng(s), clear, np.array([0] * 30), "least_visited")[0] for s in range(40)}
    assert picks == {1, 3}
    assert choose_cube(rng, clear, None)[1] == "uniform_clear"
    with pytest.raises(ValueError, match="rule must be one of"):
        choose_cube(rng, clear, batch, "most_visited")


def test_without_deliberate_cuts_no_stroke_is_drawn_through_a_cube_on_purpose():
    # p_cut 0 draws every stroke as a hand does (a stroke may still graze a cube by chance); p_cut 1
    # draws each through another cube, and nearly all then cut one.
    calm = synthesize_trials(30, seed=2, p_cut=0.0)
    cutting = synthesize_trials(30, seed=2, p_cut=1.0)
    assert sum(t.cuts for t in cutting) >= 25
    assert sum(t.cuts for t in calm) < sum(t.cuts for t in cutting) / 3


# --- metrics on hand-made cases ---------------------------------------------------------------

@pytest.mark.parametrize("is_aligned, success, outcome", [
    (True, True, "as"), (True, False, "af"), (False, True, "ms"), (False, False, "mf")])
def test_each_outcome_combination(is_aligned, success, outcome):
    r = metrics.outcome_rates(np.array([is_aligned]), np.array([success]))
    assert r["ta"] == float(is_aligned) and r["cs"] == float(success)
    assert {k: r[k] for k in metrics.OUTCOMES} == {k: float(k == outcome) for k in metrics.OUTCOMES}


def test_outcome_rates_match_the_papers_definitions():
    a = np.array([1, 1, 1, 0, 0, 1], bool)
    s = np.array([1, 0, 1, 1, 0, 0], bool)
    r = metrics.outcome_rates(a, s)
    assert r["ta"] == pytest.approx(r["as"] + r["af"]) == pytest.approx(4 / 6)
    assert r["cs"] == pytest.approx(r["as"] + r["ms"]) == pytest.approx(3 / 6)
    assert (r["as"], r["af"], r["ms"], r["mf"]) == pytest.approx((2 / 6, 2 / 6, 1 / 6, 1 / 6))
    with pytest.raises(ValueError):
        metrics.outcome_rates(a, s[:3])


BLOCKS = np.array([[0.0, 0.0, 0.025], [0.0, 0.0, 0.075], [0.1, 0.0, 0.025], [-0.1, 0.1, 0.025]])


def test_targeted_block_at_the_close_point_or_the_end():
    s = np.zeros((4, 6, 4))
    s[0, :, :3] = [0.1, 0.0, 0.03]
    s[0, 3:, 3] = 1                       # closes on cube 2
    s[1, :, :3] = [0.0, 0.0, 0.2]         # never closes, ends above the tower: its top cube, 1
    s[2, :, :3] = [0.0, 0.0, 0.025]
    s[2, 2:, 3] = 1                       # closes at the tower's bottom: cube 0
    s[3, :, :3] = [0.05, 0.05, 0.025]     # nowhere near a cube
    s[3, -1, 3] = 1
    assert metrics.targeted_block(s, BLOCKS).tolist() == [2, 1, 0, -1]
    # The close point, not the end, decides: close on cube 3, then move over cube 2.
    t = np.zeros((1, 6, 4))
    t[0, :3, :3], t[0, 3:, :3], t[0, 2:, 3] = BLOCKS[3], BLOCKS[2], 1
    assert metrics.targeted_block(t, BLOCKS).tolist() == [3]


def test_closest_sample_and_alignment():
    sketch = np.array([[0.0, 0.0, 0.2], [0.1, 0.0, 0.03]])
    near = np.linspace(sketch[0], sketch[1], 8)
    far = near + [0.0, 0.1, 0.0]
    samples = np.concatenate([np.stack([far, near, np.full_like(near, np.nan)]), np.zeros((3, 8, 1))], -1)
    l2 = metrics.sample_l2(samples, sketch)
    assert l2[1] < l2[0] and not np.isfinite(l2[2])
    assert metrics.closest_sample(l2[None]).tolist() == [1]
    assert metrics.aligned(np.array([2, 1, -1]), np.array([2, 2, -1])).tolist() == [True, False, False]


def test_a_stroke_spans_the_reach_and_leaves_the_grasp_and_lift_free():
    from envs.block_stacking.planner import MOVE_SEGMENTS

    # The reach to the grasp pose and the reach to the release pose are the same length.
    assert metrics.SKETCH_STEPS == sum(n for _, n, _ in MOVE_SEGMENTS[0:3]) == sum(n for _, n, _ in MOVE_SEGMENTS[5:8])
    assert metrics.stroke_steps(30) == metrics.SKETCH_STEPS and metrics.stroke_steps(15) == 15
    k = metrics.SKETCH_STEPS
    reach = np.linspace([0.0, 0.0, 0.2], [0.1, 0.0, 0.03], k)
    sketch = reach                                  # already k points: resampling keeps it
    plan = np.concatenate([reach, np.repeat(reach[-1:], 8, 0) + [0.0, 0.0, 0.1]])    # then a lift
    samples = np.concatenate([plan, np.zeros((len(plan), 1))], -1)[None]
    l2_lift = metrics.sample_l2(samples, sketch)[0]
    assert l2_lift == pytest.approx(0.0, abs=1e-12)
    # Whatever follows the reach does not count; the reach itself does.
    other = samples.copy()
    other[0, k:, :3] += 0.5
    assert metrics.sample_l2(other, sketch)[0] == pytest.approx(l2_lift)
    other[0, :k, 1] += 0.05
    assert metrics.sample_l2(other, sketch)[0] == pytest.approx(0.05)


def _qpos(blocks, quats=None):
    quats = np.tile([1.0, 0, 0, 0], (4, 1)) if quats is None else quats
    return np.concatenate([[0.0, 0.0, 0.2], np.concatenate([blocks, quats], 1).reshape(-1)])


def test_a_plan_span_matches_the_stroke_over_the_whole_plan(pick, trials):
    k = metrics.SKETCH_STEPS
    reach = np.linspace([0.0, 0.0, 0.2], [0.1, 0.0, 0.03], k)
    plan = np.concatenate([reach, np.repeat(reach[-1:], 8, 0)])                  # 30 steps
    samples = np.concatenate([plan, np.zeros((len(plan), 1))], -1)[None]
    assert metrics.stroke_steps(30, "plan") == 30
    # Over the whole plan the stroke is resampled to 30 points, so the same plan no longer matches
    # it exactly, and what follows the reach now counts.
    whole = metrics.sample_l2(samples, reach, "plan")[0]
    assert whole > 0.005
    moved = samples.copy()
    moved[0, k:, 2] += 0.1
    assert metrics.sample_l2(moved, reach, "plan")[0] > whole + 0.01
    assert metrics.sample_l2(moved, reach, "reach")[0] == pytest.approx(metrics.sample_l2(samples, reach)[0])
    with pytest.raises(ValueError, match="span"):
        metrics.stroke_steps(30, "move")
    # The task steers and ranks over its span; the shared task is left as it was.
    whole_task = pick.with_span("plan")
    assert pick.span == "reach" and whole_task.span == "plan"

    class _P:
        class config:
            n_action_steps = 30

    assert pick.interaction(trials[0], "gd", _P).steps == k
    assert whole_task.interaction(trials[0], "gd", _P).steps == 30
    with pytest.raises(ValueError, match="span"):
        pick.with_span("move")


def test_pick_success_needs_the_targeted_cube_held_and_the_rest_undisturbed():
    start = _qpos(BLOCKS)
    lifted = BLOCKS.copy()
    lifted[2, 2] += 0.08
    end = _qpos(lifted)
    knocked = lifted.copy()
    knocked[3, 0] += 0.03
    tipped = np.tile([1.0, 0, 0, 0], (4, 1))
    tipped[0] = [np.cos(0.25), np.sin(0.25), 0.0, 0.0]   # 29 degrees about x
    cases = [(end, 2, 2, True), (end, 1, 2, False), (end, -1, 2, False), (_qpos(knocked), 2, 2, False),
             (_qpos(lifted, tipped), 2, 2, False)]
    got = metrics.pick_success(np.stack([start] * len(cases)), np.stack([c[0] for c in cases]),
                               np.array([c[1] for c in cases]), np.array([c[2] for c in cases]))
    assert got.tolist() == [c[3] for c in cases]


@pytest.mark.parametrize("degrees, kept", [(8.0, True), (12.0, False), (90.0, True)])
def test_a_pick_reads_upright_by_the_one_rule_the_tower_and_place_checks_use(degrees, kept):
    # success.upright: some face within 10 degrees of level. A cube left tilted 12 degrees is
    # disturbed (the old 15-degree z-axis rule let it pass); one turned onto another face stands.
    from envs.block_stacking.success import upright

    lifted = BLOCKS.copy()
    lifted[2, 2] += 0.08
    quats = np.tile([1.0, 0, 0, 0], (4, 1))
    half = np.deg2rad(degrees) / 2
    quats[0] = [np.cos(half), np.sin(half), 0.0, 0.0]
    got = metrics.pick_success(_qpos(BLOCKS)[None], _qpos(lifted, quats)[None], np.array([2]), np.array([2]))[0]
    assert bool(got) == kept == bool(upright(quats[0]))


def test_collision_rate_is_the_mean_share_of_colliding_samples():
    assert metrics.collision_rate(np.array([[True, False], [False, False]])) == 0.25


# --- observations, OP, interaction ------------------------------------------------------------

class _Cfg:
    n_obs_steps = 2
    n_action_steps = 30
    input_keys = ("observation.state", "observation.environment_state")
    input_shapes = {"observation.state": (4,), "observation.environment_state": (12,)}


class _Pol:
    config = _Cfg()


class _Cfg28(_Cfg):
    input_shapes = {"observation.state": (4,), "observation.environment_state": (28,)}


class _Pol28:
    config = _Cfg28()


def test_observation_layout_matches_the_demonstrations(pick, trials):
    t = trials[0]
    obs = pick.observation(t, _Pol())
    assert obs["observation.state"].shape == (2, 4) and obs["observation.environment_state"].shape == (2, 12)
    np.testing.assert_allclose(obs["observation.state"][0, :3], t.gripper_pos)
    np.testing.assert_allclose(obs["observation.environment_state"][0], t.block_pos.reshape(-1))
    # A policy trained on centres and quaternions (the first shipped DP) gets both.
    obs28 = pick.observation(t, _Pol28())["observation.environment_state"]
    np.testing.assert_allclose(obs28[0, :12], t.block_pos.reshape(-1))
    np.testing.assert_allclose(obs28[0, 12:], t.block_quat.reshape(-1))
    z = pick.interaction(t, "gd", _Pol())
    assert np.asarray(z.points).shape == t.sketch.shape and z.steps == metrics.SKETCH_STEPS


def test_policy_inputs_take_the_centres_or_the_whole_pose():
    from envs.block_stacking.scene import policy_inputs

    flat = np.arange(2 * 32, dtype=np.float32).reshape(2, 32)
    for env_dim in (12, 28):
        got = policy_inputs(flat, env_dim)
        np.testing.assert_array_equal(got["observation.state"], flat[:, :4])
        np.testing.assert_array_equal(got["observation.environment_state"], flat[:, 4:4 + env_dim])
    with pytest.raises(ValueError, match="not 16"):
        policy_inputs(flat, 16)


def test_op_observation_moves_the_gripper_and_keeps_the_trials_cubes(pick, trials):
    t = trials[1]
    obs = pick.observation(t, _Pol())
    states = jnp.asarray([[0.1, 0.1, 0.1, 0.0], [0.05, -0.02, 0.12, 0.0]])
    for fn, args in ((pick.op_obs_fn(_Pol()), (states, obs)), (pick.op_obs_fn(_Pol(), trial=t), (states,))):
        out = fn(*args)
        np.testing.assert_allclose(out["observation.state"][:, :3], np.tile([0.05, -0.02, 0.12], (2, 1)), atol=1e-6)
        np.testing.assert_allclose(out["observation.state"][:, 3], t.grip)
        np.testing.assert_allclose(out["observation.environment_state"], obs["observation.environment_state"], atol=1e-6)
    with pytest.raises(ValueError, match="needs the cubes"):
        pick.op_obs_fn(_Pol())(states)


@pytest.mark.parametrize("pol", [_Pol(), _Pol28()])
def test_op_observation_carries_a_held_cube_with_the_gripper(pick, pol):
    place = load_scene("block_stacking").tasks["place"].load_trials()[0]
    assert place.held >= 0 and place.grip > 0.5
    obs = pick.observation(place, pol)
    to = np.array([0.08, -0.1, 0.2], np.float32)
    states = jnp.asarray([[0.0, 0.0, 0.3, 1.0], [*to, 1.0]])
    for fn, args in ((pick.op_obs_fn(pol), (states, obs)), (pick.op_obs_fn(pol, trial=place), (states,))):
        env = np.asarray(fn(*args)["observation.environment_state"])
        before = np.asarray(obs["observation.environment_state"][-1])
        centres, was = env[:, :12].reshape(2, 4, 3), before[:12].reshape(4, 3)
        np.testing.assert_allclose(centres[:, place.held], np.tile(to, (2, 1)), atol=1e-6)
        others = np.arange(4) != place.held
        np.testing.assert_allclose(centres[:, others], np.broadcast_to(was[others], (2, 3, 3)), atol=1e-6)
        np.testing.assert_allclose(env[:, 12:], np.broadcast_to(before[12:], env[:, 12:].shape), atol=1e-6)
    # The same state with the grip open holds nothing: every cube stays.
    opened = {k: np.array(v) for k, v in obs.items()}
    opened["observation.state"][:, 3] = 0.0
    env = np.asarray(pick.op_obs_fn(pol)(states, opened)["observation.environment_state"])
    np.testing.assert_allclose(env, np.broadcast_to(before, env.shape), atol=1e-6)


# --- physics: scripted picks executed in C MuJoCo, scored end to end ---------------------------

def _seg(a, b, n, grip):
    m = np.asarray(minimum_jerk(n))[:, None]
    return np.concatenate([a + (b - a) * m, np.full((n, 1), grip)], 1)


def _pick(t: Trial, k: int, offset=(0.0, 0.0)) -> np.ndarray:
    """A scripted pick (32 steps) of cube k: over it, down, close, lift."""
    g = t.gripper_pos.astype(float)
    c = t.block_pos[k].astype(float) + [offset[0], offset[1], 0.0]
    above = np.array([c[0], c[1], t.block_pos[:, 2].max() + 0.11])
    return np.concatenate([_seg(g, above, 12, 0), _seg(above, c, 8, 0), _seg(c, c, 2, 0), _seg(c, c, 2, 1),
                           _seg(c, c + [0, 0, 0.08], 8, 1)]).astype(np.float32)


def test_evaluate_scores_physical_picks(pick, trials):
    """Per trial, three samples: a clean pick of the intended cube, a clean pick of another clear
    cube, and a pick 2.5 cm off the intended cube's centre. Which one is executed is decided by
    the fake sketch each trial gets (it traces one of them exactly)."""
    chosen_trials, samples, expect = [], [], []
    for t in trials:
        others = [k for k in np.flatnonzero(clear_blocks(t.block_pos)) if k != t.intended_block]
        if not others:
            continue
        batch = np.stack([_pick(t, t.intended_block), _pick(t, others[0]), _pick(t, t.intended_block, (0.025, 0))])
        which = len(chosen_trials) % 3
        chosen_trials.append(Trial(t.qpos, t.grip, batch[which, :, :3], t.intended_block, t.target,
                                   None, t.choice, t.cuts))
        samples.append(batch)
        expect.append(which)
        if len(chosen_trials) == 6:
            break
    samples = np.stack(samples)
    summary, per = pick.evaluate("gd", {"actions": samples, "policy_actions": samples}, chosen_trials)
    assert per["chosen"].tolist() == expect
    want_aligned = [w == 0 for w in expect]          # the off-centre pick may target nothing
    assert per["aligned"][np.array(expect) != 2].tolist() == [a for a, w in zip(want_aligned, expect) if w != 2]
    # Clean picks succeed by physics; the off-centre one is not grasped (the weld's tolerance).
    assert per["success"].tolist() == [w != 2 for w in expect]
    assert per["as"].sum() == 2 and per["ms"].sum() == 2 and per["af"].sum() + per["mf"].sum() == 2
    # The off-centre descent drives a finger into the cube: MJX reports the collision.
    assert per["collided"][:, 2].all() and not per["collided"][:, :2].any()
    assert summary["cs"] == pytest.approx(4 / 6) and summary["collision"] == pytest.approx(1 / 3)
    from benchmarks.block_stacking import TABLE

    assert set(k for k, _ in TABLE.metric_rows) <= set(summary)
    # RS reads no sketch: it executes an unranked sample (the first), whatever the sketch traces.
    _, rs = pick.evaluate("rs", {"actions": samples, "policy_actions": samples}, chosen_trials)
    assert rs["chosen"].tolist() == [0] * len(chosen_trials)
    assert rs["aligned"].all() and rs["success"].all()


def test_which_sample_is_executed_ranked_or_not():
    nan = np.nan
    l2 = np.array([[0.3, 0.1, 0.2], [nan, 0.5, 0.1], [nan, nan, nan]])
    assert metrics.executed_sample(l2, ranked=True).tolist() == [1, 2, 0]
    # Unranked: the first finite sample, whatever its distance; the first when none is finite.
    assert metrics.executed_sample(l2, ranked=False).tolist() == [0, 1, 0]


def test_collision_wraps_plan_collision_with_the_trials_state(scene, trials):
    t = trials[0]
    plan = jnp.asarray(_pick(t, t.intended_block, (0.025, 0.0)))
    import jax

    mx = scene.world.mjx_model()
    check = jax.jit(lambda p, q: scene.world.collision(mx, q, p))
    per_step, hit = check(plan, jnp.asarray(t.qpos))
    assert per_step.shape == (32,) and bool(hit) and not per_step[:12].any()   # over the cube, then into it
    assert not bool(check(jnp.asarray(_pick(t, t.intended_block)), jnp.asarray(t.qpos))[1])
    with pytest.raises(ValueError, match="state"):
        scene.world.collision(scene.world.mjx_model(), None, plan)


def test_draw_puts_a_3d_scene_on_a_2d_axis(scene, trials, tmp_path):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots()
    t = trials[0]
    samples = np.stack([_pick(t, t.intended_block)] * 3)
    scene.draw(ax, t, samples, np.array([False, True, False]), np.ones(3), "gd")
    assert [a.name for a in ax.child_axes] == ["3d"] and len(ax.child_axes[0].collections) >= 5
    ax.set_title("the caller's axis still works")
    fig.savefig(tmp_path / "draw.png")
    plt.close(fig)


# --- benchmark plumbing -----------------------------------------------------------------------

def test_tiny_policies_fit_the_scene(scene):
    from benchmarks.runner import tiny_policies

    pols = tiny_policies(scene)
    assert set(pols) == {"dp"}
    cfg = pols["dp"].config
    assert dict(cfg.input_shapes) == {"observation.state": (4,), "observation.environment_state": (12,)}
    assert cfg.action_dim == 4
    maze = tiny_policies(load_scene("maze2d"))
    assert set(maze) == {"act", "dp"} and maze["dp"].config.input_shapes["observation.environment_state"] == (2,)


def test_sweep_names_a_missing_policy(tmp_path):
    from benchmarks import sweep

    with pytest.raises(FileNotFoundError, match="no_such_policy"):
        sweep.main("block_stacking", ["--out", str(tmp_path / "out"), "--no-sweep", "--dp", "no_such_policy"])


def test_the_shipped_dp_loads_by_name_and_fits_the_scene(scene):
    import itps_jax

    policy = itps_jax.load_pretrained(scene.policies["dp"])
    cfg = policy.config
    assert cfg.action_dim == scene.world.action_dim and dict(cfg.input_shapes)["observation.state"] == (4,)
    assert policy.horizon == 32 and cfg.n_action_steps == 30
    # Its weights are float16 on disk and small: all shipped weights together stay under 20 MB.
    from pathlib import Path

    weights = Path(itps_jax.__file__).parent / "weights"
    assert sum(f.stat().st_size for f in weights.rglob("*") if f.is_file()) < 20e6


def test_the_user_can_watch_a_policys_unconditional_samples(scene):
    from benchmarks.runner import tiny_policies

    fn = scene.tasks["pick"].samples_fn(tiny_policies(scene)["dp"], batch_size=4, num_inference_steps=2)
    out = synthesize_trials(2, seed=1, samples_fn=fn)
    assert [t.choice for t in out] == ["least_visited"] * 2
    assert np.asarray(fn(out[0].qpos, 0.0)).shape == (4, 15, 4)


def test_every_shipped_trial_is_pickable_and_off_centre_picks_fail(scene, trials):
    """The physics, not geometry, decides: a centred scripted pick of the intended cube succeeds
    from every shipped state; 1.5 cm off centre none does (the grasp weld's tolerance is 1 cm)."""
    states = np.stack([t.qpos for t in trials])
    blocks = np.stack([t.block_pos for t in trials])
    for offset, want in ((0.0, True), (0.015, False)):
        plans = np.stack([_pick(t, t.intended_block, (offset, 0.0)) for t in trials])
        target = metrics.targeted_block(plans[:, None], blocks)[:, 0]
        assert (target == [t.intended_block for t in trials]).all()
        rec = scene.world.execute(plans, states)
        ok = metrics.pick_success(states, rec["qpos"][:, -1], rec["held"][:, -1], target)
        assert ok.tolist() == [want] * len(trials)


def test_op_steers_from_the_corrected_gripper_with_the_trials_cubes(pick, trials):
    import dataclasses

    import jax

    import itps_jax
    from benchmarks.runner import tiny_policies

    policy = tiny_policies(load_scene("block_stacking"))["dp"]
    t = trials[2]
    moved = dataclasses.replace(t, qpos=t.qpos + np.concatenate([np.zeros(3), np.tile([0.05, 0, 0, 0, 0, 0, 0], 4)]))
    z = itps_jax.Sketch(t.sketch[:5])                  # a 5-state correction, then the policy's plan

    def op(trial):
        out = itps_jax.steer(policy, z, method="op", obs=pick.observation(trial, policy), key=jax.random.key(0),
                             batch_size=2, num_inference_steps=2, obs_fn=pick.op_obs_fn(policy))
        return np.asarray(out.actions)

    a, b = op(t), op(moved)
    assert a.shape == (2, 15, 4) and np.isfinite(a).all()
    np.testing.assert_allclose(a[:, :5, :3], np.broadcast_to(t.sketch[:5], (2, 5, 3)), atol=1e-6)
    # After the correction the policy sees the trial's cubes: other cubes, another plan.
    np.testing.assert_array_equal(a[:, :5], b[:, :5])
    assert np.abs(a[:, 5:] - b[:, 5:]).max() > 1e-4
