"""The simulated rig: emulated CiA 402 drives + twin physics + a rendered camera.

The runner talks to it through exactly the interfaces of the lab rig: the hand is the
``canopen`` backend on a python-can virtual bus where :func:`hardware.sim.emulated_drives`
runs the drives; the camera is a :class:`hardware.camera.Camera`. After every move the
rig reads the drives' *actual* positions (microsteps) and steps the twin
(:mod:`hardware.sim.twin`); the camera renders the twin's object pose through a pinhole
camera with distortion and tilt (:mod:`hardware.sim.camera`), adds noise and, at a
configurable rate, bad frames (dropped, overexposed, occluded). Everything is seeded.
"""

from __future__ import annotations

import dataclasses
import logging
from dataclasses import dataclass, field

import numpy as np

from hardware.camera import Camera, CameraConfig
from hardware.sim.camera import PinholeCamera, Scene, render_checkerboard, render_marker
from hardware.sim.twin import TwinPhysics, TwinSettings
from lmee.errors import ConfigError
from lmee.config import check_section, dataclass_from_section

log = logging.getLogger(__name__)

__all__ = ["SimSettings", "StreamSettings", "SimCamera", "SimStreamCamera", "SimWorld", "open_sim_camera",
           "sim_settings_from_mapping"]

BAD_KINDS = ("dropped", "overexposed", "occluded")


@dataclass(frozen=True)
class StreamSettings:
    """``sim.stream``: the rendered camera as an MJPEG stream (``camera.backend: opencv``)."""

    fps: float = 30.0
    latency_s: float = 0.03           # exposure start → frame sent
    quality: int = 95                 # JPEG


@dataclass(frozen=True)
class SimSettings:
    """The ``sim`` section of the simulated rig's config."""

    speed: float = 20.0
    seed: int = 0
    bad_frame_rate: float = 0.02
    twin: TwinSettings = TwinSettings()
    twin_hand: dict = field(default_factory=dict)      # twin geometry overrides, e.g. {"L_mm": 83.0}
    camera: PinholeCamera = PinholeCamera()
    scene: Scene = Scene()
    stream: StreamSettings = StreamSettings()
    faults: dict = field(default_factory=dict)          # passed to emulated_drives (tests, drills)
    lights_off_s: tuple | None = None                   # [start, end] s after the camera opens: dark frames
    drives_homed: bool = True          # the emulated drives start homed (false: homing attained clear)
    power_up_deg: dict = field(default_factory=dict)    # finger → joint angle at power-up (counter reads 0 there)
    home_switch_deg: float | None = -20.0               # a home switch active at joint angles at or below this

    def __post_init__(self):
        allowed = {"silent_nodes", "heartbeat_loss_at_s", "following_error_at_s", "refuse_transition",
                   "warning_at_s", "error_register", "no_heartbeat", "sdo_abort"}
        if not isinstance(self.faults, dict) or not set(self.faults) <= allowed:
            raise ValueError(f"sim.faults may set {', '.join(sorted(allowed))}")
        if isinstance(self.speed, bool) or not (isinstance(self.speed, (int, float)) and self.speed > 0):
            raise ValueError(f"sim.speed must be a positive number, got {self.speed!r}")
        if not (isinstance(self.bad_frame_rate, (int, float)) and 0 <= self.bad_frame_rate < 1):
            raise ValueError(f"sim.bad_frame_rate must be in [0, 1), got {self.bad_frame_rate!r}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int):
            raise ValueError(f"sim.seed must be an integer, got {self.seed!r}")
        if self.lights_off_s is not None:
            lo = self.lights_off_s
            if not (isinstance(lo, (list, tuple)) and len(lo) == 2 and 0 <= lo[0] < lo[1]):
                raise ValueError(f"sim.lights_off_s must be [start, end] seconds, got {lo!r}")
            object.__setattr__(self, "lights_off_s", (float(lo[0]), float(lo[1])))
        if not isinstance(self.drives_homed, bool):
            raise ValueError(f"sim.drives_homed must be true or false, got {self.drives_homed!r}")
        if not isinstance(self.power_up_deg, dict) or not set(self.power_up_deg) <= {"right", "left"}:
            raise ValueError(f"sim.power_up_deg maps right/left to degrees, got {self.power_up_deg!r}")


def emulator_settings(config) -> dict:
    """The :func:`hardware.sim.emulated_drives` settings of a simulated rig config: clock,
    injected faults, and the homing state (power-up counters, the home switches)."""
    hand, sim = config.hand, config.sim
    out = {"transport": hand.interface, "speed": sim.speed, "homed": sim.drives_homed, **sim.faults}
    if sim.power_up_deg:
        out["power_up_counts"] = {hand.nodes[f]: hand.counts_from_deg(f, float(v)) for f, v in sim.power_up_deg.items()}
    if sim.home_switch_deg is not None:
        out["home_switch"] = {hand.nodes[f]: [hand.counts_from_deg(f, float(sim.home_switch_deg)),
                                              "below" if hand.direction[f] > 0 else "above"] for f in hand.nodes}
    return out


def start_emulated_drives(config):
    """The simulated rig's emulated drives for a rig config (a context manager): the one
    start-up of them, for a run (:func:`hardware.rig.open_rig`) and the preflight
    (:func:`hardware.check.check_rig`)."""
    from hardware.sim import emulated_drives
    return emulated_drives(config.hand.channel, list(config.hand.nodes.values()), **emulator_settings(config))


def sim_settings_from_mapping(sec: dict | None, where: str = "rig config") -> SimSettings:
    """The ``sim`` section, its sub-sections ``twin``, ``camera``, ``scene``, ``stream`` as their dataclasses."""
    sec = check_section(sec, SimSettings, "sim", where)
    for name, cls in (("twin", TwinSettings), ("camera", PinholeCamera), ("scene", Scene), ("stream", StreamSettings)):
        sec[name] = dataclass_from_section(cls, sec.get(name), f"sim.{name}", where)
    return dataclass_from_section(SimSettings, sec, "sim", where)


class SimWorld:
    """The twin and what the camera sees; stepped by the rig after every move."""

    def __init__(self, params, settings: SimSettings, hand_config, emulator):
        twin_params = params
        if settings.twin_hand:
            from lmee.model.params import with_overrides
            try:
                twin_params = with_overrides(params, {f"hand.{k}": v for k, v in settings.twin_hand.items()})
            except ValueError as exc:
                raise ConfigError(f"sim.twin_hand: {exc}") from None
        self.params = twin_params
        self.twin = TwinPhysics(twin_params, settings.twin)
        self.hand_config = hand_config
        self.emulator = emulator
        self.state = None
        self.origin = None
        self.settle()

    def joint_degrees(self) -> tuple[float, float]:
        pos = self.emulator.positions()
        c = self.hand_config
        return (c.deg_from_counts("right", pos[c.nodes["right"]]),
                c.deg_from_counts("left", pos[c.nodes["left"]]))

    def settle(self):
        r, l = self.joint_degrees()
        self.state = self.twin.step(r, l)
        return self.state

    def truth(self) -> dict:
        """The object pose relative to the marker's centre at the first observation."""
        s = self.state
        if self.origin is None:
            self.origin = (s.x_mm, s.y_mm, s.theta_obj_deg)
        x0, y0, t0 = self.origin
        return {"x_mm": s.x_mm - x0, "y_mm": s.y_mm - y0, "theta_obj_deg": s.theta_obj_deg - t0,
                "d_r_mm": s.d_r_mm, "d_l_mm": s.d_l_mm, "force_r_N": s.force_r_N, "force_l_N": s.force_l_N}


class SimCamera(Camera):
    """Renders the twin's object with the rig's marker, and the rig's checkerboard (the
    ``marker`` and ``calibration`` sections: what the lab says it has is what is there);
    bad frames at ``bad_frame_rate`` (never the first)."""

    frame_time = "rendered at the grab (the simulated camera)"

    def __init__(self, config: CameraConfig, world: SimWorld, settings: SimSettings, board=None, marker=None):
        from lmee.vision.calibration import CalibrationSettings, MarkerSettings

        super().__init__(config)
        self.world = world
        self.settings = settings
        self.board = board or CalibrationSettings()
        self.marker = marker or MarkerSettings()
        cam = settings.camera
        if (cam.width_px, cam.height_px) != (config.width_px, config.height_px):
            cam = dataclasses.replace(cam, width_px=config.width_px, height_px=config.height_px)
        # the camera looks at where the object starts, a little lower (it sinks and swings)
        L = world.params.hand.L_mm + world.params.object.h_mm
        self.camera = dataclasses.replace(cam, look_at_mm=(0.0, L - 4.0))
        self.camera.plane_points          # the per-pixel rays, once
        self.rng = np.random.default_rng(settings.seed + 1)
        self.probe_rng = np.random.default_rng(settings.seed + 2)   # probes never disturb the recorded noise
        import time
        self._clock = time.monotonic
        self.opened = self._clock()
        self._lights_off = None
        self.frames = 0
        self.bad: dict[str, int] = {k: 0 for k in BAD_KINDS}

    def calibration_frame(self) -> np.ndarray | None:
        if self.config.calibration_frame in ("none", "file"):
            return None
        b = self.board
        return render_checkerboard(self.camera, b.board_cols, b.board_rows, b.square_mm, scene=self.settings.scene,
                                   rng=self.rng)

    def lights_off(self) -> bool:
        lo = self._lights_off or self.settings.lights_off_s
        return lo is not None and lo[0] <= self._clock() - self.opened < lo[1]

    def switch_lights_off(self, seconds: float) -> None:
        """Lights off from now for ``seconds`` (a drill, like the drives' injected faults)."""
        now = self._clock() - self.opened
        self._lights_off = (now, now + float(seconds))

    def _dark(self) -> np.ndarray:
        s = self.world.state
        img = render_marker(self.camera, s.x_mm, s.y_mm, s.theta_obj_deg, scene=self.settings.scene,
                            rng=self.probe_rng, marker=self.marker)
        return (img * 0.06).astype(np.uint8)

    def probe(self) -> np.ndarray | None:
        if self.lights_off():
            return self._dark()
        s = self.world.state
        return render_marker(self.camera, s.x_mm, s.y_mm, s.theta_obj_deg, scene=self.settings.scene,
                             rng=self.probe_rng, marker=self.marker)

    def grab(self) -> np.ndarray | None:
        if self.lights_off():      # a frame in the dark; it does not advance the seeded noise and bad frames
            return self._dark()
        s = self.world.state
        self.frames += 1
        kind = None
        if self.frames > 1 and self.rng.random() < self.settings.bad_frame_rate:
            kind = BAD_KINDS[int(self.rng.integers(len(BAD_KINDS)))]
            self.bad[kind] += 1
        if kind == "dropped":
            return None
        img = render_marker(self.camera, s.x_mm, s.y_mm, s.theta_obj_deg, scene=self.settings.scene, rng=self.rng,
                            marker=self.marker)
        if kind == "overexposed":
            img[:] = 255
        elif kind == "occluded":
            # a dark bar from the top edge over the marker (an arm, a cable)
            col = int(self.camera.project([[s.x_mm, s.y_mm]])[0, 0])
            c0 = max(col - 30, 0)
            img[: self.camera.height_px * 2 // 3, c0:c0 + 60] = 30
        return img


class SimStreamCamera(Camera):
    """A lab backend (``opencv``: cv2.VideoCapture; ``mjpeg``: the stream reader with its
    per-frame time stamps) on the rendered camera served as an MJPEG stream
    (:class:`hardware.sim.mjpeg.MjpegServer`, started here on 127.0.0.1). Only the
    calibration frame is the simulator's: ``calibration_frame: auto`` has the stream show the
    checkerboard (an operator laying the board), grabs a fresh frame of it, and takes it away."""

    def __init__(self, config: CameraConfig, source: SimCamera, stream: StreamSettings):
        from hardware.camera import open_camera
        from hardware.sim.mjpeg import MjpegServer

        self.source = source
        self.server = MjpegServer(source.grab, truth=source.world.truth, fps=stream.fps, latency_s=stream.latency_s,
                                  quality=stream.quality, board=source.calibration_frame).start()
        try:
            self.inner = open_camera(dataclasses.replace(config, device=self.server.url))
        except BaseException:
            self.server.stop()
            raise
        super().__init__(self.inner.config)

    # what the runner reads after a grab, and the run's metadata: the lab backend's
    drop_reason = property(lambda self: self.inner.drop_reason)
    last_exposure_ns = property(lambda self: self.inner.last_exposure_ns)
    frame_time = property(lambda self: self.inner.frame_time)

    def __getattr__(self, name):              # anything else a test asks of the lab backend
        if name in ("inner", "source", "server"):
            raise AttributeError(name)
        return getattr(self.inner, name)

    @property
    def world(self):
        return self.source.world

    @property
    def bad(self):
        return self.source.bad

    def grab(self):
        return self.inner.grab()

    def probe(self):
        return self.inner.probe()

    def calibration_frame(self):
        if self.config.calibration_frame != "auto":
            return self.inner.calibration_frame()
        self.server.show_board(True)
        try:
            return self.grab()
        finally:
            self.server.show_board(False)

    def _close(self) -> None:
        try:
            self.inner.close()
        finally:
            self.server.stop()


def open_sim_camera(config, world: SimWorld) -> Camera:
    """The simulated rig's camera for a rig config: the renderer itself (``camera.backend:
    sim``), or a lab backend reading the renderer's MJPEG stream (``opencv``, ``mjpeg``)."""
    source = SimCamera(config.camera, world, config.sim, config.calibration, config.marker)
    if config.camera.backend in ("opencv", "mjpeg"):
        return SimStreamCamera(config.camera, source, config.sim.stream)
    return source
