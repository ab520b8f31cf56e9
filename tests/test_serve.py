"""The lab service (issue 40) over HTTP: a real uvicorn on 127.0.0.1 in the test, a real queue
and catalogue, httpx as the client. Every endpoint against no token, a wrong, an expired and a
revoked one, and each scope; a rig-restricted token on another rig; CSRF; escaping; paths out of
the roots; body limits; the secret absent from the database; the event stream's delay."""

from __future__ import annotations

import io
import json
import os
import time
from contextlib import redirect_stderr, redirect_stdout
from pathlib import Path

import httpx
import pytest
import yaml

from lmee.lab.queue import Queue
from lmee.lab.server import ServeSettings, create_app
from lmee.lab.tokens import SCOPES
from runs import synthetic_poses, write_synthetic_run
from serving import ServerThread, tokens_of_every_kind

REPO = Path(__file__).resolve().parents[1]
XSS = "<script>alert(1)</script>"


def _campaign(rig: str = "sim", name: str = "web") -> dict:
    return {"campaign": name, "rig": rig, "grasp_angles_deg": [2.4], "repetitions": 1, "analysis": False}


@pytest.fixture(scope="module")
def lab(tmp_path_factory):
    d = tmp_path_factory.mktemp("serve")
    qpath = d / "q.sqlite"
    tokens = tokens_of_every_kind(qpath, REPO)
    results = d / "results"
    (results / "camp").mkdir(parents=True)
    (results / "camp" / "report.html").write_text("<!doctype html><title>report</title>")
    (d / "secret.txt").write_text("outside the roots")
    os.symlink(d / "secret.txt", results / "camp" / "link.txt")
    runs = results / "camp" / "runs"
    runs.mkdir()
    for i in range(2):
        write_synthetic_run(runs / f"g2.4deg_r{i + 1}.mcap", synthetic_poses(6),
                            metadata={"run": {"run_id": f"run-{i}", "start_ns": 1_700_000_000_000_000_000 + i}})
    from lmee.catalog import Catalog, run_files

    catalog = f"sqlite:///{d / 'catalog.sqlite'}"
    Catalog(catalog).index(run_files([str(runs)]))
    with Queue(qpath, repo=REPO) as q:
        running = q.add(_campaign("sim", "running"), "test")
        running_lab = q.add(_campaign("sim-lab", "running-lab"), "test")
        q.take(["sim"], os.getpid())
        q.take(["sim-lab"], os.getpid())
        ended = q.add(_campaign("sim", "ended"), "test", name=XSS)
        _, attempt = q.take(["sim"], os.getpid())
        q.finish(ended, attempt, "completed", 0, report=str(results / "camp" / "report.html"))
    app = create_app(ServeSettings(queue=str(qpath), catalog=catalog, results=[results], repo=REPO,
                                   failures_per_minute=10_000))
    with ServerThread(app) as srv, Queue(qpath, repo=REPO) as q:
        yield {"q": q, "url": srv.url, "tokens": tokens, "queue": qpath, "results": results, "dir": d,
               "running": running, "running_lab": running_lab, "ended": ended, "catalog": catalog}


def _client(lab, token: str | None = None) -> httpx.Client:
    return httpx.Client(base_url=lab["url"], timeout=10,
                        headers={"Authorization": f"Bearer {token}"} if token else {})


def _pending(lab, rig: str = "sim") -> int:
    return lab["q"].add(_campaign(rig, "pending"), "test")


# every endpoint: (method, path or a function making it, scope needed, request keywords)
def _endpoints(lab):
    yaml_body = {"content": yaml.safe_dump(_campaign()), "headers": {"Content-Type": "application/yaml"}}
    return [("GET", "/api/v1/openapi.json", "read", {}), ("GET", "/api/v1/status", "read", {}),
            ("GET", "/api/v1/queue", "read", {}), ("POST", "/api/v1/queue", "queue", yaml_body),
            ("DELETE", lambda: f"/api/v1/queue/{_pending(lab)}", "queue", {}),
            ("POST", lambda: f"/api/v1/queue/{_pending(lab)}/move?to=1", "queue", {}),
            ("POST", f"/api/v1/queue/{lab['running']}/abort", "operate", {}),
            *[("POST", f"/api/v1/rigs/sim/{a}", "operate", {}) for a in ("pause", "resume", "stop")],
            ("GET", "/api/v1/history", "read", {}), ("GET", "/api/v1/requests", "read", {}),
            ("GET", "/api/v1/runs?q=state=complete", "read", {}),
            ("GET", "/api/v1/runs/run-0", "read", {}), ("GET", "/api/v1/files/camp/report.html", "read", {}),
            ("GET", "/", "read", {}), ("GET", "/history", "read", {}), ("GET", "/runs", "read", {}),
            ("GET", f"/campaigns/{lab['ended']}", "read", {}), ("GET", "/fragments/queue", "read", {})]


def test_every_endpoint_answers_each_token_as_its_scope_says(lab):
    expect_401 = (None, "wrong", "expired", "revoked")
    clients = {who: _client(lab, lab["tokens"].get(who)) for who in (*expect_401, *SCOPES, "sim-only")}
    for method, path, scope, kw in _endpoints(lab):
        for who, c in clients.items():
            url = path() if callable(path) else path
            r = c.request(method, url, **kw)
            if who in expect_401:
                want = 401
            else:
                have = "operate" if who == "sim-only" else who
                want = 403 if SCOPES.index(have) < SCOPES.index(scope) else 200
            got = 200 if r.status_code in (200, 201) else r.status_code
            assert got == want, (method, url, who, r.status_code, r.text[:200])
    # each change made is a request with the token's name as who asked
    reqs = lab["q"].requests(1000)
    assert {(r["action"], r["asked_by"]) for r in reqs} >= {
        (a, f"{who} (token)") for a in ("add", "remove", "move") for who in ("queue", "operate", "admin", "sim-only")} | {
        (a, f"{who} (token)") for a in ("abort", "pause", "resume", "stop") for who in ("operate", "admin", "sim-only")}
    with _client(lab, lab["tokens"]["read"]) as c:                 # the stream too
        with c.stream("GET", "/api/v1/events") as r:
            assert r.status_code == 200 and r.headers["content-type"].startswith("text/event-stream")
    with _client(lab) as c:
        assert c.get("/healthz").status_code == 200
        # a browser without a session goes to the sign-in page; an API client gets 401
        r = c.get("/", headers={"Accept": "text/html"})
        assert r.status_code == 303 and r.headers["location"] == "/login"
        assert c.get("/api/v1/status").status_code == 401


def test_a_rig_restricted_token_changes_only_its_rigs(lab):
    lab_item = _pending(lab, "sim-lab")
    with _client(lab, lab["tokens"]["sim-only"]) as c:
        before = len(c.get("/api/v1/queue").json())
        for method, url in (("DELETE", f"/api/v1/queue/{lab_item}"), ("POST", f"/api/v1/queue/{lab_item}/move?to=1"),
                            ("POST", f"/api/v1/queue/{lab['running_lab']}/abort"),
                            ("POST", "/api/v1/rigs/sim-lab/pause"), ("POST", "/api/v1/rigs/*/stop")):
            r = c.request(method, url)
            assert r.status_code == 403 and "sim" in r.json()["detail"], (url, r.text)
        r = c.post("/api/v1/queue", content=yaml.safe_dump(_campaign("sim-lab")),
                   headers={"Content-Type": "application/yaml"})
        assert r.status_code == 403 and len(c.get("/api/v1/queue").json()) == before      # nothing queued
        assert c.post(f"/api/v1/queue/{lab['running']}/abort").status_code == 200         # its own rig: yes
        # every change is a request with who asked, in the history page too
        reqs = c.get("/api/v1/requests").json()
        assert reqs[0] == {**reqs[0], "asked_by": "sim-only (token)", "action": "abort", "item": lab["running"]}
        assert "sim-only (token)" in c.get("/history").text
    with Queue(lab["queue"], repo=REPO) as q:
        assert q.get(lab_item).status == "pending"
        assert q.flag_asked(f"abort:{lab['running']}")["asked_by"] == "sim-only (token)"
        assert q.flag(f"abort:{lab['running_lab']}") is None


def test_the_browser_session_needs_its_csrf_token_for_every_change(lab):
    with _client(lab) as c:
        r = c.post("/login", content="token=" + lab["tokens"]["operate"],
                   headers={"Content-Type": "application/x-www-form-urlencoded"})
        assert r.status_code == 303
        cookie = r.headers["set-cookie"].lower()
        assert "httponly" in cookie and "samesite=strict" in cookie and "secure" not in cookie   # no TLS here
        page = c.get("/").text
        csrf = page.split('name="csrf-token" content="')[1].split('"')[0]
        assert len(csrf) >= 40
        assert c.post("/api/v1/rigs/sim/pause").status_code == 403
        assert c.post("/api/v1/rigs/sim/pause", headers={"X-CSRF-Token": csrf[:-1] + "x"}).status_code == 403
        assert c.post("/api/v1/rigs/sim/pause", headers={"X-CSRF-Token": csrf}).status_code == 200
        assert c.get("/api/v1/status").status_code == 200                 # reading needs none
        assert c.post("/logout", headers={"X-CSRF-Token": csrf}).status_code == 200
        assert c.get("/api/v1/status").status_code == 401
    with Queue(lab["queue"], repo=REPO) as q:
        assert q.flag_asked("paused:sim")["asked_by"] == "operate (token)"
        q.control("resume", rigs=["sim"])


def test_names_from_campaigns_are_escaped_in_every_page(lab):
    name = XSS
    with _client(lab, lab["tokens"]["queue"]) as c:
        iid = c.post("/api/v1/queue", params={"name": name}, content=yaml.safe_dump(_campaign(name="c")),
                     headers={"Content-Type": "application/yaml"}).json()["id"]
        for path in ("/", "/history", f"/campaigns/{iid}", f"/campaigns/{lab['ended']}", "/fragments/queue",
                     "/fragments/history", "/fragments/rigs"):
            text = c.get(path).text
            assert XSS not in text, path
        assert "&lt;script&gt;alert(1)&lt;/script&gt;" in c.get("/").text
        assert "&lt;script&gt;" in c.get("/history").text
        r = c.get("/")
        assert "script-src 'self'" in r.headers["content-security-policy"] and "unsafe-inline" not in \
            r.headers["content-security-policy"]
        assert r.headers["x-frame-options"] == "DENY" and r.headers["x-content-type-options"] == "nosniff"
        assert "<script>" not in r.text.replace('<script src="/static/dashboard.js" defer></script>', "")
        assert c.delete(f"/api/v1/queue/{iid}").status_code == 200


def test_files_only_under_the_results_roots(lab):
    with _client(lab, lab["tokens"]["read"]) as c:
        assert c.get("/api/v1/files/camp/report.html").text.startswith("<!doctype html>")
        for bad in ("../secret.txt", "camp/../../secret.txt", "%2e%2e/secret.txt", "camp/link.txt",
                    f"{lab['dir']}/secret.txt", "/etc/passwd", "//etc/passwd", "camp", "nothing.html"):
            r = c.get("/api/v1/files/" + bad)
            assert r.status_code == 404 and "outside" not in r.text, bad


def test_bodies_are_limited_and_bad_campaigns_refused_as_the_cli_refuses_them(lab, tmp_path):
    from lmee.cli import main

    with _client(lab, lab["tokens"]["queue"]) as c:
        n = len(c.get("/api/v1/queue").json())
        r = c.post("/api/v1/queue", content=b"a: b\n" * ((2 << 20) // 5), headers={"Content-Type": "application/yaml"})
        assert r.status_code == 413
        r = c.post("/api/v1/queue", content="campaign: [unclosed\n", headers={"Content-Type": "application/yaml"})
        assert r.status_code == 422 and "not valid YAML at line" in r.json()["detail"]
        bad = {**_campaign(), "grasp_angles_dge": [2.4]}
        r = c.post("/api/v1/queue", content=json.dumps(bad), headers={"Content-Type": "application/json"})
        assert r.status_code == 422
        api = r.json()["detail"]
        r = c.post("/api/v1/queue", content="x", headers={"Content-Type": "text/plain"})
        assert r.status_code == 415
        assert len(c.get("/api/v1/queue").json()) == n                    # nothing queued
    f = tmp_path / "bad.yaml"
    f.write_text(yaml.safe_dump(bad))
    err = io.StringIO()
    with redirect_stderr(err), redirect_stdout(io.StringIO()):
        assert main(["queue", "--queue", str(tmp_path / "q.sqlite"), "add", str(f)]) == 2
    cli = err.getvalue().strip().split("error: ", 1)[1]
    assert "\n" not in api and api.replace("campaign sent by queue", str(f)) == cli, (api, cli)


def test_the_database_keeps_only_the_tokens_hashes(lab):
    from lmee.lab.tokens import token_hash

    raw = b"".join(p.read_bytes() for p in lab["dir"].glob("q.sqlite*"))
    for name, token in lab["tokens"].items():
        if name != "wrong":
            assert token.encode() not in raw and token.split("_", 2)[2].encode() not in raw
            assert token_hash(token).encode() in raw
    from lmee.cli import main

    out = io.StringIO()
    with redirect_stdout(out), redirect_stderr(io.StringIO()):
        assert main(["tokens", "--queue", str(lab["queue"]), "list", "--json"]) == 0
    listed = json.loads(out.getvalue())
    assert {t["name"] for t in listed} == set(lab["tokens"]) - {"wrong"}
    assert not any(tok in out.getvalue() for tok in lab["tokens"].values())
    assert next(t for t in listed if t["name"] == "revoked")["revoked"] is not None


def test_ten_bad_tokens_a_minute_from_one_client_get_429(lab):
    app = create_app(ServeSettings(queue=str(lab["queue"]), results=[lab["results"]], repo=REPO))
    with ServerThread(app) as srv, httpx.Client(base_url=srv.url, timeout=10) as c:
        codes = [c.get("/api/v1/status", headers={"Authorization": "Bearer nope"}).status_code for _ in range(10)]
        assert codes == [401] * 10
        good = {"Authorization": f"Bearer {lab['tokens']['read']}"}
        assert c.get("/api/v1/status", headers=good).status_code == 429
        assert c.post("/login", content="token=x", headers={"Content-Type": "application/x-www-form-urlencoded"}
                      ).status_code == 429
        assert c.get("/healthz").status_code == 200


def test_the_event_stream_delivers_a_change_within_a_second(lab):
    with _client(lab, lab["tokens"]["read"]) as c, c.stream("GET", "/api/v1/events", timeout=10) as r:
        lines = r.iter_lines()
        seen = set()
        while not {"status", "queue", "history"} <= seen:             # where things stand first
            line = next(lines)
            if line.startswith("event: "):
                seen.add(line[7:])
        delays = []
        for change in ("pause", "add"):
            t0 = time.monotonic()
            with Queue(lab["queue"], repo=REPO) as q:
                if change == "pause":
                    q.control("pause", rigs=["sim"])
                else:
                    q.add(_campaign(name="evt"), "test", name="evt")
            want = "status" if change == "pause" else "queue"
            for line in lines:
                if line == f"event: {want}":
                    data = json.loads(next(lines)[6:])
                    if (want == "status" and any(x["paused"] for x in data["rigs"] if x["rig"] == "sim")) or \
                            (want == "queue" and any(i["name"] == "evt" for i in data)):
                        break
                assert time.monotonic() - t0 < 5
            delays.append(time.monotonic() - t0)
        assert max(delays) < 1.0, delays
    with Queue(lab["queue"], repo=REPO) as q:
        q.control("resume", rigs=["sim"])


@pytest.mark.slow          # a dozen commands each way: make test (the API's own tests stay in test-fast)
def test_the_cli_prints_through_the_server_what_it_prints_on_the_database(lab, tmp_path):
    from lmee.cli import main

    tok = tmp_path / "token"
    tok.write_text(lab["tokens"]["admin"] + "\n")

    def run(*args):
        out, err = io.StringIO(), io.StringIO()
        with redirect_stdout(out), redirect_stderr(err):
            code = main(list(args))
        return code, out.getvalue(), err.getvalue()

    remote = ("queue", "--server", lab["url"], "--token-file", str(tok))
    local = ("queue", "--queue", str(lab["queue"]))
    for action in (("list",), ("status",), ("history",), ("list", "--json"), ("history", "--json")):
        assert run(*remote, *action)[:2] == run(*local, *action)[:2], action
    f = tmp_path / "c.yaml"
    f.write_text(yaml.safe_dump(_campaign(name="via-server")))
    code, out, _ = run(*remote, "add", str(f), "--name", "via-server", "--retries", "1")
    assert code == 0
    with Queue(lab["queue"], repo=REPO) as q:
        item = q.get(int(out))
    assert (item.name, item.retries, item.asked_by, item.rig) == ("via-server", 1, "admin (token)", "sim")
    assert run(*remote, "move", out.strip(), "--to", "1")[0] == 0
    assert run(*remote, "remove", out.strip())[0] == 0
    code, _, err = run(*remote, "remove", str(lab["running"]))
    assert code == 2 and err.count("\n") == 1 and "409" in err and "running" in err
    tok.write_text("lmee_00000000_" + "y" * 43)
    code, _, err = run(*remote, "list")
    assert code == 2 and "401" in err and err.count("\n") == 1
    code, _, err = run("queue", "--server", lab["url"], "--token-file", str(tok), "run")
    assert code == 2 and "works on the queue's database" in err


def test_serve_refuses_an_open_address_without_tls(tmp_path):
    from lmee.cli import main

    err = io.StringIO()
    with redirect_stderr(err):
        assert main(["serve", "--host", "0.0.0.0", "--queue", str(tmp_path / "q.sqlite"),
                     "--results", str(tmp_path)]) == 2
    assert err.getvalue().count("\n") == 1 and "TLS" in err.getvalue() and "--behind-proxy" in err.getvalue()


def test_the_dashboard_says_where_a_worker_serves_its_live_view(lab):
    wid = lab["q"].register_worker(["sim-lab"], "test", live="127.0.0.1:8765")
    try:
        with _client(lab, lab["tokens"]["read"]) as c:
            page = c.get("/").text
        assert "ws://127.0.0.1:8765" in page and "Foxglove WebSocket" in page
    finally:
        lab["q"].unregister_worker(wid)
