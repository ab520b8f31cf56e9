"""The lab's queue (issue 39): one queue for every rig of a lab, on SQLite and on a real
PostgreSQL; taking an item is atomic per rig, leases (not pids) decide that a worker is gone,
control requests say who asked, and a queue written by the lmee before rigs opens with every
row kept."""

from __future__ import annotations

import multiprocessing as mp
import os
import shutil
from pathlib import Path

import pytest

from lmee.lab.queue import LEASE_S, Queue, item_rig

DATA = Path(__file__).resolve().parent / "data"
REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module", params=["sqlite", pytest.param("postgresql", marks=pytest.mark.slow)])
def db(request, tmp_path_factory):
    """A queue URL: an SQLite file, and a real PostgreSQL this test starts on 127.0.0.1 (skipped
    where PostgreSQL is not installed; on CI, LMEE_REQUIRE_POSTGRES, a failure; in make test,
    not test-fast)."""
    d = tmp_path_factory.mktemp(request.param)
    if request.param == "sqlite":
        yield str(d / "q.sqlite")
        return
    from runs import postgres_server

    yield from postgres_server(plain=True)


def _campaign(name: str, rig: str) -> dict:
    return {"campaign": name, "rig": rig, "grasp_angles_deg": [2.4], "repetitions": 1, "analysis": False}


def _adder(url, rig, names, ready):
    ready.wait(30)
    with Queue(url, repo=REPO) as q:
        for n in names:
            q.add(_campaign(n, rig), f"/lab/{n}.yaml")


def _taker(url, rig, expect, out, ready):
    """A worker's part of it: take this rig's items until it has ``expect``, finishing each."""
    import time

    ready.wait(30)
    got = []
    deadline = time.monotonic() + 60
    with Queue(url, repo=REPO) as q:
        while len(got) < expect and time.monotonic() < deadline:
            taken = q.take([rig], os.getpid())
            if taken is None:
                time.sleep(0.01)
                continue
            item, attempt = taken
            got.append((item.id, item.rig, item.name))
            q.finish(item.id, attempt, "completed", 0)
    out.put((rig, got))


@pytest.mark.slow          # six processes at once: make test (test-fast keeps the queue's own tests)
def test_items_added_and_taken_from_many_processes_run_once_each_on_their_own_rig(db):
    """Nine items over two rigs added from four processes while a taker per rig takes them:
    every item taken exactly once, by its rig's taker; one attempt each. (The order among
    items added at the same moment is their commit order; the next test checks the order.)"""
    ctx = mp.get_context("spawn")
    rigs = ["sim", "sim-lab", "sim"]
    names = {r: [] for r in ("sim", "sim-lab")}
    adders = []
    for k in range(4):                       # 4 adding processes: 9 items over two rig names
        mine = [f"c{k}-{j}" for j in range(3 if k < 1 else 2)]
        rig = rigs[k % 3]
        names[rig] += mine
        adders.append((rig, mine))
    ready, out = ctx.Event(), ctx.Queue()
    with Queue(db, repo=REPO):
        pass                                 # the tables, before the processes race for them
    procs = [ctx.Process(target=_adder, args=(db, r, n, ready)) for r, n in adders]
    procs += [ctx.Process(target=_taker, args=(db, r, len(names[r]), out, ready)) for r in names]
    for p in procs:
        p.start()
    ready.set()
    results = dict(out.get(timeout=90) for _ in names)
    for p in procs:
        p.join(30)
        assert p.exitcode == 0
    taken = [t for r in results for t in results[r]]
    assert len(taken) == 9 and len({t[0] for t in taken}) == 9                 # each once
    for rig, got in results.items():
        assert {t[1] for t in got} == {rig} and sorted(t[2] for t in got) == sorted(names[rig])
    with Queue(db, repo=REPO) as q:
        h = q.history()
        assert len(h) == 9 and all(a["attempt"] == 1 and a["status"] == "completed" for a in h)
        assert q.items(("pending", "running")) == [] and q.integrity() == "ok"


def test_a_rig_s_items_are_taken_in_queue_order_moves_included(db):
    with Queue(db, repo=REPO) as q:
        for it in q.items(("pending",)):
            q.remove(it.id)
        ids = [q.add(_campaign(f"o{k}", "sim" if k % 2 else "sim-lab"), f"/lab/o{k}.yaml") for k in range(6)]
        sim = [i for k, i in enumerate(ids) if k % 2]
        q.move(sim[2], 1)                                   # the last of sim's to the front of the queue
        got = []
        while (t := q.take(["sim"], 1)) is not None:
            got.append(t[0].id)
            q.finish(t[0].id, t[1], "completed", 0)
        assert got == [sim[2], sim[0], sim[1]]
        assert [i.id for i in q.items(("pending",))] == [i for k, i in enumerate(ids) if not k % 2]
        for it in q.items(("pending",)):
            q.remove(it.id)


def _remove_pending(q) -> None:
    """The module's queue without the pending items earlier tests left (the database is shared)."""
    for it in q.items(("pending",)):
        q.remove(it.id)


def test_an_expired_lease_interrupts_its_attempt_with_the_reason(db, tmp_path):
    now = [1000.0]
    with Queue(db, clock=lambda: now[0], repo=REPO) as q:
        _remove_pending(q)
        a = q.add(_campaign("lease-a", "sim"), "/lab/a.yaml")
        b = q.add(_campaign("lease-b", "sim-lab"), "/lab/b.yaml")
        wa = q.register_worker(["sim"], "test")
        wb = q.register_worker(["sim-lab"], "test")
        (ia, _), (ib, tb) = q.take(["sim"], 11, wa), q.take(["sim-lab"], 12, wb)
        assert (ia.id, ib.id) == (a, b)
        now[0] += LEASE_S - 1
        q.renew(wb, tb)                          # b's worker renews; a's does not
        assert q.expire_leases() == []           # (not yet)
        now[0] += 2
        gone = q.expire_leases()
        assert [g["item_id"] for g in gone] == [a]
        h = {x["id"]: x for x in q.history()}
        assert h[a]["status"] == "interrupted" and "stopped renewing its lease" in h[a]["message"]
        assert q.get(a).status == "pending" and q.get(b).status == "running"
        assert q.take(["sim"], 13)[0].id == a                                    # back at the front
        alive = {w["id"]: w["alive"] for w in q.workers()}
        assert alive[wb] and not alive[wa]


def test_a_busy_worker_interrupts_another_worker_s_expired_lease(db, tmp_path, monkeypatch):
    """Every worker of a lab may be busy with an item when another's lease expires: the busy
    ones look at the leases from their lease thread (before, only between their items, so a
    dead worker's item stayed running until some other item ended). Here the worker runs its
    own item and its clock is an hour ahead: the other worker's lease is long over."""
    import time

    import lmee.lab.queue as Q
    from lmee.lab.worker import Worker

    monkeypatch.setattr(Q, "RENEW_S", 0.1)
    with Queue(db, repo=REPO) as q:
        _remove_pending(q)
        a = q.add(_campaign("busy-a", "sim"), "/lab/a.yaml")
        b = q.add(_campaign("busy-b", "sim-lab"), "/lab/b.yaml")
        dead = q.register_worker(["sim"], "test")
        assert q.take(["sim"], 2**22 + 1, dead)[0].id == a        # its worker never renews
    with Queue(db, repo=REPO, clock=lambda: time.time() + 3600) as q:
        w = Worker(q, REPO, rigs=["sim-lab"], workdir=tmp_path / "wd")
        w.worker_id = q.register_worker(["sim-lab"], "test")
        item, attempt = q.take(["sim-lab"], os.getpid(), w.worker_id)
        w._hold(attempt)
        assert item.id == b
        stop = w._renewing()
        try:
            deadline = time.monotonic() + 10
            while q.get(a).status == "running" and time.monotonic() < deadline:
                time.sleep(0.05)
        finally:
            stop.set()
        h = {x["id"]: x for x in q.history()}
        assert h[a]["status"] == "interrupted" and "stopped renewing its lease" in h[a]["message"], h
        assert q.get(a).status == "pending" and q.get(b).status == "running"


def test_an_expired_lease_applies_the_items_retries_and_failure_policy(db):
    """An expired lease is a failed attempt to the item's policy: a retry left re-queues it at
    the front, ``stop`` too, ``continue`` ends the item interrupted and the rig takes its next."""
    now = [1e6]
    with Queue(db, clock=lambda: now[0], repo=REPO) as q:
        q.expire_leases()                        # (the module's earlier tests' attempts)
        for it in q.items(("pending",)):
            q.remove(it.id)
        go_on = q.add(_campaign("lease-go-on", "sim"), "/lab/c.yaml", on_failure="continue", retries=1)
        after = q.add(_campaign("lease-after", "sim"), "/lab/d.yaml")
        msgs = []
        for expected in ("retry 1 of 1: re-queued at the front", "policy continue: not re-queued"):
            w = q.register_worker(["sim"], "test")
            assert q.take(["sim"], 21, w)[0].id == go_on         # (the retry first: back at the front)
            now[0] += LEASE_S + 1
            gone = q.expire_leases()
            assert [g["item_id"] for g in gone] == [go_on] and expected in gone[0]["message"]
            msgs.append(gone[0]["message"])
        assert q.get(go_on).status == "interrupted" and [i.id for i in q.items(("pending",))][:1] == [after]
        assert [x["message"] for x in q.history(go_on)] == msgs
        assert all(x["status"] == "interrupted" for x in q.history(go_on))
        stop = q.add(_campaign("lease-stop", "sim"), "/lab/e.yaml", front=True)
        w = q.register_worker(["sim"], "test")
        assert q.take(["sim"], 22, w)[0].id == stop
        now[0] += LEASE_S + 1
        assert "policy stop: re-queued at the front" in q.expire_leases()[0]["message"]
        assert q.get(stop).status == "pending" and q.items(("pending",))[0].id == stop
        for it in q.items(("pending",)):
            q.remove(it.id)


def test_a_worker_without_rig_serves_the_rigs_whose_file_this_pc_has(tmp_path):
    """``lmee queue run`` without ``--rig``: the queue's rigs whose rig config file is on this
    PC (config/rigs/sim.yaml here); another PC's rig (its file not here) is left to its worker,
    and ``--until-empty`` ends when nothing of this PC's rigs is pending."""
    from lmee.lab.worker import Worker

    with Queue(tmp_path / "q.sqlite", repo=REPO) as q:
        other = q.add({**_campaign("theirs", "lab"), "rig_config": str(tmp_path / "other-pc" / "lab-9.yaml")},
                      "/lab/theirs.yaml")
        assert q.get(other).rig == "lab-9"
        w = Worker(q, REPO, rig_check=False)
        assert w.rigs_here() == []
        assert w.run(until_empty=True) == 0 and q.get(other).status == "pending"      # nothing taken
        mine = q.add(_campaign("mine", "sim"), "/lab/mine.yaml")
        assert w.rigs_here() == ["sim"]
        q.remove(mine)
        assert w.rigs_here() == [] and w._here == {other: None}     # (each item's file looked at once)


def _fresh_database(db: str, tmp_path: Path, name: str) -> str:
    """A new, empty database beside ``db``'s: an SQLite file, or a database of the same server."""
    if not db.startswith("postgresql"):
        return str(tmp_path / f"{name}.sqlite")
    import sqlalchemy as sa

    url = sa.engine.make_url(db.replace("postgresql://", "postgresql+psycopg://"))
    engine = sa.create_engine(url, isolation_level="AUTOCOMMIT")
    with engine.connect() as c:
        c.execute(sa.text(f"CREATE DATABASE {name}"))
    engine.dispose()
    return url.set(database=name).render_as_string(hide_password=False)


@pytest.mark.parametrize("what", ["queue", "catalog"])
def test_a_new_database_opened_by_many_at_once_gets_its_tables_once(db, tmp_path, what):
    """Six openers of a new queue (or run catalogue) at the same moment — workers started
    together, items added from several PCs to a new lab database — all open it: its tables made
    once. (On PostgreSQL a raced CREATE TABLE failed the loser with "duplicate key value
    violates unique constraint pg_type_typname_nsp_index", which the queue reported as "not a
    queue database".)"""
    import threading
    from concurrent.futures import ThreadPoolExecutor

    from lmee.catalog import Catalog

    url = _fresh_database(db, tmp_path, f"new_{what}")
    start = threading.Barrier(6)

    def open_it(_):
        start.wait(30)
        db_ = Queue(url, repo=REPO) if what == "queue" else Catalog(url)
        db_.engine.dispose()

    with ThreadPoolExecutor(6) as ex:
        list(ex.map(open_it, range(6)))
    if what == "queue":
        with Queue(url, repo=REPO) as q:
            assert q.items() == [] and q.integrity() == "ok"
    else:
        assert Catalog(url).query() == []


def test_control_requests_say_who_asked(db):
    with Queue(db, repo=REPO) as q:
        q.set_flag("paused:sim", True, asked_by="alice")
        asked = q.flag_asked("paused:sim")
        assert asked["value"] is True and asked["asked_by"] == "alice" and asked["asked_at"]
        assert q.paused_rigs() == {"sim"}
        i = q.add(_campaign("who", "sim-lab"), "/lab/who.yaml", asked_by="bob")
        assert q.get(i).asked_by == "bob" and q.get(i).rig == "sim-lab"
        q.set_flag("paused:sim", None)


def test_a_queue_of_the_lmee_before_rigs_opens_with_every_row_kept(tmp_path):
    """tests/data/queue-before-rigs.sqlite was written by the queue before this issue: three
    items (one retried, one adaptive with its step and child, one left running), a schedule,
    a notification, a pause. Opened now: every row kept, each item's rig read from its campaign."""
    import sqlite3

    path = tmp_path / "q.sqlite"
    shutil.copy(DATA / "queue-before-rigs.sqlite", path)
    before = {t: sqlite3.connect(path).execute(f"SELECT COUNT(*) FROM {t}").fetchone()[0]
              for t in ("items", "attempts", "adaptive_steps", "schedules", "notifications", "control")}
    with Queue(path, repo=REPO) as q:
        assert {i.id: i.rig for i in q.items(("pending", "running", "completed", "failed"))} == \
            {1: "sim", 2: "sim-lab", 3: "sim", 4: "sim-lab"}
        assert [(x["id"], x["status"]) for x in q.history()] == [(1, "failed"), (1, "completed"), (2, "completed")]
        assert q.history()[1]["report"] == "/lab/results/old-a/report.html"
        assert q.steps()[0]["child"] == 4 and q.get(4).parent_id == 2
        assert q.schedules()[0]["cron"] == "0 2 * * *" and q.notifications()[0]["detail"] == "sent to lab@example.org"
        assert q.flag("paused") is True and q.running_attempts()[0]["item_id"] == 3
        assert q.integrity() == "ok"
    after = {t: sqlite3.connect(path).execute(f"SELECT COUNT(*) FROM {t}").fetchone()[0] for t in before}
    assert after == before


def test_an_item_s_rig_is_its_rig_config_s_name(tmp_path):
    lab2 = tmp_path / "lab-2.yaml"
    lab2.write_text((REPO / "config" / "rigs" / "sim.yaml").read_text())
    named = tmp_path / "bench.yaml"
    named.write_text("name: bench-3\n" + (REPO / "config" / "rigs" / "sim.yaml").read_text())
    assert item_rig({"rig": "sim"}, REPO) == "sim" and item_rig({"rig": "sim-lab"}, REPO) == "sim-lab"
    assert item_rig({"rig": "lab", "rig_config": str(lab2)}, REPO) == "lab-2"
    assert item_rig({"rig": "lab", "rig_config": str(named)}, REPO) == "bench-3"
    assert item_rig({"archive": {"runs": ["x.mcap"]}}, REPO) == "-"


def test_two_schedulers_queue_each_firing_once(db):
    """Two workers' schedulers (two PCs) on one queue: each occurrence is queued once, by
    whichever fires first (the firing's key: schedule and fire time)."""
    import datetime as dt

    from lmee.lab.worker import Worker

    now = [dt.datetime(2026, 1, 5, 23, 0, tzinfo=dt.timezone.utc).timestamp()]
    with Queue(db, clock=lambda: now[0], repo=REPO) as q1, Queue(db, clock=lambda: now[0], repo=REPO) as q2:
        sid = q1.add_schedule("30 1 * * *", "UTC", _campaign("nightly", "sim"), "n.yaml", {}, "n-{date:%Y%m%d}", "one")
        w1, w2 = Worker(q1, REPO, clock=lambda: now[0]), Worker(q2, REPO, clock=lambda: now[0])
        now[0] += 3 * 3600
        s = next(x for x in q1.schedules() if x["id"] == sid)
        assert q1.fire(s, now[0] - 1800, "n-20260106", now[0]) is not None            # the first scheduler
        assert w2.fire_schedules() == [] and w1.fire_schedules() == []              # the same firing: none
        now[0] += 86400
        got = w2.fire_schedules() + w1.fire_schedules()
        assert len(got) == 1 and q1.get(got[0]).name == "n-20260107" and q1.get(got[0]).asked_by == f"schedule {sid}"
        assert [i.name for i in q1.items(("pending",)) if i.schedule_id == sid] == ["n-20260106", "n-20260107"]


def test_a_workflow_lock_is_cleared_only_where_no_item_s_snakemake_lives(tmp_path):
    """The worker clears a killed run's workflow lock (``LockException``) only when no live
    Snakemake of this PC (a queue item's, any worker's) works in its working directory: a
    process that is one (a stand-in ``snakemake`` module that waits, with the item variable
    set) is seen in its directory and in no other."""
    import subprocess
    import sys
    import time

    from lmee.lab.worker import ITEM_ENV, Worker
    from lmee.processes import snakemakes_in

    (tmp_path / "fake").mkdir()
    (tmp_path / "fake" / "snakemake.py").write_text("import time\ntime.sleep(30)\n")
    wd, other = tmp_path / "wd", tmp_path / "other"
    wd.mkdir()
    other.mkdir()
    p = subprocess.Popen([sys.executable, "-m", "snakemake", "--directory", str(wd), "--configfile", "x.yaml"],
                         env={**os.environ, "PYTHONPATH": str(tmp_path / "fake"), ITEM_ENV: "another-queue#7"},
                         stdin=subprocess.DEVNULL)
    try:
        with Queue(tmp_path / "q.sqlite", repo=REPO) as q:
            here, there = Worker(q, REPO, workdir=wd), Worker(q, REPO, workdir=other)
            deadline = time.monotonic() + 10
            while not snakemakes_in(wd) and time.monotonic() < deadline:
                time.sleep(0.05)
            assert snakemakes_in(wd) == [p.pid] and snakemakes_in(other) == []
            assert here.dead_lock_here() is False and there.dead_lock_here() is False     # (no lock yet)
            # a lock in its directory is left alone (another worker's live workflow holds it)
            lock = wd / ".snakemake" / "locks" / "0.output.lock"
            lock.parent.mkdir(parents=True)
            lock.write_text(str(wd / "results" / "x" / "runs" / "g2.4deg_r1.mcap") + "\n")
            assert here.unlock_if_stale("q#1", tmp_path / "x.yaml") is False and lock.is_file()
    finally:
        p.kill()
        p.wait(10)


def test_before_an_item_starts_a_lock_is_dead_only_where_no_snakemake_at_all_lives(tmp_path):
    """The worker clears a workflow lock before an item's workflow starts only when no live
    Snakemake of this PC works in its directory — a person's too (a ``snakemake`` console
    script run by hand: ``-d`` relative to its folder, ``--directory=``, or in that folder),
    not only a queue item's."""
    import subprocess
    import sys
    import time

    from lmee.lab.worker import Worker

    bindir = tmp_path / "bin"
    bindir.mkdir()
    (bindir / "snakemake").write_text("import time\ntime.sleep(30)\n")         # (a console script's name)
    wd = tmp_path / "wd"
    lock = wd / ".snakemake" / "locks" / "0.output.lock"
    lock.parent.mkdir(parents=True)
    with Queue(tmp_path / "q.sqlite", repo=REPO) as q:
        here = Worker(q, REPO, workdir=wd)
        assert here.dead_lock_here() is False                       # (no lock)
        lock.write_text(str(wd / "results" / "x" / "runs" / "g2.4deg_r1.mcap") + "\n")
        assert here.dead_lock_here() is True                        # a lock, no Snakemake: dead
        other = tmp_path / "other"                                   # (a lock of another folder)
        (other / ".snakemake" / "locks").mkdir(parents=True)
        (other / ".snakemake" / "locks" / "0.input.lock").write_text("x\n")
        for where in (["-d", "wd"], [f"--directory={wd}"], []):
            p = subprocess.Popen([sys.executable, str(bindir / "snakemake"), *where, "--cores", "1"],
                                 cwd=tmp_path if where else wd, stdin=subprocess.DEVNULL)
            try:
                deadline = time.monotonic() + 10
                while here.dead_lock_here() and time.monotonic() < deadline:
                    time.sleep(0.05)
                assert here.dead_lock_here() is False and lock.is_file(), where   # a person's live workflow holds it
                assert Worker(q, REPO, workdir=other).dead_lock_here() is True, where      # (not that folder's)
            finally:
                p.kill()
                p.wait(10)
            assert here.dead_lock_here() is True
