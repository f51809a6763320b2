"""Block-stacking place trials: the gripper starts holding a cube and the user sketches where it
should go. States, the release metrics on hand-made cases, the physics of a scripted place
(success, and failure 3 cm off), the scene's scoring and a tiny end-to-end sweep."""

from pathlib import Path

import jax
import numpy as np
import pytest

from envs.block_stacking import metrics
from envs.block_stacking.planner import MOVE_STEPS, plan_episodes
from envs.block_stacking.scene import CUBE_HALF
from envs.block_stacking.stacking import SCENE
from envs.block_stacking.trials import (DEFAULT_PATH, Trial, clear_blocks, load_trials, place_states, save_trials,
                                        synthesize_place_trials)

PLACE_PATH = DEFAULT_PATH.parent / "place_trials.jsonl"
_N, _SEED = 24, 5


def _trial(q, dest, sketch=None):
    goal = q[3:31].reshape(4, 7)[dest, :3] + np.array([0, 0, 2 * CUBE_HALF], np.float32)
    return Trial(qpos=q, grip=1.0, sketch=np.stack([q[:3], goal]) if sketch is None else sketch,
                 intended_block=int(dest), target=goal, placement=goal, choice="uniform_clear", cuts=False)


@pytest.fixture(scope="module")
def scripted():
    """Place states and the scripted planner's own rest of each move (30 actions from the lift)."""
    qpos, held = place_states(_N, _SEED)
    plan = {k: np.asarray(v) for k, v in plan_episodes(jax.random.key(_SEED), _N, 3).items()}
    moves = np.random.default_rng([_SEED, 3]).integers(0, 3, _N)
    acts = np.stack([plan["actions"][i, m * MOVE_STEPS + 32:(m + 1) * MOVE_STEPS] for i, m in enumerate(moves)])
    dst = plan["dst_block"][np.arange(_N), moves]
    return qpos, held, acts, dst


def test_place_states_hold_a_cube_at_the_grasp_point(scripted):
    qpos, held, acts, _ = scripted
    assert acts.shape == (_N, 30, 4) and (acts[:, 0, 3] > 0.5).all()      # the move goes on closed
    for q, h in zip(qpos, held):
        t = _trial(q, 0)
        np.testing.assert_allclose(t.block_pos[h], t.gripper_pos, atol=1e-6)
        assert t.held == h
        # lifted clear of the stack it came off (the held cube's bottom over every cube under it)
        under = np.linalg.norm(t.block_pos[:, :2] - t.gripper_pos[:2], axis=-1) < 0.01
        under[h] = False
        assert (t.gripper_pos[2] - CUBE_HALF > t.block_pos[under, 2] + CUBE_HALF).all()
        assert t.gripper_pos[2] - CUBE_HALF > 2 * CUBE_HALF - 1e-6
    assert Trial(qpos=qpos[0], grip=0.0, sketch=np.zeros((2, 3)), intended_block=0, target=np.zeros(3),
                 placement=None, choice="", cuts=False).held == -1


def test_release_metrics_on_hand_made_cases():
    blocks = np.array([[0.1, 0.0, CUBE_HALF], [0.1, 0.0, 3 * CUBE_HALF], [-0.1, 0.0, CUBE_HALF], [0.0, 0.15, 0.2]])
    closed, opened = 1.0, 0.0
    hover = lambda x, y, z, n_closed: np.array([[x, y, z, closed]] * n_closed + [[x, y, z, opened]] * (5 - n_closed))  # noqa: E731
    samples = np.stack([hover(0.1, 0.0, 5 * CUBE_HALF, 3),      # over the 2-cube tower: onto its top (1)
                        hover(-0.1, 0.0, 3 * CUBE_HALF, 2),     # onto cube 2
                        hover(0.0, -0.15, CUBE_HALF, 2),        # on the bare table: none
                        hover(0.0, 0.15, 0.2, 2),               # where the held cube (3) is: never a destination
                        hover(-0.1, 0.0, 3 * CUBE_HALF, 5)])    # never opens: its last point
    np.testing.assert_allclose(metrics.release_point(samples)[0], [0.1, 0.0, 5 * CUBE_HALF])
    np.testing.assert_array_equal(metrics.placed_on(samples, blocks, 3), [1, 2, -1, -1, 2])

    start = np.zeros((1, 31))
    start[0, 3:] = np.concatenate([np.r_[b, 1.0, 0, 0, 0] for b in blocks])
    def end_with(**moves):
        e = start.copy()
        for k, xyz in moves.items():
            e[0, 3 + 7 * int(k[1:]):6 + 7 * int(k[1:])] = xyz
        return e
    on_two = np.array([-0.1, 0.0, 3 * CUBE_HALF])
    ok = lambda end, held_end=-1, onto=2: bool(metrics.place_success(start, end, np.array([held_end]), np.array([3]),  # noqa: E731
                                                                     np.array([onto]))[0])
    assert ok(end_with(c3=on_two))
    assert not ok(end_with(c3=on_two), held_end=3)                                  # still held
    assert not ok(end_with(c3=on_two + [0.03, 0, 0]))                               # 3 cm off its top
    assert not ok(end_with(c3=on_two, c0=[0.12, 0.0, CUBE_HALF]))                   # knocked another cube
    assert not ok(end_with(c3=on_two), onto=-1)                # released over the table, ended on a cube
    bare = np.array([0.0, -0.15, CUBE_HALF])
    assert ok(end_with(c3=bare), onto=-1)                                           # put on the table
    assert not ok(end_with(c3=bare + [0, 0, 0.03]), onto=-1)                        # not resting on it
    assert not ok(end_with(c3=bare, c2=[-0.1, 0.03, CUBE_HALF]), onto=-1)           # knocked another cube
    assert not ok(end_with(c3=bare), held_end=3, onto=-1)                           # still held


def test_a_scripted_place_succeeds_in_the_physics_and_3cm_off_fails(scripted):
    qpos, held, acts, dst = scripted
    stack = dst >= 0
    assert stack.sum() >= 8
    blocks = qpos[:, 3:31].reshape(-1, 4, 7)[..., :3]
    onto = metrics.placed_on(acts[:, None], blocks, held)[:, 0]
    np.testing.assert_array_equal(onto[stack], dst[stack])
    for shift, want in ((0.0, True), (0.03, False)):
        plans = acts.copy()
        plans[:, :, 0] += shift
        rec = SCENE.world.execute(plans, qpos, np.ones(len(qpos)))
        ok = metrics.place_success(qpos, rec["qpos"][:, -1], rec["held"][:, -1], held, np.where(stack, dst, -1))
        assert ok[stack].tolist() == [want] * int(stack.sum()), shift
        if shift == 0.0:      # the planner's places on the table succeed too
            assert (~stack).any() and ok[~stack].all()
    # the held cube travels with the gripper in the collision check: the planner's place is clean
    assert not SCENE.world.collided(acts[:, None], qpos, held).any()
    assert SCENE.world.collided(acts[:, None], qpos).any()       # left behind, it would be in the gripper's way


def test_the_scene_scores_place_trials_by_the_release(scripted):
    qpos, held, acts, dst = scripted
    stack = np.flatnonzero(dst >= 0)[:6]
    trials = [_trial(qpos[i], dst[i]) for i in stack]
    wrong = [_trial(qpos[i], next(k for k in range(4) if k not in (dst[i], held[i]))) for i in stack]
    outputs = {"actions": np.repeat(acts[stack][:, None], 3, axis=1)}
    place = SCENE.tasks["place"]
    summary, per = place.evaluate("pr", outputs, trials)
    assert summary["ta"] == 1.0 and summary["cs"] == 1.0 and summary["collision"] == 0.0
    summary, _ = place.evaluate("pr", outputs, wrong)
    assert summary["ta"] == 0.0 and summary["cs"] == 1.0        # a clean place, on the wrong cube
    with pytest.raises(ValueError, match="are not place trials"):
        place.evaluate("pr", {"actions": np.repeat(acts[:2, None], 3, axis=1)}, [trials[0], load_trials()[0]])


def test_synthetic_place_trials_ask_for_a_clear_cube_and_round_trip(tmp_path):
    trials = synthesize_place_trials(12, seed=1)
    for t in trials:
        assert t.grip == 1.0 and t.held >= 0 and t.intended_block != t.held
        rest = np.delete(np.arange(4), t.held)
        assert clear_blocks(t.block_pos[rest])[list(rest).index(t.intended_block)]
        np.testing.assert_allclose(t.placement, t.block_pos[t.intended_block] + [0, 0, 2 * CUBE_HALF], atol=1e-6)
        assert np.linalg.norm(t.sketch[-1, :2] - t.placement[:2]) < 0.04
    save_trials(tmp_path / "p.jsonl", trials)
    back = load_trials(tmp_path / "p.jsonl")
    assert [t.held for t in back] == [t.held for t in trials]
    np.testing.assert_allclose(np.stack([t.placement for t in back]), np.stack([t.placement for t in trials]), atol=1e-5)


def test_shipped_place_trials_are_place_trials():
    trials = load_trials(PLACE_PATH)
    assert len(trials) == 100 and all(t.placement is not None and t.held >= 0 for t in trials)
    assert {t.choice for t in trials} == {"least_visited"}                   # the paper's protocol
    assert not any(t.cuts for t in trials)


def test_tiny_sweep_on_place_trials(tmp_path):
    from benchmarks import sweep

    report = sweep.main("block_stacking", ["--tiny", "--task", "place", "--n-trials", "2", "--batch", "4",
                                           "--steps", "2", "--scheduler", "ddpm", "--methods", "rs,pr,gd,gd_clip,ss",
                                           "--no-sweep", "--out", str(tmp_path)])
    assert list(report["methods"]) == ["rs", "pr", "gd", "gd_clip", "ss"]
    assert report["settings"]["task"] == "place" and Path(report["settings"]["trials"]).resolve() == PLACE_PATH.resolve()
    # The DP ran DDPM's stochastic step (the author's block-stacking configuration), as recorded.
    assert report["settings"]["scheduler"] == "DDPM" and "2 DDPM steps" in (tmp_path / "table.md").read_text()
    for m in ("pr", "gd", "gd_clip", "ss"):
        r = report["results"]["dp"][m]
        assert r["as"] + r["af"] + r["ms"] + r["mf"] == pytest.approx(1.0)
