"""The camera over a real transport: the rendered camera served as MJPEG over HTTP on
127.0.0.1, read by the lab's OpenCV backend through cv2.VideoCapture(URL). A frame kept
after a move must show the scene after the move: a plain read() hands out frames from
OpenCV's and the socket's buffers (shown here), the backend's fresh grab never does."""

from __future__ import annotations

import os
import time

import pytest


from hardware.rig import load_rig_config, open_rig


def _rig(latency_s):
    cfg = load_rig_config("sim", overrides={"can.channel": f"cam-stream-{os.getpid()}-{latency_s}",
                                            "sim.speed": 50, "sim.bad_frame_rate": 0.0,
                                            "camera.backend": "opencv", "camera.device": "auto",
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


@pytest.mark.serial      # a timing assumption until issue 21 (item 9): run alone, not under the suite's load
def test_the_opencv_backend_keeps_only_frames_exposed_after_the_move():
    with _rig(0.06) as rig:
        records = _moves_and_frames(rig)
        assert rig.camera.server.sent > 0 and rig.camera.config.device.startswith("http://127.0.0.1:")
    assert _stale(records) == []
    lag = [r[0] - r[1] for r in records]
    assert max(lag) < 0.5                                              # and no needless wait


@pytest.mark.serial
@pytest.mark.slow
def test_a_client_that_never_reads_does_not_stall_the_stream():
    """A second client connects and never reads: the server keeps sending, and the rig's
    camera still gets frames exposed after it asked (the freshness property, not a rate:
    nothing here depends on how loaded the machine is)."""
    import cv2

    with _rig(0.06) as rig:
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
