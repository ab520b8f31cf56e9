"""The queue worker running real campaigns (the workflow on the simulated rig): order,
failure policies and retries, abort during acquisition, kill -9 of the worker."""

from __future__ import annotations

import json
import os
import signal
import time
from pathlib import Path

import pytest
import yaml

from lmee.lab.queue import Queue
from lmee.runfile import RunReader
from queue_helpers import history as _history, lmee as _lmee, run_status as _run_status, worker as _worker



def _campaign(d: Path, name: str, angles=(2.4, 7.2), file: str | None = None, **extra) -> Path:
    """A recording campaign (analysis: false): what the worker does with an item — order,
    policies, signals, the rig — needs its acquisition only; the analysis a finished item runs
    is the workflow's, tested in test_workflow.py."""
    cfg = {"campaign": name, "results": str(d / "results"), "rig": "sim", "analysis": False,
           "rig_set": {"sim.speed": 200, "can.channel": f"lmee-q-{name}-{os.getpid()}", "sim.seed": 3,
                       **extra.pop("rig_set", {})},
           "grasp_angles_deg": list(angles), "repetitions": 1, "protocol_step_deg": 2.0, "frame_every_steps": 2,
           **extra}
    p = d / (file or f"{name}.yaml")
    p.write_text(yaml.safe_dump(cfg))
    return p


def _wait(cond, timeout=120, what="condition"):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        v = cond()
        if v:
            return v
        time.sleep(0.2)
    raise AssertionError(f"timed out waiting for {what}")


def _status(d: Path) -> dict:
    return json.loads(_lmee(d, "queue", "status", "--json").stdout)


@pytest.mark.slow
def test_failure_policies_and_retries(tmp_path):
    """A drive that never answers fails the item at the preflight (`lmee rig check`, before
    any job): continue with one retry runs it twice and goes on; the next item under stop
    halts the worker and is at the front again."""
    silent = {"rig_set": {"sim.faults": "{silent_nodes: [2]}"}}
    a = _campaign(tmp_path, "fail-a", angles=(4.8,), **silent)
    b = _campaign(tmp_path, "fail-b", angles=(4.8,), **silent)
    ia = int(_lmee(tmp_path, "queue", "add", str(a), "--on-failure", "continue", "--retries", "1").stdout)
    ib = int(_lmee(tmp_path, "queue", "add", str(b)).stdout)
    w = _worker(tmp_path, "--until-empty")
    out, _ = w.communicate(timeout=180)
    assert w.returncode == 1, out
    h = _history(tmp_path)
    assert [(x["id"], x["status"]) for x in h] == [(ia, "failed"), (ia, "failed"), (ib, "failed")]
    # attempts are counted per item; each end is one line of the worker's, with the time taken
    assert [x["attempt"] for x in h] == [1, 2, 1]
    for item, n in ((ia, 1), (ia, 2), (ib, 1)):
        assert f"item {item} (fail-{'a' if item == ia else 'b'}), attempt {n}: failed in " in out, out
    text = _lmee(tmp_path, "queue", "history").stdout
    assert f"item {ia}, attempt 2" in text and "exit None" not in text
    assert all(x["failed_jobs"] == [] and "rig check failed: node 2 (left) answers: no answer" in x["message"]
               for x in h)
    assert "retrying" in h[0]["message"] and "policy stop" in h[2]["message"]
    assert not (tmp_path / "results").exists()                       # nothing ran
    pending = json.loads(_lmee(tmp_path, "queue", "list", "--json").stdout)
    assert [(p["id"], p["status"]) for p in pending] == [(ib, "pending")]
    log = Path(h[0]["log"]).read_text()
    assert "FAIL  node 2 (left) answers" not in log and '"name": "node 2 (left) answers"' in log   # the check's JSON


@pytest.mark.slow
def test_items_in_order_kill_9_resumes_abort_stops_the_hand(tmp_path):
    q = tmp_path / "q.sqlite"
    slow = {"rig_set": {"sim.speed": 5}}              # ~8 s per run: time to look and to abort
    c1 = _campaign(tmp_path, "c1", rig_set={"sim.speed": 20})      # ~4 s per run: time to look and to kill
    i1 = int(_lmee(tmp_path, "queue", "add", str(c1)).stdout)
    w1 = _worker(tmp_path)
    c2 = _campaign(tmp_path, "c2", angles=(4.8,))
    i2 = int(_lmee(tmp_path, "queue", "add", str(c2)).stdout)          # queued while the worker runs
    runs1 = tmp_path / "results" / "c1" / "runs"
    done = lambda: [p for p in runs1.glob("g*deg_r1.mcap") if ".part" not in p.name]   # noqa: E731
    first = _wait(lambda: next(iter(done()), None), what="the first run file")       # (in Snakemake's order)
    second = "g2.4deg_r1" if first.name.startswith("g7.2") else "g7.2deg_r1"
    _wait(lambda: _run_status(tmp_path).get("run_id") == second and _run_status(tmp_path).get("step", 0) > 5,
          what="the second run in acquisition")
    st = _status(tmp_path)
    assert st["worker"]["pid"] == w1.pid and st["current"]["item"] == i1, st
    assert st["current"]["run"]["run_id"] == second and 0 < st["current"]["run"]["step"] < st["current"]["run"]["total"]
    before = (first.stat().st_ino, first.stat().st_mtime_ns)
    os.kill(w1.pid, signal.SIGKILL)
    w1.wait(10)
    # the next worker: c1 interrupted and re-queued at the front, then c1 and c2 complete in order
    w2 = _worker(tmp_path, "--until-empty")
    out, _ = w2.communicate(timeout=300)
    assert w2.returncode == 0, out
    h = _history(tmp_path)
    assert [(x["id"], x["status"]) for x in h] == [(i1, "interrupted"), (i1, "completed"), (i2, "completed")], h
    assert "worker (pid" in h[0]["message"]
    # each end one line: interrupted (attempt 1) after its time; completed (attempt 2) with the report
    assert f"item {i1} (c1), attempt 1: interrupted after " in out, out
    assert f"item {i1} (c1), attempt 2: completed in " in out and f"; report {h[1]['report']}" in out, out
    assert f"item {i2} (c2), attempt 1: completed in " in out, out
    assert (first.stat().st_ino, first.stat().st_mtime_ns) == before          # not re-recorded
    assert (runs1 / f"{second}.mcap").exists()
    for x, name in zip(h[1:], ("c1", "c2")):
        html = Path(x["report"]).read_text()
        assert html.lstrip().lower().startswith("<!doctype html")
        assert name in html and "Recorded only" in html
    with Queue(q) as qq:
        assert qq.integrity() == "ok"

    # abort during acquisition: the hand stopped and disabled, the partial run kept, the lock
    # released; the next item (the same campaign) needs no --unlock and records the run anew
    c3 = _campaign(tmp_path, "c3", angles=(4.8,), **slow)
    i3 = int(_lmee(tmp_path, "queue", "add", str(c3)).stdout)
    c3_fast = _campaign(tmp_path, "c3", angles=(4.8,), file="c3-fast.yaml")    # the same campaign, usual speed
    i4 = int(_lmee(tmp_path, "queue", "add", str(c3_fast), "--name", "c3-again").stdout)
    w3 = _worker(tmp_path, "--until-empty")
    _wait(lambda: _run_status(tmp_path).get("run_id") == "g4.8deg_r1" and _run_status(tmp_path).get("step", 0) > 20
          and _run_status(tmp_path).get("state") == "running", what="acquisition under way")
    _lmee(tmp_path, "queue", "abort")
    out, _ = w3.communicate(timeout=300)
    assert w3.returncode == 0, out
    h = _history(tmp_path)[-2:]
    assert [(x["id"], x["status"]) for x in h] == [(i3, "aborted"), (i4, "completed")], h
    assert f"item {i3} (c3), attempt 1: aborted in " in out, out
    runs3 = tmp_path / "results" / "c3" / "runs"
    failed = runs3 / "g4.8deg_r1.failed.mcap"
    assert failed.exists() and (runs3 / "g4.8deg_r1.mcap").exists()
    r = RunReader(failed)
    events = [m.data for m in r.messages(["/rig/event"])]
    assert events[-1]["kind"] == "run_failed" and "SIGTERM" in events[-1]["message"]
    # the last controlwords the master sent each drive (RPDO1, 0x200 + node): disable voltage
    last_cw = {}
    for m in r.messages(["/can/frames"]):
        d = m.data
        if d["direction"] == "tx" and d["arbitration_id"] in (0x201, 0x202):
            last_cw[d["arbitration_id"]] = int(d["data"][:4][2:4] + d["data"][:2], 16)
    assert last_cw == {0x201: 0x00, 0x202: 0x00}, last_cw
    assert (tmp_path / "wd" / ".snakemake").is_dir() and not list((tmp_path / "wd" / ".snakemake" / "locks").glob("*"))
