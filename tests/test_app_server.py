"""The steering app's server: input validation, coalescing, trial files and play (tiny random DP)."""

import asyncio
import json
import threading

import jax
import jax.numpy as jnp
import numpy as np
import pytest

fastapi = pytest.importorskip("fastapi", reason="the app extra (fastapi) is not installed")
httpx = pytest.importorskip("httpx", reason="httpx (FastAPI's TestClient) is not installed")
from fastapi.testclient import TestClient  # noqa: E402

import itps_jax  # noqa: E402
from envs.maze2d import MAZE2D_LARGE, metrics  # noqa: E402
from envs.maze2d import trials as maze_trials  # noqa: E402
from itps_jax.app import LatestWins, Superseded, create_app, load_view  # noqa: E402

KEYS = ("observation.state", "observation.environment_state", "action")
START = [3.0, 1.0]  # a free cell at the west end of a corridor running east along row 3
SKETCH = [[3.0, 1.0 + 0.25 * i] for i in range(17)]  # east along the corridor to (3, 5)


def tiny_policy(seed: int = 0):
    """A random DP (horizon 16, 15 executed steps) with maze-sized min/max statistics."""
    cfg = itps_jax.DiffusionConfig(horizon=16, n_action_steps=15, down_dims=(8, 16), kernel_size=3, n_groups=4,
                                   diffusion_step_embed_dim=8, noise_scheduler_type="DDIM", num_inference_steps=4)
    shell = itps_jax.DiffusionPolicy(params=None, stats=None, config=cfg)
    shapes = jax.eval_shape(shell.unet.init, jax.random.key(seed), jnp.zeros((1, 16, 2)),
                            jnp.zeros((1,), jnp.int32), jnp.zeros((1, cfg.global_cond_dim)))
    rng = np.random.default_rng(seed)
    # Random weights without running the initialisers (which compile op by op on a CPU).
    params = jax.tree.map(lambda s: jnp.asarray(rng.normal(0.0, 0.3, s.shape), s.dtype), shapes)
    stats = {k: {"min": jnp.array([0.5, 0.5]), "max": jnp.array([7.5, 10.5])} for k in KEYS}
    return itps_jax.DiffusionPolicy(params=params, stats=stats, config=cfg)


@pytest.fixture(scope="module")
def scene():
    return load_view("maze2d", policy=tiny_policy())


@pytest.fixture(scope="module")
def trials_dir(tmp_path_factory):
    return tmp_path_factory.mktemp("trials")


@pytest.fixture(scope="module")
def client(scene, trials_dir):
    with TestClient(create_app(scene, [trials_dir], log=lambda msg: None, host="testserver", port=80)) as c:
        yield c


def steer_body(**kw):
    body = {"start": START, "kind": "sketch", "points": SKETCH, "method": "ss", "batch_size": 8, "seed": 0}
    body.update(kw)
    return body


def test_scene_describes_the_maze(client):
    r = client.get("/api/scene").json()
    assert r["name"] == "maze2d" and r["size"] == [12, 9]
    assert len(r["rects"]) == int(MAZE2D_LARGE.sum())
    assert r["methods"] == list(itps_jax.METHODS)
    page = client.get("/")
    assert page.status_code == 200 and "<canvas" in page.text
    assert client.get("/static/app.js").status_code == 200


# Each bad input, its HTTP status and a phrase the message must contain.
BAD = [
    ("one-point sketch", steer_body(points=[[3.0, 1.0]]), 400, "at least 2 points"),
    ("sketch outside", steer_body(points=[[3.0, 1.0], [3.0, 14.0]]), 400, "outside the maze"),
    ("start in a wall", steer_body(start=[0.0, 0.0]), 400, "inside a wall"),
    ("start off the maze", steer_body(start=[-3.0, 1.0]), 400, "outside the maze"),
    ("10,000 points", steer_body(points=[[3.0, 1.0 + i * 1e-4] for i in range(10_000)]), 400, "limit is 2000"),
    ("start wrong type", steer_body(start="3,1"), 400, "start must be a list of 2 numbers"),
    ("point wrong type", steer_body(points=[[3.0, "x"], [3.0, 2.0]]), 400, "points[0][1] must be a number"),
    ("null coordinate", steer_body(points=[[3.0, None], [3.0, 2.0]]), 400, "points[0][1] must be a number, got null"),
    ("boolean batch", steer_body(batch_size=True), 400, "batch_size must be an integer"),
    ("string batch", steer_body(batch_size="8"), 400, "batch_size must be an integer"),
    ("huge batch", steer_body(batch_size=100_000), 400, "out of range"),
    ("unknown method", steer_body(method="magic"), 400, "unknown method"),
    ("method not a string", steer_body(method=3), 400, "method must be a string"),
    ("unknown kind", steer_body(kind="scribble"), 400, "kind must be one of"),
    ("point with two points", steer_body(kind="point"), 400, "exactly one"),
    ("none with ss", steer_body(kind="none", points=[]), 400, "only 'rs' samples without an interaction"),
    ("BI with a correction", steer_body(kind="correction", method="bi"), 400, "BI starts from"),
    ("body not an object", [1, 2], 400, "must be a JSON object"),
]


@pytest.mark.parametrize("name,body,status,phrase", BAD, ids=[b[0] for b in BAD])
def test_bad_input_gets_a_clear_json_error(client, name, body, status, phrase):
    r = client.post("/api/steer", json=body)
    assert r.status_code == status, r.text
    assert phrase in r.json()["error"]


@pytest.mark.parametrize("raw,phrase", [
    ('{"start": [NaN, 1.0], "kind": "none", "method": "rs"}', "start[0] is nan; give a finite number"),
    ('{"start": [3.0, 1.0], "kind": "sketch", "points": [[3.0, Infinity], [3.0, 2.0]]}', "points[0][1] is inf"),
    ('{"start": [3.0, 1.0], ', "not JSON"),
])
def test_non_finite_and_broken_json(client, raw, phrase):
    r = client.post("/api/steer", content=raw, headers={"content-type": "application/json"})
    assert r.status_code == 400 and phrase in r.json()["error"]


def test_steer_reports_costs_collisions_and_reuses_the_program(client):
    r = client.post("/api/steer", json=steer_body())
    assert r.status_code == 200, r.text
    out = r.json()
    ss = out["methods"]["ss"]
    a = np.asarray(ss["actions"])
    assert a.shape == (8, 15, 2) and np.isfinite(a).all()
    # The reported cost is the benchmark's L2 to the resampled sketch, recomputed here.
    want = metrics.per_sample_l2(a, metrics.resample_sketch(np.asarray(SKETCH), 15))
    np.testing.assert_allclose(ss["cost"], want, atol=1e-3)
    assert ss["mean_cost"] == pytest.approx(np.mean(ss["cost"]), abs=1e-3)
    hit = metrics.collides(a)
    assert ss["collided"] == hit.tolist() and ss["collision_rate"] == pytest.approx(hit.mean())
    assert ss["best"] == int(np.lexsort((np.asarray(ss["cost"]), hit))[0])
    assert ss["guide_ratio"] == 60.0 and ss["mcmc_steps"] == 4
    assert set(out["unconditional"]) == {"mean_cost", "min_cost", "collision_rate"}
    # A new sketch and a new β reuse the compiled program (β is traced).
    r2 = client.post("/api/steer", json=steer_body(points=SKETCH[:9], guide_ratio=10.0, seed=1)).json()
    assert r2["methods"]["ss"]["compile_s"] is None and r2["methods"]["ss"]["guide_ratio"] == 10.0
    compiled = client.get("/api/status").json()["compiled"]
    assert compiled.count({"method": "ss", "batch_size": 8, "mcmc_steps": 4}) == 1


def test_unconditional_then_point_and_correction(client):
    u = client.post("/api/steer", json=steer_body(kind="none", points=[], method="rs")).json()
    assert "unconditional" not in u and np.asarray(u["methods"]["rs"]["actions"]).shape == (8, 15, 2)
    p = client.post("/api/steer", json=steer_body(kind="point", points=[[3.0, 4.0]], method="gd")).json()
    a = np.asarray(p["methods"]["gd"]["actions"])
    np.testing.assert_allclose(p["methods"]["gd"]["cost"], np.linalg.norm(a - [3.0, 4.0], axis=-1).mean(-1), atol=1e-3)
    c = client.post("/api/steer", json=steer_body(kind="correction", method="op")).json()
    corr = np.asarray(c["methods"]["op"]["correction"])
    # OP re-plans from the correction's last state: the executed actions start with the correction.
    np.testing.assert_allclose(np.asarray(c["methods"]["op"]["actions"])[:, :len(corr)],
                               np.broadcast_to(corr, (8,) + corr.shape), atol=1e-3)


def test_all_methods_side_by_side(client):
    out = client.post("/api/steer", json=steer_body(method="all")).json()
    assert list(out["methods"]) == list(itps_jax.METHODS)
    for m, r in out["methods"].items():
        assert np.asarray(r["actions"]).shape == (8, 15, 2) and len(r["cost"]) == 8, m
    # BI cannot take a correction, so "all" leaves it out rather than failing.
    corr = client.post("/api/steer", json=steer_body(method="all", kind="correction")).json()
    assert list(corr["methods"]) == [m for m in itps_jax.METHODS if m != "bi"]


def test_latest_wins_replaces_the_waiting_job():
    w = LatestWins()
    gate, entered = threading.Event(), threading.Event()
    first = w.submit("steer", lambda: (entered.set(), gate.wait(), "first")[-1])
    assert entered.wait(60)
    futures = [w.submit("steer", lambda i=i: i) for i in range(50)]
    other = w.submit("play", lambda: "play")
    assert w.waiting() == {"steer": futures[-1].generation, "play": other.generation}
    gate.set()
    assert first.result(60) == "first" and futures[-1].result(60) == 49 and other.result(60) == "play"
    for f in futures[:-1]:
        with pytest.raises(Superseded) as e:
            f.result(0)
        assert e.value.by == e.value.generation + 1
    w.close()


def test_a_burst_of_50_requests_is_coalesced_and_the_server_stays_responsive(scene, trials_dir):
    app = create_app(scene, [trials_dir], log=lambda msg: None, host="app", port=80)
    worker = app.state.worker
    gate, entered = threading.Event(), threading.Event()
    worker.submit("gate", lambda: (entered.set(), gate.wait()))
    assert entered.wait(60)

    async def burst():
        transport = httpx.ASGITransport(app=app)
        async with httpx.AsyncClient(transport=transport, base_url="http://app") as ac:
            first = worker.generation
            bodies = [steer_body(start=[3.0, 1.0 + 0.01 * i], method="rs", batch_size=4, seed=i) for i in range(50)]
            tasks = [asyncio.create_task(ac.post("/api/steer", json=b)) for b in bodies]
            while worker.generation < first + 50:  # every request has reached the worker
                await asyncio.sleep(0)
            # The worker is blocked, yet the event loop answers.
            status = (await ac.get("/api/status")).json()
            assert status["waiting"] == {"steer": first + 50}
            assert (await ac.get("/api/scene")).status_code == 200
            gate.set()
            return first, await asyncio.gather(*tasks)

    first, answers = asyncio.run(burst())
    ok = [r for r in answers if r.status_code == 200]
    superseded = [r for r in answers if r.status_code == 409]
    assert len(ok) == 1 and len(superseded) == 49
    assert ok[0].json()["generation"] == first + 50
    winner = ok[0].json()["start"]
    assert winner in [[3.0, 1.0 + 0.01 * i] for i in range(50)]
    for r in superseded:
        body = r.json()
        assert body["superseded"] is True and "superseded" in body["error"] and body["by"] > body["generation"]
    worker.close()


def test_trial_paths_outside_the_folders_are_refused(client, trials_dir, tmp_path):
    outside = tmp_path / "elsewhere.jsonl"
    maze_trials.save_trials(outside, maze_trials.synthesize_trials(1, seed=0))
    (trials_dir / "link.jsonl").symlink_to(outside)
    for path in (str(outside), "../elsewhere.jsonl", f"../{tmp_path.name}/elsewhere.jsonl", "link.jsonl"):
        r = client.post("/api/trials/load", json={"path": path})
        assert r.status_code == 403 and "refused" in r.json()["error"], path
    assert client.post("/api/trials/load", json={"path": "missing.jsonl"}).status_code == 404
    assert "not a .jsonl" in client.post("/api/trials/load", json={"path": "/etc/passwd"}).json()["error"]
    r = client.post("/api/trials/save", json={"name": "../escape", "trials": [{"start": START, "sketch": SKETCH}]})
    assert r.status_code == 400 and "plain file name" in r.json()["error"]
    assert not (trials_dir.parent / "escape.jsonl").exists()


def test_record_and_replay_round_trip_through_the_benchmark_format(client, trials_dir):
    recorded = [{"start": START, "sketch": SKETCH}, {"start": [1.2, 1.1], "sketch": [[1.2, 1.1], [1.0, 2.0], [1.0, 3.9]]}]
    r = client.post("/api/trials/save", json={"name": "recorded", "trials": recorded})
    assert r.status_code == 200 and r.json()["count"] == 2
    path = trials_dir / "recorded.jsonl"
    assert r.json()["path"] == str(path.resolve())
    assert json.loads(path.read_text().splitlines()[0])["agent_pos"]  # the published GUI-pixel format
    # The benchmark's reader sees what was drawn.
    back = maze_trials.load_trials(path)
    for t, want in zip(back, recorded):
        np.testing.assert_allclose(t.start, want["start"], atol=1e-5)
        np.testing.assert_allclose(t.sketch, want["sketch"], atol=1e-5)
    assert "recorded.jsonl" in client.get("/api/trials").json()["files"]
    loaded = client.post("/api/trials/load", json={"path": "recorded.jsonl"}).json()["trials"]
    np.testing.assert_allclose(loaded[1]["sketch"], recorded[1]["sketch"], atol=1e-5)
    # Replaying a loaded trial is a steer call with its start and sketch.
    rep = client.post("/api/steer", json=steer_body(start=loaded[0]["start"], points=loaded[0]["sketch"]))
    assert rep.status_code == 200
    again = client.post("/api/trials/save", json={"name": "recorded.jsonl", "trials": recorded})
    assert again.status_code == 409 and "exists" in again.json()["error"]
    bad = client.post("/api/trials/save", json={"name": "x", "trials": [{"start": [0.0, 0.0], "sketch": SKETCH}]})
    assert bad.status_code == 400 and "inside a wall" in bad.json()["error"]


def test_play_rolls_the_plan_out_in_the_physics(client):
    free = [[3.0, 1.0 + 0.25 * i] for i in range(15)]
    r = client.post("/api/play", json={"start": START, "plan": free})
    assert r.status_code == 200, r.text
    path = np.asarray(r.json()["path"])
    assert path.shape == (15, 2) and not r.json()["collided"]
    assert np.linalg.norm(path[-1] - free[-1]) < 0.3
    # A plan straight through the wall south of row 3: the agent is stopped at the wall face.
    through = [[3.0 + 0.2 * i, 2.0] for i in range(15)]
    blocked = client.post("/api/play", json={"start": [3.0, 2.0], "plan": through}).json()
    path = np.asarray(blocked["path"])
    assert path[:, 0].max() < 3.5
    # ... and Play says how far it fell behind the plan.
    assert blocked["tracking"]["max"] > 1.0 > r.json()["tracking"]["max"]
    bad = client.post("/api/play", content='{"start": [3.0, 1.0], "plan": [[3.0, NaN]]}',
                      headers={"content-type": "application/json"})
    assert bad.status_code == 400 and "plan[0][1] is nan" in bad.json()["error"]


def test_a_live_step_steers_executes_and_chains(client):
    # (15 steps, the horizon, as Play's plans: the rollout compiled for them serves)
    body = steer_body(kind="none", points=[], method="rs", steps=15)
    r = client.post("/api/live", json=body)
    assert r.status_code == 200, r.text
    out = r.json()
    path = np.asarray(out["played"]["path"])
    assert path.shape == (15, 2) and np.asarray(out["plan"]).shape == (15, 2)
    # The plan executed is the best-ranked of the batch shown, its first 15 actions.
    best = out["methods"]["rs"]["best"]
    np.testing.assert_allclose(out["plan"], np.asarray(out["methods"]["rs"]["actions"])[best, :15], atol=1e-4)
    assert out["next_start"] == out["played"]["path"][-1]
    # The next step plans from where the agent now is, steered by a sketch from there.
    nxt = client.post("/api/live", json=steer_body(start=out["next_start"], method="gd"))
    assert nxt.status_code == 200, nxt.text
    assert nxt.json()["start"] == pytest.approx(out["next_start"], abs=1e-4)
    assert len(nxt.json()["played"]["path"]) == 15
    # Refusals: every method at once, a step count beyond the horizon, a state the maze has not.
    for bad, field in ((steer_body(method="all"), "method"), (steer_body(steps=99), "steps"),
                       (steer_body(state={"cubes": []}), "state")):
        r = client.post("/api/live", json=bad)
        assert r.status_code == 400 and r.json()["field"] == field, r.text


def test_recorded_trials_keep_how_they_were_steered_and_a_replay_reproduces_it(client, trials_dir):
    setting = {"method": "gd", "guide_ratio": 15.0, "mcmc_steps": 2, "batch_size": 8, "seed": 3}
    first = client.post("/api/steer", json=steer_body(**{k: v for k, v in setting.items() if k != "method"},
                                                      method="gd")).json()["methods"]["gd"]
    result = {k: first[k] for k in ("mean_cost", "min_cost", "collision_rate")}
    trials = [{"start": START, "sketch": SKETCH, "steer": {**setting, "result": result}}, {"start": START, "sketch": SKETCH}]
    r = client.post("/api/trials/save", json={"name": "steered", "trials": trials})
    assert r.status_code == 200 and r.json()["steer_records"] == 1, r.text
    # The trial file stays in the published format; the records sit beside it.
    assert "steer" not in (trials_dir / "steered.jsonl").read_text()
    loaded = client.post("/api/trials/load", json={"path": "steered.jsonl"}).json()["trials"]
    assert loaded[0]["steer"] == {**setting, "result": pytest.approx(result)} and "steer" not in loaded[1]
    # Steered again with the record's settings, the trial gives what it gave.
    rec = loaded[0]["steer"]
    again = client.post("/api/steer", json=steer_body(start=loaded[0]["start"], points=loaded[0]["sketch"],
                                                      **{k: rec[k] for k in setting})).json()["methods"]["gd"]
    assert again["mean_cost"] == pytest.approx(result["mean_cost"], abs=1e-6)
    # Records that are not settings, and a record file that does not match its trials, are refused.
    for bad in ({"method": "zz"}, {"method": "gd", "seed": -1}, {"method": "gd", "beta": 3}):
        r = client.post("/api/trials/save", json={"name": "bad", "trials": [{"start": START, "sketch": SKETCH, "steer": bad}]})
        assert r.status_code == 400 and r.json()["field"].startswith("trials[0].steer"), r.text
    (trials_dir / "steered.jsonl.steer.json").write_text('{"trials": [null]}')
    r = client.post("/api/trials/load", json={"path": "steered.jsonl"})
    assert r.status_code == 400 and "2 trials" in r.json()["error"], r.text


def test_the_setting_being_compiled_is_reported_while_it_compiles(scene):
    from itps_jax.app import Steerer

    seen = []
    steerer = Steerer(scene, log=lambda msg: seen.append((msg, steerer.compiling)))
    assert steerer.compiling is None
    steerer.warm("rs", batch_size=3)
    during = [c for msg, c in seen if msg.startswith("compiling")]
    assert during == [{"method": "rs", "batch_size": 3, "mcmc_steps": 1, "since": pytest.approx(during[0]["since"])}]
    assert steerer.compiling is None and any(msg.startswith("compiled rs") for msg, _ in seen)
