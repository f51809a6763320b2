"""The steering app against hostile or careless input: the event loop never waits on a view,
bodies are refused before they are read past the limit, cross-site and DNS-rebinding requests
are refused, and malformed input is a 400, not a 500 or a traceback (tiny random DP)."""

import asyncio
import json
import socket
import threading

import pytest

pytest.importorskip("fastapi", reason="the app extra (fastapi) is not installed")
httpx = pytest.importorskip("httpx", reason="httpx (FastAPI's TestClient) is not installed")
from fastapi.testclient import TestClient  # noqa: E402

from envs.maze2d import trials as maze_trials  # noqa: E402
from itps_jax.app import create_app, load_view  # noqa: E402
from itps_jax.app.server import MAX_BODY_BYTES  # noqa: E402
from test_app_server import SKETCH, START, tiny_policy  # noqa: E402

#: How long a test waits for what should come at once; only a failing test waits this long.
PATIENCE = 5.0


@pytest.fixture(scope="module")
def scene():
    return load_view("maze2d", policy=tiny_policy())


@pytest.fixture
def trials_dir(tmp_path):
    d = tmp_path / "trials"
    d.mkdir()
    return d


def make_app(scene, trials_dir, host="testserver", port=80):
    return create_app(scene, [trials_dir], log=lambda msg: None, host=host, port=port)


@pytest.fixture
def client(scene, trials_dir):
    with TestClient(make_app(scene, trials_dir)) as c:
        yield c


def save_body(**kw):
    return {"name": "mine", "trials": [{"start": START, "sketch": SKETCH}], **kw}


def asgi_post(app, path, headers, receive):
    """One POST straight through the ASGI interface; ``(status, JSON body)``, or a timeout
    after :data:`PATIENCE` s."""
    sent = []

    async def send(message):
        sent.append(message)

    scope = {"type": "http", "asgi": {"version": "3.0"}, "http_version": "1.1", "method": "POST",
             "scheme": "http", "path": path, "raw_path": path.encode(), "query_string": b"", "root_path": "",
             "headers": [(k.encode(), v.encode()) for k, v in headers.items()],
             "client": ("127.0.0.1", 50000), "server": ("testserver", 80)}
    asyncio.run(asyncio.wait_for(app(scope, receive, send), PATIENCE))
    start = next(m for m in sent if m["type"] == "http.response.start")
    body = b"".join(m.get("body", b"") for m in sent if m["type"] == "http.response.body")
    return start["status"], json.loads(body)


# ------------------------------------------------------------------------------ 10: the event loop


def _slow_requests(trials_dir):
    """Requests whose view call is made slow, each ``(endpoint, body, view method, status)``: a
    save, a load, and a steer and a play refused after that call (so no test compiles a program)."""
    maze_trials.save_trials(trials_dir / "old.jsonl", maze_trials.synthesize_trials(1, seed=0))
    return {
        "save": ("/api/trials/save", save_body(), "check_start", 200),
        "steer": ("/api/steer", {"start": START, "kind": "sketch", "points": SKETCH, "method": "magic"},
                  "check_start", 400),
        "play": ("/api/play", {"start": START, "plan": [[3.0, 99.0]]}, "check_start", 400),
        "load": ("/api/trials/load", {"path": "old.jsonl"}, "load_trials", 200),
    }


@pytest.mark.parametrize("which", ["save", "steer", "play", "load"])
def test_status_answers_while_a_view_call_is_in_progress(scene, trials_dir, monkeypatch, which):
    path, body, method, want = _slow_requests(trials_dir)[which]
    entered, gate, released = threading.Event(), threading.Event(), []
    real = getattr(scene, method)

    def slow(*args, **kwargs):
        entered.set()
        released.append(gate.wait(PATIENCE))  # on the event loop, the test cannot set the gate
        return real(*args, **kwargs)

    monkeypatch.setattr(scene, method, slow)
    app = make_app(scene, trials_dir, host="app")

    async def scenario():
        async with httpx.AsyncClient(transport=httpx.ASGITransport(app=app), base_url="http://app") as ac:
            request = asyncio.create_task(ac.post(path, json=body))
            assert await asyncio.to_thread(entered.wait, PATIENCE)
            status = await asyncio.wait_for(ac.get("/api/status"), PATIENCE)
            answered_first = not request.done()
            gate.set()
            return status, answered_first, await request

    status, answered_first, answer = asyncio.run(scenario())
    assert status.status_code == 200
    assert released == [True] and answered_first, f"/api/status waited for the {which} request's {method}"
    assert answer.status_code == want, answer.text
    app.state.worker.close()


# ------------------------------------------------------------------------------ 11: body limits


def test_a_body_declared_over_the_limit_is_refused_before_it_is_read(scene, trials_dir):
    app = make_app(scene, trials_dir)
    read = []

    async def receive():  # a client that declared 1 GB and sends nothing
        read.append(1)
        await asyncio.Event().wait()

    status, body = asgi_post(app, "/api/trials/save", {"host": "testserver", "content-type": "application/json",
                                                      "content-length": str(1 << 30)}, receive)
    assert status == 413 and "limit" in body["error"] and not read


def test_a_chunked_body_is_refused_as_soon_as_it_passes_the_limit(scene, trials_dir):
    app = make_app(scene, trials_dir)
    chunk, total, sent = 1 << 16, 16 * MAX_BODY_BYTES, [0]

    async def receive():  # chunked: no Content-Length
        sent[0] += chunk
        return {"type": "http.request", "body": b" " * chunk, "more_body": sent[0] < total}

    status, body = asgi_post(app, "/api/trials/save", {"host": "testserver", "content-type": "application/json"},
                             receive)
    assert status == 413 and "limit" in body["error"]
    assert sent[0] <= MAX_BODY_BYTES + chunk, f"read {sent[0]} bytes of a body over {MAX_BODY_BYTES}"


# ------------------------------------------------------------------------------ 12: cross-site


def test_a_post_without_a_json_content_type_is_refused(client, trials_dir):
    assert client.post("/api/trials/save", json=save_body()).status_code == 200
    before = (trials_dir / "mine.jsonl").read_bytes()
    forged = json.dumps(save_body(trials=[{"start": [1.2, 1.1], "sketch": [[1.2, 1.1], [1.0, 2.0]]}], overwrite=True))
    for headers in ({"content-type": "text/plain"}, {"content-type": "application/x-www-form-urlencoded"}, {}):
        r = client.post("/api/trials/save", content=forged, headers=headers)
        assert r.status_code == 415 and "application/json" in r.json()["error"], (headers, r.text)
    assert (trials_dir / "mine.jsonl").read_bytes() == before
    ok = client.post("/api/trials/save", content=forged, headers={"content-type": "application/json; charset=utf-8"})
    assert ok.status_code == 200


def test_a_request_from_another_origin_is_refused(scene, trials_dir):
    with TestClient(make_app(scene, trials_dir, host="127.0.0.1", port=8000), base_url="http://127.0.0.1:8000") as c:
        assert c.post("/api/trials/save", json=save_body()).status_code == 200
        before = (trials_dir / "mine.jsonl").read_bytes()
        for origin in ("http://localhost:3000", "http://127.0.0.1:8001", "https://127.0.0.1:8000", "null",
                       "http://evil.example:8000", "http://127.0.0.1:8000.evil.example", "http://127.0.0.1:8000/x"):
            r = c.post("/api/trials/save", json=save_body(overwrite=True), headers={"origin": origin})
            assert r.status_code == 403 and "origin" in r.json()["error"], (origin, r.text)
            assert c.get("/api/trials", headers={"origin": origin}).status_code == 403, origin
        assert (trials_dir / "mine.jsonl").read_bytes() == before
        for origin in ("http://127.0.0.1:8000", "http://localhost:8000", "http://[::1]:8000"):
            r = c.post("/api/trials/save", json=save_body(overwrite=True), headers={"origin": origin})
            assert r.status_code == 200, (origin, r.text)


def test_a_host_header_naming_another_address_is_refused(scene, trials_dir):
    # DNS rebinding: a page of evil.example, its name now resolving to 127.0.0.1, is "same-origin".
    with TestClient(make_app(scene, trials_dir, host="127.0.0.1", port=8000), base_url="http://127.0.0.1:8000") as c:
        for host in ("evil.example:8000", "evil.example", "localhost:8001", "127.0.0.1", "127.0.0.1:8000@evil",
                     "localhost.:8000"):
            r = c.get("/api/trials", headers={"host": host})
            assert r.status_code == 421 and "Host" in r.json()["error"], (host, r.text)
        assert c.get("/").status_code == 200
        for host in ("127.0.0.1:8000", "localhost:8000", "LocalHost:8000", "[::1]:8000"):
            assert c.get("/api/trials", headers={"host": host}).status_code == 200, host
    # The default answers only loopback port 8000, not TestClient's "testserver".
    with TestClient(create_app(scene, [trials_dir], log=lambda msg: None)) as c:
        assert c.get("/api/status").status_code == 421
    # Listening on every interface: any address literal, never a name that DNS could rebind.
    with TestClient(make_app(scene, trials_dir, host="0.0.0.0", port=8000), base_url="http://192.168.1.20:8000") as c:
        assert c.get("/api/status").status_code == 200
        assert c.get("/api/status", headers={"host": "evil.example:8000"}).status_code == 421


def test_the_api_docs_are_off(client):
    for path in ("/docs", "/redoc", "/openapi.json", "/docs/oauth2-redirect"):
        assert client.get(path).status_code == 404, path


# ------------------------------------------------------------------------------ 13: 400, not 500


@pytest.mark.parametrize("path", ["/api/steer", "/api/trials/save", "/api/trials/load", "/api/play"])
def test_deeply_nested_json_is_a_400(client, path):
    deep = "[" * 900 + "]" * 900  # within the parser's recursion limit, but absurd
    for raw in ("[" * 100_000 + "]" * 100_000, deep,
                json.dumps({"kind": json.loads(deep), "start": START, "path": "x.jsonl", "name": "x"})):
        r = client.post(path, content=raw, headers={"content-type": "application/json"})
        assert r.status_code == 400 and "nest" in r.json()["error"], (raw[:20], r.text)


@pytest.mark.parametrize("path", ["a\x00.jsonl", "x" * 5000 + ".jsonl"], ids=["NUL", "too long"])
def test_a_bad_trial_path_is_a_400(client, path):
    r = client.post("/api/trials/load", json={"path": path})
    assert r.status_code == 400 and r.json()["field"] == "path", r.text


@pytest.mark.parametrize("value", ["NaN", "Infinity", "-Infinity", "1e999", "1" + "0" * 400, "[" * 100_000],
                         ids=["NaN", "Infinity", "-Infinity", "1e999", "1e400 as an int", "deep"])
def test_a_trial_file_holding_a_non_number_is_a_400_naming_its_line(client, trials_dir, value):
    good = json.dumps({"trial_idx": 0, "agent_pos": [125.0, 75.0], "guide": [[125.0, 75.0], [175.0, 75.0]]})
    (trials_dir / "bad.jsonl").write_text(f'{good}\n\n{{"trial_idx": 1, "agent_pos": [{value}, 75.0], '
                                          f'"guide": [[125.0, 75.0], [175.0, 75.0]]}}\n')
    r = client.post("/api/trials/load", json={"path": "bad.jsonl"})
    assert r.status_code == 400, r.text
    assert "bad.jsonl" in r.json()["error"] and "line 3" in r.json()["error"], r.text


def test_a_taken_port_is_a_one_line_error(monkeypatch, capsys, tmp_path):
    from itps_jax.app import __main__ as cli
    from itps_jax.app import view

    def load_view(*args, **kwargs):
        raise AssertionError("the app loaded the scene and its policy before taking its port")

    monkeypatch.setattr(view, "load_view", load_view)
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen(1)
        port = taken.getsockname()[1]
        rc = cli.main(["--port", str(port), "--trials-dir", str(tmp_path)])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1, err
    assert f"127.0.0.1:{port}" in err and "in use" in err and "Traceback" not in err
