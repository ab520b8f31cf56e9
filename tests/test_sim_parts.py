"""Small parts with no other fast test of their own: the emulated slcan adapter against
python-can's own slcan backend, the object dictionary's generator against the shipped EDS, and
the workflow scripts' glue (lmee.workflow)."""

from __future__ import annotations

import logging
import os
import sys
from types import SimpleNamespace

import can
import pytest

from hardware.sim.slcan import SlcanAdapter, encode_frame, frame_bits, parse_frame


def test_the_emulated_adapter_carries_frames_both_ways_for_python_can_s_slcan_backend():
    """The lab's side is python-can's slcan backend on the adapter's pty; the drives' side a
    virtual bus. A standard and an extended frame cross, each way, bit for bit."""
    channel = f"slcan-unit-{os.getpid()}"
    adapter = SlcanAdapter(channel).start()
    try:
        host = can.Bus(interface="slcan", channel=adapter.path, bitrate=1_000_000, sleep_after_open=0)
        peer = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
        try:
            for msg in (can.Message(arbitration_id=0x601, is_extended_id=False, data=bytes([0x40, 0x00, 0x10, 0, 0, 0, 0, 0])),
                        can.Message(arbitration_id=0x1ABCDE, is_extended_id=True, data=b"\xaa\x55")):
                host.send(msg)
                got = peer.recv(timeout=5)
                assert got is not None and (got.arbitration_id, got.is_extended_id, bytes(got.data)) == \
                    (msg.arbitration_id, msg.is_extended_id, bytes(msg.data))
                peer.send(msg)
                back = host.recv(timeout=5)
                assert back is not None and (back.arbitration_id, back.is_extended_id, bytes(back.data)) == \
                    (msg.arbitration_id, msg.is_extended_id, bytes(msg.data))
        finally:
            host.shutdown()
            peer.shutdown()
        import time
        deadline = time.monotonic() + 5                     # (it counts a frame after handing it over)
        while adapter.frames != {"to_bus": 2, "to_host": 2} and time.monotonic() < deadline:
            time.sleep(0.01)
        assert adapter.frames == {"to_bus": 2, "to_host": 2} and adapter.bitrate == 1_000_000
    finally:
        adapter.stop()


def test_slcan_lines_round_trip_and_bad_ones_are_refused():
    for msg in (can.Message(arbitration_id=0x7FF, is_extended_id=False, data=b""), can.Message(arbitration_id=0x181, is_extended_id=False, data=b"\x01\x02\x03"),
                can.Message(arbitration_id=0x1FFFFFFF, is_extended_id=True, data=bytes(range(8))),
                can.Message(arbitration_id=0x701, is_extended_id=False, is_remote_frame=True, dlc=1)):
        back = parse_frame(encode_frame(msg).decode())
        assert (back.arbitration_id, back.is_extended_id, back.is_remote_frame, back.dlc, bytes(back.data)) == \
            (msg.arbitration_id, msg.is_extended_id, msg.is_remote_frame, msg.dlc, bytes(msg.data))
    assert encode_frame(can.Message(arbitration_id=0x123, is_extended_id=False, data=b"\xab\xcd")) == b"t1232ABCD"
    for bad in ("x1232ABCD", "t1239", "t8002ABCD", "t1232AB"):
        with pytest.raises(ValueError):
            parse_frame(bad)
    assert frame_bits(8) == 111 and frame_bits(0, extended=True) == 67 and frame_bits(8, remote=True) == 47


def test_the_shipped_object_dictionary_is_the_generator_s():
    """hardware/cia402_stepper.eds is written by `python -m hardware.sim.make_eds`: one source."""
    from hardware.can_hand import DEFAULT_EDS
    from hardware.sim.make_eds import eds_text

    assert DEFAULT_EDS.read_text() == eds_text()


def test_a_workflow_script_logs_to_its_rule_log_and_bad_input_is_one_line(tmp_path, capsys):
    from lmee.errors import InputError
    from lmee.workflow import script_setup

    log = tmp_path / "rule.log"
    smk = SimpleNamespace(log=[str(log)], config={"_provenance": {"rig": "sim", "config_hash": "abc"}})
    hook, handlers = sys.excepthook, logging.getLogger().handlers[:]
    try:
        assert script_setup(smk) == {"rig": "sim", "config_hash": "abc"}
        logging.getLogger("lmee.test").info("extracting")
        sys.excepthook(InputError, InputError("x.mcap: unreadable MCAP header"), None)
    finally:
        sys.excepthook = hook
        for h in logging.getLogger().handlers[:]:
            if h not in handlers:
                logging.getLogger().removeHandler(h)
                h.close()
        logging.getLogger().handlers[:] = handlers
    assert capsys.readouterr().err == "lmee: error: x.mcap: unreadable MCAP header\n"
    text = log.read_text()
    assert "lmee.test: extracting" in text and "x.mcap: unreadable MCAP header" in text and "Traceback" not in text


def test_the_compiled_scene_renders_the_same_bits_as_numpy():
    """The simulated camera draws the object and its marker with a compiled loop
    (hardware.sim.camera._shapes); it must equal the NumPy expression it replaced, bit for bit,
    at any pose (so recorded runs do not change with it)."""
    import math

    import numpy as np

    from hardware.sim import camera as C

    C.compile_renderer()                      # (a short run of this process may have chosen NumPy)
    assert C._shapes() is not C.shapes_numpy
    cam, sc = C.PinholeCamera(), C.Scene()
    X, Y, fp = cam.plane_points
    rng = np.random.default_rng(11)
    for _ in range(20):
        x, y, th = rng.uniform(-30, 30), 82 + rng.uniform(-5, 5), math.radians(rng.uniform(-60, 60))
        r0, c0 = rng.integers(0, 200), rng.integers(0, 300)
        args = (X[r0:r0 + 250, c0:c0 + 300], Y[r0:r0 + 250, c0:c0 + 300], x + 1.5, y - 2.0, x, y, math.cos(th),
                math.sin(th), float(fp), sc.object_mm, 40.0, 20.0, sc.background, sc.object_level - sc.background,
                sc.marker_level)
        assert np.array_equal(C._shapes()(*args), C.shapes_numpy(*args))


def test_a_short_run_draws_with_numpy_a_long_one_or_a_stream_compiled(monkeypatch):
    """numba's load (~0.7 s of CPU a process) is paid where it pays: a run of few frames
    draws them with NumPy (the same bits, above), a long run or a stream compiled, and a
    process that compiled keeps the compiled pass."""
    from hardware.sim import camera as C

    monkeypatch.setattr(C, "_SHAPES", None)
    C.compile_renderer(frames=C.COMPILE_FROM_FRAMES - 1)
    assert C._shapes() is C.shapes_numpy
    C.compile_renderer(frames=C.COMPILE_FROM_FRAMES)
    compiled = C._shapes()
    assert compiled is not C.shapes_numpy
    C.compile_renderer(frames=10)
    assert C._shapes() is compiled
    monkeypatch.setattr(C, "_SHAPES", None)
    C.compile_renderer(None)                  # unknown (a stream): compiled
    assert C._shapes() is not C.shapes_numpy
    # a run's plan says its frames: the paper campaign's (0.1 deg, a frame every 2 moves)
    # compiled, a queue smoke test's (2 deg, every 8) not
    from lmee.plan import protocol_plan

    assert protocol_plan(4.8, 0.1, 2).looks >= C.COMPILE_FROM_FRAMES > protocol_plan(4.8, 2.0, 8).looks + 20


def test_the_twin_s_spline_is_scipy_s_bicubic_without_importing_it():
    """The twin's spring table is interpolated by its own bicubic spline: the one SciPy's
    RectBivariateSpline (FITPACK, s = 0) is, to rounding, values and the d-derivatives the
    twin uses, inside the grid and clamped outside it; the twin is built without SciPy."""
    import math
    import subprocess

    import numpy as np
    from scipy.interpolate import RectBivariateSpline

    from hardware.sim.twin import TwinPhysics, _Bicubic
    from lmee.model.params import load_params

    rng = np.random.default_rng(5)
    table = TwinPhysics(load_params()).springs._s
    x, y = np.linspace(0, 4.5, 33), np.linspace(0, math.radians(60), 21)
    rough = np.sin(1.3 * x[:, None]) * np.cos(2 * y[None, :]) + 0.1 * x[:, None] ** 3 + 0.01 * rng.normal(size=(33, 21))
    ours, ref = _Bicubic(x, y, rough), RectBivariateSpline(x, y, rough, kx=3, ky=3)
    for px, py in zip(rng.uniform(-0.2, 4.7, 3000), rng.uniform(-0.1, 1.2, 3000)):
        for dx, tol in ((0, 1e-13), (1, 1e-12), (2, 1e-10)):
            want = float(ref.ev(px, py, dx=dx))
            assert abs(ours.ev(px, py, dx) - want) <= tol * max(1.0, abs(want)), (px, py, dx)
    # the twin's own table: its grid's values back, as FITPACK's spline of them gives them
    d = np.linspace(0.0, table.xmax, 33)
    t = np.linspace(0.0, table.ymax, 21)
    grid = np.array([[table.ev(a, b) for b in t] for a in d])
    ref = RectBivariateSpline(d, t, grid, kx=3, ky=3)
    for a, b in zip(rng.uniform(0, table.xmax, 500), rng.uniform(0, table.ymax, 500)):
        assert abs(table.ev(a, b, 1) - float(ref.ev(a, b, dx=1))) <= 1e-9 * max(1.0, abs(table.ev(a, b, 1)))
    with pytest.raises(ValueError, match="uniform"):
        _Bicubic(np.array([0.0, 1.0, 3.0, 4.0]), y, rough[:4])
    code = ("import sys; from hardware.sim.twin import TwinPhysics; from lmee.model.params import load_params; "
            "TwinPhysics(load_params()); print(sorted(m for m in sys.modules if m.startswith('scipy.')))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=60)
    assert out.stdout.strip() == "[]", out.stdout
