"""The lab under faults (issue 48), against the queue itself: a late outcome of an attempt
whose lease passed changes nothing and says so (fencing, on SQLite and a real PostgreSQL);
PostgreSQL restarted (``pg_ctl restart -m fast`` and ``-m immediate``) and SQLite locked cost
the queue's calls a delay, never an error; ``lmee serve`` answers 503 in one line while its
database is down and its event stream resumes by itself. The worker's side of it, with real
processes, is test_lab_chaos.py's."""

from __future__ import annotations

import json
import os
import sqlite3
import threading
import time
from pathlib import Path

import pytest

from lmee.lab.queue import LEASE_S, Queue, QueueUnavailable

REPO = Path(__file__).resolve().parents[1]


def _campaign(name: str, rig: str = "sim") -> dict:
    return {"campaign": name, "rig": rig, "grasp_angles_deg": [2.4], "repetitions": 1, "analysis": False}


@pytest.fixture(scope="module")
def pg():
    """A PostgreSQL server of the module's own on 127.0.0.1, restarted by the tests (skipped
    where PostgreSQL is not installed; on CI, LMEE_REQUIRE_POSTGRES, a failure)."""
    from runs import postgres_servers

    yield from postgres_servers()


@pytest.fixture(params=["sqlite", pytest.param("postgresql", marks=pytest.mark.slow)])
def db(request, tmp_path):
    if request.param == "sqlite":
        return str(tmp_path / "q.sqlite")
    return request.getfixturevalue("pg").url


def test_a_late_outcome_of_an_attempt_whose_lease_passed_changes_nothing_and_says_so(db):
    """Attempt 1 taken, its worker stalls past its lease, another worker's lease watch ends it
    interrupted, attempt 2 runs: every write of the stalled worker about attempt 1 — renew,
    publish, set_attempt, finish, an adaptive step — is refused and says so; its run files are
    still linked to attempt 1 (facts about what it recorded), by it alone."""
    now = [1000.0]
    with Queue(db, clock=lambda: now[0], repo=REPO) as q:
        for it in q.items(("pending",)):
            q.remove(it.id)
        iid = q.add(_campaign("fenced"), "/lab/fenced.yaml")
        w1, w2 = q.register_worker(["sim"], "test"), q.register_worker(["sim-lab"], "test")
        item, a1 = q.take(["sim"], 11, w1)
        assert item.id == iid and q.renew(w1, a1) and q.holds(w1, a1) and not q.holds(w2, a1)
        now[0] += LEASE_S + 1
        # woken past its lease, before anyone ended the attempt: its renewal does not take it back
        assert q.renew(w1, a1) is False
        assert [g["id"] for g in q.expire_leases()] == [a1]          # (w2's lease watch)
        taken = q.take(["sim"], 12, w2)
        assert taken is not None and taken[0].id == iid
        a2 = taken[1]
        # the stalled worker's late writes: each refused, nothing changed
        assert q.finish(iid, a1, "completed", 0, message="late", worker_id=w1) is False
        assert q.finish(iid, a1, "failed", 1, worker_id=w1, requeue="front") is False
        assert q.set_attempt(a1, w1, log="/late.log") is False
        assert q.publish_run(w1, json.dumps({"step": 3}), a1) is False
        assert q.finish_step(item, a1, {"step": 1}, "late", None, _campaign("child"), "child", worker_id=w1) \
            == (False, None)
        assert q.renew(w1, a1) is False
        h = q.history(iid)
        assert [(x["attempt"], x["status"]) for x in h] == [(1, "interrupted")], h
        assert "stopped renewing its lease" in h[0]["message"] and h[0]["log"] is None
        assert q.get(iid).status == "running" and q.holds(w2, a2) and not q.holds(w1, a2)
        assert [i.id for i in q.items(("pending",))] == [] and q.steps() == []
        # nor may the stalled worker end the item's next attempt
        assert q.finish(iid, a2, "failed", 1, worker_id=w1) is False and q.holds(w2, a2)
        # the fenced attempt's run file is linked, by its own worker only
        assert q.link_runs(a1, w1, [("/r/g2.4deg_r1.failed.mcap", "failed", 1234)]) is True
        assert q.link_runs(a1, w2, [("/r/other.mcap", "completed", 1)]) is False
        assert [(r["path"], r["state"]) for r in q.attempt_runs(a1)] == [("/r/g2.4deg_r1.failed.mcap", "failed")]
        # the attempt that holds the lease writes as before
        assert q.renew(w2, a2) and q.publish_run(w2, json.dumps({"step": 1}), a2)
        assert q.set_attempt(a2, w2, log="/a2.log") and q.finish(iid, a2, "completed", 0, worker_id=w2)
        assert [(x["attempt"], x["status"]) for x in q.history(iid)] == [(1, "interrupted"), (2, "completed")]
        assert q.get(iid).status == "completed"
        assert q.finish(iid, a2, "failed", 1, worker_id=w2) is False        # (an end is written once)
        assert q.integrity() == "ok"


def _hammer(url: str, stop: threading.Event, out: dict) -> None:
    """A worker's calls, as fast as they go, until ``stop``: add, take, renew, publish, finish."""
    with Queue(url, repo=REPO) as q:
        w = q.register_worker(["sim"], "test")
        while not stop.is_set():
            t0 = time.monotonic()
            try:
                iid = q.add(_campaign(f"h{len(out['added'])}"), "/lab/h.yaml")
                out["added"].append(iid)
                item, a = q.take(["sim"], os.getpid(), w)
                assert q.renew(w, a) and q.publish_run(w, "{}", a)
                assert q.finish(item.id, a, "completed", 0, worker_id=w)
                out["done"].append(item.id)
            except Exception as exc:                # noqa: BLE001 - the test's finding
                out["errors"].append(f"{type(exc).__name__}: {exc}")
            out["slowest"] = max(out["slowest"], time.monotonic() - t0)


@pytest.mark.slow
@pytest.mark.parametrize("mode", ["fast", "immediate"])
def test_a_postgresql_restart_costs_the_queue_s_calls_a_delay_not_an_error(pg, mode):
    with Queue(pg.url, repo=REPO) as q:
        for it in q.items(("pending",)):
            q.remove(it.id)
    out = {"added": [], "done": [], "errors": [], "slowest": 0.0}
    stop = threading.Event()
    t = threading.Thread(target=_hammer, args=(pg.url, stop, out), daemon=True)
    t.start()
    try:
        deadline = time.monotonic() + 20
        while len(out["done"]) < 5 and time.monotonic() < deadline:
            time.sleep(0.02)
        before = len(out["done"])
        pg.pg_ctl("restart", "-m", mode)
        deadline = time.monotonic() + 20
        while len(out["done"]) < before + 5 and time.monotonic() < deadline:
            time.sleep(0.02)
    finally:
        stop.set()
        t.join(30)
    assert not t.is_alive()
    assert out["errors"] == [], out["errors"]
    assert len(out["done"]) >= before + 5, out
    assert out["slowest"] > 0.05, out["slowest"]              # (a call did wait for the server)
    with Queue(pg.url, repo=REPO) as q:
        # every item added once, each completed once by its one attempt
        hist = [x for x in q.history() if x["id"] in set(out["added"])]
        assert sorted(x["id"] for x in hist) == sorted(out["done"]) == sorted(set(out["added"]))
        assert all(x["status"] == "completed" and x["attempt"] == 1 for x in hist)


def test_a_locked_sqlite_queue_costs_a_delay(tmp_path):
    path = tmp_path / "q.sqlite"
    with Queue(path, repo=REPO) as q:
        iid = q.add(_campaign("locked"), "/lab/l.yaml")
        other = sqlite3.connect(path, isolation_level=None, check_same_thread=False)
        other.execute("BEGIN IMMEDIATE")                     # another process's write, held 1 s
        threading.Timer(1.0, other.execute, args=("COMMIT",)).start()
        t0 = time.monotonic()
        q.move(iid, 1)
        assert time.monotonic() - t0 >= 0.8
        other.close()


@pytest.mark.slow
def test_a_queue_away_for_longer_than_its_budget_says_so_in_one_line(tmp_path, pg):
    """A database that does not come back within the retry budget: one line naming it."""
    q = Queue(pg.url, repo=REPO, retry_s=0.5)
    try:
        pg.pg_ctl("stop", "-m", "fast")
        t0 = time.monotonic()
        with pytest.raises(QueueUnavailable) as err:
            q.items()
        assert time.monotonic() - t0 < 5
        msg = str(err.value)
        assert msg.startswith("the lab's database is not answering: postgresql://postgres@127.0.0.1:")
        assert "\n" not in msg
        # the CLI: the same line, exit 1, no traceback
        import subprocess
        import sys

        p = subprocess.run([sys.executable, "-m", "lmee.cli", "queue", "list", "--queue", pg.url],
                           capture_output=True, text=True, timeout=60, stdin=subprocess.DEVNULL,
                           env={**os.environ, "LMEE_QUEUE_RETRY_S": "0.5"})
        assert p.returncode in (1, 2), (p.returncode, p.stderr)
        last = p.stderr.strip().splitlines()[-1]
        assert "the lab's database is not answering" in last or "cannot open the queue" in last, p.stderr
        assert "Traceback" not in p.stderr, p.stderr
    finally:
        pg.pg_ctl("start")
        q.close()
    with Queue(pg.url, repo=REPO) as q:
        q.items()


@pytest.mark.slow
def test_serve_answers_503_while_its_database_is_down_and_its_event_stream_resumes(pg, tmp_path):
    import httpx

    from lmee.lab.server import ServeSettings, create_app
    from serving import ServerThread

    with Queue(pg.url, repo=REPO) as q:
        token = q.add_token(f"faults-{os.getpid()}", "admin")
    app = create_app(ServeSettings(queue=pg.url, results=[str(tmp_path)], repo=REPO))
    events: list[str] = []
    with ServerThread(app) as srv, httpx.Client(base_url=srv.url, timeout=10,
                                                headers={"Authorization": f"Bearer {token}"}) as c:
        assert c.get("/api/v1/status").status_code == 200

        def listen():
            with httpx.Client(base_url=srv.url, timeout=30, headers={"Authorization": f"Bearer {token}"}) as s, \
                    s.stream("GET", "/api/v1/events") as r:
                for line in r.iter_lines():
                    if line.startswith("event: "):
                        events.append(line[7:])
                    if events.count("queue") >= 2:
                        return

        t = threading.Thread(target=listen, daemon=True)
        t.start()
        deadline = time.monotonic() + 20
        while "queue" not in events:                    # (the stream open: its first events came)
            assert time.monotonic() < deadline and t.is_alive(), events
            time.sleep(0.05)
        pg.pg_ctl("stop", "-m", "immediate")
        try:
            for path in ("/api/v1/status", "/api/v1/queue", "/api/v1/history"):
                r = c.get(path)
                assert r.status_code == 503, (path, r.status_code, r.text)
                detail = r.json()["detail"]
                assert detail.startswith("the lab's database is not answering: ") and "\n" not in detail, detail
                assert r.headers["retry-after"] == "2" and r.headers["x-content-type-options"] == "nosniff"
            assert c.get("/healthz").status_code == 200
        finally:
            pg.pg_ctl("start")
        # back: the next request answers, and the stream (never closed) carries the next change
        deadline = time.monotonic() + 20
        while c.get("/api/v1/status").status_code != 200:
            assert time.monotonic() < deadline, "serve did not answer again"
            time.sleep(0.2)
        with Queue(pg.url, repo=REPO) as q:
            q.add(_campaign("after-restart"), "/lab/a.yaml")
        t.join(20)
        assert not t.is_alive() and events.count("queue") >= 2, events


class _Fatal(BaseException):
    """What no handler of an item catches (a worker that cannot go on)."""


def _worker_on(tmp_path, monkeypatch, **kw):
    from lmee.lab.worker import Worker

    monkeypatch.setenv("LMEE_RIG_LOCK_DIR", str(tmp_path))
    q = Queue(tmp_path / "q.sqlite", repo=REPO)
    return q, Worker(q, REPO, rigs=["sim"], workdir=tmp_path / "wd", poll_s=0.05, **kw)


def test_an_unexpected_error_fails_its_attempt_with_the_traceback_and_the_worker_goes_on(tmp_path, monkeypatch):
    from lmee.lab import worker as W

    q, w = _worker_on(tmp_path, monkeypatch, rig_check=False)
    bad = q.add(_campaign("crash"), "/lab/crash.yaml", on_failure="continue")
    good = q.add(_campaign("after"), "/lab/after.yaml")
    calls = []

    def workflow(self, item, attempt, cfg, report, logf, env, token):
        logf.write_text("(the workflow)\n")
        calls.append(item.id)
        if item.id == bad:
            raise RuntimeError("the acquisition's pipe broke")
        return 0, None

    monkeypatch.setattr(W.Worker, "_workflow", workflow)
    assert w.run(until_empty=True) == 0
    h = q.history()
    assert [(x["id"], x["status"]) for x in h] == [(bad, "failed"), (good, "completed")], h
    assert "the worker failed while it ran the item: RuntimeError: the acquisition's pipe broke" in h[0]["message"]
    log = Path(h[0]["log"]).read_text()
    assert "Traceback (most recent call last)" in log and "RuntimeError: the acquisition's pipe broke" in log
    assert calls == [bad, good] and q.running_attempts() == []
    q.close()


def test_a_stuck_rig_check_is_killed_and_fails_its_item(tmp_path, monkeypatch):
    from lmee.lab import worker as W

    monkeypatch.setattr(W, "RIG_CHECK_TIMEOUT_S", 0.05)
    q, w = _worker_on(tmp_path, monkeypatch)
    iid = q.add(_campaign("stuck"), "/lab/stuck.yaml")
    assert w.run(until_empty=True) == 1                       # (policy stop: the worker stops, as before)
    h = q.history(iid)
    assert h[0]["status"] == "failed" and "lmee rig check did not end within 0.05 s (killed)" in h[0]["message"], h
    # a stuck `snakemake --unlock` too: killed, the lock left, said
    monkeypatch.setattr(W, "UNLOCK_TIMEOUT_S", 0.05)
    cfg = tmp_path / "c.yaml"
    cfg.write_text("campaign: stuck\n")
    assert w._unlock("token", cfg) is False
    q.close()


def test_a_worker_that_cannot_go_on_ends_its_attempt_before_it_exits(tmp_path, monkeypatch):
    from lmee.lab import worker as W

    q, w = _worker_on(tmp_path, monkeypatch, rig_check=False)
    iid = q.add(_campaign("fatal"), "/lab/fatal.yaml")

    def fatal(self, item, attempt):
        raise _Fatal("out of file descriptors")

    monkeypatch.setattr(W.Worker, "_run_item_locked", fatal)
    with pytest.raises(_Fatal):
        w.run(until_empty=True)
    h = q.history(iid)
    assert [x["status"] for x in h] == ["interrupted"] and "the worker exited while it ran" in h[0]["message"], h
    assert q.get(iid).status == "pending" and q.running_attempts() == []          # back at the front, at once
    q.close()


def test_a_call_whose_commit_answer_was_lost_is_made_once(tmp_path, monkeypatch):
    """The database gone between a COMMIT and its answer (seen with ``pg_ctl restart -m
    immediate``): the commit was made, the call does not know. Made again, an add finds its own
    item, a take its own attempt, a finish its own end — none is done twice; a call that cannot
    tell (a token) says the change may or may not have been made."""
    import contextlib

    import sqlalchemy as sa

    import lmee.lab.queue as Q

    q = Queue(tmp_path / "q.sqlite", repo=REPO)
    real = Q.Queue.transaction
    lose = [0]

    @contextlib.contextmanager
    def transaction(self):
        with real(self) as c:
            yield c
        if lose[0]:                                   # committed; its answer lost once
            lose[0] -= 1
            raise Q._CommitLost(sa.exc.OperationalError("COMMIT", {}, Exception("server closed the connection")))

    monkeypatch.setattr(Q.Queue, "transaction", transaction)
    w = q.register_worker(["sim"], "test")
    lose[0] = 1
    iid = q.add(_campaign("once"), "/lab/once.yaml")
    assert [i.id for i in q.items()] == [iid]
    lose[0] = 1
    item, a = q.take(["sim"], 1, w)
    assert item.id == iid and item.attempts == 0 and len(q.running_attempts()) == 1
    lose[0] = 1
    assert q.finish(iid, a, "completed", 0, message="done", worker_id=w) is True
    assert [(x["id"], x["status"]) for x in q.history()] == [(iid, "completed")]
    lose[0] = 1
    with pytest.raises(QueueUnavailable, match="may or may not have been made"):
        q.add_token("once", "read")
    q.close()
