"""The lab under faults with real processes (issue 48): a worker stopped (SIGSTOP: a frozen
PC, a swap storm) past its lease while its item records, its attempt ended by another
worker's lease watch, then continued — its run stops at once by the abort path (the drives'
last controlwords disable voltage), it writes no outcome, and its item runs again once. On
the lab's PostgreSQL (a server of the test's own; SQLite where PostgreSQL is not installed).
The leases are 3 s here."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml

from queue_helpers import elsewhere, elsewhere_works, last_controlwords, sim_rig_file, wait_for

from lmee.lab.queue import Queue

REPO = Path(__file__).resolve().parents[1]
LEASE = 3.0


@pytest.fixture
def lab_db(tmp_path):
    from runs import postgres_bin, postgres_server

    if postgres_bin() is None and not os.environ.get("LMEE_REQUIRE_POSTGRES"):
        yield str(tmp_path / "q.sqlite")
        return
    yield from postgres_server(plain=True)


def _env(d: Path, url: str) -> dict:
    return {**os.environ, "LMEE_QUEUE": url, "LMEE_RIG_LOCK_DIR": str(d), "LMEE_QUEUE_LEASE_S": str(LEASE)}


def _worker(d: Path, url: str, rig: str, *extra, other_pc: bool = False) -> subprocess.Popen:
    cmd = [sys.executable, "-m", "lmee.cli", "queue", "run", "--rig", rig, "--no-rig-check", "--workdir",
           str(d / f"wd-{rig}"), *extra]
    return subprocess.Popen(elsewhere(*cmd) if other_pc else cmd, env=_env(d, url), stdin=subprocess.DEVNULL, cwd=d,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


@pytest.mark.slow
@pytest.mark.xdist_group("heavy-rigs")        # one at a time (tests/conftest.py)
def test_a_worker_stopped_past_its_lease_stops_its_run_writes_no_outcome_and_its_item_runs_again_once(
        tmp_path, lab_db):
    d = tmp_path
    rig = sim_rig_file(d, "sim-f", f"lmee-f-{os.getpid()}")
    cfg = {"campaign": "stalled", "results": str(d / "results"), "analysis": False, "grasp_angles_deg": [2.4],
           "repetitions": 1, "protocol_step_deg": 2.0, "frame_every_steps": 8, "rig": "lab", "rig_config": str(rig),
           "rig_set": {"sim.speed": 4, "sim.seed": 3}}
    (d / "stalled.yaml").write_text(yaml.safe_dump(cfg))
    p = subprocess.run([sys.executable, "-m", "lmee.cli", "queue", "add", str(d / "stalled.yaml")], env=_env(d, lab_db),
                       capture_output=True, text=True, timeout=60, cwd=d)
    assert p.returncode == 0, p.stderr
    iid = int(p.stdout)
    look = Queue(lab_db, repo=REPO)
    worker = _worker(d, lab_db, "sim-f", "--until-empty")
    # another rig's worker, idle, on another PC (its own hostname and pids: it cannot stop this
    # PC's processes): its lease watch ends the stalled attempt. Where this PC cannot make
    # another, none: the stalled worker finds its own lease gone as it wakes
    watcher = _worker(d, lab_db, "sim-idle", other_pc=True) if elsewhere_works() else None
    runs = d / "results" / "stalled" / "runs"
    try:
        wait_for(lambda: list(runs.glob("*.part.mcap")), 120, "the run recording")
        time.sleep(1.0)                                      # (a few steps into the run)
        os.kill(worker.pid, signal.SIGSTOP)
        stopped = time.monotonic()
        if watcher is not None:
            # the other worker's lease watch ends the attempt interrupted and puts the item back
            h = wait_for(lambda: look.history(iid), 3 * LEASE + 5, "attempt 1 interrupted by the lease watch")
            assert [(x["attempt"], x["status"]) for x in h] == [(1, "interrupted")], h
            assert "stopped renewing its lease" in h[0]["message"]
        time.sleep(max(0.0, LEASE + 0.5 - (time.monotonic() - stopped)))
        assert list(runs.glob("*.part.mcap")), "the run ended on its own while its worker was stopped"
        os.kill(worker.pid, signal.SIGCONT)
        woke = time.time()
        failed = wait_for(lambda: list(runs.glob("*.failed.mcap")), 30, "the stalled run stopped")[0]
        out, _ = worker.communicate(timeout=240)
    finally:
        if watcher is not None:
            look.control("stop", rigs=["sim-idle"])        # (a signal to unshare would not reach it)
        for w in (worker, watcher):
            if w is not None and w.poll() is None:
                w.send_signal(signal.SIGCONT)
                if w is worker:
                    w.send_signal(signal.SIGTERM)
                try:
                    w.wait(30)
                except subprocess.TimeoutExpired:
                    w.kill()
                    w.wait(10)
        look.close()
    assert worker.returncode == 0, out
    from lmee.runfile import RunReader

    r = RunReader(failed)
    events = [m for m in r.messages(["/rig/event"])]
    assert events[-1].data["kind"] == "run_failed" and "SIGTERM" in events[-1].data["message"], events[-1].data
    # stopped within a renewal period of its wake (the lease's sixth, 0.5 s) and the stop's own time
    took = events[-1].log_time_ns / 1e9 - woke
    print(f"the stalled run stopped {took:.2f} s after its worker woke")
    assert 0 < took < LEASE / 6 + 1.5, took
    assert last_controlwords(failed) == {0x201: 0x00, 0x202: 0x00}
    # one line of the worker about it, naming the attempt and why; no outcome of attempt 1 written
    lost = [x for x in out.splitlines() if "the lease is lost" in x]
    assert len(lost) == 1 and f"item {iid} (stalled), attempt 1" in lost[0] and "no renewal landed" in lost[0], out
    assert "Traceback" not in out, out
    print(out)
    with Queue(lab_db, repo=REPO) as q:
        h = q.history(iid)
        assert [(x["attempt"], x["status"]) for x in h] == [(1, "interrupted"), (2, "completed")], h
        assert q.get(iid).status == "completed"
        # the fenced attempt's run file linked to it, the next attempt's to that one
        assert [(Path(x["path"]).name, x["state"]) for x in q.attempt_runs(h[0]["attempt_id"])] == \
            [(failed.name, "failed")]
        assert ("g2.4deg_r1.mcap", "completed") in \
            [(Path(x["path"]).name, x["state"]) for x in q.attempt_runs(h[1]["attempt_id"])]
        t1, t2 = (_s(h[0]["ended"]), _s(h[1]["started"]))
        assert t2 > t1                                           # no two attempts of the item overlap
    assert (runs / "g2.4deg_r1.mcap").is_file()


def _s(iso: str) -> float:
    from datetime import datetime

    return datetime.strptime(iso, "%Y-%m-%dT%H:%M:%S.%f%z").timestamp()
