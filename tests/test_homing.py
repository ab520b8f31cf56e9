"""CiA 402 homing (mode 6): our driver and the independent canopen master on the emulated
drives (method 37 "the current position is home" and 21, a home switch on the negative side
read as digital input 0x60FD), the homing error, `lmee rig home`, and the runner refusing
unhomed drives unless the encoders are absolute."""

from __future__ import annotations

import itertools
import os

import pytest

from hardware.hand import HandConfig, HandFault, open_hand
from hardware.sim import EDS_PATH, emulated_drives
from lmee.cli import main

_n = itertools.count()
CPD = HandConfig().counts_per_deg
UNHOMED = dict(homed=False, power_up_counts={1: round(3 * CPD), 2: round(-4 * CPD)},
               home_switch={1: [round(-20 * CPD), "below"], 2: [round(-20 * CPD), "below"]})


def _ch():
    return f"homing-{os.getpid()}-{next(_n)}"


@pytest.mark.parametrize("transport", ["virtual", pytest.param("slcan", marks=pytest.mark.slow)])   # (slcan: make test)
def test_our_driver_homes_on_the_switch_and_the_joint_zero_is_the_hand_s(transport):
    with emulated_drives(_ch(), [1, 2], transport=transport, speed=20.0, **UNHOMED) as emu:
        opts = {"sleep_after_open": 0} if transport == "slcan" else {}
        cfg = HandConfig(interface=emu.interface, channel=emu.channel, options=opts,
                         homing={"method": 21, "speed_deg_s": 10.0, "offset_deg": -20.0})
        with open_hand(cfg) as hand:
            assert hand.homed() == {"right": False, "left": False}
            assert hand.read_joints() == (0.0, 0.0)              # the counters: 0 wherever the motors are
            r, l = hand.home()
            assert hand.homed() == {"right": True, "left": True}
            assert r == pytest.approx(-20.0, abs=1 / CPD) and l == pytest.approx(-20.0, abs=1 / CPD)
            hand.move_to(0.0, 0.0)
            phys = emu.positions()                              # where the motors are: the hand's zero now
            assert abs(phys[1]) <= 2 and abs(phys[2]) <= 2


def test_method_37_makes_the_current_position_home():
    with emulated_drives(_ch(), [1, 2], speed=20.0, **UNHOMED) as emu:
        with open_hand(HandConfig(channel=emu.channel, homing={"method": 37, "offset_deg": 1.0})) as hand:
            assert hand.home() == pytest.approx((1.0, 1.0), abs=1 / CPD)
            assert emu.positions() == {1: round(3 * CPD), 2: round(-4 * CPD)}    # nothing moved
            assert all(hand.homed().values())


def test_no_switch_is_a_homing_error_and_the_drives_stop():
    with emulated_drives(_ch(), [1, 2], speed=20.0, homed=False) as emu:
        with pytest.raises(HandFault, match="homing error"):
            with open_hand(HandConfig(channel=emu.channel, homing={"method": 21})) as hand:
                hand.home()
        assert {n: d.state for n, d in emu.drives.items()} == {1: "SWITCH ON DISABLED", 2: "SWITCH ON DISABLED"}


def test_the_independent_canopen_master_homes_the_emulated_drive():
    import canopen

    with emulated_drives(_ch(), [5], speed=20.0, homed=False, power_up_counts={5: 5000},
                         home_switch={5: [-3000, "below"]}) as emu:
        net = canopen.Network()
        net.connect(interface="virtual", channel=emu.channel)
        try:
            node = canopen.BaseNode402(5, str(EDS_PATH))
            net.add_node(node)
            node.nmt.wait_for_heartbeat(timeout=2)
            node.setup_402_state_machine()
            node.nmt.state = "OPERATIONAL"
            node.sdo[0x6098].raw = 21
            node.sdo[0x6099][1].raw = 20000
            node.sdo[0x607C].raw = -1234
            assert node.homing(timeout=5) is True
            assert node.sdo[0x6064].raw == -1234 and emu.positions()[5] == -3000
            node.state = "SWITCH ON DISABLED"
        finally:
            net.disconnect()


@pytest.mark.slow          # in make test; test-fast keeps test_rig_home_and_rig_check_on_unhomed_drives
def test_a_run_on_unhomed_drives_is_refused_unless_the_encoders_are_absolute(tmp_path, capsys):
    base = ["rig", "run", "--grasp-angle", "4.8", "--step", "2", "--set", f"can.channel={_ch()}",
            "--set", "sim.drives_homed=false", "--set", "sim.speed=50"]
    assert main([*base, "-o", str(tmp_path / "a.mcap")]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "refused" in err[0] and "nothing was recorded" in err[0], err
    assert "not homed (right, left)" in err[0] and "lmee rig home" in err[0] and "hand.absolute_encoders" in err[0]
    assert list(tmp_path.iterdir()) == []             # a refusal creates no file: no .part, no .failed
    assert main([*base, "--set", "hand.absolute_encoders=true", "-o", str(tmp_path / "b.mcap")]) == 0
    assert (tmp_path / "b.mcap").exists()


def test_rig_home_and_rig_check_on_unhomed_drives(capsys):
    sets = ["--set", f"can.channel={_ch()}", "--set", "sim.drives_homed=false"]
    assert main(["rig", "check", "--rig", "sim", *sets]) == 1
    out = capsys.readouterr().out
    assert "FAIL  node 1 (right) homed: not homed since power-up" in out and "lmee rig home" in out
    assert main(["rig", "home", "--rig", "sim", *sets, "--set", "hand.homing={method: 21, offset_deg: -20.0}"]) == 0
    out = capsys.readouterr().out
    assert "right: homed with method 21 (was not homed); the joint now reads -20.000 deg" in out


def test_a_protocol_outside_the_joint_limits_is_refused_before_any_file(tmp_path, capsys):
    assert main(["rig", "run", "--grasp-angle", "4.8", "--step", "2", "--set", f"can.channel={_ch()}",
                 "--set", "hand.limits_deg={right: [-5.0, 20.0], left: [-25.0, 35.0]}",
                 "-o", str(tmp_path / "a.mcap")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "right needs [" in err[0] and "limits [-5, 20]" in err[0], err
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("rig", ["sim", pytest.param("sim-lab", marks=pytest.mark.slow)])
def test_rig_home_is_a_recorded_plan_of_the_runner(tmp_path, capsys, rig):
    """`lmee rig home` runs homing as a plan (the rig lock, checks, stop): the drives home on the
    switch and end disabled, and the homing is recorded — its CAN frames, the homing events and
    the result — in a run file that opens like any other. On sim and on sim-lab (a rig name that
    is not its kind: the drives over slcan in their own process)."""
    from lmee.runfile import RunReader

    sets = ["--set", "sim.drives_homed=false", "--set", "hand.homing={method: 21, offset_deg: -20.0}"]
    if rig == "sim":
        sets += ["--set", f"can.channel={_ch()}"]
    out = tmp_path / "home.mcap"
    assert main(["rig", "home", "--rig", rig, *sets, "-o", str(out)]) == 0
    text = capsys.readouterr().out
    assert "right: homed with method 21 (was not homed); the joint now reads -20.000 deg" in text
    assert f"recorded {out}" in text
    r = RunReader(out).scan()
    assert r.complete and r.metadata["run"]["plan"] == "homing" and r.metadata["run"]["homing_method"] == 21
    assert r.metadata["rig"]["can"]["interface"] == ("virtual" if rig == "sim" else "slcan")
    events = [m.data for m in r.messages(["/rig/event"])]
    kinds = [e["kind"] for e in events]
    assert kinds[:2] == ["run_start", "homing_start"] and "homing_done" in kinds and kinds[-1] == "run_end"
    done = next(e for e in events if e["kind"] == "homing_done")
    assert done["homed"] == "right,left" and abs(done["right_deg"] + 20.0) < 1e-3
    assert r.expected_counts()["/can/frames"] > 20                  # SDO writes, the homing's PDOs, heartbeats


def test_homing_holds_for_an_interlock_and_a_stop_ends_it_with_the_drives_disabled(tmp_path, capsys):
    """An interlock that holds: the homing does not start (the drives never move) and, held
    past suspenders.max_suspend_s, the run is aborted, the drives disabled and the record kept
    as NAME.failed.mcap. A stop request during the homing ends it the same way."""
    from hardware.rig import home_rig, load_rig_config
    from hardware.runner import RunAborted, Runner
    from lmee.runfile import RunReader

    door = tmp_path / "door-open"
    door.write_text("")
    over = {"can.channel": _ch(), "sim.drives_homed": "false", "sim.speed": "5",
            "hand.homing": "{method: 21, offset_deg: -20.0}", "suspenders.interlock_file": str(door),
            "suspenders.max_suspend_s": "0.3", "suspenders.poll_s": "0.05"}
    out = tmp_path / "held.mcap"
    assert main(["rig", "home", "--rig", "sim", *sum((["--set", f"{k}={v}"] for k, v in over.items()), []),
                 "-o", str(out)]) == 1
    err = capsys.readouterr().err
    assert "stopped: suspended for more than 0.3 s" in err and "the drives are disabled" in err
    held = RunReader(tmp_path / "held.failed.mcap")
    kinds = [m.data["kind"] for m in held.messages(["/rig/event"])]
    assert "suspended" in kinds and "homing_start" not in kinds and kinds[-1] == "run_failed"

    cfg = load_rig_config("sim", overrides={k: v for k, v in over.items() if not k.startswith("suspenders")}
                          | {"can.channel": _ch()})
    runner = Runner()
    states = {}

    def stop_when_homing_starts(doc):
        if doc.kind == "event" and doc.data["kind"] == "homing_start":
            runner.request_stop("operator pressed stop")
        if doc.kind == "end":
            rig = runner.state.rig
            states.update({n: d.state for n, d in rig.emulator.drives.items()}, enabled=rig.hand.enabled)

    stop_when_homing_starts.synchronous = True
    runner.subscribers.append(stop_when_homing_starts)
    with pytest.raises(RunAborted, match="operator pressed stop"):
        home_rig(cfg, tmp_path / "stopped.mcap", runner=runner)
    assert states == {1: "SWITCH ON DISABLED", 2: "SWITCH ON DISABLED", "enabled": False}
    kinds = [m.data["kind"] for m in RunReader(tmp_path / "stopped.failed.mcap").messages(["/rig/event"])]
    assert "homing_start" in kinds and "homing_done" not in kinds and kinds[-1] == "run_failed"
