"""Adaptive campaigns (issue 25): a step's decision (lmee.analysis.adaptive), the queue's
record of it (one transaction), ``lmee queue add --adaptive``, and the worker's design step
stopped by an abort. The campaigns on the simulated rig are in test_adaptive_rig.py."""

from __future__ import annotations

import json
import math
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml
from scipy import stats

from lmee.analysis import adaptive as A
from lmee.campaign import plan_runs, validate_campaign
from lmee.lab.queue import Queue

REPO = Path(__file__).resolve().parents[1]
SCHEMA = REPO / "workflow" / "schemas" / "config.schema.yaml"
SPEC = {"targets": {"hand.L_mm": 0.2}, "max_runs": 8, "batch": 1, "min_gain": 0.01, "history": []}


def _fit(L=(81.9, 82.1), dfi=(9.0, 11.0), k=3, tau=None, not_determined=None):
    """A fit document: the reported intervals, and the between-runs spread of ``k`` runs."""
    fit = {"keys": ["hand.L_mm", "hand.d_fi_mm"], "estimate": {"hand.L_mm": sum(L) / 2, "hand.d_fi_mm": sum(dfi) / 2},
           "ci": {"hand.L_mm": list(L), "hand.d_fi_mm": list(dfi)},
           "ci_jacobian": {"hand.L_mm": list(L), "hand.d_fi_mm": list(dfi)},
           "correlation": [[1.0, 0.0], [0.0, 1.0]], "not_determined": not_determined or {},
           "between_runs": ({"hand.L_mm": {"tau": tau, "k": k}, "hand.d_fi_mm": {"tau": 0.0, "k": k}}
                            if tau is not None else {}),
           "goodness": {"reduced": 1.0, "noise_mm": 0.1, "noise_deg": 0.2}}
    return {"fit": fit}


def _design(now_L=0.1, after_L=0.05, angles=(9.6,), model_error=None):
    return {"half_width_now": {"hand.L_mm": now_L, "hand.d_fi_mm": 1.0},
            "proposed": [{"grasp_angle_deg": g, "half_width_after": {"hand.L_mm": after_L, "hand.d_fi_mm": 0.9}}
                         for g in angles],
            "model_error": model_error or {}, "model_error_after": {}}


def test_a_target_is_met_only_on_an_interval_with_the_model_error_in_it():
    narrow = _fit(L=(81.99, 82.01))                     # ±0.01, well within ±0.2
    assert A.decide(narrow, SPEC, runs=2).decision == "design"          # two runs: the camera's interval only
    step = A.decide(narrow, SPEC, runs=3)
    assert step.decision == "target" and step.unmet == [] and "every target met after 3 runs" in step.reason
    # narrow, but the fit says it does not determine it (e.g. at a search bound): not met
    nd = _fit(L=(81.99, 82.01), not_determined={"hand.L_mm": "stopped at the search bound"})
    assert A.decide(nd, SPEC, runs=5).unmet == ["hand.L_mm"]
    assert A.decide(_fit(L=(81.0, 83.0)), SPEC, runs=3).decision == "design"           # ±1 > ±0.2


def test_the_budget_then_the_gain_decide_when_targets_are_not_met():
    wide = _fit(L=(81.0, 83.0))
    step = A.decide(wide, SPEC, runs=8)
    assert step.decision == "budget" and "8 of 8 runs" in step.reason and step.unmet == ["hand.L_mm"]
    # a design that halves the camera's half-width: the achieved one predicted halved, queued next
    roomy = {**SPEC, "max_runs": 20}
    step = A.decide(wide, roomy, runs=3, design=_design(0.1, 0.05))
    assert step.decision == "next" and step.proposed == [9.6]
    assert step.predicted["hand.L_mm"] == pytest.approx(0.5) and step.gain == pytest.approx(0.5)
    # the same design with 5 runs left: each adds 3x the information so far (±1 -> ±0.5), so
    # five such steps reach ±1/√16 = ±0.25, not ±0.2: out of reach, said before spending them
    step = A.decide(wide, SPEC, runs=3, design=_design(0.1, 0.05))
    assert step.decision == "out-of-reach" and "hand.L_mm at ±0.25 (target ±0.2)" in step.reason
    assert A.reachable(1.0, 0.5, 5) == pytest.approx(0.25) and A.reachable(1.0, 0.5, 0) == 1.0
    # a design that barely helps: negligible gain, and the model error named where it decides
    step = A.decide(wide, roomy, runs=3, design=_design(0.1, 0.0995, model_error={"hand.L_mm": "τ = 1"}))
    assert step.decision == "no-gain" and "at most 0.5 %" in step.reason
    assert "the model error, not the camera, decides hand.L_mm" in step.reason
    assert A.decide(wide, roomy, runs=3, design=_design(angles=())).decision == "no-gain"


def test_a_measured_model_error_shrinks_only_as_the_random_effects_interval_does():
    """With τ > 0 the reported interval is the runs' spread: one more run of four shrinks it by
    t(4)/t(3)·√(4/5), however much the camera's information grows."""
    fit = _fit(L=(81.0, 83.0), k=4, tau=0.5)["fit"]
    pred = A.predicted_half_widths({"hand.L_mm": 1.0, "hand.d_fi_mm": 1.0}, _design(0.1, 0.01), fit)
    want = stats.t.ppf(0.975, 4) / stats.t.ppf(0.975, 3) * math.sqrt(4 / 5)
    assert pred["hand.L_mm"] == pytest.approx(want, rel=1e-12)
    assert pred["hand.d_fi_mm"] == pytest.approx(0.9)                     # τ = 0: the camera's shrink


def test_the_next_step_is_the_same_campaign_with_the_runs_added():
    cfg = validate_campaign({"campaign": "ad", "grasp_angles_deg": [2.4, 9.6], "adaptive": dict(SPEC)}, SCHEMA)
    before = [r.run_id for r in plan_runs(cfg)]
    step = A.decide(_fit(L=(81.0, 83.0)), cfg["adaptive"], runs=2, design=_design(angles=(9.6, 4.8)))
    nxt = validate_campaign(A.next_config(cfg, step, {"hand.L_mm": 82.0}), SCHEMA)
    after = [r.run_id for r in plan_runs(nxt)]
    assert after[:2] == before and after[2:] == ["g9.6deg_r2", "g4.8deg_r1"]    # the recorded runs keep their ids
    h = nxt["adaptive"]["history"]
    assert len(h) == 1 and h[0]["runs"] == 2 and h[0]["predicted_runs"] == 4 and h[0]["proposed"] == [9.6, 4.8]
    assert cfg["adaptive"]["history"] == [] and "added_runs" not in cfg      # the step's own config unchanged


@pytest.mark.parametrize("bad, message", [
    ({"adaptive": {"targets": {"hand.a_mm": 0.1}, "max_runs": 9}}, "adaptive.targets.hand.a_mm: not a fitted"),
    ({"adaptive": {"targets": {"hand.L_mm": 0.1}, "max_runs": 1}}, "fewer than the campaign already plans (2)"),
    ({"adaptive": {"targets": {"hand.L_mm": -1}, "max_runs": 9}}, "adaptive.targets.hand.L_mm"),
    ({"adaptive": {"targets": {"hand.L_mm": 0.1}, "max_runs": 9}, "analysis": False}, "not with archive or analysis"),
])
def test_a_wrong_adaptive_campaign_is_refused_naming_the_key(bad, message):
    from lmee.errors import ConfigError
    with pytest.raises(ConfigError, match=message.replace("(", r"\(").replace(")", r"\)")):
        validate_campaign({"campaign": "ad", "grasp_angles_deg": [2.4, 7.2], **bad}, SCHEMA)


def _item(q: Queue, cfg: dict) -> tuple:
    iid = q.add(cfg, "c.yaml")
    return q.get(iid), q.start(iid, 1)


def test_a_step_its_record_and_its_child_land_in_one_transaction(tmp_path):
    cfg = {"campaign": "ad", "adaptive": dict(SPEC)}
    with Queue(tmp_path / "q.sqlite") as q:
        other = q.add({"campaign": "other"}, "o.yaml")
        item, attempt = _item(q, cfg)
        # a step whose record cannot be stored: nothing of it lands, the attempt stays running
        with pytest.raises(TypeError):
            q.finish_step(item, attempt, {"bad": object()}, "m", None, {**cfg, "added_runs": [9.6]}, "ad step 2")
        assert q.get(item.id).status == "running" and [i.id for i in q.items(("pending",))] == [other]
        assert q.steps() == []
        applied, child = q.finish_step(item, attempt, {"step": 1, "decision": "next"}, "completed; adaptive step 1",
                                       "r.html", {**cfg, "added_runs": [9.6]}, "ad step 2")
        assert applied
        assert q.next_pending().id == child and q.get(child).parent_id == item.id     # at the front, linked
        assert q.get(child).config["added_runs"] == [9.6] and q.get(child).name == "ad step 2"
        h = q.history()
        assert h[-1]["adaptive"] == {"step": 1, "decision": "next", "child": child} and h[-1]["report"] == "r.html"
        assert q.steps(item.id)[0]["child"] == child
        # the last step: completed, no child
        item2, attempt2 = q.get(child), q.start(child, 1)
        assert q.finish_step(item2, attempt2, {"step": 2, "decision": "target"}, "done", None) == (True, None)
        # a late second end of the same attempt (its lease passed meanwhile): refused, nothing queued
        assert q.finish_step(item2, attempt2, {"step": 2, "decision": "next"}, "late", None, cfg, "x") == (False, None)
        assert len(q.steps()) == 2
        assert q.get(child).status == "completed" and q.next_pending().id == other
        assert q.integrity() == "ok"


def test_a_queue_of_an_older_lmee_gets_the_adaptive_column(tmp_path):
    p = tmp_path / "old.sqlite"
    db = sqlite3.connect(p)
    db.executescript("CREATE TABLE items (id INTEGER PRIMARY KEY AUTOINCREMENT, name TEXT NOT NULL, campaign TEXT "
                     "NOT NULL, source TEXT NOT NULL, config TEXT NOT NULL, overrides TEXT NOT NULL, on_failure TEXT "
                     "NOT NULL, retries INTEGER NOT NULL, attempts INTEGER NOT NULL DEFAULT 0, position REAL NOT NULL,"
                     " status TEXT NOT NULL, submitted REAL NOT NULL, schedule_id INTEGER);"
                     "INSERT INTO items VALUES (1, 'old', 'old', 'o.yaml', '{}', '{}', 'stop', 0, 0, 1.0, 'pending', "
                     "0.0, NULL);")
    db.commit()
    db.close()
    with Queue(p) as q:
        old = q.get(1)
        assert old.parent_id is None and not old.adaptive
        assert q.get(q.add({"campaign": "new"}, "n.yaml")).parent_id is None


def _lmee(tmp_path, *args):
    env = {"LMEE_QUEUE": str(tmp_path / "q.sqlite"), "PATH": "/usr/bin:/bin"}
    return subprocess.run([sys.executable, "-m", "lmee.cli", *args], capture_output=True, text=True, env=env,
                          stdin=subprocess.DEVNULL, timeout=60, cwd=REPO)


@pytest.mark.slow          # in make test; test-fast keeps a sibling of it
def test_queue_add_adaptive_stores_the_settings_and_refuses_a_bad_one(tmp_path):
    c = tmp_path / "c.yaml"
    c.write_text(yaml.safe_dump({"campaign": "ad", "grasp_angles_deg": [2.4, 7.2]}))
    p = _lmee(tmp_path, "queue", "add", str(c), "--adaptive", "--target", "hand.L_mm=0.05", "--target",
              "hand.d_fi_mm=0.2", "--max-runs", "6", "--batch", "2")
    assert p.returncode == 0, p.stderr
    with Queue(tmp_path / "q.sqlite") as q:
        it = q.get(int(p.stdout))
    assert it.adaptive and it.config["adaptive"] == {"targets": {"hand.L_mm": 0.05, "hand.d_fi_mm": 0.2},
                                                     "max_runs": 6, "batch": 2}
    listed = json.loads(_lmee(tmp_path, "queue", "list", "--json").stdout)
    assert listed[0]["adaptive"] is True and listed[0]["parent"] is None
    for args, message in ((["--adaptive"], "needs at least one --target"),
                          (["--target", "hand.L_mm=0.1"], "go with --adaptive"),
                          (["--adaptive", "--target", "hand.L_mm=x"], "--target 'hand.L_mm=x': expected KEY="),
                          (["--adaptive", "--target", "hand.W_fi_mm=0.1", "--max-runs", "5"],
                           "adaptive.targets.hand.W_fi_mm: not a fitted parameter"),
                          (["--adaptive", "--target", "hand.L_mm=0.1"], "'max_runs' is a required property")):
        p = _lmee(tmp_path, "queue", "add", str(c), *args)
        assert p.returncode == 2 and message in p.stderr and len(p.stderr.strip().splitlines()) == 1, (args, p.stderr)


@pytest.mark.slow          # make test; test-fast keeps its module's other tests (its 90 s)
def test_an_abort_during_the_design_stops_it_and_queues_nothing(tmp_path, params, monkeypatch):
    """The worker's design runs in its own process, watched like the workflow: an abort
    requested from another thread while that process works (the real ``lmee design``, 85
    candidates at 0.1 deg: many seconds) stops it — the process ends by the signal, before it
    wrote its design — and the flag is used up."""
    import signal
    import subprocess
    import threading

    import lmee.lab.worker as worker_module
    from lmee.lab.worker import Worker

    fit = tmp_path / "fit.json"
    fit.write_text(json.dumps(_fit(L=(81.8, 82.2), dfi=(9.4, 10.6))))
    full = validate_campaign({"campaign": "ad", "protocol_step_deg": 0.1, "frame_every_steps": 1,
                              "adaptive": {"targets": {"hand.L_mm": 0.01}, "max_runs": 9,
                                           "candidates": "grasp_angle_deg=1.2:9.6:0.1"}}, SCHEMA)
    with Queue(tmp_path / "q.sqlite") as q:
        w = Worker(q, REPO)
        item, _ = _item(q, full)
        logf = tmp_path / "log"
        logf.write_text("")
        token = w._token(item.id)
        env = {**__import__("os").environ, "LMEE_QUEUE_ITEM": token}
        started, procs = threading.Event(), []
        real_popen = subprocess.Popen

        def popen(*a, **k):                     # the design's process, seen by the test
            procs.append(real_popen(*a, **k))
            started.set()
            return procs[-1]

        monkeypatch.setattr(worker_module.subprocess, "Popen", popen)

        def abort_while_it_runs():
            assert started.wait(30)
            time.sleep(1.0)                     # the design is under way (its imports done, designing)
            with Queue(tmp_path / "q.sqlite") as q2:
                q2.set_flag("abort", True)

        t = threading.Thread(target=abort_while_it_runs)
        t.start()
        got = w._design(item, full, full["adaptive"], 5, fit, tmp_path / "design.json", logf, env, token)
        t.join(30)
        assert got.aborted.startswith("lmee queue abort (asked by ") and got.design is None and q.flag("abort") is None
        (p,) = procs
        assert p.returncode in (-signal.SIGTERM, -signal.SIGKILL)          # stopped, not finished
        assert (tmp_path / "design.json").read_text() == ""                 # no design was written
        monkeypatch.undo()
        # and without the request it designs: the same process, to the end
        got = w._design(item, {**full, "adaptive": {**full["adaptive"], "candidates": "grasp_angle_deg=2.4:7.2:2.4"},
                               "protocol_step_deg": 1.0},
                        {**full["adaptive"], "candidates": "grasp_angle_deg=2.4:7.2:2.4"}, 5, fit,
                        tmp_path / "design2.json", logf, env, token)
        assert got.aborted is None and got.error is None
        assert len(got.design["proposed"]) == 1 and got.design["proposed"][0]["grasp_angle_deg"] in (2.4, 4.8, 7.2)


def test_runs_that_widen_what_the_design_said_they_would_shrink_end_the_campaign():
    """The twin's lesson: where the model error grows with the runs chosen, the interval
    widens as runs are added; the step after such a step ends the campaign saying so."""
    before = A.Step("next", "", 4, {"hand.L_mm": 0.5, "hand.d_fi_mm": 1.0}, ["hand.L_mm"], [9.6],
                    {"hand.L_mm": 0.4, "hand.d_fi_mm": 0.9}, 0.2)
    spec = {**SPEC, "history": [A.history_entry(before, {"hand.L_mm": 82.0})]}
    step = A.decide(_fit(L=(81.0, 83.0)), spec, runs=5)                  # ±1.0 after ±0.5, predicted ±0.4
    assert step.decision == "diverging" and "hand.L_mm ±0.5 -> ±1, predicted ±0.4" in step.reason
    assert A.decide(_fit(L=(81.6, 82.4)), spec, runs=5).decision == "design"      # ±0.4: it shrank
    # from two runs to three the interval changes kind (the model error enters): not a verdict
    early = {**SPEC, "history": [{**spec["history"][0], "runs": 2}]}
    assert A.decide(_fit(L=(81.0, 83.0)), early, runs=3).decision == "design"
