"""The hand: one small interface, backends chosen by name (the way python-can picks interfaces).

    from hardware.hand import open_hand, hand_config_from_mapping
    cfg = hand_config_from_mapping(rig_config)           # the rig config's can + hand sections
    with open_hand(cfg, recorder=run_writer) as hand:    # always leaves the drives disabled
        hand.enable()
        hand.move_to(4.8, 4.8)                           # degrees; waits until reached
        print(hand.read_joints())

Every fault (a drive that does not answer, heartbeat loss, EMCY, a target not reached in
time, a refused state transition, Ctrl-C) stops both drives (quick stop, then disable),
is reported to the recorder as a ``fault`` event, and surfaces as :class:`HandFault`
naming the node and the cause. Commands outside the configured joint limits are refused
with :class:`JointLimitError` before anything is sent.
"""

from __future__ import annotations

import importlib
import logging
import math
import threading
from dataclasses import dataclass, field
from typing import Mapping, Protocol

from lmee.errors import ConfigError

log = logging.getLogger(__name__)

__all__ = ["HandFault", "JointLimitError", "HandConfig", "Hand", "Recorder", "BACKENDS", "open_hand",
           "hand_config_from_mapping"]


class HandFault(RuntimeError):
    """A fault of the hand. ``node`` is the CANopen node id (None: not one drive's), ``cause`` text."""

    def __init__(self, node: int | None, cause: str, finger: str | None = None):
        self.node, self.cause, self.finger = node, cause, finger
        who = f"node {node}" + (f" ({finger} finger)" if finger else "") if node is not None else "hand"
        super().__init__(f"{who}: {cause}")


class NotHomed(HandFault):
    """A run asked of drives whose joint zero is not known (not homed this power cycle)."""


class JointLimitError(ValueError):
    """A joint command outside the configured limits (nothing was sent)."""


class Recorder(Protocol):
    """What the hand reports to (a :class:`lmee.runfile.RunWriter` is one)."""

    def log(self, topic: str, message: dict, t_ns: int | None = None) -> None: ...

    def log_event(self, kind: str, message: str = "", t_ns: int | None = None, level: int = 2,
                  **fields) -> None: ...


FINGERS = ("right", "left")


@dataclass(frozen=True)
class HandConfig:
    """The ``can`` and ``hand`` sections of a rig config, validated.

    Angles in degrees; drive positions in microsteps: counts per joint degree =
    steps_per_rev · microsteps · gear_ratio / 360, times ``direction`` (±1) per finger.
    """

    backend: str = "canopen"
    interface: str = "virtual"
    channel: str = "lmee-sim"
    bitrate: int = 1_000_000
    options: Mapping[str, object] = field(default_factory=dict)   # further python-can Bus arguments
    nodes: Mapping[str, int] = field(default_factory=lambda: {"right": 1, "left": 2})
    steps_per_rev: int = 200
    microsteps: int = 16
    gear_ratio: float = 50.0
    direction: Mapping[str, int] = field(default_factory=lambda: {"right": 1, "left": 1})
    limits_deg: Mapping[str, tuple] = field(default_factory=lambda: {"right": (-25.0, 35.0), "left": (-25.0, 35.0)})
    profile_velocity_deg_s: float = 20.0
    profile_acceleration_deg_s2: float = 400.0
    quick_stop_deceleration_deg_s2: float = 2000.0
    position_tolerance_counts: int = 2
    move_timeout_s: float = 5.0
    state_timeout_s: float = 1.0
    sdo_timeout_s: float = 0.3
    heartbeat_period_ms: int = 100
    heartbeat_timeout_factor: float = 3.0
    # Homing (CiA 402 mode 6): method (35/37: the current position is home; 19/21: a home
    # switch on the positive/negative side, home at its edge), speeds, acceleration, the joint
    # angle the home position is (0x607C, home offset), and how long it may take.
    homing: Mapping[str, object] = field(default_factory=lambda: dict(HOMING_DEFAULTS))
    absolute_encoders: bool = False      # true: joint zero survives a power cycle, no homing needed

    @property
    def counts_per_deg(self) -> float:
        return self.steps_per_rev * self.microsteps * self.gear_ratio / 360.0

    def counts_from_deg(self, finger: str, deg: float) -> int:
        return int(round(deg * self.counts_per_deg)) * int(self.direction[finger])

    def deg_from_counts(self, finger: str, counts: int) -> float:
        return counts * int(self.direction[finger]) / self.counts_per_deg

    def __post_init__(self):
        def bad(key, msg):
            raise ValueError(f"{key}: {msg}")

        if self.backend not in BACKENDS:
            bad("hand.backend", f"unknown backend {self.backend!r}; known: {', '.join(BACKENDS)}")
        for name in ("nodes", "direction", "limits_deg"):
            m = getattr(self, name)
            if not isinstance(m, Mapping) or set(m) != set(FINGERS):
                bad(f"hand.{name}", f"must give both fingers (right, left), got {m!r}")
        ids = [self.nodes[f] for f in FINGERS]
        if not all(isinstance(n, int) and 1 <= n <= 127 for n in ids) or ids[0] == ids[1]:
            bad("hand.nodes", f"two distinct CANopen node ids 1..127, got {dict(self.nodes)}")
        for f in FINGERS:
            if self.direction[f] not in (1, -1):
                bad(f"hand.direction.{f}", f"must be 1 or -1, got {self.direction[f]!r}")
            lim = self.limits_deg[f]
            if (not isinstance(lim, (list, tuple)) or len(lim) != 2
                    or not all(isinstance(x, (int, float)) for x in lim) or not lim[0] < lim[1]):
                bad(f"hand.limits_deg.{f}", f"must be [low, high] in degrees with low < high, got {lim!r}")
        object.__setattr__(self, "limits_deg", {f: tuple(map(float, self.limits_deg[f])) for f in FINGERS})
        for key in ("steps_per_rev", "microsteps", "gear_ratio", "profile_velocity_deg_s",
                    "profile_acceleration_deg_s2", "quick_stop_deceleration_deg_s2", "move_timeout_s",
                    "state_timeout_s", "sdo_timeout_s", "heartbeat_period_ms", "heartbeat_timeout_factor"):
            v = getattr(self, key)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not v > 0 or not math.isfinite(v):
                bad(f"hand.{key}", f"must be a positive number, got {v!r}")
        if not isinstance(self.bitrate, int) or isinstance(self.bitrate, bool) or self.bitrate <= 0:
            bad("can.bitrate", f"must be a positive integer, got {self.bitrate!r}")
        from hardware.cia402 import HOMING_METHODS
        h = {**HOMING_DEFAULTS, **dict(self.homing or {})}
        unknown = set(h) - set(HOMING_DEFAULTS)
        if unknown:
            bad(f"hand.homing.{sorted(unknown)[0]}", f"unknown key; known: {', '.join(HOMING_DEFAULTS)}")
        if h["method"] not in HOMING_METHODS:
            bad("hand.homing.method", f"one of {', '.join(map(str, HOMING_METHODS))}, got {h['method']!r}")
        for k in ("speed_deg_s", "zero_speed_deg_s", "acceleration_deg_s2", "timeout_s"):
            if isinstance(h[k], bool) or not isinstance(h[k], (int, float)) or not h[k] > 0:
                bad(f"hand.homing.{k}", f"must be a positive number, got {h[k]!r}")
        if isinstance(h["offset_deg"], bool) or not isinstance(h["offset_deg"], (int, float)):
            bad("hand.homing.offset_deg", f"must be a number of degrees, got {h['offset_deg']!r}")
        object.__setattr__(self, "homing", h)
        if not isinstance(self.absolute_encoders, bool):
            bad("hand.absolute_encoders", f"must be true or false, got {self.absolute_encoders!r}")
        if not isinstance(self.options, Mapping) or not all(isinstance(k, str) for k in self.options):
            bad("can.options", f"must map python-can Bus argument names to values, got {self.options!r}")
        if not isinstance(self.interface, str) or not self.interface:
            bad("can.interface", "must name a python-can interface (socketcan, pcan, kvaser, virtual, ...)")

    def check_limits(self, theta_r_deg: float, theta_l_deg: float) -> None:
        for finger, v in zip(FINGERS, (theta_r_deg, theta_l_deg)):
            lo, hi = self.limits_deg[finger]
            if not (isinstance(v, (int, float)) and math.isfinite(v)):
                raise JointLimitError(f"{finger} joint command {v!r} is not a finite angle")
            if not lo <= v <= hi:
                raise JointLimitError(f"{finger} joint command {v:g} deg is outside the limits "
                                      f"[{lo:g}, {hi:g}] deg (hand.limits_deg.{finger}); nothing was sent")


_CAN_KEYS = ("interface", "channel", "bitrate", "options")
HOMING_DEFAULTS = {"method": 37, "speed_deg_s": 5.0, "zero_speed_deg_s": 0.5, "acceleration_deg_s2": 50.0,
                   "offset_deg": 0.0, "timeout_s": 60.0}


def hand_config_from_mapping(rig: Mapping | None, where: str = "rig config") -> HandConfig:
    """Build a :class:`HandConfig` from a rig config's ``can`` and ``hand`` sections."""
    from lmee.config import check_section, dataclass_from_section

    rig = rig or {}
    can = dict(rig.get("can") or {})
    for k in can:
        if k not in _CAN_KEYS:
            raise ConfigError(f"{where}: unknown key can.{k}; known: {', '.join(_CAN_KEYS)}")
    hand = check_section(rig.get("hand"), HandConfig, "hand", where)
    for k in hand:
        if k in _CAN_KEYS:
            raise ConfigError(f"{where}: hand.{k} belongs in the can section")
    return dataclass_from_section(HandConfig, {**can, **hand}, "hand", where)


class Hand:
    """The two-finger hand. Backends implement the ``_hooks``; this class keeps the
    shared behaviour: limits, fault reporting, the context manager, idempotent shutdown."""

    def __init__(self, config: HandConfig, recorder: Recorder | None = None):
        self.config = config
        self.recorder = recorder
        self._fault: HandFault | None = None
        self._fault_lock = threading.Lock()
        self._fault_seen = False
        self._closed = False
        self.enabled = False

    # -- public API
    def enable(self) -> None:
        """Bring both drives to OPERATION ENABLED in Profile Position mode."""
        self._guard()
        try:
            self._enable()
        except HandFault as exc:
            self._on_fault(exc)
            raise self._fault from None
        self.enabled = True

    def disable(self) -> None:
        """Disable both drives (idempotent; never raises for a dead drive)."""
        try:
            self._disable()
        finally:
            self.enabled = False

    def quick_stop(self) -> None:
        self._quick_stop()

    def stop_and_disable(self, always: bool = False) -> None:
        """Quick stop (if enabled, or ``always``: after a fault) and disable both drives; never
        raises (the one way a fault, an abort, a closing hand and a failed run end the motion:
        each step logged if it fails)."""
        try:
            if self.enabled or always:
                self._quick_stop()
        except Exception:
            log.exception("quick stop failed")
        try:
            self.disable()
        except Exception:
            log.exception("disable failed")

    def move_to(self, theta_r_deg: float, theta_l_deg: float, timeout: float | None = None) -> tuple[float, float]:
        """Move both joints to (θ_r, θ_l) in degrees and wait until both are reached.

        Returns the actual angles. Raises :class:`JointLimitError` (nothing sent) or
        :class:`HandFault`.
        """
        self.config.check_limits(theta_r_deg, theta_l_deg)
        self._guard()
        if not self.enabled:
            raise HandFault(None, "move_to before enable()")
        return self._faulting(self._move, float(theta_r_deg), float(theta_l_deg),
                              self.config.move_timeout_s if timeout is None else float(timeout))

    def _faulting(self, hook, *args):
        """Run a backend hook: a HandFault or Ctrl-C stops the hand (once) and propagates."""
        try:
            return hook(*args)
        except HandFault as exc:
            self._on_fault(exc)
            raise self._fault from None
        except KeyboardInterrupt:
            self._on_fault(HandFault(None, "interrupted (Ctrl-C)"))
            raise

    def homed(self) -> dict[str, bool]:
        """finger → whether its drive reports homing attained (this power cycle)."""
        self._guard()
        return self._faulting(self._homed)

    def home(self, should_stop=None) -> tuple[float, float]:
        """Home both drives with ``hand.homing`` (enabling them first); returns the joint
        angles after homing (the home offset, for methods 35/37 and at a switch's edge).
        ``should_stop()`` is asked while waiting; it ends the homing by raising (the runner's
        stop request: the caller then stops and disables the hand)."""
        self._guard()
        if not self.enabled:
            self.enable()
        return self._faulting(self._home, float(self.config.homing["timeout_s"]), should_stop)

    def warnings(self) -> dict[int, str]:
        """Active drive warnings (node id → text): not faults, the hand keeps running."""
        return {}

    def read_joints(self) -> tuple[float, float]:
        """Actual joint angles (θ_r, θ_l) in degrees."""
        self._guard()
        return self._read()

    def close(self) -> None:
        """Stop and disable the drives and release the bus (idempotent)."""
        if self._closed:
            return
        self._closed = True
        try:
            self.stop_and_disable()      # the drives may already be gone; still release the bus
        finally:
            self._shutdown()

    def __enter__(self) -> "Hand":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is KeyboardInterrupt and self._fault is None:
            self._on_fault(HandFault(None, "interrupted (Ctrl-C)"))
        self.close()

    # -- faults
    @property
    def fault(self) -> HandFault | None:
        return self._fault

    def _guard(self) -> None:
        if self._fault is not None:
            raise self._fault
        if self._closed:
            raise HandFault(None, "the hand is closed")

    def _on_fault(self, fault: HandFault) -> None:
        """Record the fault once, then stop both drives; later calls raise it. The record
        comes first, so that whoever the fault stops (the runner, on another thread) has it
        recorded before it ends the run."""
        with self._fault_lock:
            if self._fault_seen:              # (set before _fault, which follows the record)
                return
            self._fault_seen = True
        log.error("hand fault: %s", fault)
        if self.recorder is not None:
            try:
                self.recorder.log_event("fault", str(fault), level=4, node=fault.node)
            except Exception:
                log.exception("could not record the fault")
        self._fault = fault
        self.stop_and_disable(always=True)

    # -- backend hooks
    def _enable(self) -> None: raise NotImplementedError
    def _disable(self) -> None: raise NotImplementedError
    def _quick_stop(self) -> None: raise NotImplementedError
    def _move(self, theta_r: float, theta_l: float, timeout: float) -> tuple[float, float]: raise NotImplementedError
    def _read(self) -> tuple[float, float]: raise NotImplementedError
    def _shutdown(self) -> None: raise NotImplementedError
    def _homed(self) -> dict[str, bool]: raise NotImplementedError
    def _home(self, timeout: float, should_stop=None) -> tuple[float, float]: raise NotImplementedError


#: backend name → "module:class", imported on first use.
BACKENDS = {"canopen": "hardware.can_hand:CanopenHand"}


def open_hand(config: HandConfig, recorder: Recorder | None = None, **kwargs) -> Hand:
    """Create the configured backend (connects to the bus; does not enable)."""
    target = BACKENDS.get(config.backend)
    if target is None:
        raise ConfigError(f"hand.backend: unknown backend {config.backend!r}; known: {', '.join(BACKENDS)}")
    module, _, cls = target.partition(":")
    return getattr(importlib.import_module(module), cls)(config, recorder=recorder, **kwargs)
