"""``lmee rig check``: passes on the simulated rigs, a FAIL line with a hint for each injected
fault, the lab rig without a bus fails at its first line in a sentence; the pure checks."""

from __future__ import annotations

import errno
import json
import os

import numpy as np
import pytest

from hardware.check import can_open_hint, exposure_line, heartbeat_line, limits_line, marker_line
from hardware.hand import HandConfig
from lmee.cli import main


def _check(capsys, rig, *sets):
    args = ["rig", "check", "--rig", rig, "--json"]
    if rig == "sim":
        args += ["--set", f"can.channel=check-{os.getpid()}-{len(sets)}"]
    for s in sets:
        args += ["--set", s]
    rc = main(args)
    doc = json.loads(capsys.readouterr().out)
    return rc, doc["lines"]


@pytest.mark.parametrize("rig", ["sim", pytest.param("sim-lab", marks=pytest.mark.slow)])   # (sim-lab: make test)
def test_the_simulated_rigs_pass(capsys, rig):
    rc, lines = _check(capsys, rig)
    assert rc == 0 and all(x["ok"] for x in lines), [x for x in lines if not x["ok"]]
    names = [x["name"] for x in lines]
    for want in ("opens", "node 1 (right) answers", "node 2 (left) heartbeat", "node 1 (right) error register 0x1001",
                 "node 2 (left) error field 0x1003", "node 1 (right) state", "joint limits and gearing",
                 "camera delivers frames", "camera exposure", "marker found and measurable",
                 "checkerboard calibrates"):
        assert any(want in n for n in names), (want, names)


@pytest.mark.parametrize("fault, failing", [
    ("sim.faults={silent_nodes: [2]}", ["node 2 (left) answers"]),
    ("sim.faults={no_heartbeat: [1]}", ["node 1 (right) heartbeat"]),
    ("sim.faults={error_register: {1: 0x8611}}", ["node 1 (right) error register 0x1001",
                                                  "node 1 (right) error field 0x1003"]),
    ("sim.lights_off_s=[0, 1000]", ["camera exposure"]),
])
def test_each_injected_fault_gives_its_fail_line_and_exit_1(capsys, fault, failing):
    rc, lines = _check(capsys, "sim", fault)
    bad = [x for x in lines if not x["ok"]]
    assert rc == 1 and [x["name"] for x in bad] == failing
    assert all(x["hint"] for x in bad)
    if "error_register" in fault:
        assert "0x00008611" in bad[1]["detail"]


@pytest.mark.slow          # the drives in their own process over slcan: make test
def test_a_fault_over_slcan_too(capsys):
    rc, lines = _check(capsys, "sim-lab", "sim.faults={error_register: {2: 0x8611}}")
    assert rc == 1 and [x["name"] for x in lines if not x["ok"]] == ["node 2 (left) error register 0x1001",
                                                                   "node 2 (left) error field 0x1003"]


def test_the_lab_rig_without_a_bus_fails_at_the_first_line_in_a_sentence(capsys):
    rc = main(["rig", "check", "--rig", "lab"])
    out = capsys.readouterr().out.splitlines()
    assert rc == 1
    assert out[0].startswith("FAIL  CAN interface socketcan:can0 opens: ")
    assert "Errno" not in out[0] and out[1].strip().startswith("fix: ")


def test_can_open_hints_are_sentences():
    what, fix = can_open_hint(OSError(errno.EAFNOSUPPORT, "Address family not supported by protocol"),
                              "socketcan", "can0", 1_000_000)
    assert "no SocketCAN" in what and "modprobe" in fix
    what, fix = can_open_hint(OSError(errno.ENODEV, "No such device"), "socketcan", "can1", 500_000)
    assert "can1" in what and "ip link set can1 up type can bitrate 500000" in fix
    what, fix = can_open_hint(OSError(errno.ENETDOWN, "Network is down"), "socketcan", "can0", 1_000_000)
    assert "down" in what
    what, fix = can_open_hint(Exception("could not open port /dev/ttyACM9"), "slcan", "/dev/ttyACM9", 1_000_000)
    assert "/dev/ttyACM9" in what and "can.channel" in fix


def test_limits_and_gearing_against_the_protocol():
    assert limits_line(HandConfig()).ok
    narrow = HandConfig(limits_deg={"right": (-5.0, 20.0), "left": (-25.0, 35.0)})
    line = limits_line(narrow)
    assert not line.ok and "right needs [-12.8, 27.2] deg" in line.detail
    geared = HandConfig(gear_ratio=1e7)
    assert "overflow" in limits_line(geared).detail


def test_the_heartbeat_period_survives_a_stalled_reader_and_catches_a_wrong_producer_time():
    hand = HandConfig()                                   # 100 ms configured
    p = hand.heartbeat_period_ms / 1000.0
    steady = [k * p for k in range(6)]
    assert heartbeat_line("n", steady, hand).ok
    # the PC stalled 0.5 s: the heartbeats sent meanwhile read at once (the median of the
    # intervals ~0; the check once said "every 41 ms" of a drive sending every 100 in a CI run)
    burst = [0.0, 0.1, 0.6, 0.6004, 0.6008, 0.6012, 0.6016, 0.7]
    line = heartbeat_line("n", burst, hand)
    assert line.ok and "every 100 ms" in line.detail, line
    # a producer time that did not stick: the drive's default 1 s, or twice the period
    for factor in (10, 2):
        line = heartbeat_line("n", [k * factor * p for k in range(3)], hand)
        assert not line.ok and "does not stick" in line.hint, line
    assert not heartbeat_line("n", [0.0], hand).ok


def test_exposure_and_marker_on_frames():
    rng = np.random.default_rng(0)
    lit = np.full((120, 160), 200, np.uint8)
    lit[40:70, 50:120] = 20
    assert exposure_line(lit).ok and marker_line(lit).ok
    assert not exposure_line((lit * 0.05).astype(np.uint8)).ok
    white = np.full((120, 160), 255, np.uint8)
    assert "saturated" in exposure_line(white).detail
    noise = rng.integers(150, 250, (120, 160)).astype(np.uint8)
    assert not marker_line(noise).ok
