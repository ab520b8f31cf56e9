"""The hand over CAN: our driver on emulated CiA 402 drives, an independent canopen master,
injected faults, limits, and the bus log.

``TestHand`` and the fault cases run against the emulated drives twice: on a python-can
virtual bus in this process, and in a process of their own behind an emulated slcan
USB–CAN adapter on a pty, which the master opens with python-can's own ``slcan`` backend
(``hardware.sim.drive_server``). Set
``LMEE_CAN_INTERFACE`` and ``LMEE_CAN_CHANNEL`` (and optionally ``LMEE_CAN_NODES=1,2``) to
run the same class against a real bus with two drives, which must be free to move a few
degrees.
"""

from __future__ import annotations

import _thread
import itertools
import os
import threading
import time

import can
import pytest

from hardware.hand import HandConfig, HandFault, JointLimitError, hand_config_from_mapping, open_hand
from hardware.sim import EDS_PATH, emulated_drives
from lmee.errors import ConfigError

_counter = itertools.count()
REAL = os.environ.get("LMEE_CAN_INTERFACE")


class Recorder:
    def __init__(self):
        self.frames, self.events = [], []
        self.lock = threading.Lock()

    def log(self, topic, message, t_ns=None):
        with self.lock:
            if topic == "/can/frames":
                self.frames.append(message)

    def log_event(self, kind, message="", t_ns=None, level=2, **fields):
        self.events.append({"kind": kind, "message": message, "level": level, **fields})


TRANSPORTS = ("virtual", "slcan")
# python-can's slcan backend sleeps 2 s after opening the port by default (for adapters that
# reset on open); the emulated adapter does not
_OPTIONS = {"virtual": {}, "slcan": {"sleep_after_open": 0}}
#: the faults over slcan in make test; test-fast sees them on the virtual bus and slcan's own
#: moves, stops and independent master below
FAULT_TRANSPORTS = ("virtual", pytest.param("slcan", marks=pytest.mark.slow))


def _channel():
    return f"lmee-test-{os.getpid()}-{next(_counter)}"


def _config(emu, **kw) -> HandConfig:
    """The master's config for an emulator's bus (virtual channel or the adapter's pty). The SDO
    timeout is the simulated rig's 1 s, not a real drive's 0.3 s: the emulated drives answer from
    this test's own process, and under the suite's load a bring-up read once waited longer. The
    heartbeat's limit is the simulated rig's too (8 periods, config/rigs/sim.yaml), not a real
    drive's 3: a CI run under the suite's load once starved the slcan emulator's process 657 ms."""
    return HandConfig(interface=emu.interface, channel=emu.channel, options=_OPTIONS[emu.interface],
                      **{"sdo_timeout_s": 1.0, "heartbeat_timeout_factor": 8.0, **kw})


@pytest.fixture(params=TRANSPORTS)
def bus(request):
    """(HandConfig, emulator or None) — the emulated drives unless a real bus is named."""
    if REAL:
        if request.param != "virtual":
            pytest.skip("a real bus is named: run once")
        nodes = [int(n) for n in os.environ.get("LMEE_CAN_NODES", "1,2").split(",")]
        cfg = HandConfig(interface=REAL, channel=os.environ["LMEE_CAN_CHANNEL"],
                         nodes={"right": nodes[0], "left": nodes[1]})
        yield cfg, None
        return
    with emulated_drives(_channel(), [1, 2], transport=request.param, speed=20.0) as emu:
        yield _config(emu), emu


def _states(emu):
    return {n: d.state for n, d in emu.drives.items()}


class TestHand:
    def test_enable_move_read_disable(self, bus):
        cfg, emu = bus
        rec = Recorder()
        with open_hand(cfg, recorder=rec) as hand:
            hand.enable()
            if emu is not None:
                assert _states(emu) == {1: "OPERATION ENABLED", 2: "OPERATION ENABLED"}
                assert all(d.mode == 1 for d in emu.drives.values())
            r, l = hand.move_to(2.4, 2.4)
            assert abs(r - 2.4) < 2 / cfg.counts_per_deg and abs(l - 2.4) < 2 / cfg.counts_per_deg
            assert hand.read_joints() == pytest.approx((r, l))
            hand.move_to(-1.0, 3.0)
            if emu is not None:
                pos = emu.positions()
                assert pos[1] == cfg.counts_from_deg("right", -1.0) and pos[2] == cfg.counts_from_deg("left", 3.0)
            hand.move_to(0.0, 0.0)
        if emu is not None:
            assert _states(emu) == {1: "SWITCH ON DISABLED", 2: "SWITCH ON DISABLED"}
        assert rec.events == []
        dirs = {f["direction"] for f in rec.frames}
        assert dirs == {"rx", "tx"}
        # the bus log has the NMT start, SDO traffic, RPDO set-points and TPDOs
        ids = {f["arbitration_id"] for f in rec.frames}
        assert {0x000, 0x601, 0x581, 0x201, 0x181, 0x202, 0x182} <= ids

    def test_out_of_range_is_refused_before_anything_is_sent(self, bus):
        cfg, _ = bus
        rec = Recorder()
        # a second listener on the bus (a serial port has one owner: not on slcan)
        sniffer = can.Bus(interface=cfg.interface, channel=cfg.channel) if cfg.interface == "virtual" else None
        try:
            with open_hand(cfg, recorder=rec) as hand:
                hand.enable()
                time.sleep(0.05)
                if sniffer is not None:
                    while sniffer.recv(timeout=0) is not None:
                        pass
                n = len(rec.frames)
                before = [f for f in rec.frames if f["direction"] == "tx"]
                for bad in ((40.0, 0.0), (0.0, -30.0), (float("nan"), 0.0)):
                    with pytest.raises(JointLimitError, match="nothing was sent|not a finite"):
                        hand.move_to(*bad)
                tx_after = [f for f in rec.frames[n:] if f["direction"] == "tx"]
                assert len([f for f in rec.frames if f["direction"] == "tx"]) == len(before)
                assert tx_after == []
                if sniffer is not None:
                    seen = []
                    while (m := sniffer.recv(timeout=0)) is not None:
                        seen.append(m.arbitration_id)
                    # only the drives' own TPDOs and heartbeats: no RPDO, SDO or NMT from the master
                    assert all(i in (0x181, 0x182, 0x701, 0x702) for i in seen), [hex(i) for i in seen]
                assert hand.fault is None
                hand.move_to(1.0, 1.0)       # still usable
        finally:
            if sniffer is not None:
                sniffer.shutdown()


def _fault_case(settings, action, expect_node, expect_cause, transport, timeout=5.0):
    rec = Recorder()
    before = set(threading.enumerate())
    t0 = time.monotonic()
    with emulated_drives(_channel(), [1, 2], transport=transport, speed=20.0, **settings) as emu:
        cfg = _config(emu)
        with pytest.raises(HandFault) as info:
            with open_hand(cfg, recorder=rec) as hand:
                action(hand)
        elapsed = time.monotonic() - t0
        states = _states(emu)
    time.sleep(0.05)
    left = [t.name for t in set(threading.enumerate()) - before if t.is_alive()]
    assert info.value.node == expect_node and expect_cause in info.value.cause, str(info.value)
    assert f"node {expect_node}" in str(info.value)
    live = [n for n in (1, 2) if n not in settings.get("silent_nodes", ())
            and n not in settings.get("heartbeat_loss_at_s", {})]
    for n in live:
        assert states[n] in ("SWITCH ON DISABLED", "FAULT"), states   # stopped and disabled
    faults = [e for e in rec.events if e["kind"] == "fault"]
    assert len(faults) == 1 and faults[0]["node"] == expect_node and expect_cause in faults[0]["message"]
    assert left == [], left
    assert elapsed < timeout, elapsed
    return info.value, states


# Injected faults come at 12 s of emulator time (0.6 s of wall time at speed 20): after the
# hand has connected and enabled even on a loaded machine. (A fault before the master
# connects is cleared by its fault reset at enable, as on a real bus.)
def _enable_and_move(hand, n=2000):
    hand.enable()
    for i in range(n):
        hand.move_to(5.0 * (i % 2), -5.0 * (i % 2))


@pytest.mark.parametrize("transport", FAULT_TRANSPORTS)
def test_fault_drive_never_answers(transport):
    _fault_case({"silent_nodes": [2]}, lambda h: h.enable(), 2, "no answer", transport)


@pytest.mark.parametrize("transport", FAULT_TRANSPORTS)
def test_fault_heartbeat_loss(transport):
    _, states = _fault_case({"heartbeat_loss_at_s": {1: 12.0}}, _enable_and_move, 1, "heartbeat lost", transport)


@pytest.mark.parametrize("transport", FAULT_TRANSPORTS)
def test_fault_following_error_emcy(transport):
    _, states = _fault_case({"following_error_at_s": {2: 12.0}}, _enable_and_move, 2, "EMCY 0x8611", transport)
    assert states[2] == "FAULT"


@pytest.mark.parametrize("transport", FAULT_TRANSPORTS)
def test_fault_refused_state_transition(transport):
    _fault_case({"refuse_transition": {1: "OPERATION ENABLED"}}, lambda h: h.enable(), 1,
                "refused transition to OPERATION ENABLED", transport)


@pytest.mark.parametrize("transport", FAULT_TRANSPORTS)
def test_fault_target_not_reached_in_time(transport):
    def act(h):
        h.enable()
        h.move_to(30.0, 30.0, timeout=0.005)
    _fault_case({}, act, 1, "target not reached", transport)


@pytest.mark.parametrize("transport", TRANSPORTS)
def test_ctrl_c_stops_both_drives(transport):
    rec = Recorder()
    with emulated_drives(_channel(), [1, 2], transport=transport, speed=1.0) as emu:
        with pytest.raises(KeyboardInterrupt):
            with open_hand(_config(emu, profile_velocity_deg_s=5.0), recorder=rec) as hand:
                hand.enable()
                threading.Timer(0.2, _thread.interrupt_main).start()
                hand.move_to(30.0, 30.0, timeout=20)          # ~6 s: interrupted
        assert _states(emu) == {1: "SWITCH ON DISABLED", 2: "SWITCH ON DISABLED"}
        assert not any(d.motion.moving for d in emu.drives.values())
    assert [e["message"] for e in rec.events if e["kind"] == "fault"] == ["hand: interrupted (Ctrl-C)"]


@pytest.mark.parametrize("transport", TRANSPORTS)
def test_independent_canopen_master_completes_a_profile_position_move(transport):
    import canopen

    with emulated_drives(_channel(), [5], transport=transport, speed=10.0) as emu:
        net = canopen.Network()
        net.connect(interface=emu.interface, channel=emu.channel, **_OPTIONS[transport])
        try:
            node = canopen.BaseNode402(5, str(EDS_PATH))
            net.add_node(node)
            node.nmt.wait_for_heartbeat(timeout=2)     # canopen needs the heartbeat's NMT state first
            node.setup_402_state_machine()
            node.nmt.state = "OPERATIONAL"
            time.sleep(0.05)
            node.state = "OPERATION ENABLED"
            assert node.state == "OPERATION ENABLED"
            node.op_mode = "PROFILED POSITION"
            assert node.op_mode == "PROFILED POSITION"        # read back: the setter only warns
            node.rpdo[1]["Target position"].raw = 5000
            node.controlword = 0x0F | 0x10 | 0x20
            deadline = time.monotonic() + 3
            while not node.statusword & 0x1000:
                assert time.monotonic() < deadline
                time.sleep(0.001)
            node.controlword = 0x0F
            while not node.statusword & 0x0400:
                assert time.monotonic() < deadline
                time.sleep(0.001)
            assert node.sdo[0x6064].raw == 5000 == emu.positions()[5]
            node.state = "SWITCH ON DISABLED"
        finally:
            net.disconnect()


def test_emulated_profile_is_trapezoidal_in_emulator_time():
    from hardware.sim.drives import _Faults, EmulatedDrive, SimClock

    clock = SimClock(1.0)
    d = EmulatedDrive(1, clock, _Faults())
    for idx, v in ((0x6081, 10000), (0x6083, 100000), (0x6084, 50000)):
        d._store(idx, 0, v)
    d.state, d.mode, d.last_t = "OPERATION ENABLED", 1, 0.0
    d._store(0x607A, 0, 20000)
    d.on_controlword(0x0F)
    d.last_t = 0.0
    d.on_controlword(0x1F)
    d.last_t = 0.0
    # accelerate 0.1 s (500 steps), cruise, decelerate 0.2 s (1000 steps): 2.15 s in all
    t, samples = 0.0, []
    while d.motion.moving and t < 5:
        t += 0.01
        d._advance(t)
        samples.append((t, d.motion.p, d.motion.v))
    assert d.position == 20000 and d.target_reached
    assert abs(t - 2.15) < 0.02
    peak = max(v for _, _, v in samples)
    assert peak == pytest.approx(10000, rel=1e-6)


def test_hand_config_validation():
    with pytest.raises(ConfigError, match="hand.nodes"):
        hand_config_from_mapping({"hand": {"nodes": {"right": 1, "left": 1}}})
    with pytest.raises(ConfigError, match="hand.bogus"):
        hand_config_from_mapping({"hand": {"bogus": 1}})
    with pytest.raises(ConfigError, match="hand.limits_deg.left"):
        hand_config_from_mapping({"hand": {"limits_deg": {"right": [-1, 1], "left": [2, 1]}}})
    with pytest.raises(ConfigError, match="hand.backend"):
        hand_config_from_mapping({"hand": {"backend": "serial"}})
    cfg = hand_config_from_mapping({"can": {"interface": "socketcan", "channel": "can0", "bitrate": 500000},
                                    "hand": {"gear_ratio": 100}})
    assert cfg.counts_per_deg == pytest.approx(200 * 16 * 100 / 360)
    assert cfg.counts_from_deg("right", 1.0) == 889
    with pytest.raises(ValueError, match="not one of the emulated nodes"):
        with emulated_drives("x", [1], following_error_at_s={3: 1.0}):
            pass


@pytest.mark.parametrize("rig", ["sim", "lab"])
def test_rig_configs_load(rig):
    import yaml
    from pathlib import Path

    data = yaml.safe_load((Path(__file__).resolve().parents[1] / "config" / "rigs" / f"{rig}.yaml").read_text())
    cfg = hand_config_from_mapping(data, where=f"config/rigs/{rig}.yaml")
    assert cfg.backend == "canopen" and set(cfg.nodes) == {"right", "left"}
    assert cfg.interface == ("virtual" if rig == "sim" else "socketcan")


def test_can_log_and_faults_go_into_the_run_file(tmp_path):
    from lmee.runfile import RunReader, RunWriter

    ch = _channel()
    with emulated_drives(ch, [1, 2], speed=20.0, following_error_at_s={1: 12.0}):
        with pytest.raises(HandFault):
            with RunWriter(tmp_path / "r.mcap") as w:
                with open_hand(HandConfig(channel=ch), recorder=w) as hand:
                    _enable_and_move(hand)
    failed = tmp_path / "r.failed.mcap"
    assert failed.exists()
    msgs = list(RunReader(failed).messages(["/can/frames", "/rig/event"]))
    frames = [m.data for m in msgs if m.topic == "/can/frames"]
    events = [m.data for m in msgs if m.topic == "/rig/event"]
    assert len(frames) > 100 and {f["direction"] for f in frames} == {"rx", "tx"}
    assert any(f["arbitration_id"] == 0x81 for f in frames)          # the EMCY frame itself
    assert [e["kind"] for e in events] == ["fault", "run_failed"]
    assert events[0]["node"] == 1 and "EMCY 0x8611" in events[0]["message"]


def test_the_heartbeat_watch_forgives_a_stalled_pc_until_its_reader_catches_up_never_a_dead_drive():
    """The consumer's rule (hardware.can_hand.HeartbeatWatch), on scripted times: heartbeats
    every 0.1 s, a limit of 0.8 s, a look every 0.05 s. A PC that stands still 1.6 s and whose
    bus reader delivers the heartbeats of that time two looks later loses no drive (the rule
    before counted the stall only at the first look: the second said 1.65 s of silence); a
    drive that died in the stall, or after it, is lost 0.8 s after its last heartbeat plus the
    stall, at the first look past that."""
    from hardware.can_hand import HeartbeatWatch

    def looks(watch, times, heard_of):
        for now in times:
            lost = watch.lost(now, {"r": heard_of(now)})
            if lost:
                return now, lost
        return None

    tick = [round(0.05 * k, 2) for k in range(21)]                       # 0 .. 1.0
    after = [2.6, 2.65, 2.7] + [round(2.7 + 0.05 * k, 2) for k in range(1, 40)]
    # alive: heard every 0.1 s, but nothing of 1.1-2.6 read before the look at 2.7
    def alive(now):
        if now <= 1.0 or now >= 2.7:
            return round(int(now * 10) / 10, 1)
        return 1.0
    assert looks(HeartbeatWatch(0.8, 0.05), tick + after, alive) is None
    # died at 1.05, in the stall: lost at the first look past 1.0 + 0.8 + the stall (1.55 s)
    got = looks(HeartbeatWatch(0.8, 0.05), tick + after, lambda now: min(alive(now), 1.0))
    assert got is not None and got[0] == 3.4 and got[1] == [("r", pytest.approx(2.4))], got
    # died at 3.05, after it: lost 0.8 s after its last heartbeat (3.0), the stall long forgiven
    got = looks(HeartbeatWatch(0.8, 0.05), tick + after, lambda now: min(alive(now), 3.0))
    assert got is not None and got[0] == 3.85, got
