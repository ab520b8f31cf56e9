"""Adaptive campaigns run by the queue's worker on the simulated rig (issue 25): the worker
records, identifies, designs and queues the next step at the front until the budget is spent
or the target is met; an abort between steps stops the chain with nothing lost, and queuing
the campaign again goes on from its runs. The campaign drives a lab's own rig file (`rig: lab`,
a `lab-2.yaml` whose kind is sim, its own bus), checked by the worker before each item. The
target's decision (met only on an interval with the model error in it) is tested on its own in
test_adaptive.py; here the chain ends on the budget, through the same decision path."""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

import pandas as pd
import pytest
import yaml

from lmee.campaign import plan_runs
from lmee.lab.queue import Queue
from lmee.runfile import RunReader
from queue_helpers import history as _history, lmee as _lmee, run_status as _run_status, sim_rig_file, worker

REPO = Path(__file__).resolve().parents[1]


def _campaign(d: Path, name: str, **extra) -> Path:
    """Two runs at coarse steps on a twin whose hand is not config/hand.yaml's (L 83.5 mm);
    the analysis trimmed to what a step needs (no bootstrap, a 3-point sensitivity)."""
    cfg = {"campaign": name, "results": str(d / "results"), "params": str(REPO / "config" / "hand.yaml"),
           "rig": "sim", "rig_set": {"sim.speed": 50, "can.channel": f"lmee-ad-{name}-{os.getpid()}", "sim.seed": 3,
                                     "sim.twin_hand": "{L_mm: 83.5}"},
           "grasp_angles_deg": [2.4, 7.2], "repetitions": 1, "protocol_step_deg": 2.0, "frame_every_steps": 2,
           "identify": {"bootstrap": 0}, "sensitivity": {"points": 3}, **extra}
    p = d / f"{name}.yaml"
    p.write_text(yaml.safe_dump(cfg))
    return p


@pytest.mark.slow
@pytest.mark.xdist_group("heavy-rigs")        # one at a time (tests/conftest.py)
def test_an_adaptive_campaign_stops_on_its_budget_and_survives_an_abort_between_steps(tmp_path):
    rig = sim_rig_file(tmp_path, "lab-2", "lmee-lab2")
    c = _campaign(tmp_path, "ad", rig="lab", rig_config=str(rig))
    add = ["queue", "add", str(c), "--adaptive", "--target", "hand.L_mm=1.0", "--max-runs", "3",
           "--candidates", "grasp_angle_deg=2.4:9.6:2.4 rotation_deg=20:25:5"]
    first = int(_lmee(tmp_path, *add).stdout)
    w = worker(tmp_path, "--until-empty")
    # step 1 (2 runs) ends by queuing step 2 at the front: the run the design chose, a 25 deg
    # rotation (within the rig's -25..35 deg joints); abort while step 2 records it
    deadline = time.monotonic() + 400       # (~35 s alone; 150 s once passed by in a loaded CI run)
    while True:
        assert time.monotonic() < deadline and w.poll() is None, "step 2's run never started"
        with Queue(tmp_path / "q.sqlite") as q:
            child = q.items(("pending", "running"))
            planned = [r.run_id for r in plan_runs(child[0].config)] if child and child[0].id == first + 1 else []
        st = _run_status(tmp_path)
        # the designed run recording, and far from its end (a run that ended says state done)
        if planned and st.get("run_id") == planned[-1] and st.get("state") == "running" and \
                2 <= st.get("step", 0) <= st.get("total", 0) // 2:
            break
        time.sleep(0.1)
    designed = planned[-1]
    assert designed.startswith("g") and designed.endswith("deg_rot25_r1"), designed
    with Queue(tmp_path / "q.sqlite") as q:             # what lmee queue abort asks, without its start-up
        q.control("abort")
    out, _ = w.communicate(timeout=120)
    assert w.returncode == 0, out
    h = _history(tmp_path)
    assert [(x["id"], x["status"]) for x in h] == [(first, "completed"), (first + 1, "aborted")], h
    step1 = h[0]["adaptive"]
    assert step1["step"] == 1 and step1["decision"] == "next" and step1["child"] == first + 1
    assert step1["runs"] == 2 and step1["unmet"] == ["hand.L_mm"]
    assert step1["proposed"] == [{"grasp_angle_deg": float(designed[1:designed.index("deg")]), "rotation_deg": 25.0}]
    assert set(step1["achieved"]) == set(step1["predicted"]) == {"hand.L_mm", "hand.d_fi_mm"}
    assert Path(step1["fit"]).is_file() and Path(step1["design"]).is_file()       # each step's fit is kept
    assert h[1]["parent"] == first and h[1]["adaptive"] is None
    runs = tmp_path / "results" / "ad" / "runs"
    assert (runs / f"{designed}.failed.mcap").exists() and not (runs / f"{designed}.mcap").exists()
    kept = {p.name: p.stat().st_mtime_ns for p in runs.glob("g*_r1.mcap")}
    assert set(kept) == {"g2.4deg_r1.mcap", "g7.2deg_r1.mcap"}

    # queued again: its runs are not recorded again; the same design, then the budget ends it
    again = int(_lmee(tmp_path, *add).stdout)
    w = worker(tmp_path, "--until-empty", "--no-rig-check")
    out, _ = w.communicate(timeout=240)
    assert w.returncode == 0, out
    h = _history(tmp_path)[2:]
    assert [(x["id"], x["status"]) for x in h] == [(again, "completed"), (again + 1, "completed")], h
    assert h[0]["adaptive"]["proposed"] == step1["proposed"] and h[0]["adaptive"]["child"] == again + 1
    last = h[1]["adaptive"]
    assert last["decision"] == "budget" and last["runs"] == 3 and last["child"] is None
    assert "the campaign ends: the run budget is spent (3 of 3 runs)" in h[1]["message"]
    assert {p.name: p.stat().st_mtime_ns for p in runs.glob("g[27]*_r1.mcap")} == kept
    assert RunReader(runs / f"{designed}.mcap").scan().metadata["run"]["rotation_deg"] == 25.0
    fit = json.loads((tmp_path / "results" / "ad" / "fit.json").read_text())
    assert sorted(fit["fit"]["per_run"]) == sorted(["g2.4deg_r1", "g7.2deg_r1", designed])    # refitted on all three
    assert fit["provenance"]["rig"] == "lab" and fit["provenance"]["simulated"] is True
    # the paper's figures and claims compare only the paper's protocol
    compared = pd.read_csv(tmp_path / "results" / "ad" / "comparison.csv")
    assert designed not in set(compared["run"]) and {"g2.4deg_r1", "g7.2deg_r1"} <= set(compared["run"])
    html = Path(h[1]["report"]).read_text()
    assert "Adaptive campaign" in html and (tmp_path / "results" / "ad" / "adaptive.png").stat().st_size > 10_000
    with Queue(tmp_path / "q.sqlite") as q:
        assert q.get(again + 1).config["adaptive"]["history"][0]["runs"] == 2 and q.integrity() == "ok"
        assert q.items(("pending", "running")) == []
