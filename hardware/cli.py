"""``lmee rig run``: the rig's command, plugged into the ``lmee`` CLI (entry point group
``lmee.commands``), so :mod:`lmee` itself never imports :mod:`hardware`."""

from __future__ import annotations

import argparse
import logging
import sys
import time
from pathlib import Path

log = logging.getLogger("lmee")


def say_simulated(cfg) -> None:
    """The SIMULATED banner, once per command, on standard error (the log): one line naming the
    transports of the rig actually used. A lab rig says nothing."""
    if cfg.kind != "sim":
        return
    from hardware.rig import rig_name
    from lmee.provenance import simulated_rig_line

    log.info("%s", simulated_rig_line(rig_name(cfg), cfg.hand.interface, cfg.camera.backend))


def _cmd_rig_run(args: argparse.Namespace) -> int:
    from hardware.camera import CameraFault
    from hardware.hand import HandFault, JointLimitError, NotHomed
    from hardware.rig import load_rig_config, run_protocol
    from hardware.runner import RunAborted
    from lmee.diskspace import DiskFull
    from lmee.errors import InputError
    from lmee.model.params import PARAMETER_KEYS, load_params, parse_overrides
    from lmee.progress import progress_printer
    from lmee.runfile import final_path_for

    overrides = parse_overrides(args.set)
    # hand.L_mm etc. are model parameters (config/hand.yaml); the rest is rig config
    hand_keys = {k: v for k, v in overrides.items() if k in PARAMETER_KEYS}
    rig_keys = {k: v for k, v in overrides.items() if k not in hand_keys}
    cfg = load_rig_config(args.rig, args.config, rig_keys)
    say_simulated(cfg)
    params = load_params(args.params, hand_keys)
    out = Path(args.output)
    if not out.name.endswith(".mcap"):
        raise InputError(f"{out}: a run file's name must end in .mcap")
    if final_path_for(out).exists():
        raise InputError(f"{final_path_for(out)}: a complete run with this name exists; it is never overwritten")
    live = None
    if args.live:
        from hardware.live import LiveView, parse_address
        host, port = parse_address(args.live)
        from hardware.rig import view_settings
        live = LiveView(params, host, port, max_image_hz=args.live_max_image_hz, settings=view_settings(cfg))
        print(f"lmee rig run: live view on ws://{host}:{live.port}", file=sys.stderr, flush=True)
    began = time.time_ns()
    try:
        summary = run_protocol(cfg, out, args.grasp_angle, step_deg=args.step, params=params,
                               progress=progress_printer(f"rig run {args.grasp_angle:g} deg"),
                               subscribers=[live] if live else [])
    except NotHomed as exc:
        print(f"lmee rig run: refused: {exc}; nothing was recorded", file=sys.stderr)
        return 1
    except (HandFault, CameraFault, RunAborted, DiskFull) as exc:
        from lmee.runfile import kept_failed_for, part_path_for
        failed = kept_failed_for(out, since_ns=began)
        part = part_path_for(out)
        kept = (f"the partial run is kept as {failed}" if failed is not None else
                f"the partial run is kept as {part} (lmee recover {part} -o FIXED.mcap reads it)" if part.exists()
                else "nothing was recorded")
        print(f"lmee rig run: fault: {exc}; {kept}", file=sys.stderr)
        return 1
    except JointLimitError as exc:
        print(f"lmee rig run: error: {exc}", file=sys.stderr)
        return 2
    finally:
        if live is not None:
            live.close()
    t = summary.timers
    log.info("wrote %s: %d basic motions, %d frames (%d dropped) in %.1f s (CAN %.1f s, physics %.1f s, "
             "camera %.1f s)", summary.path, summary.steps, summary.frames, summary.dropped,
             summary.seconds, t["can"], t["physics"], t["camera"])
    return 0


def _cmd_rig_check(args: argparse.Namespace) -> int:
    import json

    from hardware.check import check_rig, format_lines
    from hardware.rig import load_rig_config
    from lmee.model.params import PARAMETER_KEYS, load_params, parse_overrides

    overrides = parse_overrides(args.set)
    hand_keys = {k: v for k, v in overrides.items() if k in PARAMETER_KEYS}
    cfg = load_rig_config(args.rig, args.config, {k: v for k, v in overrides.items() if k not in hand_keys})
    say_simulated(cfg)
    from lmee.lab.riglock import RigBusy
    try:
        lines = check_rig(cfg, load_params(args.params, hand_keys))
    except RigBusy as exc:
        print(f"lmee rig check: {exc}; check when it is free", file=sys.stderr)
        return 3
    failed = [line for line in lines if not line.ok]
    if args.json:
        print(json.dumps({"rig": args.rig, "config": cfg.source, "ok": not failed,
                          "lines": [line.to_dict() for line in lines]}, indent=1))
    else:
        print(format_lines(lines))
        print(f"lmee rig check: {args.rig}: " + (f"{len(failed)} FAIL of {len(lines)} checks" if failed
                                                  else f"all {len(lines)} checks ok"))
    return 1 if failed else 0


def _cmd_rig_home(args: argparse.Namespace) -> int:
    from hardware.hand import HandFault
    from hardware.rig import home_rig, homing_path, load_rig_config
    from hardware.runner import RunAborted
    from lmee.model.params import parse_overrides
    from lmee.runfile import kept_failed_for

    cfg = load_rig_config(args.rig, args.config, parse_overrides(args.set))
    say_simulated(cfg)
    h = cfg.hand.homing
    if cfg.hand.absolute_encoders:
        print(f"lmee rig home: {args.rig}: hand.absolute_encoders is true: nothing to home", file=sys.stderr)
        return 0
    out = Path(args.output) if args.output else homing_path(args.rig)
    began = time.time_ns()
    try:
        res = home_rig(cfg, out)                # RigBusy: the one-line error of every holder (exit 2)
    except (HandFault, RunAborted) as exc:
        failed = kept_failed_for(out, since_ns=began)
        kept = f"the homing record is kept as {failed}" if failed is not None else "nothing was recorded"
        print(f"lmee rig home: {'fault' if isinstance(exc, HandFault) else 'stopped'}: {exc}; the drives are "
              f"disabled; {kept}", file=sys.stderr)
        return 1
    for finger, angle in zip(("right", "left"), res.joints_deg):
        was = "homed" if res.homed_before.get(finger) else "not homed"
        print(f"{finger}: {'homed' if res.homed.get(finger) else 'NOT homed'} with method {h['method']} (was {was}); "
              f"the joint now reads {angle:+.3f} deg (hand.homing.offset_deg {float(h['offset_deg']):+g})")
    print(f"lmee rig home: recorded {res.path}")
    if cfg.kind == "sim":
        print("(simulated rig: its emulated drives live as long as this command; a run starts them afresh, "
              "as sim.drives_homed says)")
    return 0 if res.homed and all(res.homed.values()) else 1


def _cmd_rig_calibrate(args: argparse.Namespace) -> int:
    import dataclasses

    from hardware.calibfile import calibration_path, camera_identity, write_calibration
    from hardware.camera import CameraFault
    from hardware.rig import load_rig_config, open_rig
    from lmee.lab import riglock
    from lmee.model.params import parse_overrides
    from lmee.vision.calibration import CalibrationError, calibrate_checkerboard

    cfg = load_rig_config(args.rig, args.config, parse_overrides(args.set))
    say_simulated(cfg)
    out = Path(args.output) if args.output else calibration_path(cfg)
    # the board frame: rendered (sim), shown by the stream (sim-lab), laid by the operator (lab)
    how = "auto" if cfg.kind == "sim" else "ask"
    cam_cfg = cfg if cfg.camera.calibration_frame == how else dataclasses.replace(
        cfg, camera=dataclasses.replace(cfg.camera, calibration_frame=how))
    lock = riglock.rig_lock_path(riglock.rig_identity(cfg.raw))
    try:
        with riglock.hold(lock, "lmee rig calibrate"), open_rig(cam_cfg) as rig:
            board = rig.camera.calibration_frame()
    except CameraFault as exc:
        print(f"lmee rig calibrate: {exc}", file=sys.stderr)
        return 1
    if board is None:
        print("lmee rig calibrate: the camera gave no frame of the board", file=sys.stderr)
        return 1
    try:
        cal = calibrate_checkerboard(board, cfg.calibration)
    except CalibrationError as exc:
        print(f"lmee rig calibrate: the board does not calibrate: {exc}", file=sys.stderr)
        return 1
    path = write_calibration(out, cfg, cal, board)
    print(f"lmee rig calibrate: wrote {path}: RMS {cal.rms_px:.3f} px, {cal.mm_per_px:.4f} mm/px, rotation "
          f"{cal.rotation_deg:+.2f} deg, camera {camera_identity(cfg)}")
    return 0


def _rig_arguments(p) -> None:
    """--rig, --config, --set: which rig, as every rig command names it."""
    p.add_argument("--rig", default="sim", metavar="RIG", help="sim, sim-lab or lab (config/rigs/RIG.yaml)")
    p.add_argument("--config", metavar="FILE", help="rig config (default config/rigs/<rig>.yaml)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a rig setting")


def add_parser(sub) -> None:
    rig = sub.add_parser("rig", help="run the protocol on a rig (simulated or lab)",
                         description="Drive the hand through the paper's protocol and record a run file.")
    rsub = rig.add_subparsers(dest="rig_command", required=True, metavar="ACTION")
    run = rsub.add_parser("run", help="one run: one grasp angle, the whole protocol",
                          description="Run the 7-operation protocol for one grasp angle and record RUN.mcap "
                                      "(CAN frames, joint commands and states, camera frames, events, metadata).")
    run.add_argument("--rig", default="sim", metavar="RIG",
                     help="sim: emulated drives + twin physics + rendered camera (default); sim-lab: the same "
                          "with the drives in their own process behind an emulated slcan adapter; lab: the real "
                          "hand (config/rigs/RIG.yaml)")
    run.add_argument("--grasp-angle", type=float, required=True, metavar="DEG", help="Operation 1 joint angle")
    run.add_argument("--step", type=float, default=0.1, metavar="DEG", help="basic motion, deg (default 0.1)")
    run.add_argument("--config", metavar="FILE", help="rig config (default config/rigs/<rig>.yaml)")
    run.add_argument("--params", metavar="FILE", help="hand parameters (default config/hand.yaml)")
    run.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                     help="override a rig setting, e.g. --set sim.speed=50 --set can.channel=can1")
    run.add_argument("--live", metavar="[HOST:]PORT", help="serve a live view for Foxglove (e.g. 8765 or "
                     "127.0.0.1:8765; 0 picks a free port); the host defaults to 127.0.0.1")
    run.add_argument("--live-max-image-hz", type=float, default=10.0, metavar="HZ",
                     help="camera frames per second sent to the viewer at most (default 10)")
    run.add_argument("-o", "--output", required=True, metavar="RUN.mcap", help="run file (never overwritten)")
    run.set_defaults(func=_cmd_rig_run, command="rig run")
    chk = rsub.add_parser("check", help="preflight: is the rig fit to run? (CAN, drives, limits, camera)",
                          description="One line per check, ok or FAIL with a hint for the fix; exit 1 on any FAIL. "
                                      "On the simulated rigs the emulators are started and checked as a lab is.")
    _rig_arguments(chk)
    chk.add_argument("--params", metavar="FILE", help="hand parameters (default config/hand.yaml)")
    chk.add_argument("--json", action="store_true", help="the lines as JSON (for the queue worker)")
    chk.set_defaults(func=_cmd_rig_check, command="rig check")
    home = rsub.add_parser("home", help="home the drives (CiA 402 homing, hand.homing): the joints' zero",
                           description="Run each drive's homing method (hand.homing: method, speeds, acceleration, "
                                       "offset) so that the joint angles count from the hand's zero. Homing is a "
                                       "plan the runner executes: the rig lock, the suspenders and a stop "
                                       "(SIGTERM) apply, the drives end disabled, and it is recorded.")
    _rig_arguments(home)
    home.add_argument("-o", "--output", metavar="HOMING.mcap", help="the homing's record (its CAN frames, events "
                      "and result; default: $XDG_STATE_HOME/lmee/homing/RIG-TIME.mcap)")
    home.set_defaults(func=_cmd_rig_home, command="rig home")
    cal = rsub.add_parser("calibrate", help="record the checkerboard and the camera calibration to a file",
                          description="Record the checkerboard frame and the calibration it gives (with the time, "
                                      "the camera's identity and the RMS) to the rig's calibration file; runs with "
                                      "camera.calibration_frame: file embed it without prompting. On the lab rig "
                                      "the operator lays the board (at a terminal).")
    _rig_arguments(cal)
    cal.add_argument("-o", "--output", metavar="FILE.json", help="calibration file (default: camera.calibration_file, "
                     "else $LMEE_CALIBRATION_DIR or ~/.local/state/lmee/calibration/<rig>.json)")
    cal.set_defaults(func=_cmd_rig_calibrate, command="rig calibrate")
