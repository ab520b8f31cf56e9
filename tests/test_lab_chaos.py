"""The lab under faults with real processes (issue 48): a worker stopped (SIGSTOP: a frozen
PC, a swap storm) past its lease while its item records, its attempt ended by another
worker's lease watch, then continued — its run stops at once by the abort path (the drives'
last controlwords disable voltage), it writes no outcome, and its item runs again once. On
the lab's PostgreSQL (a server of the test's own; SQLite where PostgreSQL is not installed).
The leases are 3 s here."""

from __future__ import annotations

import contextlib

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml

from queue_helpers import elsewhere, elsewhere_works, fill, last_controlwords, sim_rig_file, wait_for

from lmee.lab.queue import Queue

REPO = Path(__file__).resolve().parents[1]
LEASE = 3.0


@pytest.fixture
def pg():
    """A PostgreSQL server of the test's own, restarted by it (skipped where PostgreSQL is not
    installed; on CI, LMEE_REQUIRE_POSTGRES, a failure)."""
    from runs import postgres_servers

    yield from postgres_servers()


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


@pytest.mark.slow
def test_a_run_goes_on_through_postgresql_restarts_and_its_attempt_completes_once(tmp_path, pg):
    """``pg_ctl restart -m fast`` and ``-m immediate`` while a worker records: a delay, nothing
    more — the run goes on (it never waits on the database), the renewals ride through, the
    attempt completes, the only one."""
    d = tmp_path
    url = pg.url.replace("postgresql+psycopg://", "postgresql://")
    rig = sim_rig_file(d, "sim-r", f"lmee-r-{os.getpid()}")
    cfg = {"campaign": "restarts", "results": str(d / "results"), "analysis": False, "grasp_angles_deg": [2.4],
           "repetitions": 1, "protocol_step_deg": 2.0, "frame_every_steps": 8, "rig": "lab",
           "rig_config": str(rig), "rig_set": {"sim.speed": 6, "sim.seed": 3}}
    with Queue(url, repo=REPO) as q:
        iid = q.add(cfg, str(d / "restarts.yaml"))
    worker = _worker(d, url, "sim-r", "--until-empty")
    runs = d / "results" / "restarts" / "runs"
    try:
        wait_for(lambda: list(runs.glob("*.part.mcap")), 120, "the run recording")
        pg.pg_ctl("restart", "-m", "fast")
        time.sleep(1.0)
        assert list(runs.glob("*.part.mcap")), "the run ended before the second restart"
        pg.pg_ctl("restart", "-m", "immediate")
        out, _ = worker.communicate(timeout=180)
    finally:
        if worker.poll() is None:
            worker.send_signal(signal.SIGTERM)
            worker.wait(30)
    assert worker.returncode == 0, out
    with Queue(url, repo=REPO) as q:
        h = q.history(iid)
    assert [(x["attempt"], x["status"]) for x in h] == [(1, "completed")], h
    assert (runs / "g2.4deg_r1.mcap").is_file() and not list(runs.glob("*.failed.mcap"))
    assert "the lease is lost" not in out and "Traceback" not in out, out


def _s(iso: str) -> float:
    from datetime import datetime

    return datetime.strptime(iso, "%Y-%m-%dT%H:%M:%S.%f%z").timestamp()


@contextlib.contextmanager
def small_filesystem(where: Path, size: str):
    """A real small filesystem at ``where``: a tmpfs of ``size`` mounted by the test (root), and
    unmounted after; skipped with the reason where mounting is not allowed — a failure on CI."""
    where.mkdir(parents=True, exist_ok=True)
    p = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(where)], capture_output=True,
                       text=True, timeout=30)
    if p.returncode != 0:
        why = f"cannot mount a tmpfs here ({(p.stderr.strip() or 'mount failed').splitlines()[-1]})"
        if os.environ.get("CI"):
            pytest.fail(f"{why}; CI runs as root and must test a full disk")
        pytest.skip(why)
    try:
        yield where
    finally:
        subprocess.run(["umount", "-l", str(where)], capture_output=True, timeout=30)


@pytest.mark.slow
def test_a_full_disk_fails_its_attempt_in_one_line_keeps_the_recording_and_pauses_the_rig(tmp_path):
    """The rig's runs on a 32 MB filesystem; another process fills it while the first run
    records: the hand stopped and disabled, the part file recoverable, the attempt failed with
    ``disk full: PATH (N MB free)``, the rig paused with a notification (its next item waits);
    space freed and the rig resumed, the campaign goes on with its missing runs. Then a
    campaign that cannot fit is refused before anything records, in one line."""
    from lmee.diskspace import DISK_FULL_RE

    d = tmp_path
    url = str(d / "q.sqlite")
    rig = sim_rig_file(d, "sim-d", f"lmee-d-{os.getpid()}")
    runs = d / "results" / "full" / "runs"

    def campaign(name, angles, speed):
        cfg = {"campaign": name, "results": str(d / "results"), "analysis": False, "grasp_angles_deg": angles,
               "repetitions": 1, "protocol_step_deg": 2.0, "frame_every_steps": 8, "rig": "lab",
               "rig_config": str(rig), "rig_set": {"sim.speed": speed, "sim.seed": 3}}
        (d / f"{name}.yaml").write_text(yaml.safe_dump(cfg))
        return str(d / f"{name}.yaml")

    def lmee(*args):
        p = subprocess.run([sys.executable, "-m", "lmee.cli", *args], env=_env(d, url), capture_output=True, text=True,
                           timeout=120, cwd=d)
        assert p.returncode == 0, (args, p.stdout, p.stderr)
        return p.stdout

    with small_filesystem(runs, "32m"):
        iid = int(lmee("queue", "add", campaign("full", [2.4, 7.2], 6)))
        nxt = int(lmee("queue", "add", campaign("next", [2.4], 200)))
        lmee("queue", "notify", "--command", f"echo \"$LMEE_STATUS $LMEE_MESSAGE\" >> {d / 'notified.txt'}")
        worker = _worker(d, url, "sim-d")
        look = Queue(url, repo=REPO)
        try:
            wait_for(lambda: list(runs.glob("*.part.mcap")), 120, "the first run recording")
            time.sleep(1.5)                                   # (some of its moves recorded)
            filler = fill(runs)
            h = wait_for(lambda: look.history(iid), 60, "the attempt failed on the full disk")
            wait_for(lambda: "sim-d" in look.paused_rigs(), 10, "the rig paused")
            time.sleep(1.0)
            assert look.get(nxt).status == "pending" and look.history(nxt) == []      # (its next item waits)
            # the run the disk stopped (the first, or on a loaded PC the second) and its log, before
            # the next attempt's job writes it anew
            parts = list(runs.glob("*.part.mcap"))
            assert len(parts) == 1, parts
            stopped = parts[0].name.removesuffix(".part.mcap")
            acq = (d / "results" / "full" / "logs" / "acquire" / f"{stopped}.log").read_text()
            filler.unlink()
            lmee("queue", "resume", "--rig", "sim-d")
            wait_for(lambda: look.get(nxt).status == "completed", 120, "the rig going on after its resume")
            look.control("stop", rigs=["sim-d"])
            out, _ = worker.communicate(timeout=60)
        finally:
            if worker.poll() is None:
                worker.send_signal(signal.SIGTERM)
                worker.wait(30)
            look.close()
        assert worker.returncode == 0, out
        h = Queue(url, repo=REPO).history(iid)
        assert [x["status"] for x in h] == ["failed", "completed"], h
        m = DISK_FULL_RE.search(h[0]["message"])
        assert m and Path(m["path"]) == runs and m["mb"] == "0", h[0]["message"]
        assert "the rig sim-d is paused" in h[0]["message"] and "lmee queue resume --rig sim-d" in h[0]["message"]
        assert h[0]["message"].count("\n") == 0
        # the hand's own word in the run's log (the run file could take no more), the part kept
        # and read by lmee recover, then set aside by the next attempt, which recorded the run anew
        assert "the hand is disabled: node 1 SWITCH ON DISABLED, node 2 SWITCH ON DISABLED" in acq, acq[-3000:]
        assert "disk full: " in acq and "Traceback" not in acq, acq[-3000:]
        names = sorted(p.name for p in runs.glob("*.mcap"))
        assert names == sorted(["g2.4deg_r1.mcap", "g7.2deg_r1.mcap", f"{stopped}.crashed.mcap"]), names
        p = subprocess.run([sys.executable, "-m", "lmee.cli", "recover", str(runs / f"{stopped}.crashed.mcap"), "-o",
                            str(d / "fixed.mcap")], capture_output=True, text=True, timeout=60)
        assert p.returncode == 3 and "input was unfinished" in p.stdout, (p.stdout, p.stderr)   # (3: a tail lost)
        from lmee.runfile import RunReader

        assert len(list(RunReader(d / "fixed.mcap").messages(["/hand/joint_state"]))) > 0
        with Queue(url, repo=REPO) as q:
            asked = [r for r in q.requests() if r["action"] == "pause" and r["rig"] == "sim-d"]
            assert asked and asked[0]["asked_by"].endswith("(disk full)"), asked
        notified = (d / "notified.txt").read_text()
        assert "failed disk full: " in notified, notified
        # a campaign that cannot fit: refused before anything records, the rig paused
        fill(runs)
        big = int(lmee("queue", "add", campaign("full", [2.4, 4.8, 6.0], 200)))
        w = _worker(d, url, "sim-d")
        try:
            h = wait_for(lambda: Queue(url, repo=REPO).history(big), 60, "the refusal")
        finally:
            Queue(url, repo=REPO).control("stop", rigs=["sim-d"])
            out, _ = w.communicate(timeout=60)
        assert h[0]["status"] == "failed" and "nothing was recorded" in h[0]["message"], h
        assert "its runs need about 2 runs, " in h[0]["message"] and "measured on g" in h[0]["message"], h
        assert not list(runs.glob("g4.8*")) and not list(runs.glob("g6.0*"))
