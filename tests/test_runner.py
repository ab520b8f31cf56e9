"""The plan, the runner, its checks and subscribers, on the simulated rig."""

from __future__ import annotations

import itertools
import os

import numpy as np
import pytest

from hardware.rig import load_rig_config, run_protocol
from hardware.runner import RunAborted, Runner
from lmee.vision.extract import extract_poses
from lmee.plan import Boundary, Look, Move, protocol_plan
from lmee.protocol import joint_path, paper_protocol
from lmee.runfile import RunReader

_ids = itertools.count()
STEP = 2.0                      # coarse basic motions: a whole protocol in a few seconds


def _cfg(**over):
    base = {"can.channel": f"runner-{os.getpid()}-{next(_ids)}", "sim.speed": 500, "sim.seed": 3,
            "sim.bad_frame_rate": 0.0, "camera.frame_every_steps": 3}
    return load_rig_config("sim", overrides={**base, **over})


def test_plan_is_the_protocol_with_a_look_at_every_operation_end():
    plan = protocol_plan(4.8, 0.5, frame_every_steps=4)
    path = joint_path(paper_protocol(4.8), 0.5)
    moves = [s for s in plan.steps if isinstance(s, Move)]
    assert plan.moves == len(path) == len(moves)
    assert np.array_equal([m.theta_r_deg for m in moves], path.theta_r_deg)
    assert [m.index for m in moves] == list(range(len(path)))
    assert isinstance(plan.steps[0], Look) and plan.steps[0].why == "start"
    # after the last move of every (op, cycle) comes a look, then that operation's end
    for i, s in enumerate(plan.steps):
        if isinstance(s, Boundary) and s.kind == "op_end":
            assert isinstance(plan.steps[i - 1], Look) and plan.steps[i - 1].why == "op_end"
            assert isinstance(plan.steps[i - 2], Move) and (plan.steps[i - 2].op, plan.steps[i - 2].cycle) == (s.op,
                                                                                                           s.cycle)
    starts = [(s.op, s.cycle) for s in plan.steps if isinstance(s, Boundary) and s.kind == "op_start"]
    assert starts == [(1, 1), (2, 1), (3, 1), (4, 1), (3, 2), (4, 2), (3, 3), (4, 3), (6, 1), (7, 1)]
    with pytest.raises(ValueError, match="frame_every_steps"):
        protocol_plan(4.8, 0.5, frame_every_steps=0)


class _Docs:
    def __init__(self):
        self.docs = []

    def __call__(self, doc):
        self.docs.append(doc)


def _drive_states(rig):
    return {n: d.state for n, d in rig.emulator.drives.items()}


def test_failing_subscriber_is_dropped_and_the_run_completes(tmp_path):
    calls = {"n": 0}

    def broken(doc):
        calls["n"] += 1
        raise RuntimeError("display went away")

    seen = _Docs()
    s = run_protocol(_cfg(), tmp_path / "r.mcap", 4.8, step_deg=STEP, subscribers=[broken, seen])
    assert calls["n"] == 1                                  # dropped after its first failure
    assert s.path.name == "r.mcap" and RunReader(s.path).scan().complete
    last = [d for d in seen.docs if d.kind != "message"][-1]       # CAN frames go on until the bus closes
    assert last.kind == "end" and "error" not in last.data
    kinds = {d.kind for d in seen.docs}
    assert {"start", "joint_command", "joint_state", "frame", "event", "message", "end"} <= kinds


def test_recorder_failure_is_a_fault_hand_stopped_run_kept_as_failed(tmp_path, monkeypatch):
    from lmee.runfile import RunWriter

    real = RunWriter.log_image
    n = {"frames": 0}

    def failing(self, *a, **k):
        n["frames"] += 1
        if n["frames"] == 5:
            raise OSError(28, "No space left on device")
        return real(self, *a, **k)

    monkeypatch.setattr(RunWriter, "log_image", failing)
    states = {}

    class AtEnd:
        def __init__(self):
            self.runner = None

        def __call__(self, doc):
            if doc.kind == "end":
                states.update(_drive_states(self.runner.state.rig))
                states["enabled"] = self.runner.state.rig.hand.enabled

    at_end = AtEnd()
    runner = Runner(subscribers=[at_end])
    at_end.runner = runner
    from lmee.diskspace import DiskFull

    # (a full disk: said in one line, an OSError still)
    with pytest.raises(DiskFull, match=r"^disk full: .+ \(\d+ MB free\)$"):
        run_protocol(_cfg(), tmp_path / "r.mcap", 4.8, step_deg=STEP, runner=runner)
    assert states == {1: "SWITCH ON DISABLED", 2: "SWITCH ON DISABLED", "enabled": False}
    assert not (tmp_path / "r.mcap").exists()
    failed = tmp_path / "r.failed.mcap"
    r = RunReader(failed)
    events = [m.data for m in r.messages(["/rig/event"])]
    assert events[-1]["kind"] == "run_failed" and "No space" in events[-1]["message"]


def test_stop_request_ends_the_run_between_moves(tmp_path):
    runner = Runner()
    states = {}

    def stop_at_20(doc):
        if doc.kind == "progress" and doc.data["done"] == 20:
            runner.request_stop("operator pressed stop")
        if doc.kind == "end":
            states.update(_drive_states(runner.state.rig))

    stop_at_20.synchronous = True        # called in the runner's thread: the request is made at step 20
    runner.subscribers.append(stop_at_20)
    with pytest.raises(RunAborted, match="operator pressed stop"):
        run_protocol(_cfg(), tmp_path / "r.mcap", 4.8, step_deg=STEP, runner=runner)
    assert states == {1: "SWITCH ON DISABLED", 2: "SWITCH ON DISABLED"}
    commands = list(RunReader(tmp_path / "r.failed.mcap").messages(["/hand/joint_command"]))
    assert len(commands) == 20                         # no command after the request


def test_a_sigterm_caught_by_a_subscriber_still_ends_the_run_at_the_next_step(tmp_path):
    """SIGTERM raises RunAborted wherever the main thread is; code there that catches every
    Exception (here a subscriber, as the live view's publishing does) cannot lose the abort:
    the run ends at the next step, the hand disabled, the partial run kept as failed."""
    import signal

    caught = []

    def swallows(doc):
        if doc.kind == "progress" and doc.data["done"] == 20:
            try:
                os.kill(os.getpid(), signal.SIGTERM)        # the queue's abort, delivered here
                for _ in range(1000):                       # the handler runs between bytecodes
                    pass
            except Exception as exc:                        # noqa: BLE001 — what broad handlers do
                caught.append(exc)

    swallows.synchronous = True
    with pytest.raises(RunAborted, match="SIGTERM"):
        run_protocol(_cfg(), tmp_path / "r.mcap", 4.8, step_deg=STEP, subscribers=[swallows])
    assert caught and isinstance(caught[0], RunAborted)
    assert not (tmp_path / "r.mcap").exists()
    commands = list(RunReader(tmp_path / "r.failed.mcap").messages(["/hand/joint_command"]))
    assert 20 <= len(commands) <= 21                     # the step after the signal, no further


@pytest.mark.slow          # in make test; test-fast keeps a sibling of it (tests/test_lab.py's drive_warning hold)
def test_hold_keeps_the_hand_still_and_the_run_is_the_same(tmp_path):
    plain = run_protocol(_cfg(), tmp_path / "plain.mcap", 4.8, step_deg=STEP)
    held = {"polls": 0, "positions": []}

    def hold_at_12(state):
        if state.step == 12 and held["polls"] < 4:
            held["polls"] += 1
            held["positions"].append(state.rig.emulator.positions())
            return "interlock: door open"
        return None

    seen = _Docs()
    run = run_protocol(_cfg(), tmp_path / "held.mcap", 4.8, step_deg=STEP, checks=[hold_at_12], subscribers=[seen])
    assert held["polls"] == 4 and all(p == held["positions"][0] for p in held["positions"])
    kinds = [(d.kind, d.data.get("kind")) for d in seen.docs if d.kind in ("event", "joint_command")]
    i, j = kinds.index(("event", "suspended")), kinds.index(("event", "resumed"))
    assert i < j and all(k != "joint_command" for k, _ in kinds[i:j])   # no target while suspended
    events = [m.data for m in RunReader(run.path).messages(["/rig/event"])]
    assert [e["kind"] for e in events if e["kind"] in ("suspended", "resumed")] == ["suspended", "resumed"]
    assert "door open" in next(e for e in events if e["kind"] == "suspended")["message"]
    a, b = extract_poses(plain.path).table, extract_poses(run.path).table
    cols = ["op", "cycle", "theta_r_deg", "theta_l_deg", "x_mm", "y_mm", "theta_obj_deg", "ok"]
    assert a[cols].equals(b[cols])                     # seeded: identical to the last digit


def test_hold_too_long_aborts(tmp_path):
    """The rig's suspender timings are the run's, whatever runner runs it (a passed runner
    no longer ignores them)."""
    runner = Runner(max_hold_s=600)
    with pytest.raises(RunAborted, match="suspended for more than 0.2 s"):
        run_protocol(_cfg(**{"suspenders.max_suspend_s": 0.2, "suspenders.poll_s": 0.02}), tmp_path / "r.mcap", 4.8,
                     step_deg=STEP, runner=runner, checks=[lambda st: "lights off" if st.step >= 5 else None])
    assert (tmp_path / "r.failed.mcap").exists()


class _Checked:
    """A synchronous subscriber that checks every document against lmee.documents.KINDS and
    counts them up to the run's end."""

    synchronous = True
    thread_safe = True

    def __init__(self):
        import collections
        self.counts, self.ended, self.errors = collections.Counter(), 0, []

    def __call__(self, doc):
        from lmee.documents import DocumentError, check_document
        try:
            check_document(doc.kind, doc.data, doc.t_ns)
        except DocumentError as exc:
            self.errors.append(str(exc))
        if not self.ended:
            self.counts[doc.kind if doc.kind != "message" else doc.data["topic"]] += 1
            self.counts["image"] += doc.kind == "frame" and doc.data["image"] is not None
        self.ended += doc.kind == "end"


@pytest.mark.parametrize("rig", ["sim", pytest.param("sim-lab", marks=pytest.mark.slow)])
def test_a_slow_subscriber_falls_behind_and_says_so_and_the_recorder_loses_nothing(tmp_path, rig):
    """A non-critical subscriber that sleeps 50 ms per document: it has its own queue (16 here),
    so the run neither faults (no false heartbeat loss: the CAN receive thread never waits on
    it) nor waits for it; it loses its oldest documents, and the run file says how many. The
    recorder records every document up to the end (counted by a synchronous subscriber)."""
    import time as _time

    got = []

    def slow(doc):
        got.append(doc.kind)
        _time.sleep(0.05)

    slow.queue_size = 16
    seen = _Checked()
    over = {"sim.speed": 50, "sim.seed": 3, "sim.bad_frame_rate": 0.0, "camera.frame_every_steps": 3}
    if rig == "sim":
        over["can.channel"] = f"runner-{os.getpid()}-{next(_ids)}"
    run = run_protocol(load_rig_config(rig, overrides=over), tmp_path / "r.mcap", 4.8, step_deg=STEP,
                       subscribers=[slow, seen], runner=Runner(drain_s=0.3))     # at the end, 0.3 s to catch up
    r = RunReader(run.path)
    assert r.scan().complete and seen.errors == []
    counts = r.expected_counts()
    for kind, topic in (("joint_command", "/hand/joint_command"), ("joint_state", "/hand/joint_state"),
                        ("image", "/camera/image")):
        assert counts[topic] == seen.counts[kind] > 0, (kind, counts[topic], seen.counts[kind])
    assert counts["/can/frames"] >= seen.counts["/can/frames"] > 1000     # and those of the shutdown after it
    behind = [m.data for m in r.messages(["/rig/event"]) if m.data["kind"] == "subscriber_behind"]
    assert len(behind) == 1 and behind[0]["subscriber"] == "slow" and behind[0]["lost"] > 0
    assert len(got) < behind[0]["documents"] - behind[0]["lost"] // 2        # it never had what it lost
    assert "fell behind and lost" in behind[0]["message"]


@pytest.mark.slow          # in make test; test-fast keeps a sibling of it
def test_one_runner_runs_plans_again_and_again(tmp_path):
    """A runner passed to two runs: each its own recorder and file (the second never writes to
    the first's closed writer); the runner's own subscriber sees both runs."""
    seen = _Checked()
    runner = Runner(subscribers=[seen])
    a = run_protocol(_cfg(), tmp_path / "a.mcap", 4.8, step_deg=STEP, runner=runner)
    b = run_protocol(_cfg(), tmp_path / "b.mcap", 2.4, step_deg=STEP, runner=runner)
    assert RunReader(a.path).scan().complete and RunReader(b.path).scan().complete
    assert RunReader(b.path).scan().metadata["run"]["grasp_angle_deg"] == 2.4
    assert seen.ended >= 2 and seen.errors == []
    assert extract_poses(b.path).frames == b.frames


def test_every_subscriber_takes_only_declared_kinds_and_the_runs_documents_follow_the_schema():
    from hardware.live import LiveView
    from hardware.runner import ProgressSubscriber, RunFileRecorder, StatusSubscriber, Timers
    from lmee.documents import KINDS, DocumentError, check_document

    for sub in (RunFileRecorder, ProgressSubscriber, StatusSubscriber, Timers, LiveView):
        assert sub.kinds <= set(KINDS), (sub, sub.kinds - set(KINDS))
    import json

    from hardware.runner import Document
    from lmee.lab import STATUS_FIELDS
    import tempfile
    with tempfile.TemporaryDirectory() as d:           # the status file holds the fields the worker reads
        status = StatusSubscriber(f"{d}/status.json", every_s=0)
        for kind, data in (("start", {"run_id": "r", "grasp_angle_deg": 4.8, "steps": 3}),
                           ("progress", {"done": 1, "total": 3, "op": 1, "cycle": 0}),
                           ("status", {"suspended": "door open"}), ("end", {"moves": 1, "frames": 1, "dropped": 0})):
            status(Document(kind, 1_000_000_000, data))
            assert set(json.loads(open(f"{d}/status.json").read())) <= set(STATUS_FIELDS)
    with pytest.raises(DocumentError, match="joint_state: missing field 'theta_l_deg'"):
        check_document("joint_state", {"theta_r_deg": 1.0, "op": 1, "cycle": 0})
    with pytest.raises(DocumentError, match="undeclared field 'speed'"):
        check_document("progress", {"done": 1, "total": 2, "op": 1, "cycle": 0, "speed": 3})
    with pytest.raises(DocumentError, match="unknown document kind 'frames'"):
        check_document("frames", {})
