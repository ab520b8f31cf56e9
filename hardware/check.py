"""Preflight: ``lmee rig check`` — is the rig fit to run? One line per check, ok or FAIL
with a hint for the fix.

CAN: the interface opens (an error becomes a sentence a lab understands); per drive, with
the independent ``canopen`` master and the object dictionary (EDS): it answers (device type
0x1000), its identity 0x1018 is the dictionary's, its heartbeat arrives at the configured
period, its error register 0x1001 and pre-defined error field 0x1003 are clear, its CiA 402
state. The joint limits and gearing: the full protocol at the largest grasp angle stays
inside the limits and the drives' position range. The camera: it opens, delivers frames of
the configured size, neither dark nor saturated, the marker is found and measurable, and the
checkerboard (when the camera shows one) calibrates.

On the simulated rigs the check starts their emulators first and then checks them as it
checks a lab. The pure parts (:func:`can_open_hint`, :func:`limits_line`,
:func:`exposure_line`, :func:`marker_line`) take values, not devices.
"""

from __future__ import annotations

import contextlib
import dataclasses
import errno
import time
from pathlib import Path
from dataclasses import dataclass

import numpy as np

from lmee.protocol import PAPER_MAX_GRASP_DEG, PAPER_ROTATION_DEG     # the preflight's defaults

__all__ = ["CheckLine", "check_rig", "can_open_hint", "limits_line", "exposure_line", "marker_line", "format_lines"]


@dataclass(frozen=True)
class CheckLine:
    name: str
    ok: bool
    detail: str = ""
    hint: str = ""

    def text(self) -> str:
        s = f"{'ok  ' if self.ok else 'FAIL'}  {self.name}: {self.detail}"
        return s + (f"\n      fix: {self.hint}" if not self.ok and self.hint else "")

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


def format_lines(lines) -> str:
    return "\n".join(line.text() for line in lines)


# ----------------------------------------------------------------------------- CAN

def can_open_hint(exc: BaseException, interface: str, channel: str, bitrate: int) -> tuple[str, str]:
    """(what happened, how to fix it) for a CAN bus that does not open."""
    text = str(exc)
    code = getattr(exc, "errno", None)
    cause = exc.__cause__ or exc.__context__
    code = code if code is not None else getattr(cause, "errno", None)
    up = f"sudo ip link set {channel} up type can bitrate {bitrate}"
    if interface == "socketcan":
        if code == errno.EAFNOSUPPORT or "Address family not supported" in text:
            return ("this machine's kernel has no SocketCAN (address family AF_CAN not supported)",
                    "run on the rig's PC, or load the modules: sudo modprobe can can_raw (and the adapter's "
                    "driver, e.g. gs_usb or peak_usb)")
        if code == errno.ENODEV or "No such device" in text:
            return (f"there is no CAN interface {channel!r}",
                    f"plug in the adapter and bring it up: {up} (ip -details link show lists the interfaces; "
                    "can.channel names it)")
        if code == errno.ENETDOWN or "Network is down" in text:
            return f"CAN interface {channel!r} is down", f"bring it up: {up}"
    if interface == "slcan":
        if "could not open port" in text or code == errno.ENOENT or "No such file" in text:
            return (f"serial port {channel!r} does not exist",
                    "plug in the USB-CAN adapter and name its port in can.channel (ls /dev/ttyACM* /dev/ttyUSB*)")
        if code == errno.EACCES or "Permission denied" in text:
            return (f"no permission to open {channel!r}", "add yourself to the dialout group (sudo usermod -aG "
                    "dialout $USER) and log in again")
    if "No module named" in text or "not installed" in text:
        return text, f"install the python-can backend for {interface!r} (see python-can's interface list)"
    return f"{type(exc).__name__}: {text}", f"check can.interface ({interface}), can.channel ({channel}) and " \
                                              "can.bitrate in the rig config"


def _od_default(od, index: int, sub: int = 0) -> int:
    entry = od[index]
    if sub or not hasattr(entry, "default"):
        entry = entry[sub]
    return int(entry.default)


def _sdo_errors() -> tuple:
    from canopen.sdo import SdoAbortedError, SdoCommunicationError
    return SdoAbortedError, SdoCommunicationError, OSError


def _node_lines(net, finger: str, node_id: int, hand, eds):
    """A generator of one node's check lines, in two halves: up to the heartbeat's producer time
    (it yields ``None`` there while the caller listens, for every node at once), then the rest;
    its return value (StopIteration) is the node's lines."""
    import canopen

    errors = _sdo_errors()
    who = f"node {node_id} ({finger})"
    node = canopen.RemoteNode(node_id, str(eds))
    node.sdo.RESPONSE_TIMEOUT = hand.sdo_timeout_s
    net.add_node(node)
    wiring = (f"check the node id (hand.nodes.{finger} = {node_id}), the drive's power and its CAN wiring, "
              f"termination (120 Ω at both ends) and bit rate (can.bitrate = {hand.bitrate})")

    def upload(index, sub=0) -> int:
        return int.from_bytes(node.sdo.upload(index, sub), "little")

    try:
        dt = upload(0x1000)
    except errors as exc:
        return [CheckLine(f"{who} answers", False, f"no answer to SDO 0x1000 within {hand.sdo_timeout_s:g} s "
                                                  f"({type(exc).__name__})", wiring)]
    out = _identity_lines(who, dt, upload, node.object_dictionary, wiring)
    # heartbeat: set the producer time as the driver does, then time what arrives
    seen: list[float] = []
    net.subscribe(0x700 + node_id, lambda *_: seen.append(time.monotonic()))
    try:
        node.sdo.download(0x1017, 0, int(hand.heartbeat_period_ms).to_bytes(2, "little"))
    except errors:
        pass                                 # a read-only producer time: what arrives is what counts
    seen.clear()
    yield None                               # the caller listens to every node's heartbeat at once
    out.append(heartbeat_line(who, seen, hand))
    out += _error_lines(who, upload, wiring)
    out.append(_state_line(who, upload, wiring))
    if not hand.absolute_encoders:
        out.append(_homed_line(who, node, upload, wiring))
    return out


def _identity_lines(who, dt, upload, od, wiring) -> list[CheckLine]:
    """The device type (0x1000, already read: ``dt``) and identity (0x1018) against the EDS's."""
    want = _od_default(od, 0x1000)
    out = [CheckLine(f"{who} answers", dt == want, f"device type 0x{dt:08X}" +
                     ("" if dt == want else f", the object dictionary says 0x{want:08X}"),
                     "" if dt == want else "a different device answers at this node id: check hand.nodes")]
    try:
        ident = {name: upload(0x1018, sub) for sub, name in ((1, "vendor"), (2, "product"), (3, "revision"))}
    except _sdo_errors() as exc:
        out.append(CheckLine(f"{who} identity 0x1018", False, f"cannot read ({exc})", wiring))
        return out
    want = {name: _od_default(od, 0x1018, sub) for sub, name in ((1, "vendor"), (2, "product"), (3, "revision"))}
    same = ident == want
    out.append(CheckLine(f"{who} identity 0x1018", same,
                         " ".join(f"{k} 0x{v:X}" for k, v in ident.items()) +
                         ("" if same else "; the EDS says " + " ".join(f"{k} 0x{v:X}" for k, v in want.items())),
                         "" if same else "the drive is not the one the object dictionary describes: use its "
                                         "own EDS (hardware/cia402_stepper.eds is the emulated drive's)"))
    return out


def heartbeat_line(who, seen: list, hand) -> CheckLine:
    """The heartbeats ``seen`` (the PC's monotonic times of their arrival) against the
    configured producer time. The period is their mean interval, (last − first) / (n − 1): a
    PC that stalls reads the heartbeats that came meanwhile at once (a burst of near-zero
    intervals after a long one: the median of the intervals then says "every 41 ms" of a
    drive that sends every 100), while the mean over what was heard stays the producer's."""
    period = hand.heartbeat_period_ms / 1000.0
    if len(seen) < 2:
        return CheckLine(f"{who} heartbeat", False, f"{len(seen)} heartbeat(s) in {period * 5.5:.2f} s, "
                                                    f"expected one every {hand.heartbeat_period_ms} ms",
                         "the drive answers SDO but sends no heartbeat: set its producer time 0x1017 "
                         "(hand.heartbeat_period_ms) or replace the drive's firmware/settings")
    got = (seen[-1] - seen[0]) / (len(seen) - 1)
    fine = 0.5 * period <= got <= 1.5 * period
    return CheckLine(f"{who} heartbeat", fine, f"every {got * 1000:.0f} ms (configured "
                                               f"{hand.heartbeat_period_ms} ms)",
                     "" if fine else "the producer time 0x1017 does not stick: check the drive's settings")


def _error_lines(who, upload, wiring) -> list[CheckLine]:
    """The error register (0x1001) and the first entries of the error field (0x1003)."""
    try:
        er = upload(0x1001)
        n_err = upload(0x1003, 0)
        errors = [upload(0x1003, k) for k in range(1, min(n_err, 4) + 1)]
    except _sdo_errors() as exc:
        return [CheckLine(f"{who} error register", False, f"cannot read 0x1001/0x1003 ({exc})", wiring)]
    return [CheckLine(f"{who} error register 0x1001", er == 0, f"0x{er:02X}",
                      "" if er == 0 else "the drive reports an error: find its cause (0x1003 below), "
                                         "then fault-reset or power-cycle the drive"),
            CheckLine(f"{who} error field 0x1003", n_err == 0,
                      "empty" if n_err == 0 else f"{n_err} error(s): " + ", ".join(f"0x{e:08X}" for e in errors),
                      "" if n_err == 0 else "read the codes in the drive's manual; clear the history by "
                                            "writing 0 to 0x1003 sub 0 once the cause is fixed")]


def _state_line(who, upload, wiring) -> CheckLine:
    """The CiA 402 state from the statusword (0x6041): FAULT fails."""
    from hardware.cia402 import state_of

    try:
        sw = upload(0x6041)
    except _sdo_errors() as exc:
        return CheckLine(f"{who} state", False, f"cannot read the statusword ({exc})", wiring)
    state = state_of(sw)
    bad = state in ("FAULT", "FAULT REACTION ACTIVE")
    return CheckLine(f"{who} state", not bad, f"{state} (statusword 0x{sw:04X})",
                     "in FAULT: fix the cause, then a run's enable resets it (controlword 0x80)" if bad else "")


def _homed_line(who, node, upload, wiring) -> CheckLine:
    """Whether the drive has homed since power-up: the driver's own reading, through this master."""
    from hardware.cia402 import OD_MODE, OD_STATUSWORD, read_homed

    try:
        homed = read_homed(lambda m: node.sdo.download(OD_MODE, 0, m.to_bytes(1, "little", signed=True)),
                           lambda: upload(OD_STATUSWORD))
    except _sdo_errors() as exc:
        return CheckLine(f"{who} homed", False, f"cannot ask ({exc})", wiring)
    return CheckLine(f"{who} homed", homed, "homing attained" if homed else "not homed since power-up",
                     "" if homed else "lmee rig home (hand.homing), or hand.absolute_encoders: true if "
                                      "the encoders keep their zero")


def can_lines(hand, eds=None) -> list[CheckLine]:
    """The CAN checks on ``hand`` (a HandConfig whose channel is the one to open)."""
    import canopen

    from hardware.sim import EDS_PATH

    eds = eds or EDS_PATH
    net = canopen.Network()
    net.NOTIFIER_CYCLE = 0.1                  # the disconnect waits at most this for the receive loop
    try:
        net.connect(interface=hand.interface, channel=hand.channel, bitrate=hand.bitrate, **dict(hand.options))
    except Exception as exc:      # noqa: BLE001 — every backend raises its own; the line says which
        what, fix = can_open_hint(exc, hand.interface, hand.channel, hand.bitrate)
        return [CheckLine(f"CAN interface {hand.interface}:{hand.channel} opens", False, what, fix)]
    out = [CheckLine(f"CAN interface {hand.interface}:{hand.channel} opens", True, f"{hand.bitrate} bit/s")]
    try:
        nodes = [_node_lines(net, finger, node_id, hand, eds) for finger, node_id in hand.nodes.items()]
        done: dict[int, list[CheckLine]] = {}
        listening = []
        for i, gen in enumerate(nodes):               # each up to its heartbeat ...
            try:
                next(gen)
                listening.append(i)
            except StopIteration as stop:
                done[i] = stop.value
        if listening:
            time.sleep(hand.heartbeat_period_ms / 1000.0 * 5.5)      # ... listened to at once
        for i in listening:
            try:
                next(gen := nodes[i])
            except StopIteration as stop:
                done[i] = stop.value
            else:
                gen.close()
                raise RuntimeError("a node's check yielded twice")
        for i in range(len(nodes)):
            out += done[i]
    finally:
        net.disconnect()
    return out


# ----------------------------------------------------------------------------- limits

def protocol_problem(rig_config, params, grasp_angle_deg: float, step_deg: float = 0.1,
                     rotation_deg: float = PAPER_ROTATION_DEG) -> str | None:
    """Why the protocol at this grasp angle cannot run on this rig (None: it can): first the
    hand's reach from its geometry (:func:`lmee.model.simulation.grasp_angle_problem`: on a real
    hand nothing else would stop the fingers short of the object or past the fingertips'
    radius), then the joint limits and gearing (:func:`limits_line`). One line naming the
    grasp angle — the run's refusal, and the queue's at ``add``."""
    from lmee.model.reach import grasp_angle_problem

    problem = grasp_angle_problem(params, grasp_angle_deg)
    if problem:
        return problem
    limits = limits_line(rig_config.hand, grasp_angle_deg, step_deg, rotation_deg)
    if not limits.ok:
        return f"grasp angle {grasp_angle_deg:g} deg: {limits.detail} ({rig_config.source})"
    return None


def check_campaign_rig(config: dict, runs, params, repo, where: str) -> None:
    """What the worker will check of a campaign's rig, at ``lmee queue add``: its rig config
    file exists and is valid, every ``rig_set`` key and value is one the rig config takes, and
    every planned run's grasp angle is one the hand can do (:func:`protocol_problem`). A
    ConfigError naming the campaign file (``where``) and the key otherwise. ``runs``:
    (grasp angle, Operation 2's rotation) of each run it records."""
    from lmee.campaign import campaign_rig_file
    from lmee.config import load_yaml
    from lmee.errors import ConfigError

    from hardware.rig import rig_config_from_mapping

    repo = Path(repo)
    name = str(config.get("rig", "sim"))
    path = campaign_rig_file(config, repo)
    if not path.is_file():
        known = sorted(f.stem for f in (repo / "config" / "rigs").glob("*.yaml"))
        what = f"rig_config: {path}" if config.get("rig_config") else f"rig: {name!r}: no {path}"
        raise ConfigError(f"{where}: {what}: no such rig config; known rigs: {', '.join(known)}")
    data = load_yaml(path, "rig config", mapping=False)
    rig_config_from_mapping(data, None, where=str(path))       # the file itself (its own errors name it)
    rig_set = config.get("rig_set") or {}
    try:
        rig = rig_config_from_mapping(data, rig_set, where=str(path))
    except (ConfigError, ValueError) as exc:
        detail = str(exc).removeprefix(f"{path}: ")
        raise ConfigError(f"{where}: rig_set (on {path.name}): {detail}") from None
    step = float(config.get("protocol_step_deg", 0.1))
    for g, rotation in runs:
        problem = protocol_problem(rig, params, float(g), step, float(rotation))
        if problem:
            raise ConfigError(f"{where}: {problem}")

def limits_line(hand, grasp_angle_deg: float = PAPER_MAX_GRASP_DEG, step_deg: float = 0.1,
                rotation_deg: float = PAPER_ROTATION_DEG) -> CheckLine:
    """The full protocol at ``grasp_angle_deg`` (Operation 2's rotation ``rotation_deg``)
    against the joint limits and the drives' 32-bit position range (gearing)."""
    from lmee.protocol import joint_path, paper_protocol

    path = joint_path(paper_protocol(grasp_angle_deg, rotation_deg), step_deg)
    problems = []
    for finger, angles in (("right", path.theta_r_deg), ("left", path.theta_l_deg)):
        lo, hi = hand.limits_deg[finger]
        a, b = float(np.min(angles)), float(np.max(angles))
        if a < lo or b > hi:
            problems.append(f"{finger} needs [{a:g}, {b:g}] deg, limits [{lo:g}, {hi:g}]")
        counts = max(abs(hand.counts_from_deg(finger, a)), abs(hand.counts_from_deg(finger, b)))
        if counts >= 2 ** 31:
            problems.append(f"{finger}: {counts} microsteps overflow the drive's 32-bit position")
    if problems:
        return CheckLine("joint limits and gearing", False, "; ".join(problems),
                         "widen hand.limits_deg if the hand allows it, or check steps_per_rev, microsteps, "
                         "gear_ratio")
    return CheckLine("joint limits and gearing", True,
                     f"the protocol at {grasp_angle_deg:g} deg spans right [{np.min(path.theta_r_deg):g}, "
                     f"{np.max(path.theta_r_deg):g}], left [{np.min(path.theta_l_deg):g}, "
                     f"{np.max(path.theta_l_deg):g}] deg; {hand.counts_per_deg:.1f} microsteps/deg")


# ----------------------------------------------------------------------------- camera

def exposure_line(img: np.ndarray) -> CheckLine:
    """Neither dark nor saturated by :func:`lmee.vision.blob.exposure_problem` (its defaults:
    the rule the camera suspender applies with the rig's thresholds)."""
    from lmee.vision.blob import exposure_problem

    problem, detail = exposure_problem(img)
    if problem == "dark":
        return CheckLine("camera exposure", False, "dark: " + detail,
                         "switch the lights on, open the aperture or raise camera.exposure")
    if problem == "saturated":
        return CheckLine("camera exposure", False, "saturated: " + detail,
                         "lower camera.exposure or the light; the marker's edges are lost in white")
    return CheckLine("camera exposure", True, detail)


def marker_line(img: np.ndarray, vision=None) -> CheckLine:
    from lmee.vision.blob import measure_blob

    m = measure_blob(img, vision)
    if not m.ok:
        return CheckLine("marker found and measurable", False, m.reason,
                         "put the object with its dark marker in view on the light background; vision.threshold "
                         "sets dark")
    return CheckLine("marker found and measurable", True, f"{m.area_px:.0f} px at ({m.cx_px:.1f}, {m.cy_px:.1f}), "
                                                          f"θ {m.theta_deg:+.2f} deg")


def camera_lines(camera, config, n_frames: int = 10) -> list[CheckLine]:
    from lmee.vision.calibration import CalibrationError, calibrate_checkerboard

    out = []
    frames, t0 = [], time.perf_counter()
    for _ in range(n_frames):
        try:
            img = camera.grab()
        except Exception as exc:      # noqa: BLE001 — a camera fault is a FAIL line
            out.append(CheckLine("camera delivers frames", False, str(exc), "check camera.device and the cable"))
            return out
        if img is not None:
            frames.append(img)
    dt = time.perf_counter() - t0
    want = (config.camera.height_px, config.camera.width_px)
    shapes = {f.shape for f in frames}
    good = len(frames) >= n_frames // 2 and shapes == {want}
    out.append(CheckLine("camera delivers frames", good,
                         f"{len(frames)} of {n_frames} frames, {' '.join(f'{s[1]}x{s[0]}' for s in shapes) or 'none'}, "
                         f"{len(frames) / dt:.1f} frames/s",
                         "" if good else f"camera.width_px × height_px is {want[1]}x{want[0]}: set the camera's "
                                         "resolution or the config; dropped frames point at the cable or the bus"))
    if not frames:
        return out
    # one bad frame (a passing arm, a dropped packet) is not a bad camera: the median frame's
    # exposure, and the marker in most frames
    img = sorted(frames, key=lambda f: float(f.mean()))[len(frames) // 2]
    out.append(exposure_line(img))
    marks = [marker_line(f) for f in frames]
    good_marks = [m for m in marks if m.ok]
    out.append(good_marks[0] if len(good_marks) * 2 >= len(marks) else next(m for m in marks if not m.ok))
    board = None if config.camera.calibration_frame == "ask" else camera.calibration_frame()
    if board is not None:
        try:
            cal = calibrate_checkerboard(board, config.calibration)
        except CalibrationError as exc:
            out.append(CheckLine("checkerboard calibrates", False, str(exc),
                                 "the whole board in view, flat, lit evenly; calibration.board_cols/rows count "
                                 "inner corners"))
        else:
            out.append(CheckLine("checkerboard calibrates", True, f"RMS {cal.rms_px:.3f} px, {cal.mm_per_px:.4f} "
                                                                  f"mm/px, rotation {cal.rotation_deg:+.2f} deg"))
    return out


# ----------------------------------------------------------------------------- the rig

def check_rig(config, params=None) -> list[CheckLine]:
    """All the checks of one rig config (see the module docstring); never raises for a
    faulty rig: every problem is a FAIL line."""
    from hardware.camera import open_camera
    from lmee.lab import riglock

    lines: list[CheckLine] = []
    with contextlib.ExitStack() as stack:
        # a second master on the bus mid-run would collide with the run's SDO traffic
        stack.enter_context(riglock.hold(riglock.rig_lock_path(riglock.rig_identity(config.raw)),
                                         "lmee rig check"))
        hand = config.hand
        emulator = None
        if config.kind == "sim":
            from hardware.sim.rig import start_emulated_drives
            emulator = stack.enter_context(start_emulated_drives(config))
            hand = dataclasses.replace(hand, channel=emulator.channel)
        lines += can_lines(hand)
        lines.append(limits_line(hand))
        try:
            if config.kind == "sim":
                from hardware.sim.rig import SimWorld, open_sim_camera
                from lmee.model.params import load_params
                world = SimWorld(params or load_params(), config.sim, config.hand, emulator)
                camera = stack.enter_context(open_sim_camera(config, world))
            else:
                camera = stack.enter_context(open_camera(config.camera))
        except Exception as exc:      # noqa: BLE001
            lines.append(CheckLine("camera opens", False, str(exc),
                                   f"check camera.device ({config.camera.device!r}) and that no other program "
                                   "holds the camera"))
            return lines
        lines.append(CheckLine("camera opens", True, f"{config.camera.backend} {config.camera.device!r}"))
        lines += camera_lines(camera, config)
    return lines
