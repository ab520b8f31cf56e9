"""The rig: a full protocol on the simulated rig, its twin, faults mid-run, kill -9."""

from __future__ import annotations

import io
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from hardware.rig import load_rig_config, run_protocol
from hardware.sim.twin import TwinPhysics
from lmee.cli import main
from lmee.vision.extract import extract_poses
from lmee.model.params import load_params
from lmee.protocol import joint_path, paper_protocol
from lmee.provenance import simulated_rig_line
from lmee.runfile import RunReader, image_from_protobuf
from lmee.model.simulation import simulate

REPO = Path(__file__).resolve().parents[1]


def _truth_by_time(path):
    t, v = [], []
    for m in RunReader(path).messages(["/sim/truth"]):
        t.append(m.t_ns)                       # the frame's exposure start, as the poses' t_s
        v.append((m.data["x_mm"], m.data["y_mm"], m.data["theta_obj_deg"]))
    return np.array(t), np.array(v)


STEP = 1.0      # the whole protocol in 290 basic motions, a frame after each: every property below holds at
                # any step (make reproduce records the paper's 0.1 deg)


@pytest.fixture(scope="module")
def full_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("rig") / "g4.8.mcap"
    cfg = load_rig_config("sim", overrides={"can.channel": f"rig-test-{os.getpid()}", "sim.bad_frame_rate": 0.03,
                                            "sim.seed": 7, "sim.speed": 200})
    summary = run_protocol(cfg, out, 4.8, step_deg=STEP)
    return summary


@pytest.fixture(scope="module")
def full_poses(full_run):
    """The run extracted once, for every test that reads its poses."""
    return extract_poses(full_run.path)


def test_full_protocol_extracts_within_0_02_mm_and_0_05_deg_of_truth(full_run, full_poses):
    res = full_poses
    t_truth, truth = _truth_by_time(full_run.path)
    start = RunReader(full_run.path).scan().metadata["run"]["start_ns"]
    t_frames = start + np.round(res.table["t_s"].to_numpy() * 1e9).astype(np.int64)
    idx = np.clip(np.searchsorted(t_truth, t_frames), 0, len(t_truth) - 1)
    assert np.abs(t_truth[idx] - t_frames).max() < 1000        # each frame has its truth sample
    ok = res.table["ok"].to_numpy()
    err = np.abs(res.table[["x_mm", "y_mm", "theta_obj_deg"]].to_numpy()[ok] - truth[idx][ok])
    # measured: ~0.004 mm and ~0.015 deg (README); the bound leaves room for the seed, not for a bias
    assert err[:, 0].max() < 0.02 and err[:, 1].max() < 0.02 and err[:, 2].max() < 0.05, err.max(axis=0)
    bad = (~ok).sum()
    assert bad == sum(res.bad_reasons.values()) and bad > 0           # bad frames are counted
    assert res.frames + full_run.dropped == full_run.steps + 1        # one frame per step, plus the start
    assert full_run.dropped > 0


def test_a_recorded_run_is_in_log_time_order_with_frames_stamped_at_their_exposure(full_run):
    """Format v2: in file order (the plain mcap reader, no sorting) log times never
    decrease; a frame's own timestamp is the start of its exposure, at or before its log
    time, and the truth record has the same timestamp."""
    from mcap.reader import make_reader

    from lmee.runfile import stamp_ns

    last, n, later = 0, 0, 0
    frames, truths = [], []
    with open(full_run.path, "rb") as f:
        for _, ch, m in make_reader(f).iter_messages(log_time_order=False):
            assert m.log_time >= last, (ch.topic, m.log_time, last)
            last, n = m.log_time, n + 1
            if ch.topic in ("/camera/image", "/sim/truth"):
                head = image_from_protobuf(m.data)[0] if ch.topic == "/camera/image" else json.loads(m.data)
                t = stamp_ns(head, -1)
                assert 0 < t <= m.log_time
                later += t < m.log_time
                (frames if ch.topic == "/camera/image" else truths).append(t)
    assert n > 2_000 and len(frames) == full_run.frames and len(truths) == full_run.frames + full_run.dropped
    assert set(frames) <= set(truths)           # each frame's truth record, stamped alike
    assert later > 0                      # frames whose exposure began before messages written ahead of them
    assert RunReader(full_run.path).scan().metadata["run"]["format_version"] == 3


def test_the_channels_named_after_foxglove_schemas_validate_against_the_official_ones(full_run):
    """/rig/event says foxglove.Log and the frames foxglove.RawImage: every event and frame of a
    recorded run validates against the official JSON Schema (tests/data/foxglove-jsonschema,
    from foxglove-sdk), file and line included."""
    from mcap.reader import make_reader

    from runs import message_json, official_validators

    official = official_validators("Log", "RawImage")
    checked = {}
    with open(full_run.path, "rb") as f:
        for schema, channel, message in make_reader(f).iter_messages(
                topics=["/rig/event", "/camera/image", "/camera/calibration_image"]):
            name = schema.name.removeprefix("foxglove.")
            errors = [e.message for e in official[name].iter_errors(message_json(schema, channel, message.data))]
            assert not errors, (channel.topic, errors[:3])
            checked[channel.topic] = checked.get(channel.topic, 0) + 1
    assert checked["/rig/event"] > 10 and checked["/camera/image"] == full_run.frames
    assert checked["/camera/calibration_image"] == 1
    events = [m.data for m in RunReader(full_run.path).messages(["/rig/event"])]
    assert {e["file"] for e in events} >= {"hardware/runner.py"} and all(e["line"] > 0 for e in events)


def test_a_v2_archive_still_extracts_to_the_poses_v2_extracted():
    """tests/data/lmee-run-v2.mcap was recorded by lmee with format v2 (frames as JSON with
    base64 pixels) and its poses extracted then."""
    v2 = REPO / "tests" / "data" / "lmee-run-v2.mcap"
    assert RunReader(v2).scan().metadata["run"]["format_version"] == 2
    want = pd.read_csv(REPO / "tests" / "data" / "lmee-run-v2.poses.csv")
    got = pd.read_csv(io.StringIO(extract_poses(v2).table.to_csv(index=False)))
    assert len(want) == 27 and want["ok"].sum() == 26
    pd.testing.assert_frame_equal(got, want, check_dtype=False, rtol=1e-8, atol=1e-8)


@pytest.mark.slow          # a rig run
def test_the_v2_run_recorded_again_in_v3_gives_the_same_poses(tmp_path):
    """The v2 fixture's run recorded now (v3: frames as protobuf), with the same seed and
    settings: the same poses, a smaller file."""
    v2 = REPO / "tests" / "data" / "lmee-run-v2.mcap"
    want = pd.read_csv(REPO / "tests" / "data" / "lmee-run-v2.poses.csv")
    v3 = tmp_path / "v3.mcap"
    assert main(["rig", "run", "--rig", "sim", "--grasp-angle", "4.8", "--step", "1", "--set", "camera.frame_every_steps=15",
                 "--set", "sim.seed=5", "--set", "sim.speed=50", "--set", "sim.scene.noise_sigma=0",
                 "--set", "can.channel=lmee-v2-again", "-o", str(v3)]) == 0
    assert RunReader(v3).scan().metadata["run"]["format_version"] == 3
    again = pd.read_csv(io.StringIO(extract_poses(v3).table.to_csv(index=False)))
    cols = ["frame", "op", "cycle", "theta_r_deg", "theta_l_deg", "x_mm", "y_mm", "theta_obj_deg", "area_px", "ok"]
    pd.testing.assert_frame_equal(again[cols], want[cols], check_dtype=False, rtol=0, atol=1e-9)
    assert v3.stat().st_size < v2.stat().st_size


def test_a_v1_archive_still_extracts_to_the_poses_v1_extracted():
    """tests/data/lmee-run-v1.mcap was recorded by lmee with format v1 (frames logged at
    their exposure's start, after later CAN frames) and its poses extracted then."""
    from mcap.reader import make_reader

    v1 = REPO / "tests" / "data" / "lmee-run-v1.mcap"
    with open(v1, "rb") as f:
        t = [m.log_time for _, _, m in make_reader(f).iter_messages(log_time_order=False)]
    assert any(b < a for a, b in zip(t, t[1:]))                     # the v1 order, as archived
    assert RunReader(v1).scan().metadata["run"]["format_version"] == 1
    want = pd.read_csv(REPO / "tests" / "data" / "lmee-run-v1.poses.csv")
    got = pd.read_csv(io.StringIO(extract_poses(v1).table.to_csv(index=False)))
    assert len(want) == 19 and want["ok"].sum() == 18
    pd.testing.assert_frame_equal(got, want, check_dtype=False, rtol=1e-8, atol=1e-8)


def test_run_file_contents(full_run):
    r = RunReader(full_run.path)
    topics = {}
    for m in r.messages():
        topics[m.topic] = topics.get(m.topic, 0) + 1
    md = r.metadata
    assert md["run"]["grasp_angle_deg"] == 4.8 and md["run"]["seed"] == 7 and md["run"]["simulated"] is True
    assert md["rig"]["kind"] == "sim" and md["rig"]["note"] == simulated_rig_line("sim", "virtual", "sim")
    assert "virtual bus in this process" in md["rig"]["note"] and "OpenCV" not in md["rig"]["note"]
    assert md["calibration"]["method"] == "checkerboard" and md["calibration"]["rms_px"] < 0.2
    assert md["hand"]["parameters"]["hand.L_mm"] == pytest.approx(81.99)
    assert topics["/hand/joint_command"] == full_run.steps
    assert topics["/hand/joint_state"] == full_run.steps + 1            # and the joints the first frame sees
    assert topics["/can/frames"] > 4 * full_run.steps
    assert topics["/camera/calibration_image"] == 1
    events = [m.data for m in r.messages(["/rig/event"])]
    starts = [(e["op"], e["cycle"]) for e in events if e["kind"] == "op_start"]
    assert starts == [(1, 1), (2, 1), (3, 1), (4, 1), (3, 2), (4, 2), (3, 3), (4, 3), (6, 1), (7, 1)]


def test_each_frame_carries_the_joints_it_shows(full_run, full_poses):
    """A frame is taken after its move and the read-back, and before the next move's: its
    joint angles are those of the last move commanded before it (quantised to microsteps),
    although the next move's read-back is often nearer in time."""
    import json

    res = full_poses
    assert res.run["protocol_step_deg"] == STEP and res.run["grasp_angle_deg"] == 4.8 and res.run["simulated"]
    t = res.table
    cmd_t, cmd_r, frame_t = [0], [0.0], []
    for topic, log_t, raw, _ in RunReader(full_run.path).records():
        if topic == "/camera/image":
            frame_t.append(log_t)
        elif topic == "/hand/joint_command":
            cmd_t.append(log_t)
            cmd_r.append(json.loads(raw)["theta_r_deg"])
    counts_per_deg = 200 * 16 * 50 / 360
    last = np.searchsorted(np.array(cmd_t), np.array(frame_t), side="right") - 1
    expected = np.round(np.array(cmd_r)[last] * counts_per_deg) / counts_per_deg
    np.testing.assert_allclose(t["theta_r_deg"], expected, atol=1e-9)
    assert t["theta_r_deg"].iloc[0] == 0.0 and t["op"].iloc[0] == 0


def _twin_path(params, g, step=0.2, counts_per_deg=200 * 16 * 50 / 360):
    jp = joint_path(paper_protocol(g), step)
    tw = TwinPhysics(params)
    q = lambda a: np.round(a * counts_per_deg) / counts_per_deg     # noqa: E731  the drives' microsteps
    states = [tw.step(r, l) for r, l in zip(q(jp.theta_r_deg), q(jp.theta_l_deg))]
    xyz = np.array([[s.x_mm, s.y_mm, s.theta_obj_deg] for s in states])
    xyz[:, 1] -= params.hand.L_mm
    return jp, xyz


@pytest.mark.slow          # in make test; test-fast keeps a sibling of it
def test_twin_reproduces_the_end_points_and_differs_from_lmee():
    """At 0.4 deg basic motions (the twin steps in Python, ~0.7 ms each), compared with LMEE at
    the same ones."""
    p = load_params()
    ends2, ends3, diffs = [], [], []
    for g in (2.4, 4.8, 7.2):              # the paper's extremes and middle (LMEE's all five: test_paper_claims)
        jp, xyz = _twin_path(p, g, step=0.4)
        i2 = np.where(jp.op == 2)[0][-1]
        i3 = np.where(jp.op == 3)[0][-1]
        ends2.append(xyz[i2, 0])
        ends3.append(xyz[i3, 0])
        sim = simulate(g, p, 0.4)[["x_mm", "y_mm", "theta_obj_deg"]].to_numpy()
        diffs.append(np.abs(sim - xyz).max(axis=0))
    ends2, ends3, diffs = np.array(ends2), np.array(ends3), np.array(diffs)
    assert np.ptp(ends2) < 1.0 and np.ptp(ends3) < 1.0
    assert abs(ends2.mean() + 28.0) < 1.0 and abs(ends3.mean() - 28.0) < 1.0
    # measurably different from LMEE: the twin sinks more while grasping, turns differently
    assert (diffs[:, 1] > 0.3).all() and (diffs[:, 2] > 0.5).all()
    assert (diffs[:, 0] < 2.0).all() and (diffs[:, 1] < 3.0).all() and (diffs[:, 2] < 8.0).all()


@pytest.mark.slow          # in make test; test-fast keeps a sibling of it
def test_twin_sinks_during_grasping_like_the_paper_says():
    p = load_params()
    jp, xyz = _twin_path(p, 7.2)
    i1 = np.where(jp.op == 1)[0][-1]
    lmee = simulate(7.2, p, 0.2)                              # the same basic motions as the twin's
    assert xyz[i1, 1] < lmee["y_mm"].iloc[i1] - 1.0          # more than a millimetre lower
    assert abs(xyz[i1, 0]) < 1e-6 and abs(xyz[i1, 2]) < 1e-6  # symmetric grasp: no sideways motion


def test_fault_mid_run_keeps_the_partial_run_and_it_recovers(tmp_path, capsys, monkeypatch):
    from lmee.catalog import Catalog

    monkeypatch.setenv("LMEE_CATALOG", str(tmp_path / "cat.sqlite"))      # a configured catalogue takes it
    out = tmp_path / "f.mcap"
    # the fault 40 s of emulator time (2 s at sim.speed 20) after the drives start: inside the
    # run (a fault before the run starts is a refusal that records nothing, test_homing)
    rc = main(["rig", "run", "--grasp-angle", "4.8", "--step", "0.5", "--set", f"can.channel=rig-fault-{os.getpid()}",
               "--set", "sim.faults={following_error_at_s: {2: 40.0}}", "-o", str(out)])
    err = capsys.readouterr().err
    assert rc == 1 and "node 2" in err and "EMCY 0x8611" in err
    failed = tmp_path / "f.failed.mcap"
    assert f"the partial run is kept as {failed}" in err                # where it is, not "nothing was recorded"
    assert failed.exists() and not out.exists()
    (row,) = Catalog(str(tmp_path / "cat.sqlite")).query()
    assert row["path"] == str(failed) and row["state"] == "failed" and row["faults"] >= 1
    assert any("EMCY 0x8611" in r for r in row["fault_reasons"])
    assert main(["recover", str(failed), "-o", str(tmp_path / "fixed.mcap")]) == 0
    events = [m.data["kind"] for m in RunReader(tmp_path / "fixed.mcap").messages(["/rig/event"])]
    assert "fault" in events and events[-1] == "run_failed"


def test_refuses_to_overwrite_a_complete_run(full_run, capsys):
    before = full_run.path.stat().st_mtime_ns
    assert main(["rig", "run", "--grasp-angle", "4.8", "-o", str(full_run.path)]) == 2
    assert "never overwritten" in capsys.readouterr().err
    assert full_run.path.stat().st_mtime_ns == before


@pytest.mark.slow
def test_kill_9_leaves_a_recoverable_part_file_and_a_new_run_starts_clean(tmp_path, monkeypatch):
    out = tmp_path / "k.mcap"
    part = tmp_path / "k.part.mcap"
    cmd = [sys.executable, "-m", "lmee.cli", "-q", "rig", "run", "--grasp-angle", "4.8", "--step", "0.1",
           "--set", "can.channel=kill", "-o", str(out)]
    proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and (not part.exists() or part.stat().st_size < 3_000_000):
        time.sleep(0.1)
    assert part.exists() and part.stat().st_size >= 3_000_000, proc.stderr.read() if proc.poll() else ""
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=10)
    assert part.exists() and not out.exists()
    fixed = tmp_path / "k.fixed.mcap"
    rc = main(["recover", str(part), "-o", str(fixed)])
    assert rc in (0, 3)
    frames = sum(1 for _ in RunReader(fixed).messages(["/camera/image"]))
    assert frames > 5
    # the same output again: the crashed part is set aside (kept), the new run completes, and a
    # configured catalogue takes both (the crashed one as such, read by the linear scan)
    from lmee.catalog import Catalog

    monkeypatch.setenv("LMEE_CATALOG", str(tmp_path / "cat.sqlite"))
    rc = main(["rig", "run", "--grasp-angle", "4.8", "--step", "2", "--set", "can.channel=kill2", "-o", str(out)])
    assert rc == 0 and out.exists() and not part.exists()
    assert (tmp_path / "k.crashed.mcap").exists()
    rows = {Path(r["path"]).name: r for r in Catalog(str(tmp_path / "cat.sqlite")).query()}
    assert rows["k.mcap"]["state"] == "complete" and rows["k.crashed.mcap"]["state"] == "crashed"
    crashed = rows["k.crashed.mcap"]
    assert crashed["frames"] > 5 and crashed["reason"]          # what its scan read, and why it stopped


def test_lab_rig_config_and_a_missing_camera(tmp_path):
    from hardware.camera import CameraFault, OpenCVCamera, camera_config_from_mapping

    cfg = load_rig_config("lab")
    assert cfg.kind == "lab" and cfg.hand.interface == "socketcan" and cfg.camera.backend == "opencv"
    with pytest.raises(CameraFault, match="cannot open camera"):
        OpenCVCamera(camera_config_from_mapping({"camera": {"backend": "opencv",
                                                            "device": str(tmp_path / "none.mp4")}}))


@pytest.mark.slow          # a rig run in a subprocess (~6 s)
def test_a_stalled_pc_is_not_a_lost_heartbeat(tmp_path):
    """The whole rig process stopped for 1.6 s (SIGSTOP: as a loaded PC stalls it) — twice the
    heartbeat limit of the simulated rig, 800 ms — and continued: the watchdog, late itself, does
    not count this PC's stall as the drives' silence, and the run completes. (A drive that does
    fall silent is still a fault: tests/test_hand.py::test_fault_heartbeat_loss.) With a real
    drive's 300 ms limit and a 0.6 s stop, a CI run's load on top delayed the in-process drives'
    next heartbeat past the limit after the stall (730 ms)."""
    out = tmp_path / "s.mcap"
    part = tmp_path / "s.part.mcap"
    proc = subprocess.Popen([sys.executable, "-m", "lmee.cli", "-q", "rig", "run", "--grasp-angle", "4.8", "--step", "0.5",
                             "--set", f"can.channel=stall-{os.getpid()}", "--set", "sim.speed=20",
                             "--set", "hand.heartbeat_timeout_factor=8", "-o", str(out)],    # the limit: 800 ms
                            cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and (not part.exists() or part.stat().st_size < 1_000_000):
            time.sleep(0.05)
        assert part.exists(), proc.stderr.read() if proc.poll() is not None else "no part file"
        for _ in range(2):
            proc.send_signal(signal.SIGSTOP)
            time.sleep(1.6)
            proc.send_signal(signal.SIGCONT)
            time.sleep(0.5)
        err = proc.communicate(timeout=120)[1]
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0 and out.exists(), err[-2000:]
