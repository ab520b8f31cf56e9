"""The rig: its config, opening it (hand, camera, and on the simulated rig the emulators
and the world), and :func:`run_protocol`, which records one run of the paper's protocol::

    cfg = load_rig_config("sim", overrides={"sim.seed": "3"})    # config/rigs/sim.yaml
    summary = run_protocol(cfg, "results/c/runs/r1.mcap", grasp_angle_deg=4.8)

One run: the checkerboard frame and calibration record; the hand enabled; for every basic
motion of the plan (:mod:`lmee.plan`) the joint command, the move (waits until reached),
the joint state read back, and every ``camera.frame_every_steps`` a frame; operation
boundaries as events; metadata ``run``, ``rig``, ``hand``, ``calibration``. On the
simulated rig also ``/sim/truth``. The execution is :class:`hardware.runner.Runner`'s; the
recording is a subscriber of it. Any fault stops the hand, is recorded, and leaves the
partial run as ``NAME.failed.mcap``.
"""

from __future__ import annotations

import contextlib
import dataclasses
import copy
import logging
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

from hardware.camera import (ASK_NEEDS_A_TERMINAL, Camera, CameraConfig, camera_config_from_mapping, open_camera,
                             would_prompt_without_terminal)
from hardware.hand import Hand, HandConfig, hand_config_from_mapping, open_hand
from lmee.diskspace import check_space, run_space
from lmee.errors import ConfigError
from lmee.protocol import PAPER_ROTATION_DEG

log = logging.getLogger(__name__)

__all__ = ["RigConfig", "Rig", "load_rig_config", "rig_config_from_mapping", "open_rig", "run_protocol",
           "RunSummary", "default_rig_file", "home_rig", "HomingSummary", "homing_path"]

def default_rig_file(kind: str) -> Path:
    """``config/rigs/<kind>.yaml``, shipped in the package as ``hardware/rigs/`` (a link in a
    checkout, a copy in an installed wheel)."""
    from importlib.resources import files
    return Path(str(files("hardware") / "rigs" / f"{kind}.yaml"))


@dataclass(frozen=True)
class RigConfig:
    kind: str
    hand: HandConfig
    camera: CameraConfig
    sim: Any = None                 # hardware.sim.rig.SimSettings on the simulated rig
    calibration: Any = None         # lmee.vision.calibration.CalibrationSettings (the checkerboard)
    marker: Any = None              # lmee.vision.calibration.MarkerSettings (the black paper on the object)
    suspenders: Any = None          # hardware.suspenders.SuspenderSettings
    raw: dict = field(default_factory=dict, compare=False)
    source: str = ""


def rig_config_from_mapping(data: dict, overrides: dict | None = None, where: str = "rig config") -> RigConfig:
    from lmee.config import apply_overrides, dataclass_from_section
    from lmee.vision.calibration import CalibrationSettings, MarkerSettings

    if not isinstance(data, dict):
        raise ConfigError(f"{where}: expected a mapping")
    raw = apply_overrides(data, overrides)
    known = {"name", "kind", "can", "hand", "camera", "sim", "calibration", "marker", "suspenders"}
    for k in raw:
        if k not in known:
            raise ConfigError(f"{where}: unknown section {k!r}; known: {', '.join(sorted(known))}")
    if "name" in raw and not (isinstance(raw["name"], str) and raw["name"].strip()):
        raise ConfigError(f"{where}: name must be a rig's name (text), got {raw['name']!r}")
    kind = raw.get("kind")
    if kind not in ("sim", "lab"):
        raise ConfigError(f"{where}: kind must be sim or lab, got {kind!r}")
    hand = hand_config_from_mapping(raw, where)
    camera = camera_config_from_mapping(raw, where)
    sim = None
    if kind == "sim":
        from hardware.sim.rig import sim_settings_from_mapping
        sim = sim_settings_from_mapping(raw.get("sim"), where)
        if hand.interface not in ("virtual", "slcan"):
            raise ConfigError(f"{where}: the simulated rig runs on can.interface: virtual (in process) or slcan "
                              f"(its drives in a process of their own behind an emulated adapter), "
                              f"not {hand.interface!r}")
        if hand.interface == "slcan" and hand.channel != "auto":
            raise ConfigError(f"{where}: can.channel: on the simulated rig with slcan it must be auto (the "
                              f"emulated adapter's pty), not {hand.channel!r}")
    elif "sim" in raw:
        raise ConfigError(f"{where}: a lab rig has no sim section")
    calibration = dataclass_from_section(CalibrationSettings, raw.get("calibration"), "calibration", where)
    marker = dataclass_from_section(MarkerSettings, raw.get("marker"), "marker", where)
    from hardware.suspenders import SuspenderSettings
    suspenders = dataclass_from_section(SuspenderSettings, raw.get("suspenders"), "suspenders", where)
    return RigConfig(kind, hand, camera, sim, calibration, marker, suspenders, raw, where)


def rig_name(rig_config: "RigConfig") -> str:
    """A rig's name: its config's ``name:``, else its file's stem (``sim``, ``sim-lab``, a lab's
    ``lab-2.yaml`` → ``lab-2``). Its physical identity is the rig lock's (kind and bus)."""
    name = rig_config.raw.get("name")
    if name:
        return str(name)
    return Path(rig_config.source).stem if rig_config.source and rig_config.source != "rig config" else rig_config.kind


def load_rig_config(rig: str = "sim", path: str | os.PathLike | None = None,
                    overrides: dict | None = None) -> RigConfig:
    """Read ``config/rigs/<rig>.yaml`` (or ``path``) and apply ``--set`` overrides."""
    from lmee.config import load_yaml

    p = Path(path) if path is not None else default_rig_file(rig)
    if path is None and not p.exists():
        known = sorted(f.stem for f in p.parent.glob("*.yaml"))
        raise ConfigError(f"--rig {rig}: no such rig; known: {', '.join(known)}")
    # what the rig is (sim or lab) is its file's kind:, never its name (sim-lab, a lab's lab-2)
    return rig_config_from_mapping(load_yaml(p, "rig config", mapping=False), overrides, where=str(p))


class Rig:
    """A hand, a camera and (sim only) the world they act on."""

    def __init__(self, config: RigConfig, hand: Hand, camera: Camera, world=None, emulator=None,
                 stack: contextlib.ExitStack | None = None):
        self.config, self.hand, self.camera, self.world, self.emulator = config, hand, camera, world, emulator
        self._stack = stack

    @property
    def simulated(self) -> bool:
        return self.config.kind == "sim"

    def settle(self) -> None:
        """After a move: the simulated world follows the drives' actual positions."""
        if self.world is not None:
            self.world.settle()

    def truth(self) -> dict | None:
        return self.world.truth() if self.world is not None else None

    def metadata(self) -> dict:
        raw = copy.deepcopy(self.config.raw)
        raw["kind"] = self.config.kind
        raw["simulated"] = self.simulated
        raw["config_file"] = self.config.source
        raw.setdefault("can", {})["channel"] = self.hand.config.channel     # slcan: the pty it opened
        if self.camera is not None:               # how the run's frames were shown fresh (after the move)
            raw.setdefault("camera", {})["freshness"] = self.camera.frame_time
        if self.simulated:                        # what this simulated rig is, by the transports it used
            from lmee.provenance import simulated_rig_line
            raw["note"] = simulated_rig_line(rig_name(self.config), self.config.hand.interface,
                                             self.config.camera.backend)
        return raw

    def calibration_record(self, board) -> dict:
        """The calibration of the checkerboard frame ``board`` with this rig's board and lens
        model (its ``calibration`` section), as the run's ``calibration`` record. Raises
        :class:`lmee.vision.calibration.CalibrationError`."""
        from lmee.vision.calibration import calibrate_checkerboard

        cal = calibrate_checkerboard(board, self.config.calibration)
        log.info("calibrated: %.4f mm/px, rotation %.2f deg, rms %.3f px", cal.mm_per_px, cal.rotation_deg,
                 cal.rms_px)
        return cal.to_record()

    def end_records(self) -> dict[str, dict]:
        """Metadata records the rig adds at a run's end: on the simulated rig the bad frames
        its camera made (``sim_bad_frames``)."""
        return {"sim_bad_frames": dict(self.camera.bad)} if self.simulated and self.camera is not None else {}

    def close(self) -> None:
        if self._stack is not None:
            self._stack.close()
            self._stack = None

    def __enter__(self) -> "Rig":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def open_rig(config: RigConfig, params=None, recorder=None, hand_only: bool = False,
             frames: int | None = None) -> Rig:
    """Open the rig: on the simulated one start the emulated drives first (same code path
    for the hand and camera as the lab otherwise). ``hand_only``: no camera (and on the
    simulated rig no twin), for homing and other work on the drives alone. ``frames``: how
    many frames the run takes, when known (the simulated camera draws a few with NumPy rather
    than load numba: :func:`hardware.sim.camera.compile_renderer`)."""
    from lmee.model.params import load_params

    params = params or load_params()
    stack = contextlib.ExitStack()
    try:
        world = emulator = None
        if config.kind == "sim":
            from hardware.sim.camera import compile_renderer
            from hardware.sim.rig import SimWorld, open_sim_camera, start_emulated_drives
            if not hand_only:
                # numba's import and compile hold the GIL ~1 s: before any heartbeat (a stream
                # draws frames at its rate whatever the run takes: compiled)
                stream = config.camera.backend in ("opencv", "mjpeg")
                compile_renderer(None if stream else frames)
            emulator = stack.enter_context(start_emulated_drives(config))
            # slcan: the master opens the emulated adapter's pty with python-can's slcan backend
            hand_config = dataclasses.replace(config.hand, channel=emulator.channel)
            hand = stack.enter_context(open_hand(hand_config, recorder=recorder))
            if hand_only:
                return Rig(config, hand, None, None, emulator, stack)
            world = SimWorld(params, config.sim, config.hand, emulator)
            camera = stack.enter_context(open_sim_camera(config, world))
        else:
            hand = stack.enter_context(open_hand(config.hand, recorder=recorder))
            if hand_only:
                return Rig(config, hand, None, None, None, stack)
            camera = stack.enter_context(open_camera(config.camera))
        return Rig(config, hand, camera, world, emulator, stack)
    except BaseException:
        stack.close()
        raise


@dataclass
class RunSummary:
    path: Path
    steps: int
    frames: int
    dropped: int
    seconds: float
    timers: dict


def catalogue_run(*paths) -> None:
    """Add run files to the run catalogue when one is configured (``$LMEE_CATALOG``,
    :mod:`lmee.catalog`); a catalogue that cannot take them is a warning, never a failed run."""
    from lmee.catalog import CATALOG_ENV, Catalog

    url = os.environ.get(CATALOG_ENV)
    files = [Path(p) for p in paths if p is not None and Path(p).is_file()]
    if not url or not files:
        return
    try:
        Catalog(url).index(files)
    except Exception as exc:                    # the run file is safe; the catalogue can be re-indexed
        log.warning("run catalogue %s: %s not added (%s); `lmee runs index` adds it later", url,
                    ", ".join(map(str, files)), exc)


def run_metadata(rig_config: RigConfig, output, plan, params, run_id: str | None = None) -> dict:
    """The ``run`` and ``hand`` metadata records of one run (with the queue item that runs it, if any)."""
    from lmee import __version__
    from lmee.lab import ITEM_ENV
    from lmee.runfile import final_path_for

    return {
        "run": {"run_id": run_id or final_path_for(output).name.removesuffix(".mcap"), "plan": plan.kind,
                "grasp_angle_deg": plan.grasp_angle_deg, "protocol_step_deg": plan.step_deg, "steps": plan.moves,
                **({"rotation_deg": plan.rotation_deg} if plan.rotation_deg is not None else {}),
                "start_ns": time.time_ns(), "seed": rig_config.sim.seed if rig_config.sim is not None else None,
                "rig_kind": rig_config.kind, "lmee_version": __version__,
                "command": " ".join(sys.argv) if sys.argv else "", "simulated": rig_config.kind == "sim",
                **({"queue_item": os.environ[ITEM_ENV]} if os.environ.get(ITEM_ENV) else {})},
        "hand": {"parameters": params.as_dict(), "provenance": dict(params.provenance)},
    }


def view_settings(rig_config: RigConfig, settings=None):
    """What a live view of this rig measures with: ``settings`` (a campaign's
    :class:`lmee.vision.extract.ExtractSettings`), else the rig's own ``marker`` and
    ``calibration`` sections with the default vision settings."""
    from lmee.vision.extract import ExtractSettings

    if settings is not None:
        return settings
    d = ExtractSettings()
    return ExtractSettings(vision=d.vision, marker=rig_config.marker or d.marker,
                           calibration=rig_config.calibration or d.calibration)


def run_protocol(rig_config: RigConfig, output, grasp_angle_deg: float, step_deg: float = 0.1,
                 params=None, run_id: str | None = None, progress: Callable | None = None,
                 extra_metadata: dict | None = None, subscribers=(), checks=(), runner=None,
                 view=None, rotation_deg: float = PAPER_ROTATION_DEG) -> RunSummary:
    """Run the paper's protocol for one grasp angle on the rig and record ``output``
    (Operation 2 rotating by ``rotation_deg``: the paper's 20 deg unless a design chose another).

    The plan (:func:`lmee.plan.protocol_plan`) is executed by a :class:`hardware.runner.Runner`
    whose subscribers are the run-file recorder, the timers, the progress callback
    ``progress(done, total, note)`` if given, a status file when ``$LMEE_STATUS_FILE`` is set
    (the queue worker), and ``subscribers``; the rig config's suspenders and ``checks`` are
    asked before every move. The rig lock (:mod:`lmee.lab.riglock`) is held throughout, and
    SIGTERM ends the run like a fault. ``view``: the extraction settings the queue worker's
    live view (``$LMEE_LIVE``) measures with (:func:`view_settings`).
    Raises the fault (:class:`hardware.hand.HandFault`,
    :class:`hardware.camera.CameraFault`, :class:`hardware.runner.RunAborted`) after the
    partial run was kept as ``NAME.failed.mcap``; :class:`lmee.lab.riglock.RigBusy` when
    another process holds the rig.
    """
    from hardware.runner import HoldTimings, ProgressSubscriber, RunFileRecorder, Runner, StatusSubscriber, Timers
    from hardware.suspenders import build_checks
    from lmee.lab import riglock
    from lmee.model.params import load_params
    from lmee.runfile import RunWriter
    from lmee.plan import protocol_plan

    params = params or load_params()
    plan = protocol_plan(grasp_angle_deg, step_deg, rig_config.camera.frame_every_steps, rotation_deg)
    s = rig_config.suspenders
    runner = runner or Runner()
    from lmee.lab import LIVE_ENV, STATUS_ENV
    status = os.environ.get(STATUS_ENV)
    lock = riglock.rig_lock_path(riglock.rig_identity(rig_config.raw))
    with contextlib.ExitStack() as stack:
        stack.enter_context(riglock.hold(lock, f"lmee rig run {Path(output).name}"))
        stack.enter_context(_sigterm_aborts(runner))
        live = None
        if os.environ.get(LIVE_ENV):        # the queue worker's --live: each run serves the view in turn
            from hardware.live import LiveView, parse_address
            try:
                live = stack.enter_context(LiveView(params, *parse_address(os.environ[LIVE_ENV]),
                                                    settings=view_settings(rig_config, view)))
            except Exception as exc:           # a view that cannot start never stops the run
                log.warning("live view on %s: %s; the run goes on without it", os.environ[LIVE_ENV], exc)
        meta = {**run_metadata(rig_config, output, plan, params, run_id), **(extra_metadata or {})}
        from hardware.check import protocol_problem      # refused here, before anything moves or is recorded
        problem = protocol_problem(rig_config, params, grasp_angle_deg, step_deg, rotation_deg)
        if problem:
            from hardware.hand import JointLimitError
            raise JointLimitError(problem)
        if rig_config.camera.calibration_frame == "file":
            from hardware.calibfile import calibration_for_run
            meta["calibration"] = calibration_for_run(rig_config)
        elif would_prompt_without_terminal(rig_config.camera):
            from lmee.errors import InputError
            raise InputError(ASK_NEEDS_A_TERMINAL)
        # the space the run will take, there before it starts (refused in one line, nothing recorded)
        check_space(Path(output).parent, run_space(plan.looks + 2, rig_config.camera.width_px,
                                                   rig_config.camera.height_px, Path(output).parent))
        t0 = time.perf_counter()
        timers = Timers()
        # deferred: the file is created when the runner starts the run, after its own refusals
        # (drives not homed): a refused run leaves no file
        # the recorder writes every record, metadata included, from the runner's documents
        writer = RunWriter(Path(output), metadata={}, on_stale="keep_aside", deferred=True)
        try:
            stack.enter_context(_disk_full_said(writer))
            # the recorder is attached from before the hand opens to after it closes: the CAN frames
            # of its bring-up and of its shutdown (after `end`) are in the file
            with writer, runner.attached(RunFileRecorder(writer)):
                subs = [timers, *([ProgressSubscriber(progress)] if progress is not None else []),
                        *([StatusSubscriber(status)] if status else []), *([live] if live is not None else []),
                        *subscribers]
                # (the plan's frames, and a few more for the holds' probes and the calibration)
                with open_rig(rig_config, params=params, recorder=runner.recorder, frames=plan.looks + 20) as rig:
                    # this run's subscribers, checks and hold timings (the rig's suspenders section)
                    state = runner.run(rig, plan, meta, subscribers=subs, checks=[*build_checks(s), *checks],
                                       hold=HoldTimings.from_suspenders(s))
        finally:                            # finished, failed, or a crashed one set aside: catalogued
            catalogue_run(writer.path, writer.set_aside)
    return RunSummary(writer.path, plan.moves, state.frames, state.dropped, time.perf_counter() - t0,
                      dict(timers.seconds))


@contextlib.contextmanager
def _disk_full_said(writer):
    """A full disk met while recording (the run file, anything else of the run): said in one
    line, ``disk full: PATH (N MB free)``, and raised as :class:`lmee.diskspace.DiskFull` —
    after the hand was stopped and disabled and the recording kept (a ``.failed`` file, or the
    part file where nothing more could be written: ``lmee recover`` reads it)."""
    from lmee.diskspace import DiskFull, disk_full_line, is_disk_full

    try:
        yield
    except BaseException as exc:
        if not is_disk_full(exc) or isinstance(exc, DiskFull):
            raise
        line = disk_full_line(writer.final_path.parent)
        log.error("%s; the hand is stopped and disabled, the recording kept as %s", line, writer.path)
        raise DiskFull(line) from None


@dataclass
class HomingSummary:
    path: Path
    homed: dict               # finger -> homed after it
    homed_before: dict        # finger -> homed before it
    joints_deg: tuple         # (right, left) read back after homing
    seconds: float


def homing_path(rig: str) -> Path:
    """Where ``lmee rig home`` records a homing by default:
    ``$XDG_STATE_HOME/lmee/homing/<rig>-<UTC time>.mcap`` (``~/.local/state``), beside the
    calibration files."""
    base = Path(os.environ.get("XDG_STATE_HOME") or Path.home() / ".local" / "state") / "lmee" / "homing"
    base.mkdir(parents=True, exist_ok=True)
    return base / f"{rig}-{time.strftime('%Y%m%dT%H%M%SZ', time.gmtime())}.mcap"


def home_rig(rig_config: RigConfig, output, runner=None, checks=()) -> HomingSummary:
    """Home the rig's drives as a plan the runner executes (:func:`lmee.plan.homing_plan`):
    the rig lock held, SIGTERM and a stop request end it, the rig's suspenders (those that do
    not need the camera) and ``checks`` hold it, any fault stops and disables the hand; the
    homing is recorded in ``output`` (its CAN frames, events and result; ``NAME.failed.mcap``
    when it failed). The hand ends disabled."""
    from hardware.runner import HoldTimings, RunFileRecorder, Runner
    from hardware.suspenders import build_checks
    from lmee import __version__
    from lmee.lab import riglock
    from lmee.plan import homing_plan
    from lmee.runfile import RunWriter, final_path_for

    plan = homing_plan(rig_config.hand.homing["method"])
    runner = runner or Runner()
    s = rig_config.suspenders
    meta = {"run": {"run_id": final_path_for(output).name.removesuffix(".mcap"), "plan": plan.kind, "steps": 0,
                    "homing_method": int(rig_config.hand.homing["method"]), "start_ns": time.time_ns(),
                    "rig_kind": rig_config.kind, "lmee_version": __version__, "simulated": rig_config.kind == "sim",
                    "command": " ".join(sys.argv) if sys.argv else ""}}
    lock = riglock.rig_lock_path(riglock.rig_identity(rig_config.raw))
    t0 = time.perf_counter()
    with contextlib.ExitStack() as stack:
        stack.enter_context(riglock.hold(lock, f"lmee rig home {Path(output).name}"))
        stack.enter_context(_sigterm_aborts(runner))
        with RunWriter(Path(output), metadata={}, on_stale="keep_aside", deferred=True) as writer, \
                runner.attached(RunFileRecorder(writer)):      # every CAN frame to the hand's close
            with open_rig(rig_config, recorder=runner.recorder, hand_only=True) as rig:
                state = runner.run(rig, plan, meta,
                                   checks=[*(c for c in build_checks(s) if not c.needs_camera),
                                           *checks],
                                   hold=HoldTimings.from_suspenders(s))
                joints = rig.hand.read_joints()
    return HomingSummary(writer.path, dict(state.homed or {}), dict(state.homed_before or {}), joints,
                         time.perf_counter() - t0)


@contextlib.contextmanager
def _sigterm_aborts(runner):
    """SIGTERM (the queue's abort, a service stop) raises RunAborted in the main thread, so the
    runner stops and disables the hand and the partial run is kept. It also tells ``runner``
    (:meth:`~hardware.runner.Runner.stop_from_signal`): the exception may land inside code that
    catches every Exception (a subscriber the runner drops when it fails, a recorder call on
    the bus), and then the run ends at its next step all the same — before, the abort was lost
    and the run went on to its end (seen under load: the queue's abort test)."""
    import signal
    import threading

    from hardware.runner import RunAborted

    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum, frame):
        signal.signal(signal.SIGTERM, signal.SIG_IGN)      # once: the cleanup is not interrupted again
        runner.stop_from_signal("terminated (SIGTERM)")
        raise RunAborted("terminated (SIGTERM)")

    old = signal.signal(signal.SIGTERM, handler)
    try:
        yield
    except BaseException as exc:
        # the abort raised inside a library that wraps what it meets (python-can's serial write
        # turns it into "Could not write to serial device"): the run ended by the abort, said so
        aborted = exc
        while aborted is not None and not isinstance(aborted, RunAborted):
            aborted = aborted.__cause__ or aborted.__context__
        if aborted is not None and aborted is not exc:
            raise aborted from None
        raise
    finally:
        signal.signal(signal.SIGTERM, old)
