"""Several rigs, one lab queue (issue 39), on the lab's PostgreSQL (a server of the test's own;
SQLite where PostgreSQL is not installed), with real workers in their own processes: three
workers serving three simulated rigs (two `sim` rigs on their own CAN buses, one `sim-lab`
behind its emulated slcan adapter), items added from four processes at once, a worker killed
with -9 mid-item (its lease expires, the other rigs go on, its restart recovers), an abort of
one rig's item from another PC (a process with its own hostname and pid namespace: it sees no
process of the workers' PC, only the queue's database; where unshare cannot make one, another
process), and a second worker for a rig refused. The leases are 3 s here ($LMEE_QUEUE_LEASE_S;
30 s by default)."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from datetime import datetime
from pathlib import Path

import pytest
import yaml

from queue_helpers import OTHER_PC, elsewhere, elsewhere_works, sim_rig_file, wait_for

from lmee.lab.queue import Queue, queue_path
from lmee.lab.worker import item_processes

REPO = Path(__file__).resolve().parents[1]
LEASE = "3"


def _env(d: Path) -> dict:
    return {**os.environ, "LMEE_QUEUE": _QUEUE[0], "LMEE_RIG_LOCK_DIR": str(d), "LMEE_QUEUE_LEASE_S": LEASE}


def _lmee(d: Path, *args, check=True):
    p = subprocess.run([sys.executable, "-m", "lmee.cli", *args], capture_output=True, text=True, timeout=120,
                       env=_env(d), stdin=subprocess.DEVNULL, cwd=d)
    assert not check or p.returncode == 0, (args, p.stdout, p.stderr)
    return p


def _lmee_elsewhere(d: Path, *args):
    """``lmee ARGS`` on another PC when this one can make one (root: unshare), else here."""
    if not elsewhere_works():
        print("unshare cannot make another PC here: the abort is asked from another process of this one")
        return _lmee(d, *args), False
    cmd = elsewhere(sys.executable, "-m", "lmee.cli", *args)
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=120, env=_env(d), stdin=subprocess.DEVNULL, cwd=d)
    assert p.returncode == 0, (args, p.stdout, p.stderr)
    return p, True


def _worker(d: Path, rig: str, *extra) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "lmee.cli", "queue", "run", "--rig", rig, "--no-rig-check",
                             "--workdir", str(d / f"wd-{rig}"), *extra], env=_env(d), stdin=subprocess.DEVNULL, cwd=d,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def _campaign(d: Path, name: str, rig_file: Path | None, speed: float = 200) -> Path:
    """A small recording item: one run, 2 deg motions, a frame every 8 (the queue's business
    is which rig records what, not what the camera sees: the workflow's tests)."""
    cfg = {"campaign": name, "results": str(d / "results"), "analysis": False, "grasp_angles_deg": [2.4],
           "repetitions": 1, "protocol_step_deg": 2.0, "frame_every_steps": 8,
           "rig_set": {"sim.speed": speed, "sim.seed": 3}}
    if rig_file is None:
        cfg["rig"] = "sim-lab"
    else:
        cfg.update(rig="lab", rig_config=str(rig_file))
    p = d / f"{name}.yaml"
    p.write_text(yaml.safe_dump(cfg))
    return p


_QUEUE: list = []          # the queue's URL: the lab's PostgreSQL where there is one (CI), else an SQLite file


@pytest.fixture
def lab_queue(tmp_path):
    """The lab's database: a real PostgreSQL of the test's own on 127.0.0.1 where PostgreSQL is
    installed (on CI it must be: LMEE_REQUIRE_POSTGRES), else the one-PC SQLite file. (SQLite
    under several processes is test_lab_queue.py's, with processes taking at once.)"""
    from runs import postgres_bin, postgres_server

    if postgres_bin() is None and not os.environ.get("LMEE_REQUIRE_POSTGRES"):
        _QUEUE[:] = [str(tmp_path / "q.sqlite")]
        yield _QUEUE[0]
        return
    for url in postgres_server(plain=True):
        _QUEUE[:] = [url]
        yield url


def _state() -> str:
    if not _QUEUE:
        return "?"
    with Queue(_QUEUE[0], repo=REPO) as q:
        return json.dumps({"items": [(i.id, i.name, i.rig, i.status) for i in q.items(("pending", "running"))],
                           "history": [(x["name"], x["status"], x["message"][:200]) for x in q.history()],
                           "workers": q.workers()}, default=str)


def _seconds(iso: str) -> float:
    """A time the queue says (ISO 8601 with milliseconds and offset), in seconds since the epoch."""
    return datetime.strptime(iso, "%Y-%m-%dT%H:%M:%S.%f%z").timestamp()


def _wait(cond, timeout, what):
    return wait_for(cond, timeout, what, _state)


@pytest.mark.slow
@pytest.mark.xdist_group("heavy-rigs")        # one at a time (tests/conftest.py)
def test_three_rigs_one_queue_kill_9_abort_and_a_second_worker(tmp_path, lab_queue):
    d = tmp_path
    rigs = {"sim-a": sim_rig_file(d, "sim-a", f"lmee-a-{os.getpid()}"), "sim-b": sim_rig_file(d, "sim-b", f"lmee-b-{os.getpid()}"),
            "sim-lab": None}
    # sim-b's first item is slow (time to kill its worker mid-item); sim-a's first slower (it is aborted)
    # (sim-b's chain is the longest: its killed item runs again, slowly; so it has two items, sim-a four)
    plan = {"sim-a": [("a2", 0.1), ("a1", 200), ("a3", 200), ("a4", 200)], "sim-b": [("b1", 10), ("b2", 200)],
            "sim-lab": [("l1", 200), ("l2", 200), ("l3", 200)]}
    files = {n: _campaign(d, n, rigs[r], speed) for r, items in plan.items() for n, speed in items}
    def add(names):
        return {n: int(_lmee(d, "queue", "add", str(files[n])).stdout) for n in names}

    # the first item of each rig (sim-a's and sim-b's the slow ones), then the workers, then six
    # more items added from four processes at once while the workers take them
    adders = ThreadPoolExecutor(4)
    ids = {k: v for b in adders.map(add, [["a2"], ["b1"], ["l1"]]) for k, v in b.items()}
    workers = {r: _worker(d, r) for r in plan}
    # l3's report cannot be written (a folder where the file goes): its item still completes
    (d / "results" / "l3" / "report.html").mkdir(parents=True)
    adding = [adders.submit(add, b) for b in [["a1", "l2"], ["b2"], ["a3", "a4"], ["l3"]]]

    # the test's own polling reads the queue in its process (as `lmee queue history/status
    # --json` do: one command a look would cost a core's second each, under two cores of rigs);
    # the commands themselves are asked at the end and once the abort is asked
    from lmee.lab.worker import status_of

    def _json(doc):
        return json.loads(json.dumps(doc, default=str))

    look = Queue(lab_queue, repo=REPO)         # (one open queue for the polls, not an open a poll)

    def ended(name):
        return [x for x in _json(look.history()) if x["id"] == ids[name]]

    def status(cli=False):
        if cli:
            st = json.loads(_lmee(d, "queue", "status", "--json").stdout)
        else:
            st = _json(status_of(look))
        return {r["rig"]: r for r in st["rigs"]}

    try:
        # kill -9 of sim-b's worker while its first (slow) item records, and of every process
        # of its item with it (its PC lost power: the acquisition's part file stays as it was;
        # a worker killed alone leaves Snakemake to finish the acquisition, SIGTERM being its
        # graceful stop): its lease expires
        runs = d / "results" / "b1" / "runs"
        _wait(lambda: list(runs.glob("*.part.mcap")), 120, "b1's run in progress")
        # (the item's processes carry the worker's token: its queue's local path, from the
        # worker's directory, and the item)
        item_pids = item_processes(f"{(d / queue_path(lab_queue)).resolve()}#{ids['b1']}")
        assert len(item_pids) >= 2, item_pids                 # (Snakemake and the acquisition)
        workers["sim-b"].kill()
        for pid in item_pids:
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)
        killed_at = time.time()
        workers["sim-b"].wait(10)
        # meanwhile, the abort of sim-a's slow item, from another process, by its id, once its
        # acquisition says a step (its part file exists before the first)
        st = _wait(lambda: (lambda s: s if ((s["current"] or {}).get("run") or {}).get("step") else None)(
            status()["sim-a"]), 120, "sim-a's acquisition under way")
        run = st["current"]["run"]
        # (far from its end: at 0.5 x the motors' speed, under a loaded suite, a2 once ended on its
        # own while the abort was on its way, and Snakemake removed the finished run it was killed over)
        assert st["current"]["item"] == ids["a2"] and 0 < run["step"] < run["total"] // 2, st
        _, from_other_pc = _lmee_elsewhere(d, "queue", "abort", str(ids["a2"]))
        st = status(cli=True)
        assert set(st) == {"sim-a", "sim-b", "sim-lab"}, st
        assert [w["pid"] for w in st["sim-a"]["workers"]] == [workers["sim-a"].pid] and st["sim-lab"]["workers"]
        a2 = _wait(lambda: ended("a2"), 30, "a2 aborted")
        assert a2[0]["status"] == "aborted" and "asked by" in a2[0]["message"]
        assert not from_other_pc or f"@{OTHER_PC}" in a2[0]["message"], a2        # (asked from the other PC)
        for f in adding:
            ids.update(f.result(timeout=120))
        adders.shutdown()
        b1 = _wait(lambda: ended("b1"), 30, "b1 interrupted by its expired lease")
        # ended (the queue's own time of it) within the lease and a few renewals of the kill,
        # though every other worker is busy with an item: each looks at the leases from its
        # lease thread (before, only between its items: 21 s here once under a loaded suite;
        # the proof on its own is test_lab_queue's, in one process)
        took = _seconds(b1[0]["ended"]) - killed_at
        assert 0 < took < 2 * float(LEASE) + 2, took
        assert b1[0]["status"] == "interrupted" and "stopped renewing its lease" in b1[0]["message"]
        # status for people, per rig: sim-b's worker gone, its item pending again at the front
        st = status()
        assert st["sim-b"]["workers"] == [] and st["sim-b"]["current"] is None
        assert st["sim-b"]["pending"] == [ids["b1"], ids["b2"]], st["sim-b"]
        with Queue(lab_queue, repo=REPO) as q:
            assert {q.get(i).rig for n, i in ids.items() if n[0] == "l"} == {"sim-lab"}
            assert {n: q.get(i).rig for n, i in ids.items() if n[0] != "l"} == \
                {n: r for r, its in plan.items() for n, _ in its if r != "sim-lab"}
        # sim-b's worker again: b1 recorded anew (the killed run kept aside), then b2
        workers["sim-b"] = _worker(d, "sim-b", "--until-empty")
        # a second worker for a rig (once the first serves it): refused in one line
        _wait(lambda: ("sim-b",) in {tuple(w["rigs"]) for w in look.workers() if w["alive"] and w["id"] > 3}, 60,
              "sim-b's worker registered again")
        second = _worker(d, "sim-b")
        out, _ = second.communicate(timeout=60)
        assert second.returncode == 2 and "a worker already serves rig sim-b" in out and out.count("\n") == 1, out
        for r in ("sim-a", "sim-lab"):
            _wait(lambda r=r: not look.items(("pending", "running"), [r]), 180, f"{r}'s items")
        out, _ = workers["sim-b"].communicate(timeout=180)
        assert workers["sim-b"].returncode == 0, out
        # (the killed workflow's lock cleared before b1's workflow started, not after a start on it)
        assert "cleared before the workflow started" in out, out
    finally:
        look.close()
        for w in workers.values():
            if w.poll() is None:
                w.send_signal(signal.SIGTERM)
                w.wait(30)
    # the aborted acquisition: the hand stopped and disabled (the last controlword to each drive,
    # RPDO1 0x200 + node, is 0: disable voltage), the partial run kept as failed, no stale
    # workflow lock (a3 ran after it in the same working directory)
    from lmee.runfile import RunReader

    failed = RunReader(d / "results" / "a2" / "runs" / "g2.4deg_r1.failed.mcap")
    msgs = list(failed.messages(["/rig/event"]))
    events = [m.data for m in msgs]
    assert events[-1]["kind"] == "run_failed" and "SIGTERM" in events[-1]["message"]
    # the hand stopped within 2 s of the abort asked on the other PC (the request's time in the
    # queue, the run's end in its file: one clock, this PC's)
    with Queue(lab_queue, repo=REPO) as q:
        asked = next(r for r in q.requests() if r["action"] == "abort" and r["item"] == ids["a2"])
    asked_s = _seconds(asked["time"])
    assert 0 < msgs[-1].log_time_ns / 1e9 - asked_s <= 2.0, (asked, msgs[-1].log_time_ns)
    last_cw = {}
    for m in failed.messages(["/can/frames"]):
        if m.data["direction"] == "tx" and m.data["arbitration_id"] in (0x201, 0x202):
            last_cw[m.data["arbitration_id"]] = int(m.data["data"][:4][2:4] + m.data["data"][:2], 16)
    assert last_cw == {0x201: 0x00, 0x202: 0x00}, last_cw
    assert not list((d / "wd-sim-a" / ".snakemake" / "locks").glob("*"))
    h = json.loads(_lmee(d, "queue", "history", "--json").stdout)
    report = Path(next(x["report"] for x in h if x["name"] == "b2")).read_text()
    assert report.lstrip().lower().startswith("<!doctype html") and "b2" in report and "Recorded only" in report
    l3 = next(x for x in h if x["name"] == "l3")
    assert l3["report"] is None and "the HTML report failed (see the log)" in l3["message"], l3
    assert (d / "results" / "l3" / "runs" / "g2.4deg_r1.mcap").is_file()
    done = sorted(x["name"] for x in h if x["status"] == "completed")
    assert done == sorted(["a1", "a3", "a4", "b1", "b2", "l1", "l2", "l3"]), h
    assert all(x["rig"] == {"a": "sim-a", "b": "sim-b", "l": "sim-lab"}[x["name"][0]] for x in h)
    assert len([x for x in h if x["name"] == "b1"]) == 2 and len(h) == 10                 # no attempt doubled
    assert "LockException" not in Path([x for x in h if x["name"] == "b1"][1]["log"]).read_text()
    # nothing of the killed item lost: the restarted worker's acquisition of b1 set the killed
    # run's part file aside as crashed (its data kept) and recorded the run anew
    runs = sorted(p.name for p in (d / "results" / "b1" / "runs").glob("g2.4deg_r1*.mcap"))
    assert runs == ["g2.4deg_r1.crashed.mcap", "g2.4deg_r1.mcap"], runs
