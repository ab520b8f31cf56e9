"""Emulated CiA 402 stepper drives on a python-can virtual bus.

Each drive is a :class:`canopen.LocalNode` with the object dictionary of
``cia402_stepper.eds`` (the SDO server, NMT slave and heartbeat are canopen's), plus what
canopen's LocalNode leaves to the application, implemented here:

* the CiA 402 state machine (controlword 0x6040 → statusword 0x6041), fault reset,
  quick stop (option code 2: decelerate with 0x6085, then SWITCH ON DISABLED);
* Profile Position mode (0x6060 = 1): the new-set-point handshake (controlword bit 4,
  statusword bit 12), change-set-immediately (bit 5), relative targets (bit 6), halt (bit 8),
  target reached (statusword bit 10); a trapezoidal profile in microsteps from profile
  velocity 0x6081, acceleration 0x6083 and deceleration 0x6084, integrated on a clock that
  may run faster than real time (``speed``);
* RPDOs decoded by the mapping in the drive's own dictionary (0x1400/0x1600…; a master
  may remap them by SDO in PRE-OPERATIONAL) and TPDOs (0x1800/0x1A00…) sent while
  OPERATIONAL: at once when a non-position value changes (the statusword, say), and every
  event timer (0x180x:5, ms) otherwise;
* EMCY on faults.

Injectable faults (keyword settings of :func:`emulated_drives`):

* ``silent_nodes=[id]`` — the drive never answers (no boot-up, SDO, PDO or heartbeat);
* ``heartbeat_loss_at_s={id: t}`` — at emulator time t the drive dies: heartbeat, PDOs and
  SDO answers stop, the motor stops;
* ``following_error_at_s={id: t}`` — at time t the drive faults with EMCY 0x8611
  (following error), statusword bits 3 and 13;
* ``refuse_transition={id: "OPERATION ENABLED"}`` — the drive ignores the command that
  would enter that state;
* ``warning_at_s={id: [t0, t1]}`` — from t0 to t1 the drive warns (not a fault): EMCY
  0x4210 (temperature) with error register 0 and statusword bit 7 (warning) at t0, EMCY
  0x0000 (no error) at t1; it keeps running;
* ``no_heartbeat=[id]`` — the drive answers SDO and PDO but its heartbeat producer never
  sends (a producer time that does not stick);
* ``homed=False`` — the drives start unhomed (homing attained clear) and, with
  ``power_up_counts={id: n}``, with their counters reading 0 where the motor is n microsteps
  from the joint's zero; ``home_switch={id: [edge, "below"|"above"]}`` puts a home switch
  (digital input 0x60FD bit 2) active below or above that physical position, for homing
  methods 21 and 19;
* ``sdo_abort={id: [index, code]}`` — the drive answers every SDO write of object ``index``
  with an SDO abort of ``code`` (e.g. ``[0x6083, 0x06090031]``: value too high), as a drive
  whose limits are tighter than the configuration does;
* ``error_register={id: code}`` — the drive boots with an error recorded: error register
  0x1001 = 0x01 (generic) and ``code`` in its pre-defined error field 0x1003 (a drive
  that faulted before this power cycle and kept its error history).

Times are on the emulator's clock: seconds since the drives started, times ``speed``.
"""

from __future__ import annotations

import contextlib
import logging
import math
import struct
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

from hardware.cia402 import (MODE_HOMING, STATE_BITS, SW_FOLLOWING_ERROR, SW_HOMING_ATTAINED, SW_HOMING_ERROR,
                             SW_REMOTE, SW_SETPOINT_ACK, SW_TARGET_REACHED, SW_VOLTAGE, SW_WARNING)

log = logging.getLogger(__name__)

EDS_PATH = Path(__file__).resolve().parents[1] / "cia402_stepper.eds"     # the same dictionary as the driver's

__all__ = ["EDS_PATH", "EmulatedDrive", "DriveEmulator", "emulated_drives"]


EMCY_FOLLOWING_ERROR = 0x8611
EMCY_TEMPERATURE = 0x4210          # "temperature device": sent as a warning (error register 0)
_DT = 2e-4          # emulator integration step, s of emulator time


def _int(v) -> int:
    """An int from an int or a string such as "0x6083" (YAML and --set give either)."""
    return int(v, 0) if isinstance(v, str) else int(v)


class SimClock:
    """Seconds since start, running ``speed`` times faster than the wall clock."""

    def __init__(self, speed: float = 1.0):
        if not (speed > 0 and math.isfinite(speed)):
            raise ValueError(f"speed must be a positive number, got {speed!r}")
        self.speed = float(speed)
        self._t0 = time.monotonic()

    def now(self) -> float:
        return (time.monotonic() - self._t0) * self.speed


@dataclass
class _Motion:
    p: float = 0.0          # position, microsteps
    v: float = 0.0          # velocity, microsteps/s
    target: float = 0.0
    moving: bool = False
    decel_override: float | None = None   # quick stop / halt
    vmax_override: float | None = None    # homing speeds


@dataclass
class _Faults:
    heartbeat_loss_at: float | None = None
    following_error_at: float | None = None
    refuse: str | None = None
    warning: tuple | None = None       # (t0, t1) emulator seconds


class EmulatedDrive:
    """One CiA 402 stepper drive (see the module docstring)."""

    def __init__(self, node_id: int, clock: SimClock, faults: _Faults, eds: Path = EDS_PATH):
        import canopen

        self.id = node_id
        self.clock = clock
        self.faults = faults
        self.node = canopen.LocalNode(node_id, str(eds))
        self.state = "NOT READY TO SWITCH ON"
        self.mode = 0
        self.motion = _Motion()
        self.last_t = clock.now()
        self.cw = 0
        self.setpoint_ack = False
        self.target_reached = True
        self.following_error = False
        self.warning = False
        self.dead = False
        # homing: the counter is the physical position (what the twin sees) minus phys_offset;
        # at power-up it reads 0 wherever the motor is, until homing sets it
        self.phys_offset = 0
        self.homed = True
        self.home_switch = None          # (edge counts, physical; "above" or "below": where it is active)
        self.homing_active = False
        self.homing_error = False
        self._homing_final = None        # (edge in counter counts) while homing moves to a switch edge
        self.lock = threading.RLock()
        self._rpdos: dict[int, list] = {}
        self._tpdo_last: dict[int, tuple[bytes, float]] = {}
        self._tpdo_sent = 0
        self.on_change = lambda: None          # set by the emulator: wake its thread
        self.sdo_abort: tuple[int, int] | None = None     # (index, abort code) its SDO server refuses
        self.node.add_read_callback(self._on_read)
        self.node.add_write_callback(self._on_write)

    # -- dictionary access
    def _raw(self, index: int, sub: int = 0) -> int:
        od = self.node.object_dictionary[index]
        if sub or not hasattr(od, "decode_raw"):
            od = od[sub]
        return od.decode_raw(self.node.get_data(index, sub))

    def _store(self, index: int, sub: int, value: int) -> None:
        od = self.node.object_dictionary[index]
        if sub or not hasattr(od, "encode_raw"):
            od = od[sub]
        self.node.data_store.setdefault(index, {})[sub] = od.encode_raw(value)

    @property
    def statusword(self) -> int:
        sw = STATE_BITS[self.state] | SW_VOLTAGE * (self.state not in ("NOT READY TO SWITCH ON",
                                                                         "SWITCH ON DISABLED")) | SW_REMOTE
        if self.mode == MODE_HOMING:
            if not self.homing_active:
                sw |= SW_TARGET_REACHED
            if self.homed and not self.homing_active:
                sw |= SW_HOMING_ATTAINED
            if self.homing_error:
                sw |= SW_HOMING_ERROR
        else:
            if self.target_reached:
                sw |= SW_TARGET_REACHED
            if self.setpoint_ack:
                sw |= SW_SETPOINT_ACK
            if self.following_error:
                sw |= SW_FOLLOWING_ERROR
        if self.warning:
            sw |= SW_WARNING
        return sw

    @property
    def position(self) -> int:
        """Position actual value: whole microsteps."""
        return int(round(self.motion.p))

    @property
    def physical(self) -> int:
        """Where the motor is, microsteps from the joint's true zero (what the twin reads)."""
        return self.position + self.phys_offset

    def _switch_active(self) -> bool:
        if self.home_switch is None:
            return False
        edge, side = self.home_switch
        return self.physical >= edge if side == "above" else self.physical <= edge

    def _on_read(self, index, subindex, od):
        with self.lock:
            if index == 0x6041:
                return self.statusword
            if index == 0x6064:
                return self.position
            if index == 0x6062:
                return int(round(self.motion.target))
            if index == 0x606C:
                return int(round(self.motion.v))
            if index == 0x6061:
                return self.mode
            if index == 0x60FD:
                return 0x4 if self._switch_active() else 0      # bit 2: home switch
        return None

    def _on_write(self, index, subindex, od, data):
        if self.dead:
            return
        if self.sdo_abort is not None and index == self.sdo_abort[0]:
            from canopen.sdo.exceptions import SdoAbortedError
            raise SdoAbortedError(self.sdo_abort[1])        # canopen's SDO server sends the abort
        with self.lock:
            if index == 0x6040:
                (cw,) = struct.unpack("<H", data)
                self.node.data_store.setdefault(index, {})[0] = bytes(data)
                self.on_controlword(cw)
            elif index == 0x6060:
                (self.mode,) = struct.unpack("<b", data)
            elif 0x1400 <= index <= 0x1BFF:
                self._pdo_config_changed = True
        self.on_change()

    # -- boot and PDO configuration
    def boot(self, network) -> None:
        network.add_node(self.node)
        self.node.nmt.state = "INITIALISING"        # boot-up message
        self.node.nmt.state = "PRE-OPERATIONAL"     # starts the heartbeat producer (0x1017)
        self.state = "SWITCH ON DISABLED"           # automatic after initialisation
        self._pdo_config_changed = True

    def _configure_pdos(self, network) -> None:
        """(Re)read the RPDO/TPDO configuration from the dictionary and subscribe."""
        for cob in list(self._rpdos):
            network.unsubscribe(cob, self._on_rpdo)
        self._rpdos = {}
        self._tpdos = []
        for k in range(4):
            if 0x1400 + k in self.node.object_dictionary:
                cob = self._raw(0x1400 + k, 1)
                if not cob & 0x80000000:
                    self._rpdos[cob & 0x7FF] = self._mapping(0x1600 + k)
                    network.subscribe(cob & 0x7FF, self._on_rpdo)
            if 0x1800 + k in self.node.object_dictionary:
                cob = self._raw(0x1800 + k, 1)
                if not cob & 0x80000000:
                    self._tpdos.append((cob & 0x7FF, self._mapping(0x1A00 + k), self._raw(0x1800 + k, 5)))
        self._pdo_config_changed = False

    def _mapping(self, index: int) -> list[tuple[int, int, int]]:
        n = self._raw(index, 0)
        out = []
        for s in range(1, n + 1):
            v = self._raw(index, s)
            if v:
                out.append((v >> 16, (v >> 8) & 0xFF, v & 0xFF))
        return out

    def _on_rpdo(self, can_id, data, timestamp) -> None:
        if self.dead or self.node.nmt.state != "OPERATIONAL":
            return
        mapping = self._rpdos.get(can_id)
        if mapping is None:
            return
        with self.lock:
            offset = 0
            cw = None
            for index, sub, bits in mapping:
                n = bits // 8
                chunk = bytes(data[offset:offset + n])
                offset += n
                if len(chunk) < n:
                    return                          # short PDO: ignored, as drives do
                if index == 0x6040:
                    cw = struct.unpack("<H", chunk)[0]
                    self.node.data_store.setdefault(index, {})[sub] = chunk
                elif index == 0x6060:
                    self.mode = struct.unpack("<b", chunk)[0]
                else:
                    self.node.data_store.setdefault(index, {})[sub] = chunk
            if cw is not None:
                self.on_controlword(cw)             # after the target: a set-point uses it
        self.on_change()

    # -- the state machine
    def _enter(self, state: str) -> bool:
        if self.faults.refuse == state:
            log.info("drive %d refuses to enter %s (injected)", self.id, state)
            return False
        self.state = state
        return True

    def on_controlword(self, cw: int) -> None:
        prev = self.cw
        self.cw = cw
        st = self.state
        if st == "FAULT":
            if cw & 0x80 and not prev & 0x80:       # fault reset, rising edge
                self.following_error = False
                self._store(0x603F, 0, 0)
                self._store(0x1001, 0, 0)
                self._enter("SWITCH ON DISABLED")
                self.node.emcy.reset()
            return
        if st in ("FAULT REACTION ACTIVE", "NOT READY TO SWITCH ON"):
            return
        disable_voltage = (cw & 0x02) == 0
        quick_stop = (cw & 0x06) == 0x02
        shutdown = (cw & 0x87) == 0x06
        switch_on = (cw & 0x8F) == 0x07
        enable = (cw & 0x8F) == 0x0F
        if disable_voltage:
            if st != "SWITCH ON DISABLED":
                self._stop_now()
                self._enter("SWITCH ON DISABLED")
            return
        if quick_stop:
            if st == "OPERATION ENABLED":
                if self._enter("QUICK STOP ACTIVE"):
                    self._begin_stop(self._raw(0x6085))
            elif st in ("READY TO SWITCH ON", "SWITCHED ON"):
                self._enter("SWITCH ON DISABLED")
            return
        if shutdown:
            if st in ("SWITCH ON DISABLED", "SWITCHED ON", "OPERATION ENABLED"):
                if st == "OPERATION ENABLED":
                    self._stop_now()
                self._enter("READY TO SWITCH ON")
            return
        if switch_on:
            if st == "READY TO SWITCH ON":
                self._enter("SWITCHED ON")
            elif st == "OPERATION ENABLED":
                self._stop_now()
                self._enter("SWITCHED ON")
            return
        if enable:
            if st in ("SWITCHED ON", "QUICK STOP ACTIVE"):
                if self._enter("OPERATION ENABLED"):
                    self.motion.target = self.motion.p
                    self.target_reached = True
            elif st == "READY TO SWITCH ON" and self.faults.refuse != "SWITCHED ON":
                self.state = "SWITCHED ON"
                if self._enter("OPERATION ENABLED"):
                    self.motion.target = self.motion.p
            if self.state == "OPERATION ENABLED":
                if self.mode == MODE_HOMING:
                    self._homing(cw, prev)
                else:
                    self._profile_position(cw, prev)

    def _homing(self, cw: int, prev: int) -> None:
        """Homing mode: bit 4's rising edge starts the method in 0x6098 (see HOMING_METHODS)."""
        if cw & 0x100:                               # halt: homing interrupted
            self._begin_stop(self._raw(0x6084))
            self.homing_active = False
            return
        if not (cw & 0x10 and not prev & 0x10):
            return
        method = self._raw(0x6098)
        self._advance(self.clock.now())
        self.homing_error = False
        if method in (35, 37):                       # the current position is home
            self._set_home(self.position)
            return
        if method not in (19, 21) or self.home_switch is None or \
                self.home_switch[1] != ("above" if method == 19 else "below"):
            self.homing_error, self.homed = True, False
            log.info("drive %d: homing method %d: no such home switch here", self.id, method)
            return
        edge_counter = self.home_switch[0] - self.phys_offset
        # towards the edge: at the switch-search speed, or at the zero-search speed when it
        # starts on the switch (one approach; a real drive may also back off and return slowly)
        self.homing_active = True
        self.motion.target = float(edge_counter)
        self.motion.vmax_override = float(self._raw(0x6099, 1) if not self._switch_active() else self._raw(0x6099, 2))
        self.motion.moving = True
        self._homing_final = edge_counter

    def _set_home(self, at_counter: int) -> None:
        """The counter at ``at_counter`` becomes the home offset 0x607C."""
        offset = self._raw(0x607C)
        self.phys_offset += at_counter - offset
        self.motion.p = self.motion.target = float(offset)
        self.motion.v, self.motion.moving, self.motion.vmax_override = 0.0, False, None
        self.homed, self.homing_active, self._homing_final = True, False, None
        self.target_reached = True

    def _profile_position(self, cw: int, prev: int) -> None:
        if self.mode != 1:
            return
        if cw & 0x100:                               # halt
            self._begin_stop(self._raw(0x6084))
            return
        if cw & 0x10 and not prev & 0x10:            # new set-point, rising edge
            target = self._raw(0x607A)
            if cw & 0x40:                            # relative
                target += self.motion.target
            self._advance(self.clock.now())
            self.motion.target = float(target)
            self.motion.decel_override = None
            self.motion.moving = True
            self.target_reached = False
            self.setpoint_ack = True
        elif not cw & 0x10 and prev & 0x10:
            self.setpoint_ack = False

    def _stop_now(self) -> None:
        self.homing_active, self._homing_final, self.motion.vmax_override = False, None, None
        self.motion.v = 0.0
        self.motion.target = self.motion.p
        self.motion.moving = False

    def _begin_stop(self, decel: float) -> None:
        m = self.motion
        if m.v == 0:
            m.target, m.moving = m.p, False
            return
        d = max(float(decel), 1.0)
        m.target = m.p + math.copysign(m.v * m.v / (2 * d), m.v)
        m.decel_override = d
        m.moving = True

    def fault(self, code: int, message: str) -> None:
        with self.lock:
            self._stop_now()
            self.state = "FAULT"
            self.target_reached = False
            if code == EMCY_FOLLOWING_ERROR:
                self.following_error = True
            self._store(0x603F, 0, code)
            self._store(0x1001, 0, 0x01 | 0x20)      # generic + device profile specific
        log.info("drive %d fault 0x%04X: %s", self.id, code, message)
        self.node.emcy.send(code, 0x21, message.encode()[:5])

    # -- time
    def _advance(self, now: float) -> None:
        """Integrate the profile up to emulator time ``now``."""
        m = self.motion
        t = self.last_t
        self.last_t = now
        if not m.moving:
            return
        vmax = max(m.vmax_override or float(self._raw(0x6081)), 1.0)
        acc = max(float(self._raw(0x609A) if m.vmax_override else self._raw(0x6083)), 1.0)
        dec = m.decel_override or (acc if m.vmax_override else max(float(self._raw(0x6084)), 1.0))
        while t < now and m.moving:
            dt = min(_DT, now - t)
            t += dt
            dist = m.target - m.p
            direction = math.copysign(1.0, dist) if dist else 0.0
            stop = m.v * m.v / (2 * dec)
            if direction * m.v < 0 or abs(dist) <= stop + abs(m.v) * dt * 0.5:
                # moving away, or time to brake
                dv = dec * dt
                m.v = 0.0 if abs(m.v) <= dv else m.v - math.copysign(dv, m.v)
            elif abs(m.v) < vmax:
                m.v = max(-vmax, min(vmax, m.v + direction * acc * dt))
            step = m.v * dt
            if (m.target - m.p - step) * dist <= 0 or (abs(dist) < 0.5 and abs(m.v) <= dec * dt * 2):
                m.p, m.v, m.moving = m.target, 0.0, False
            else:
                m.p += step
        if not m.moving:
            if self.state == "QUICK STOP ACTIVE":
                self.state = "SWITCH ON DISABLED"    # quick stop option code 2
            m.decel_override = None
            self.target_reached = True
            if self._homing_final is not None and self.homing_active:
                self._set_home(self._homing_final)

    def time_to_target(self) -> float:
        """Emulator seconds until the current move ends (an estimate for scheduling)."""
        m = self.motion
        if not m.moving:
            return math.inf
        d = abs(m.target - m.p)
        vmax = max(float(self._raw(0x6081)), 1.0)
        acc = max(float(self._raw(0x6083)), 1.0)
        return max(d / vmax + vmax / acc, _DT)

    def tick(self, now: float, network, wall: float) -> None:
        """Advance, inject faults, and send due TPDOs."""
        with self.lock:
            if self.dead:
                return
            f = self.faults
            if f.heartbeat_loss_at is not None and now >= f.heartbeat_loss_at:
                log.info("drive %d: heartbeat loss (injected) at %.3f s", self.id, now)
                self.dead = True
                self._stop_now()
                self.node.nmt.stop_heartbeat()
                network.unsubscribe(self.node.sdo.rx_cobid, self.node.sdo.on_request)
                return
            self._advance(now)
            if (f.following_error_at is not None and now >= f.following_error_at
                    and self.state != "FAULT"):
                f.following_error_at = None
                self.fault(EMCY_FOLLOWING_ERROR, "following error")
            if f.warning is not None and self.node.nmt.state == "OPERATIONAL":
                on = f.warning[0] <= now < f.warning[1]
                if on != self.warning:
                    self.warning = on
                    log.info("drive %d: warning %s (injected) at %.3f s", self.id, "on" if on else "off", now)
                    self.node.emcy.send(EMCY_TEMPERATURE if on else 0x0000, 0x00, b"warn" if on else b"")
                    if not on:
                        f.warning = None
            if self._pdo_config_changed:
                self._configure_pdos(network)
            if self.node.nmt.state != "OPERATIONAL":
                return
            for cob, mapping, event_ms in self._tpdos:
                data = self._pack(mapping)
                last = self._tpdo_last.get(cob)
                changed = last is None or self._non_position(mapping, data) != self._non_position(mapping, last[0])
                due = last is None or (event_ms and wall - last[1] >= event_ms / 1000.0)
                if changed or due:
                    network.send_message(cob, data)
                    self._tpdo_last[cob] = (data, wall)
                    self._tpdo_sent += 1

    def _pack(self, mapping) -> bytes:
        out = bytearray()
        for index, sub, bits in mapping:
            out += self.node.get_data(index, sub)[: bits // 8]
        return bytes(out)

    @staticmethod
    def _non_position(mapping, data: bytes) -> bytes:
        out, off = bytearray(), 0
        for index, _, bits in mapping:
            n = bits // 8
            if index not in (0x6064, 0x606C, 0x6062):
                out += data[off:off + n]
            off += n
        return bytes(out)


class DriveEmulator:
    """The drives of one virtual bus channel and the thread that runs them."""

    def __init__(self, channel: str, node_ids: list[int], speed: float = 1.0,
                 silent_nodes=(), heartbeat_loss_at_s=None, following_error_at_s=None,
                 refuse_transition=None, warning_at_s=None, error_register=None, no_heartbeat=(), sdo_abort=None, homed=True,
                 power_up_counts=None, home_switch=None, tick_s: float = 0.0005, eds: str | Path = EDS_PATH):
        ids = [int(n) for n in node_ids]
        if not ids or len(set(ids)) != len(ids) or not all(1 <= n <= 127 for n in ids):
            raise ValueError(f"node_ids must be distinct CANopen node ids 1..127, got {node_ids!r}")
        for name, mapping in (("heartbeat_loss_at_s", heartbeat_loss_at_s),
                              ("following_error_at_s", following_error_at_s),
                              ("refuse_transition", refuse_transition), ("warning_at_s", warning_at_s),
                              ("error_register", error_register), ("power_up_counts", power_up_counts),
                              ("sdo_abort", sdo_abort),
                              ("home_switch", home_switch)):
            for n in (mapping or {}):
                if int(n) not in ids:
                    raise ValueError(f"{name}: node {n} is not one of the emulated nodes {ids}")
        for state in (refuse_transition or {}).values():
            if state not in STATE_BITS:
                raise ValueError(f"refuse_transition: unknown CiA 402 state {state!r}")
        self.channel = channel
        self.interface = "virtual"
        self.clock = SimClock(speed)
        self.tick_s = float(tick_s)
        self.silent = {int(n) for n in silent_nodes}
        self.drives: dict[int, EmulatedDrive] = {}
        def of(mapping, n, default=None):          # a per-node setting (node ids may come as strings)
            return {int(k): v for k, v in (mapping or {}).items()}.get(n, default)

        for n in ids:
            w = of(warning_at_s, n)
            f = _Faults(of(heartbeat_loss_at_s, n), of(following_error_at_s, n), of(refuse_transition, n),
                        tuple(map(float, w)) if w else None)
            d = self.drives[n] = EmulatedDrive(n, self.clock, f, Path(eds))
            d.on_change = self.kick
            d.homed = bool(homed)
            d.phys_offset = int(of(power_up_counts, n, 0))
            sw = of(home_switch, n)
            if sw is not None:
                if not (isinstance(sw, (list, tuple)) and len(sw) == 2 and sw[1] in ("above", "below")):
                    raise ValueError(f"home_switch: node {n}: [edge microsteps, 'above' or 'below'], got {sw!r}")
                d.home_switch = (int(sw[0]), sw[1])
            if n in {int(k) for k in no_heartbeat}:
                d.node.nmt.start_heartbeat = lambda *_: None
            refused = of(sdo_abort, n)
            if refused is not None:
                if not (isinstance(refused, (list, tuple)) and len(refused) == 2):
                    raise ValueError(f"sdo_abort: node {n}: [object index, abort code], got {refused!r}")
                d.sdo_abort = (_int(refused[0]), _int(refused[1]))
            code = of(error_register, n)
            if code is not None:
                d._store(0x1001, 0, 0x01)
                d._store(0x1003, 0, 1)
                d._store(0x1003, 1, int(code))
        self.network = None
        self._stop = threading.Event()
        self._wake = threading.Event()
        self._thread: threading.Thread | None = None

    def warn(self, node_id: int, seconds: float) -> None:
        """A warning on one drive from now for ``seconds`` of wall time (a drill; see warning_at_s)."""
        now = self.clock.now()
        d = self.drives[int(node_id)]
        with d.lock:
            d.faults.warning = (now, now + float(seconds) * self.clock.speed)
        self.kick()

    def positions(self) -> dict[int, int]:
        """Actual positions (microsteps from each joint's true zero) of all drives — what the
        twin physics reads; the drives' own counters equal them once homed."""
        out = {}
        now = self.clock.now()
        for n, d in self.drives.items():
            with d.lock:
                d._advance(now)
                out[n] = d.physical
        return out

    def start(self) -> "DriveEmulator":
        import canopen

        self.network = canopen.Network()
        # the receive loop's cycle bounds how long a disconnect waits for it (canopen: 1 s)
        self.network.NOTIFIER_CYCLE = 0.05
        self.network.connect(interface="virtual", channel=self.channel, receive_own_messages=False)
        for n, d in self.drives.items():
            if n in self.silent:
                continue
            d.boot(self.network)
        self._thread = threading.Thread(target=self._run, name=f"cia402-emulator-{self.channel}", daemon=True)
        self._thread.start()
        return self

    def _run(self) -> None:
        while not self._stop.is_set():
            now, wall = self.clock.now(), time.monotonic()
            wait = 0.01
            for n, d in self.drives.items():
                if n in self.silent:
                    continue
                try:
                    d.tick(now, self.network, wall)
                except Exception:  # keep the other drives running; a test sees the silence
                    log.exception("emulated drive %d failed", n)
                if d.motion.moving:
                    wait = min(wait, max(d.time_to_target() / self.clock.speed, self.tick_s))
                    wait = min(wait, self.tick_s * 4)
                for t_f in (d.faults.heartbeat_loss_at, d.faults.following_error_at):
                    if t_f is not None and not d.dead:
                        wait = min(wait, max((t_f - now) / self.clock.speed, 0.0) + 1e-4)
            self._wake.wait(wait)
            self._wake.clear()

    def kick(self) -> None:
        self._wake.set()

    def stop(self) -> None:
        self._stop.set()
        self._wake.set()
        if self._thread is not None:
            self._thread.join(timeout=5)
        senders = []
        for d in self.drives.values():
            # python-can's cyclic send thread behind canopen's heartbeat task: stopped, then
            # waited for (it ends at its next period), so a stopped emulator leaves no thread
            task = getattr(getattr(d.node.nmt, "_send_task", None), "_task", None)
            senders.append(getattr(task, "thread", None))
            with contextlib.suppress(Exception):
                d.node.nmt.stop_heartbeat()
        for t in senders:
            if t is not None and t is not threading.current_thread():
                t.join(timeout=1.0)
        if self.network is not None:
            self.network.disconnect()
            self.network = None


@contextlib.contextmanager
def emulated_drives(channel: str, node_ids: list[int], transport: str = "virtual",
                    **settings) -> Iterator[DriveEmulator]:
    """Run emulated CiA 402 drives on the python-can virtual bus ``channel`` until exit; or,
    with ``transport="slcan"``, in a process of their own behind an emulated slcan USB–CAN
    adapter on a pty (:mod:`hardware.sim.drive_server`; ``channel`` is then unused). Either
    way the result's ``interface`` and ``channel`` are what the master connects to.

    Settings: ``speed`` (emulator clock factor, default 1), ``silent_nodes``,
    ``heartbeat_loss_at_s``, ``following_error_at_s``, ``refuse_transition`` (see the
    module docstring), ``tick_s`` (scheduling granularity while moving, wall seconds).
    """
    if transport == "slcan":
        from hardware.sim.drive_server import remote_drives

        with remote_drives(node_ids, **settings) as rd:
            yield rd
        return
    if transport != "virtual":
        raise ValueError(f"transport must be 'virtual' or 'slcan', got {transport!r}")
    emu = DriveEmulator(channel, node_ids, **settings)
    emu.start()
    try:
        yield emu
    finally:
        emu.stop()
