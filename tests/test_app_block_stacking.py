"""The steering app on the block-stacking scene: layouts, lifted strokes, refusals and play (tiny random DP)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

fastapi = pytest.importorskip("fastapi", reason="the app extra (fastapi) is not installed")
pytest.importorskip("httpx", reason="httpx (FastAPI's TestClient) is not installed")
from fastapi.testclient import TestClient  # noqa: E402

import itps_jax  # noqa: E402
from envs.block_stacking import BLOCK_COLORS, CUBE_HALF, SCENE, metrics  # noqa: E402
from envs.block_stacking.trials import DEFAULT_PATH, load_trials, reach_stroke  # noqa: E402
from itps_jax.app import InputError, create_app, load_view  # noqa: E402
from envs.block_stacking.view import REACH, cube_under, lift_stroke  # noqa: E402

TRIALS = load_trials()
# Layout 0: two towers, red under yellow and green under blue; the gripper above yellow.
LAYOUT = TRIALS[0]
START = LAYOUT.gripper_pos.astype(float).tolist()
BLUE = LAYOUT.block_pos[2].astype(float)


def tiny_policy(seed: int = 0):
    """A random DP of the shipped block-stacking DP's sizes (state 4, cubes 28, action 4, 30 steps)."""
    cfg = itps_jax.DiffusionConfig(
        horizon=32, n_action_steps=30, down_dims=(8, 16), kernel_size=3, n_groups=4, diffusion_step_embed_dim=8,
        input_shapes={"observation.state": (4,), "observation.environment_state": (28,)},
        output_shapes={"action": (4,)}, noise_scheduler_type="DDIM", num_inference_steps=4)
    shell = itps_jax.DiffusionPolicy(params=None, stats=None, config=cfg)
    shapes = jax.eval_shape(shell.unet.init, jax.random.key(seed), jnp.zeros((1, 32, 4)),
                            jnp.zeros((1,), jnp.int32), jnp.zeros((1, cfg.global_cond_dim)))
    rng = np.random.default_rng(seed)
    # Random weights without running the initialisers (which compile op by op on a CPU).
    params = jax.tree.map(lambda s: jnp.asarray(rng.normal(0.0, 0.3, s.shape), s.dtype), shapes)
    lo, hi = SCENE.world.bounds
    cubes_lo = np.concatenate([np.tile([-0.2, -0.2, 0.0], 4), -np.ones(16)])
    cubes_hi = np.concatenate([np.tile([0.2, 0.2, 0.2], 4), np.ones(16)])
    f32 = lambda a: jnp.asarray(a, jnp.float32)  # noqa: E731
    stats = {"observation.state": {"min": f32(lo), "max": f32(hi)},
             "observation.environment_state": {"min": f32(cubes_lo), "max": f32(cubes_hi)},
             "action": {"min": f32(lo), "max": f32(hi)}}
    return itps_jax.DiffusionPolicy(params=params, stats=stats, config=cfg)


@pytest.fixture(scope="module")
def scene():
    return load_view("block_stacking", policy=tiny_policy())


@pytest.fixture(scope="module")
def client(scene, tmp_path_factory):
    with TestClient(create_app(scene, [tmp_path_factory.mktemp("trials")], log=lambda msg: None,
                               host="testserver", port=80)) as c:
        yield c


def stroke_to(xy, n=16):
    """A straight top-view stroke from the gripper to ``xy``."""
    return [[START[0] + (xy[0] - START[0]) * i / (n - 1), START[1] + (xy[1] - START[1]) * i / (n - 1)]
            for i in range(n)]


def steer_body(**kw):
    body = {"start": START, "kind": "sketch", "points": stroke_to(BLUE[:2]), "method": "ss", "batch_size": 8,
            "seed": 0}
    body.update(kw)
    return body


def test_scene_describes_the_cubes_of_each_layout(client):
    r = client.get("/api/scene").json()
    assert r["name"] == "block_stacking" and r["layouts"] == len(TRIALS) and r["layout"] == 0
    assert r["start_dim"] == 3 and r["point_dim"] == 2 and r["kinds"] == ["none", "sketch"]
    assert r["methods"] == list(itps_jax.METHODS)
    np.testing.assert_allclose([c["pos"] for c in r["cubes"]], LAYOUT.block_pos, atol=1e-4)
    np.testing.assert_allclose(r["default_start"], LAYOUT.gripper_pos, atol=1e-6)
    assert [c["clear"] for c in r["cubes"]] == [False, False, True, True]
    # Top view: one coloured square per cube, lower cubes first, labelled with their level.
    colors = {"#" + "".join(f"{round(255 * v):02x}" for v in c[:3]) for c in BLOCK_COLORS}
    assert {b["color"] for b in r["boxes"]} == colors
    assert [b["label"][1] for b in r["boxes"]] == ["1", "1", "2", "2"]
    m = np.asarray(r["world_to_view"])
    u, v = m @ np.append(BLUE, 1.0)
    rect = next(b["rect"] for b in r["boxes"] if b["label"] == "B2")
    assert rect[0] < u < rect[0] + rect[2] and rect[1] < v < rect[1] + rect[3]
    other = client.get("/api/scene", params={"layout": 5}).json()
    assert other["layout"] == 5
    np.testing.assert_allclose([c["pos"] for c in other["cubes"]], TRIALS[5].block_pos, atol=1e-4)
    np.testing.assert_allclose(other["default_start"], TRIALS[5].gripper_pos, atol=1e-6)
    for bad in (len(TRIALS), "first"):
        r = client.get("/api/scene", params={"layout": bad})
        assert r.status_code == 400 and r.json()["field"] == "layout", r.text


def test_the_lift_rule_travels_the_drawn_path_as_the_reach_and_ends_on_the_cube_under_it():
    gz = float(LAYOUT.gripper_pos[2])
    pts = np.asarray(stroke_to(BLUE[:2]))
    lifted = lift_stroke(pts, gz, LAYOUT.block_pos)
    assert lifted.shape == (metrics.SKETCH_STEPS, 3)
    np.testing.assert_allclose(lifted[-1], BLUE, atol=1e-9)   # blue tops its tower: its centre
    # along the drawn line as the demonstrated reach goes (the planner's style the policy was
    # trained on), then straight down onto the cube: a straight drag is that reach exactly
    line = pts[-1] - pts[0]
    along = (lifted[:, :2] - pts[0]) @ line / (line @ line)
    np.testing.assert_allclose(lifted[:, :2], pts[0] + np.outer(along, line), atol=1e-9)
    np.testing.assert_allclose(lifted, reach_stroke(LAYOUT.gripper_pos, BLUE, LAYOUT.block_pos), atol=1e-5)
    assert lifted[11, 2] > BLUE[2] + 0.04 and np.allclose(lifted[12:, :2], BLUE[:2])
    no_cube = lift_stroke(np.array([[0.0, 0.0], [0.2, -0.2]]), gz, LAYOUT.block_pos)
    assert no_cube[-1, 2] == pytest.approx(CUBE_HALF)
    # The cube under each shipped stroke's end is the cube its synthetic user intended, wherever a
    # cube is under it: a hand's end can land beside the cube (1 of the 100, 3.2 cm off its centre).
    under = [cube_under(t.sketch[-1, :2], t.block_pos) for t in TRIALS]
    assert all(k in (t.intended_block, -1) for k, t in zip(under, TRIALS)) and under.count(-1) <= 2
    off = [np.linalg.norm(t.sketch[-1, :2] - t.block_pos[t.intended_block, :2]) for t in TRIALS]
    assert max(off) < 0.035


def test_a_sketch_steers_the_batch_toward_it(client, scene):
    for method in ("ss", "gd"):
        out = client.post("/api/steer", json=steer_body(method=method)).json()
        r = out["methods"][method]
        a = np.asarray(r["actions"])
        assert a.shape == (8, 30, 4) and np.isfinite(a).all()
        lifted = np.asarray(out["points"])
        np.testing.assert_allclose(lifted, lift_stroke(np.asarray(steer_body()["points"]), START[2],
                                                       LAYOUT.block_pos), atol=1e-4)
        # The benchmark's ranking distance, recomputed here.
        np.testing.assert_allclose(r["cost"], metrics.sample_l2(a, lifted), atol=1e-3)
        assert r["mean_cost"] < out["unconditional"]["mean_cost"], method
    best = a[r["best"]]
    hits = np.asarray(jax.jit(lambda p: SCENE.world.collision(SCENE.world.mjx_model(), jnp.asarray(LAYOUT.qpos), p)[0])(
        jnp.asarray(best, jnp.float32)))
    assert r["collision_steps"][r["best"]] == np.flatnonzero(hits).tolist()


@pytest.mark.parametrize("name,body,field,phrase", [
    ("stroke outside", steer_body(points=[[0.0, 0.0], [0.1, 0.0], [REACH + 0.05, 0.0]]), "sketch[2]",
     "outside the workspace"),
    ("start inside the blue cube", steer_body(start=[float(BLUE[0]), float(BLUE[1]), float(BLUE[2]) - 0.02]),
     "start", "inside the blue cube"),
    ("start off the table", steer_body(start=[0.4, 0.0, 0.2]), "start", "outside the workspace"),
    ("a 2-D start", steer_body(start=START[:2]), "start", "list of 3 numbers"),
    ("a point", steer_body(kind="point", points=[[0.0, 0.0]]), "kind", "steered by a sketch"),
    ("no such layout", steer_body(layout=100), "layout", "0 to 99"),
    ("layout not a number", steer_body(layout="3"), "layout", "0 to 99"),
])
def test_refusals_name_the_field(client, name, body, field, phrase):
    r = client.post("/api/steer", json=body)
    assert r.status_code == 400, r.text
    assert r.json()["field"] == field and phrase in r.json()["error"]


def test_a_start_is_checked_against_the_chosen_layout(client):
    t = TRIALS[1]   # a tower of three at x = 0.02, y = 0.14 whose top cube is red
    inside = [float(t.block_pos[0, 0]), float(t.block_pos[0, 1]), float(t.block_pos[0, 2]) - 0.02]
    unconditional = steer_body(start=inside, kind="none", points=[], method="rs")
    assert client.post("/api/steer", json=unconditional).status_code == 200
    r = client.post("/api/steer", json={**unconditional, "layout": 1})
    assert r.status_code == 400 and "inside the red cube" in r.json()["error"]
    ok = client.post("/api/steer", json=steer_body(start=t.gripper_pos.tolist(), layout=1,
                                                    points=[t.gripper_pos[:2].tolist(), t.block_pos[0, :2].tolist()]))
    assert ok.status_code == 200 and ok.json()["layout"] == 1
    assert np.asarray(ok.json()["points"])[-1, 2] == pytest.approx(t.block_pos[0, 2], abs=1e-4)


def test_play_executes_the_plan_and_reports_the_pick(client):
    t = TRIALS[2]   # four single cubes; the gripper 9 cm above yellow
    g, cube = t.gripper_pos.astype(float), t.block_pos[3].astype(float)
    down = np.linspace(g, cube, 10)
    up = np.linspace(cube, cube + [0.0, 0.0, 0.12], 15)
    plan = np.concatenate([np.c_[down, np.zeros(10)], np.c_[np.repeat(cube[None], 5, 0), np.ones(5)],
                           np.c_[up, np.ones(15)]])
    r = client.post("/api/play", json={"start": g.tolist(), "plan": plan.tolist(), "layout": 2})
    assert r.status_code == 200, r.text
    out = r.json()
    path, cubes = np.asarray(out["path"]), np.asarray(out["objects"])
    assert path.shape == (30, 3) and cubes.shape == (30, 4, 3)
    assert out["success"] is True and not out["collided"]
    assert cubes[-1, 3, 2] > cube[2] + 0.08 and np.linalg.norm(cubes[-1, :3] - t.block_pos[:3]) < 0.01
    # The benchmark's executor gives the same path.
    rec = SCENE.world.execute(plan[None], t.qpos[None].astype(np.float64))
    np.testing.assert_allclose(path, rec["qpos"][0, 1:, 0:3], atol=1e-4)
    # Closing beside the cube picks nothing.
    beside = plan.copy()
    beside[:, 0] += 0.08
    miss = client.post("/api/play", json={"start": g.tolist(), "plan": beside.tolist(), "layout": 2}).json()
    assert miss["success"] is False and len(miss["path"]) == 30


def test_a_scene_without_layouts_refuses_a_layout_number():
    maze = load_view("maze2d", policy=tiny_policy())
    assert maze.at_layout(None) is maze
    with pytest.raises(InputError) as e:
        maze.at_layout(0)
    assert e.value.field == "layout" and "one layout" in str(e.value)


def test_recorded_strokes_are_saved_as_benchmark_trials_and_read_back_in_their_layouts(client, scene):
    t1 = TRIALS[1]
    to_yellow = [t1.gripper_pos[:2].tolist(), t1.block_pos[3, :2].tolist()]
    recorded = [{"start": START, "sketch": stroke_to(BLUE[:2]), "layout": 0},
                {"start": t1.gripper_pos.tolist(), "sketch": to_yellow, "layout": 1}]
    r = client.post("/api/trials/save", json={"name": "picks", "trials": recorded})
    assert r.status_code == 200, r.text
    saved = load_trials(r.json()["path"])   # the benchmark's reader
    for t, rec, lay in zip(saved, recorded, (LAYOUT, t1)):
        np.testing.assert_allclose(t.qpos[3:], lay.qpos[3:], atol=1e-6)
        np.testing.assert_allclose(t.gripper_pos, rec["start"], atol=1e-6)
        np.testing.assert_allclose(t.sketch, lift_stroke(np.asarray(rec["sketch"]), rec["start"][2], lay.block_pos),
                                   atol=1e-5)
    assert [t.intended_block for t in saved] == [2, 3] and [t.choice for t in saved] == ["person", "person"]
    np.testing.assert_allclose(saved[0].target, BLUE, atol=1e-6)
    back = client.post("/api/trials/load", json={"path": "picks.jsonl"}).json()["trials"]
    assert [b["layout"] for b in back] == [0, 1]
    # A trial read back shows its stroke's top view: along the drawn path, to its end; lifted
    # again by the page's rule it is the saved stroke within 3 mm (the top view starts one control
    # step along the path, so the re-lifted transfer is a step shorter and descends a little
    # differently toward the pre-grasp point).
    top, (a, b) = np.asarray(back[1]["sketch"]), np.asarray(recorded[1]["sketch"])
    np.testing.assert_allclose(top[-1], b, atol=1e-5)
    d, ab = top - a, b - a
    np.testing.assert_allclose(d[:, 0] * ab[1] - d[:, 1] * ab[0], 0.0, atol=1e-6)   # on the drawn line
    np.testing.assert_allclose(lift_stroke(top, back[1]["start"][2], t1.block_pos), saved[1].sketch, atol=3e-3)
    # A stroke ending on the bare table names no cube to pick.
    bare = [{**recorded[0], "sketch": [[0.0, 0.0], [0.2, -0.2]]}]
    off = client.post("/api/trials/save", json={"name": "off", "trials": bare})
    assert off.status_code == 400 and off.json()["field"] == "trials[0].sketch"
    # The shipped trials read back in their own layouts.
    assert [j for _, _, j in scene.load_trials(DEFAULT_PATH)] == list(range(len(TRIALS)))


def test_guided_methods_run_at_the_scenes_beta_when_the_request_leaves_it_out(client):
    """One β rule: the page's GD and SS without a β run at the scene's (the benchmark's) β."""
    PICK = SCENE.tasks["pick"]
    from itps_jax.steering import guide_schedule

    for m in ("gd", "ss"):
        out = client.post("/api/steer", json=steer_body(method=m)).json()
        assert out["methods"][m]["guide_ratio"] == PICK.guide_ratio[m] == guide_schedule(
            m, None, 10, PICK.guide_ratio)[0], m
    assert PICK.guide_ratio["gd"] == 25.0            # the paper's block-stacking GD (§IV-B)
    given = client.post("/api/steer", json=steer_body(method="gd", guide_ratio=7.0)).json()
    assert given["methods"]["gd"]["guide_ratio"] == 7.0


def test_op_steers_with_the_scenes_observation_and_keeps_the_grip(client, scene):
    """The page's OP re-observes through the scene's op_obs_fn (the cubes stay, a held cube moves):
    it used to answer every OP request with a library-internal 400."""
    r = client.post("/api/steer", json=steer_body(method="op"))
    assert r.status_code == 200, r.text
    a = np.asarray(r.json()["methods"]["op"]["actions"])
    assert a.shape == (8, 30, 4) and np.isfinite(a).all()
    grip = float(LAYOUT.grip)
    k = min(itps_jax.DEFAULTS["op_steps"], metrics.SKETCH_STEPS)      # OP's correction: the stroke's first points
    np.testing.assert_allclose(a[:, :k, 3], grip, atol=1e-6)   # the correction moves xyz, not the grip


def test_a_live_step_carries_the_cubes_state_to_the_next(client):
    first = client.post("/api/live", json={**steer_body(method="pr"), "steps": 10})
    assert first.status_code == 200, first.text
    out = first.json()
    state = out["played"]["state"]
    assert np.asarray(state["cubes"]).shape == (4, 7) and state["grip"] in (0.0, 1.0)
    np.testing.assert_allclose(np.asarray(state["cubes"])[:, :3], np.asarray(out["played"]["objects"])[-1], atol=1e-4)
    # From where the first step left the gripper and the cubes; the state moves the cubes the
    # scene steers among (a cube shifted 3 cm is where the next step sees it).
    moved = np.asarray(state["cubes"]).copy()
    moved[3, 0] += 0.03
    nxt = client.post("/api/live", json={**steer_body(method="pr"), "start": out["next_start"], "steps": 5,
                                         "state": {"cubes": moved.tolist(), "grip": state["grip"]}})
    assert nxt.status_code == 200, nxt.text
    cubes = np.asarray(nxt.json()["played"]["objects"])[0]
    assert cubes[3, 0] == pytest.approx(moved[3, 0], abs=5e-3)
    far = moved.copy()
    far[0, 0] = 50.0
    for bad in ({"cubes": moved[:3].tolist(), "grip": 0}, {"cubes": [["x"] * 7] * 4, "grip": 0},
                {"cubes": moved.tolist()}, [1, 2], {"cubes": far.tolist(), "grip": 0}):
        r = client.post("/api/live", json={**steer_body(method="pr"), "steps": 5, "state": bad})
        assert r.status_code == 400 and r.json()["field"] == "state", r.text


def test_a_stroke_ending_on_no_cube_is_steered_but_flagged_as_no_trial(client):
    ok = client.post("/api/steer", json=steer_body(method="pr")).json()
    assert ok["trial_problem"] is None
    off = client.post("/api/steer", json=steer_body(method="pr", points=stroke_to([0.19, -0.19]))).json()
    assert "ends on no cube" in off["trial_problem"] and off["methods"]["pr"]["actions"]
    # The one rule: Save refuses that stroke with the same words.
    r = client.post("/api/trials/save", json={"name": "off", "trials": [
        {"start": START, "sketch": stroke_to([0.19, -0.19]), "layout": 0}]})
    assert r.status_code == 400 and "ends on no cube" in r.json()["error"], r.text


def test_lift_previews_a_stroke_as_the_steer_lifts_it(client):
    r = client.post("/api/lift", json={"start": START, "kind": "sketch", "points": stroke_to(BLUE[:2]), "layout": 0})
    assert r.status_code == 200, r.text
    steered = client.post("/api/steer", json=steer_body(method="pr", batch_size=2)).json()
    np.testing.assert_allclose(r.json()["points"], steered["points"], atol=1e-4)
    bad = client.post("/api/lift", json={"start": START, "kind": "sketch", "points": [[0.0, 0.0]], "layout": 0})
    assert bad.status_code == 400 and bad.json()["field"] == "points"
    off = client.post("/api/lift", json={"start": START, "kind": "sketch", "points": [[0.0, 0.0], [0.9, 0.0]]})
    assert off.status_code == 400 and "workspace" in off.json()["error"]


def test_holding_a_cube_a_stroke_is_lifted_as_a_place_onto_the_cube_under_its_end(client, scene):
    # A live run's state: the yellow cube (3) in the closed gripper, at the start.
    cubes = np.concatenate([LAYOUT.block_pos, np.tile([1.0, 0, 0, 0], (4, 1))], axis=1)
    cubes[3, :3] = START
    state = {"cubes": cubes.tolist(), "grip": 1.0}
    assert scene.at_state(state).held == 3 and scene.held == -1
    r = client.post("/api/lift", json={"start": START, "kind": "sketch", "points": stroke_to(BLUE[:2]),
                                       "layout": 0, "state": state})
    assert r.status_code == 200, r.text
    placed = np.asarray(r.json()["points"])
    assert placed[-1, 2] == pytest.approx(BLUE[2] + 2 * CUBE_HALF, abs=1e-6)      # on top of blue
    picked = np.asarray(client.post("/api/lift", json={"start": START, "kind": "sketch",
                                                       "points": stroke_to(BLUE[:2]), "layout": 0}).json()["points"])
    assert picked[-1, 2] == pytest.approx(BLUE[2], abs=1e-6)                       # empty: onto blue
