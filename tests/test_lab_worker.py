"""The queue worker running real campaigns (the workflow on the simulated rig): failure
policies and retries. Order, kill -9 of a worker, abort during acquisition and status are
tests/test_lab_rigs.py's, with a worker per rig."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest
import yaml

from queue_helpers import history as _history, lmee as _lmee, worker as _worker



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
    # the logs are named as history numbers the attempts
    assert [Path(x["log"]).name for x in h] == [f"item{ia}-attempt1.log", f"item{ia}-attempt2.log",
                                                 f"item{ib}-attempt1.log"]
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
