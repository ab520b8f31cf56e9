"""The ``canopen`` backend: each finger a CiA 402 stepper drive in Profile Position mode.

Bring-up per drive (SDO unless said): NMT pre-operational; identify (0x1000 must say CiA
402); heartbeat producer 0x1017 and a consumer watchdog here; EMCY callback; PDO mapping
RPDO1 = controlword + target position, TPDO1 = statusword + position actual (event-driven,
event timer), the drive's other PDOs disabled; profile velocity/acceleration/deceleration
0x6081/0x6083/0x6084, quick-stop deceleration 0x6085; mode 0x6060 = 1, read back from
0x6061; NMT start; then the 402 state machine to OPERATION ENABLED by controlword over
RPDO1 (fault reset first when the drive is in FAULT).

A move: RPDO1 with the target and controlword bits 4 (new set-point) and 5 (change set
immediately) → wait for statusword bit 12 (set-point acknowledge) on both drives → clear
bit 4 → wait for bit 10 (target reached) with the position within tolerance on both.

Every CAN frame, sent and received, goes to the recorder's ``/can/frames`` — the received
ones through a listener on the network's own notifier (python-can ≥ 4.6 allows only one
notifier per bus), the sent ones from :meth:`_LoggingNetwork.send_message`.
"""

from __future__ import annotations

import logging
import struct
import threading
import time
from pathlib import Path

import can
import canopen
from canopen.sdo.exceptions import SdoAbortedError, SdoCommunicationError

from hardware.cia402 import (OD_MODE, OD_MODE_DISPLAY, OD_STATUSWORD,
                             CW_CHANGE_IMMEDIATELY, CW_DISABLE_VOLTAGE, CW_ENABLE, CW_FAULT_RESET, CW_NEW_SETPOINT,
                             CW_QUICK_STOP, CW_SHUTDOWN, CW_SWITCH_ON, MODE_HOMING, MODE_PROFILE_POSITION,
                             SW_HOMING_ATTAINED, SW_HOMING_ERROR, SW_SETPOINT_ACK, SW_TARGET_REACHED, state_of)
from hardware.hand import FINGERS, Hand, HandConfig, HandFault

log = logging.getLogger(__name__)

__all__ = ["CanopenHand"]

_RPDO1 = struct.Struct("<Hi")
_TPDO1 = struct.Struct("<Hi")
DEFAULT_EDS = Path(__file__).resolve().parent / "cia402_stepper.eds"   # the drives' object dictionary


def _map_pdo(pdo, cob_id: int, objects, event_timer_ms: int | None = None) -> None:
    """Map ``objects`` into one PDO, event-driven (transmission type 255), and write it (SDO)."""
    pdo.clear()
    for index in objects:
        pdo.add_variable(index)
    pdo.cob_id = cob_id
    pdo.trans_type = 255
    if event_timer_ms is not None:
        pdo.event_timer = event_timer_ms
    pdo.enabled = True
    pdo.save()


class _LoggingNetwork(canopen.Network):
    """A canopen network that reports every frame it sends."""

    def __init__(self, on_tx):
        super().__init__()
        self._on_tx = on_tx

    def send_message(self, can_id: int, data, remote: bool = False) -> None:
        super().send_message(can_id, data, remote)
        self._on_tx(can_id, bytes(data), remote)


class _RxLogger(can.Listener):
    def __init__(self, on_rx):
        self._on_rx = on_rx

    def on_message_received(self, msg: can.Message) -> None:
        self._on_rx(msg)


class _Drive:
    """What the master knows about one drive, updated from its TPDO1."""

    def __init__(self, finger: str, node_id: int):
        self.finger, self.id = finger, node_id
        self.node: canopen.RemoteNode | None = None
        self.statusword: int | None = None
        self.position: int | None = None
        self.updates = 0
        self.last_heartbeat = 0.0
        self.target = 0
        self.rpdo_cob = 0x200 + node_id
        self.tpdo_cob = 0x180 + node_id


class HeartbeatWatch:
    """The heartbeat consumer's rule, apart from its thread and clock: a drive is lost when it
    has been silent for longer than ``limit_s`` *while this PC ran*. The watchdog looks every
    ``tick_s``; a look that comes late means this PC did not run it (load, a stalled VM), and
    its bus reader did not run either: the heartbeats of that time wait unread. Each drive's
    silence is credited with the stalls since it was last heard — not only the last look's
    (once the reader's backlog took longer to drain than a tick, the look after a long stall
    counted the whole stall as the drive's silence) — so a drive that is really gone is
    reported ``limit_s`` after its last heartbeat plus the time this PC stood still."""

    def __init__(self, limit_s: float, tick_s: float):
        self.limit, self.tick = float(limit_s), float(tick_s)
        self._last: float | None = None
        self._seen: dict = {}
        self._credit: dict = {}

    def lost(self, now: float, heard: dict) -> list:
        """(key, seconds since last heard) of each drive lost at ``now``, given when each was
        last heard (``heard``: key -> the time of its last heartbeat)."""
        start = None if self._last is None else self._last + self.tick    # this look's stall began
        self._last = now
        out = []
        for k, t in heard.items():
            if self._seen.get(k) != t:                 # heard since the last look: silent anew
                self._seen[k], self._credit[k] = t, 0.0
            if start is not None and now > start:
                self._credit[k] += max(0.0, now - max(t, start))
            if now - t - self._credit[k] > self.limit:
                out.append((k, now - t))
        return out


class CanopenHand(Hand):
    """Two CiA 402 drives on one CAN bus (see the module docstring)."""

    def __init__(self, config: HandConfig, recorder=None, clock_ns=time.time_ns, eds: str | Path | None = None):
        super().__init__(config, recorder)
        self._warnings: dict[int, str] = {}
        self._clock_ns = clock_ns
        self._eds = str(eds or DEFAULT_EDS)
        self._cond = threading.Condition()
        self._drives = {f: _Drive(f, int(config.nodes[f])) for f in FINGERS}
        self._by_id = {d.id: d for d in self._drives.values()}
        self._watchdog: threading.Thread | None = None
        self._stop_watchdog = threading.Event()
        self.network = _LoggingNetwork(self._log_tx)
        self.network.NOTIFIER_CYCLE = 0.1     # closing the hand waits at most this for the receive loop (canopen: 1 s)
        try:
            self.network.connect(interface=config.interface, channel=config.channel, bitrate=config.bitrate,
                                 **dict(config.options))
        except (can.CanError, OSError, ValueError, ImportError) as exc:
            raise HandFault(None, f"cannot open CAN bus {config.interface}:{config.channel} ({exc})") from None
        self.network.notifier.add_listener(_RxLogger(self._log_rx))
        for d in self._drives.values():
            d.node = self.network.add_node(d.id, self._eds)
            d.node.sdo.RESPONSE_TIMEOUT = config.sdo_timeout_s
            d.node.sdo.MAX_RETRIES = 1          # one attempt (canopen counts attempts; 0 would loop forever)
            d.node.emcy.add_callback(lambda err, d=d: self._on_emcy(d, err))
            d.node.nmt.add_heartbeat_callback(lambda state, d=d: self._on_heartbeat(d, state))
            self.network.subscribe(d.tpdo_cob, lambda can_id, data, ts, d=d: self._on_tpdo(d, data))

    # -- the bus log
    def _frame(self, can_id, data, direction, extended=False, remote=False, t_ns=None):
        if self.recorder is None:
            return
        try:
            self.recorder.log("/can/frames", {
                "arbitration_id": int(can_id), "is_extended_id": bool(extended), "is_remote_frame": bool(remote),
                "dlc": len(data), "data": bytes(data).hex(), "direction": direction,
                "channel": str(self.config.channel)}, self._clock_ns() if t_ns is None else t_ns)
        except Exception:       # a closed recorder must not break the bus
            log.debug("frame not recorded", exc_info=True)

    def _log_tx(self, can_id, data, remote):
        self._frame(can_id, data, "tx", remote=remote)

    def _log_rx(self, msg: can.Message):
        self._frame(msg.arbitration_id, msg.data, "rx", msg.is_extended_id, msg.is_remote_frame)

    # -- callbacks (notifier thread)
    def _on_tpdo(self, d: _Drive, data) -> None:
        if len(data) < _TPDO1.size:
            return
        sw, pos = _TPDO1.unpack_from(bytes(data))
        with self._cond:
            d.statusword, d.position = sw, pos
            d.updates += 1
            self._cond.notify_all()

    def _on_emcy(self, d: _Drive, err) -> None:
        """A fault (error register set) stops the hand; a warning (error register 0, e.g. a
        temperature warning) is kept in :meth:`warnings` until the drive sends EMCY 0x0000."""
        if err.code == 0:
            self._warnings.pop(d.id, None)
            return
        if err.register == 0:
            self._warnings[d.id] = f"EMCY 0x{err.code:04X} ({err.get_desc() or 'no description'}), a warning"
            log.warning("node %d (%s finger): %s", d.id, d.finger, self._warnings[d.id])
            return
        self._async_fault(HandFault(d.id, f"EMCY 0x{err.code:04X} ({err.get_desc() or 'no description'})",
                                    d.finger))

    def warnings(self) -> dict[int, str]:
        return dict(self._warnings)

    def _on_heartbeat(self, d: _Drive, state: int) -> None:
        d.last_heartbeat = time.monotonic()

    def _async_fault(self, fault: HandFault) -> None:
        # stop now, from this thread; the caller's next wait raises it
        threading.Thread(target=self._on_fault, args=(fault,), name="lmee-hand-fault", daemon=True).start()
        with self._cond:
            self._cond.notify_all()

    def _watch(self) -> None:
        period = self.config.heartbeat_period_ms / 1000.0
        limit = period * self.config.heartbeat_timeout_factor
        watch = HeartbeatWatch(limit, period / 2)
        watch.lost(time.monotonic(), {f: d.last_heartbeat for f, d in self._drives.items()})
        while not self._stop_watchdog.wait(period / 2):
            lost = watch.lost(time.monotonic(), {f: d.last_heartbeat for f, d in self._drives.items()})
            if lost:
                d, silent = self._drives[lost[0][0]], lost[0][1]
                self._async_fault(HandFault(d.id, f"heartbeat lost (none for {silent * 1000:.0f} ms, limit "
                                                  f"{limit * 1000:.0f} ms)", d.finger))
                return

    # -- SDO helpers
    def _sdo_write(self, d: _Drive, index: int, sub: int, value: int, what: str) -> None:
        try:
            var = d.node.sdo[index] if not sub else d.node.sdo[index][sub]
            var.raw = value
        except SdoCommunicationError as exc:
            raise HandFault(d.id, f"no answer writing {what} 0x{index:04X}:{sub} (SDO {exc})", d.finger) from None
        except SdoAbortedError as exc:
            raise HandFault(d.id, f"drive refused {what} 0x{index:04X}:{sub} = {value} ({exc})", d.finger) from None

    def _sdo_read(self, d: _Drive, index: int, what: str) -> int:
        try:
            return d.node.sdo[index].raw
        except SdoCommunicationError as exc:
            raise HandFault(d.id, f"no answer reading {what} 0x{index:04X} (SDO {exc})", d.finger) from None
        except SdoAbortedError as exc:
            raise HandFault(d.id, f"cannot read {what} 0x{index:04X} ({exc})", d.finger) from None

    def _rpdo(self, d: _Drive, cw: int, target: int | None = None) -> None:
        if target is not None:
            d.target = int(target)
        self.network.send_message(d.rpdo_cob, _RPDO1.pack(cw, d.target))

    # -- waiting
    def _wait(self, done, timeout: float, on_timeout) -> None:
        """Wait until ``done()`` (checked under the condition), a fault, or the timeout."""
        deadline = time.monotonic() + timeout
        with self._cond:
            while True:
                if self._fault is not None:
                    raise self._fault
                if done():
                    return
                left = deadline - time.monotonic()
                if left <= 0:
                    raise on_timeout()
                self._cond.wait(min(left, 0.05))

    # -- hooks
    def _enable(self) -> None:
        c = self.config
        cpd = c.counts_per_deg
        for d in self._drives.values():
            d.node.nmt.state = "PRE-OPERATIONAL"
            device = self._sdo_read(d, 0x1000, "device type")
            if device & 0xFFFF != 402:
                raise HandFault(d.id, f"device type 0x{device:08X} is not a CiA 402 drive", d.finger)
            d.last_heartbeat = time.monotonic()     # the first heartbeat comes one period later
            self._sdo_write(d, 0x1017, 0, int(c.heartbeat_period_ms), "heartbeat time")
            self._configure_pdos(d)
            self._sdo_write(d, 0x6081, 0, int(round(c.profile_velocity_deg_s * cpd)), "profile velocity")
            acc = int(round(c.profile_acceleration_deg_s2 * cpd))
            self._sdo_write(d, 0x6083, 0, acc, "profile acceleration")
            self._sdo_write(d, 0x6084, 0, acc, "profile deceleration")
            self._sdo_write(d, 0x6085, 0, int(round(c.quick_stop_deceleration_deg_s2 * cpd)), "quick stop deceleration")
            self._sdo_write(d, 0x6060, 0, 1, "mode of operation")
            mode = self._sdo_read(d, 0x6061, "mode of operation display")
            if mode != 1:
                raise HandFault(d.id, f"mode of operation reads back {mode}, not 1 (Profile Position)", d.finger)
        if self._watchdog is None:
            self._stop_watchdog.clear()
            self._watchdog = threading.Thread(target=self._watch, name="lmee-heartbeat-watchdog", daemon=True)
            self._watchdog.start()
        for d in self._drives.values():
            d.node.nmt.state = "OPERATIONAL"
        for d in self._drives.values():
            self._wait(lambda d=d: d.statusword is not None, c.state_timeout_s,
                       lambda d=d: HandFault(d.id, "no TPDO after NMT start", d.finger))
            d.target = d.position
            if state_of(d.statusword) in ("FAULT", "FAULT REACTION ACTIVE"):
                self._rpdo(d, CW_DISABLE_VOLTAGE)
                self._rpdo(d, CW_FAULT_RESET)
                self._wait_state(d, ("SWITCH ON DISABLED",), "fault reset")
        for cw, state in ((CW_SHUTDOWN, "READY TO SWITCH ON"), (CW_SWITCH_ON, "SWITCHED ON"),
                          (CW_ENABLE, "OPERATION ENABLED")):
            for d in self._drives.values():
                self._rpdo(d, cw)
            for d in self._drives.values():
                self._wait_state(d, (state,), f"transition to {state}")

    def _wait_state(self, d: _Drive, states, what: str) -> None:
        self._wait(lambda: d.statusword is not None and state_of(d.statusword) in states,
                   self.config.state_timeout_s,
                   lambda: HandFault(d.id, f"refused {what} (state {state_of(d.statusword or 0)}, "
                                           f"statusword 0x{(d.statusword or 0):04X})", d.finger))

    def _configure_pdos(self, d: _Drive) -> None:
        node = d.node
        try:
            node.tpdo.read()
            node.rpdo.read()
            for maps in (node.tpdo, node.rpdo):
                for num, pdo in maps.items():
                    if num != 1 and pdo.enabled:
                        pdo.enabled = False
                        pdo.save()
            _map_pdo(node.rpdo[1], d.rpdo_cob, (0x6040, 0x607A))        # controlword, target position
            _map_pdo(node.tpdo[1], d.tpdo_cob, (0x6041, 0x6064), event_timer_ms=20)  # statusword, position
        except SdoCommunicationError as exc:
            raise HandFault(d.id, f"no answer while mapping PDOs (SDO {exc})", d.finger) from None
        except SdoAbortedError as exc:
            raise HandFault(d.id, f"drive refused the PDO mapping ({exc})", d.finger) from None

    def _move(self, theta_r: float, theta_l: float, timeout: float) -> tuple[float, float]:
        c = self.config
        targets = {"right": c.counts_from_deg("right", theta_r), "left": c.counts_from_deg("left", theta_l)}
        drives = list(self._drives.values())
        for d in drives:
            with self._cond:
                d.updates_at_cmd = d.updates
            self._rpdo(d, CW_ENABLE | CW_NEW_SETPOINT | CW_CHANGE_IMMEDIATELY, targets[d.finger])
        for d in drives:
            self._wait(lambda d=d: d.statusword is not None and d.statusword & SW_SETPOINT_ACK,
                       c.state_timeout_s,
                       lambda d=d: HandFault(d.id, "set-point not acknowledged (statusword bit 12)", d.finger))
        for d in drives:
            self._rpdo(d, CW_ENABLE)
        tol = c.position_tolerance_counts

        def reached(d):
            sw = d.statusword
            return (sw is not None and sw & SW_TARGET_REACHED and not sw & SW_SETPOINT_ACK
                    and d.position is not None and abs(d.position - d.target) <= tol)

        for d in drives:
            self._wait(lambda d=d: reached(d), timeout,
                       lambda d=d: HandFault(d.id, f"target not reached within {timeout:g} s (position "
                                                   f"{d.position}, target {d.target} microsteps)", d.finger))
        with self._cond:
            return (c.deg_from_counts("right", self._drives["right"].position),
                    c.deg_from_counts("left", self._drives["left"].position))

    def _set_mode(self, d: _Drive, mode: int) -> None:
        self._sdo_write(d, OD_MODE, 0, mode, "mode of operation")
        got = self._sdo_read(d, OD_MODE_DISPLAY, "mode of operation display")
        if got != mode:
            raise HandFault(d.id, f"mode of operation reads back {got}, not {mode}", d.finger)

    def _homed(self) -> dict[str, bool]:
        out = {}
        from hardware.cia402 import read_homed

        for d in self._drives.values():
            out[d.finger] = read_homed(lambda m, d=d: self._set_mode(d, m),
                                       lambda d=d: self._sdo_read(d, OD_STATUSWORD, "statusword"))
        return out

    def _home(self, timeout: float, should_stop=None) -> tuple[float, float]:
        c, h = self.config, self.config.homing
        cpd = c.counts_per_deg
        drives = list(self._drives.values())
        for d in drives:
            self._sdo_write(d, 0x6098, 0, int(h["method"]), "homing method")
            self._sdo_write(d, 0x6099, 1, int(round(h["speed_deg_s"] * cpd)), "homing speed (switch)")
            self._sdo_write(d, 0x6099, 2, int(round(h["zero_speed_deg_s"] * cpd)), "homing speed (zero)")
            self._sdo_write(d, 0x609A, 0, int(round(h["acceleration_deg_s2"] * cpd)), "homing acceleration")
            self._sdo_write(d, 0x607C, 0, c.counts_from_deg(d.finger, float(h["offset_deg"])), "home offset")
            self._set_mode(d, MODE_HOMING)
            self._rpdo(d, CW_ENABLE)
        for d in drives:
            with self._cond:
                d.updates_at_cmd = d.updates
            self._rpdo(d, CW_ENABLE | CW_NEW_SETPOINT)       # bit 4: homing operation start

        def settled(d):
            # a statusword sent after the start (the TPDO's event timer sends one at the latest),
            # not the "attained" of an earlier homing
            if d.updates < d.updates_at_cmd + 2:
                return False
            sw = d.statusword
            if sw is not None and sw & SW_HOMING_ERROR:
                raise HandFault(d.id, f"homing error (method {h['method']}; statusword 0x{sw:04X}): check the home "
                                      "switch and hand.homing", d.finger)
            return sw is not None and sw & SW_HOMING_ATTAINED and sw & SW_TARGET_REACHED

        for d in drives:
            self._wait(lambda d=d: (should_stop is not None and should_stop()) or settled(d), timeout,
                       lambda d=d: HandFault(d.id, f"homing not attained within {timeout:g} s", d.finger))
        for d in drives:
            self._rpdo(d, CW_ENABLE)
            self._set_mode(d, MODE_PROFILE_POSITION)
            pos = self._sdo_read(d, 0x6064, "position actual")
            with self._cond:
                d.position = d.target = pos
        return self._read()

    def _read(self) -> tuple[float, float]:
        with self._cond:
            pos = {f: d.position for f, d in self._drives.items()}
        if any(v is None for v in pos.values()):
            pos = {f: self._sdo_read(d, 0x6064, "position actual") for f, d in self._drives.items()}
        c = self.config
        return c.deg_from_counts("right", pos["right"]), c.deg_from_counts("left", pos["left"])

    def _quick_stop(self) -> None:
        for d in self._drives.values():
            if d.statusword is not None:
                self._rpdo(d, CW_QUICK_STOP)
        deadline = time.monotonic() + 0.5
        with self._cond:
            while time.monotonic() < deadline:
                busy = [d for d in self._drives.values() if d.statusword is not None
                        and state_of(d.statusword) in ("OPERATION ENABLED", "QUICK STOP ACTIVE")
                        and time.monotonic() - d.last_heartbeat < 1.0]
                if not busy:
                    break
                self._cond.wait(0.02)

    def _disable(self) -> None:
        for d in self._drives.values():
            if d.statusword is not None:
                self._rpdo(d, CW_DISABLE_VOLTAGE)
        # wait (bounded) until every drive that is alive says so: "disabled" means confirmed
        deadline = time.monotonic() + self.config.state_timeout_s
        with self._cond:
            while time.monotonic() < deadline:
                busy = [d for d in self._drives.values() if d.statusword is not None
                        and state_of(d.statusword) not in ("SWITCH ON DISABLED", "FAULT", "NOT READY TO SWITCH ON")
                        and time.monotonic() - d.last_heartbeat < 1.0]
                if not busy:
                    break
                self._cond.wait(0.02)
        # the hand's own word on it, in the run's log (which stays where a full disk stops the run file)
        said = ", ".join(f"node {d.id} {state_of(d.statusword) if d.statusword is not None else 'silent'}"
                         for d in self._drives.values())
        if said != getattr(self, "_said_disabled", None):
            log.info("the hand is disabled: %s", said)
            self._said_disabled = said

    def _shutdown(self) -> None:
        self._stop_watchdog.set()
        if self._watchdog is not None and self._watchdog is not threading.current_thread():
            self._watchdog.join(timeout=2)
        self._watchdog = None
        for t in threading.enumerate():
            if t.name == "lmee-hand-fault" and t is not threading.current_thread():
                t.join(timeout=2)
        try:
            for d in self._drives.values():
                d.node.nmt.state = "PRE-OPERATIONAL"
        except (can.CanError, OSError, ValueError) as exc:     # the bus is going away: said, not hidden
            log.warning("closing the hand: NMT pre-operational not sent (%s)", exc)
        self.network.disconnect()
