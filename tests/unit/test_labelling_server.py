"""`flora label serve`'s app over a real socket: token on every request, same-Origin POSTs, loopback by default."""

from __future__ import annotations

import json
import urllib.error
import urllib.request

import pytest

pytest.importorskip("fastapi")
pytest.importorskip("uvicorn")

from flora.preferences.label_queue import LabelQueue  # noqa: E402
from labelling.serve import DEFAULT_HOST, LabelServer  # noqa: E402

SEG = {"bank_path": "", "bank_hash": "", "env": "walker-walk", "style": "walker/height", "length": 4,
       "first": {"episode": 1, "start": 0}, "second": {"episode": 2, "start": 3}}


@pytest.fixture
def served(tmp_path):
    queue = LabelQueue(str(tmp_path / "q.sqlite"))
    queue.open_study("s", 3, "walker-walk", "walker/height")
    ids = queue.enqueue("s", 0, [SEG, SEG])
    server = LabelServer(queue, port=0).start()
    yield server, queue, ids
    server.stop()


def call(server, path, *, method="GET", body=None, token=True, origin="self", cookie=None):
    url = f"http://{server.host}:{server.port}{path}"
    if token:
        url += ("&" if "?" in path else "?") + f"token={server.token}"
    headers = {"Content-Type": "application/json"}
    if origin == "self":
        headers["Origin"] = f"http://{server.host}:{server.port}"
    elif origin:
        headers["Origin"] = origin
    if cookie:
        headers["Cookie"] = cookie
    req = urllib.request.Request(url, method=method, headers=headers,
                                 data=None if body is None else json.dumps(body).encode())
    try:
        with urllib.request.urlopen(req, timeout=10) as r:
            return r.status, r.read(), dict(r.headers)
    except urllib.error.HTTPError as e:
        return e.code, e.read(), dict(e.headers)


def test_the_server_binds_loopback_by_default(tmp_path):
    assert DEFAULT_HOST == "127.0.0.1"
    server = LabelServer(LabelQueue(str(tmp_path / "q.sqlite")), port=0)
    try:
        assert server.host == "127.0.0.1" and server.url.startswith("http://127.0.0.1:")
    finally:
        server.sock.close()
    from flora_cli.main import build_parser

    args = build_parser().parse_args(["label", "serve"])
    assert args.host == "127.0.0.1"


def test_every_request_needs_the_token(served):
    server, queue, ids = served
    for path in ("/", "/app.js", "/app.css", "/api/state", f"/clip/{ids[0]}/first.mp4"):
        assert call(server, path, token=False)[0] == 403, path
    status, body, headers = call(server, "/")
    assert status == 200 and b"Which segment" in body
    assert "flora_label_token" in headers.get("set-cookie", "") and "HttpOnly" in headers["set-cookie"]
    assert "frame-ancestors 'none'" in headers["content-security-policy"]
    # the cookie alone is as good as the token in the URL
    assert call(server, "/api/state", token=False, cookie=f"flora_label_token={server.token}")[0] == 200
    assert call(server, "/api/state", token=False, cookie="flora_label_token=guess")[0] == 403


def test_a_post_without_the_token_is_refused_and_writes_nothing(served):
    server, queue, ids = served
    answer = {"pair_id": ids[0], "label": "left", "annotator": "ann"}
    status, body, _ = call(server, "/api/answer", method="POST", body=answer, token=False)
    assert status == 403 and b"token" in body
    assert queue.answers(ids) == {}


@pytest.mark.parametrize("origin", ["http://evil.example", "null", "http://127.0.0.1:1", None])
def test_a_post_from_another_origin_is_refused(served, origin):
    server, queue, ids = served
    answer = {"pair_id": ids[0], "label": "left", "annotator": "ann"}
    status, body, _ = call(server, "/api/answer", method="POST", body=answer, origin=origin)
    assert status == 403 and b"Origin" in body
    assert queue.answers(ids) == {}


def test_answers_are_the_only_write_and_each_pair_is_answered_once(served):
    server, queue, ids = served
    state = json.loads(call(server, "/api/state")[1])
    assert state["pair"]["pair_id"] == ids[0] and state["waiting"] == 2 and state["remaining"] == 1
    assert state["pair"]["clips"] is False  # no bank: the page says there is no clip
    assert "torso" in state["description"]  # from the style registry's docstring
    ok = call(server, "/api/answer", method="POST", body={"pair_id": ids[0], "label": "right", "annotator": "ann"})
    assert ok[0] == 200
    again = call(server, "/api/answer", method="POST", body={"pair_id": ids[0], "label": "left", "annotator": "x"})
    assert again[0] == 409
    a = queue.answers(ids)[ids[0]]
    assert (a.label, a.annotator, a.timed_out) == ("right", "ann", False) and a.latency_s is not None
    bad = [{"pair_id": ids[1], "label": "up", "annotator": "ann"}, {"pair_id": "nope", "label": "left",
                                                                     "annotator": "ann"},
           {"pair_id": ids[1], "label": "left", "annotator": ""}]
    assert [call(server, "/api/answer", method="POST", body=b)[0] for b in bad] == [400, 404, 400]
    assert call(server, "/api/state", method="PUT")[0] in (403, 405)
    assert call(server, "/api/state", method="POST", body={})[0] in (404, 405)  # no other write route
    assert set(queue.answers(ids)) == {ids[0]}


def test_a_page_opened_before_its_trial_waits_for_the_study(tmp_path):
    queue = LabelQueue(str(tmp_path / "q.sqlite"))
    server = LabelServer(queue, port=0, study="later").start()
    try:
        status, body, _ = call(server, "/api/state")
        assert status == 200 and json.loads(body) == {"study": "later", "pair": None}
    finally:
        server.stop()
