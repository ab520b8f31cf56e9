"""The camera over a real transport: the rendered camera served as MJPEG over HTTP on
127.0.0.1 (each part with its exposure's X-Timestamp), read by the lab's backends — ``mjpeg``
(the stream reader) and ``opencv`` (cv2.VideoCapture(URL)). A frame kept after a move must
show the scene after the move: a plain read() hands out frames from OpenCV's and the
socket's buffers (shown here); the mjpeg backend keeps only frames whose own time stamp is
after the request, and shows it under load, where a rule by arrival time goes stale."""

from __future__ import annotations

import os
import re
import time

import pytest


from hardware.camera import CameraFault
from hardware.rig import load_rig_config, open_rig
from runs import busy_cores


def _rig(latency_s, backend="opencv"):
    cfg = load_rig_config("sim", overrides={"can.channel": f"cam-stream-{os.getpid()}-{latency_s}-{backend}",
                                            "sim.speed": 50, "sim.bad_frame_rate": 0.0,
                                            "camera.backend": backend, "camera.device": "auto",
                                            "camera.latency_s": latency_s})
    return open_rig(cfg)


def _moves_and_frames(rig, n=12):
    """Move, let the twin follow, keep a frame; for each kept frame: (its exposure's start,
    when the scene took its new state, the exposure's truth, the truth now)."""
    server = rig.camera.server
    rig.hand.enable()
    out = []
    for k in range(n):
        a = 4.8 + 1.5 * (k % 2)                      # between two grasps: the object moves each time
        rig.hand.move_to(a, a)
        rig.settle()
        settled = time.time()
        now_truth = rig.truth()
        time.sleep(0.15)                             # the run's own work between moves (CAN, recording)
        img = rig.camera.grab()
        seq, t_exp, truth = server.exposure_of(img)
        out.append((t_exp, settled, truth, now_truth))
    rig.hand.disable()
    return out


def _stale(records):
    return [r for r in records if r[0] < r[1] or abs(r[2]["y_mm"] - r[3]["y_mm"]) > 1e-9]


def test_a_plain_read_after_each_move_hands_out_frames_from_before_the_move():
    with _rig(None) as rig:
        records = _moves_and_frames(rig)
    assert len(_stale(records)) >= len(records) // 2, records       # what the fresh grab is for


@pytest.mark.slow          # spinning processes slow the other workers too: make test, not test-fast
def test_the_mjpeg_backend_keeps_only_frames_exposed_after_the_move_under_load():
    """Three processes spinning on the rig's core: frames arrive late, and a rule by arrival
    would keep stale ones (issue 21 item 9); by the frames' own X-Timestamp none is stale."""
    with _rig(0.06, "mjpeg") as rig, busy_cores(3):
        assert rig.camera.frame_time == "exposure time stamp (X-Timestamp)"
        records = _moves_and_frames(rig, n=8)
        assert rig.camera.server.sent > 0 and rig.camera.config.device.startswith("http://127.0.0.1:")
        assert rig.camera.last_exposure_ns is not None
    assert _stale(records) == []


def test_the_opencv_backend_on_a_stream_says_its_frames_are_fresh_by_arrival_only():
    """cv2.VideoCapture on an HTTP stream (FFmpeg) gives no frame time stamps: its frames are
    fresh only by the latency_s assumption, and the run's rig metadata says so."""
    with _rig(0.06) as rig:
        assert rig.camera.frame_time == "arrival" and rig.camera.grab() is not None
        assert rig.metadata()["camera"]["freshness"] == "arrival"


def test_a_stream_whose_clock_is_not_this_pcs_is_refused_in_a_sentence():
    with _rig(0.06, "mjpeg") as rig:
        rig.camera.server.clock_offset_s = 30.0                   # the camera's clock 30 s ahead
        with pytest.raises(CameraFault, match=r"frame time stamps are \+(29|30)\.\d s from this PC's clock.*"
                                              r"camera.frame_time: arrival"):
            for _ in range(40):
                rig.camera.grab()


def test_a_frame_that_cannot_be_shown_fresh_is_not_usable_with_its_reason():
    """The stream keeps sending, but every frame's exposure is from before the request (a
    camera whose pipeline stalls): the grab waits grab_timeout_s, then gives no frame and says
    why — never a stale one."""
    cfg = load_rig_config("sim", overrides={"can.channel": f"cam-stale-{os.getpid()}", "sim.speed": 50,
                                            "sim.bad_frame_rate": 0.0, "camera.backend": "mjpeg",
                                            "camera.device": "auto", "camera.grab_timeout_s": 0.5})
    with open_rig(cfg) as rig:
        assert rig.camera.grab() is not None
        # exposures stamped 1.5 s in the past: the newest, 0.5 s on, ~1 s before the request
        rig.camera.server.clock_offset_s = -1.5
        time.sleep(0.2)
        assert rig.camera.grab() is None
        assert re.fullmatch(r"no frame exposed after the request within 0\.5 s \(the newest was exposed "
                            r"[01]\.\d{3} s before it\)", rig.camera.drop_reason), rig.camera.drop_reason


@pytest.mark.slow
def test_a_client_that_never_reads_does_not_stall_the_stream():
    """A second client connects and never reads: the server keeps sending, and the rig's
    camera still gets frames exposed after it asked (the freshness property, not a rate:
    nothing here depends on how loaded the machine is)."""
    import cv2

    with _rig(0.06, "mjpeg") as rig:
        server = rig.camera.server
        slow = cv2.VideoCapture(server.url)                          # a second client that never reads
        try:
            n0 = server.sent
            deadline = time.monotonic() + 20                         # bounded: a stall fails here
            while server.sent < n0 + 30 and time.monotonic() < deadline:
                time.sleep(0.05)
            assert server.sent >= n0 + 30, (n0, server.sent)         # 30 frames more went out
            for _ in range(3):
                asked = time.time()
                img = rig.camera.grab()
                _, t_exp, _ = server.exposure_of(img)
                assert t_exp >= asked, (t_exp, asked)               # exposed after the request: fresh
        finally:
            slow.release()


@pytest.mark.slow
def test_a_sim_lab_run_under_load_is_within_0_02_mm_of_the_truth_or_says_which_frames_it_refused(tmp_path):
    """The issue's reproduction: a 2-deg run on sim-lab (drives over slcan in their own process,
    the camera an MJPEG stream) with three processes spinning on its core (tests/runs.py). Every pose
    extracted is the twin's truth at that frame (the in-process sim rig: ~0.006 mm); a frame
    that could not be shown fresh is recorded as not usable, with its reason."""
    from hardware.rig import run_protocol
    from lmee.analysis.endpoints import accuracy_against_truth
    from lmee.runfile import RunReader, truth_table
    from lmee.vision.extract import extract_poses

    cfg = load_rig_config("sim-lab", overrides={"sim.speed": 50, "sim.seed": 5, "sim.bad_frame_rate": 0,
                                                "camera.frame_every_steps": 2})
    with busy_cores(3):
        path = run_protocol(cfg, tmp_path / "loaded.mcap", 2.4, step_deg=2.0).path
    reader = RunReader(path)
    res = extract_poses(path)
    assert reader.scan().metadata["rig"]["camera"]["freshness"] == "exposure time stamp (X-Timestamp)"
    refused = [m.data["message"] for m in reader.messages(["/rig/event"]) if m.data["kind"] == "frame_dropped"]
    assert all(r.startswith("no frame exposed after the request") for r in refused), refused
    truth = truth_table(reader)
    start = int(reader.scan().metadata["run"]["start_ns"])
    frame_t = start + (res.table["t_s"].to_numpy() * 1e9).round().astype("int64")
    acc = accuracy_against_truth(res.table, frame_t, truth["t_ns"].to_numpy(),
                                 truth[["x_mm", "y_mm", "theta_obj_deg"]].to_numpy())
    assert acc["usable"] + len(refused) >= 50 and acc["usable"] > 40, (acc, refused)
    assert acc["max_x_mm"] < 0.02 and acc["max_y_mm"] < 0.02 and acc["max_theta_obj_deg"] < 0.05, acc
