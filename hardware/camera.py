"""The camera above the hand: one small interface, backends chosen by name.

``grab()`` returns a mono8 frame (a 2-D uint8 array), or None for a frame the camera
dropped; a backend that cannot deliver frames at all raises :class:`CameraFault`.
``calibration_frame()`` returns a frame of the checkerboard (None when the camera cannot
provide one); the rig calibrates from it before the protocol starts.

Backends: ``opencv`` (cv2.VideoCapture, a device index or a URL) and ``sim`` (the
simulated rig's rendered camera, :class:`hardware.sim.rig.SimCamera`).
"""

from __future__ import annotations

import importlib
import logging
import time
from dataclasses import dataclass

import numpy as np


log = logging.getLogger(__name__)

__all__ = ["CameraFault", "CameraConfig", "Camera", "OpenCVCamera", "CAMERA_BACKENDS", "camera_config_from_mapping"]


class CameraFault(RuntimeError):
    """The camera cannot deliver frames."""


#: why ``calibration_frame: ask`` is refused where nobody can answer
ASK_NEEDS_A_TERMINAL = ("camera.calibration_frame: ask needs an operator at a terminal, and this run has none (a "
                        "queued or scheduled run would wait forever): record a calibration with `lmee rig "
                        "calibrate` and set camera.calibration_frame: file")


def would_prompt_without_terminal(config: "CameraConfig") -> bool:
    """``ask`` on a camera that prompts (not the simulated one), with no terminal to answer."""
    import sys
    return (config.calibration_frame == "ask" and config.backend != "sim"
            and not (sys.stdin is not None and sys.stdin.isatty()))


@dataclass(frozen=True)
class CameraConfig:
    """The ``camera`` section of a rig config.

    backend : ``opencv`` or ``sim``.
    device : OpenCV device index or stream URL.
    width_px, height_px : requested resolution; exposure : OpenCV exposure value (None: auto).
    frame_every_steps : a frame after every n-th basic motion.
    grab_retries : failed grabs in a row before the camera is declared faulty.
    calibration_frame : ``auto`` (the sim camera renders one; a lab camera: none),
        ``ask`` (prompt the operator to lay the board, then grab — at a terminal only),
        ``file`` (no frame: the run embeds the current calibration file of
        ``lmee rig calibrate``, see :mod:`hardware.calibfile`), or ``none``.
    calibration_file : that file (None: the default place, :func:`hardware.calibfile.calibration_path`).
    calibration_max_age_h : a run refuses an older calibration file (None: any age).
    latency_s : opencv: the longest time from an exposure's start to its frame's arrival
        (exposure, read-out, encoding, transport). A grab returns the first frame that
        arrives at least this long after the grab was asked for, so its exposure began
        after it (OpenCV's and the stream's buffers hold older frames). None: a plain
        ``read()``, which may hand out a frame from before the last move.
    grab_timeout_s : opencv: how long a grab waits for such a frame.
    """

    backend: str = "sim"
    device: int | str = 0
    width_px: int = 640
    height_px: int = 480
    exposure: float | None = None
    frame_every_steps: int = 1
    grab_retries: int = 3
    calibration_frame: str = "auto"
    latency_s: float | None = 0.1
    grab_timeout_s: float = 2.0
    calibration_file: str | None = None
    calibration_max_age_h: float | None = 24.0

    def __post_init__(self):
        if self.backend not in CAMERA_BACKENDS:
            raise ValueError(f"camera.backend: unknown backend {self.backend!r}; known: {', '.join(CAMERA_BACKENDS)}")
        for k in ("width_px", "height_px", "frame_every_steps"):
            v = getattr(self, k)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"camera.{k} must be a positive integer, got {v!r}")
        if isinstance(self.grab_retries, bool) or not isinstance(self.grab_retries, int) or self.grab_retries < 0:
            raise ValueError(f"camera.grab_retries must be an integer >= 0, got {self.grab_retries!r}")
        if self.latency_s is not None and (isinstance(self.latency_s, bool) or not isinstance(
                self.latency_s, (int, float)) or self.latency_s < 0):
            raise ValueError(f"camera.latency_s must be seconds >= 0 or null, got {self.latency_s!r}")
        if isinstance(self.grab_timeout_s, bool) or not isinstance(self.grab_timeout_s, (int, float)) \
                or not self.grab_timeout_s > 0:
            raise ValueError(f"camera.grab_timeout_s must be seconds > 0, got {self.grab_timeout_s!r}")
        if self.calibration_frame not in ("auto", "ask", "file", "none"):
            raise ValueError(f"camera.calibration_frame must be auto, ask, file or none, got {self.calibration_frame!r}")
        if self.calibration_max_age_h is not None and (isinstance(self.calibration_max_age_h, bool) or not isinstance(
                self.calibration_max_age_h, (int, float)) or not self.calibration_max_age_h > 0):
            raise ValueError(f"camera.calibration_max_age_h must be hours > 0 or null, got "
                             f"{self.calibration_max_age_h!r}")


def camera_config_from_mapping(rig: dict | None, where: str = "rig config") -> CameraConfig:
    from lmee.config import dataclass_from_section

    return dataclass_from_section(CameraConfig, (rig or {}).get("camera"), "camera", where)


class Camera:
    """Base: context manager and idempotent close; backends implement ``_grab``."""

    def __init__(self, config: CameraConfig):
        self.config = config
        self._closed = False

    def grab(self) -> np.ndarray | None:
        raise NotImplementedError

    def probe(self) -> np.ndarray | None:
        """A look that is not part of the record (a suspender asking whether the light is
        back); by default a grab."""
        return self.grab()

    def calibration_frame(self) -> np.ndarray | None:
        return None

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            self._close()

    def _close(self) -> None:
        pass

    def __enter__(self) -> "Camera":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class OpenCVCamera(Camera):
    """A camera through ``cv2.VideoCapture`` (USB device index or stream URL).

    With ``camera.latency_s`` set (the default) a thread reads the capture continuously and
    keeps the newest frame with its arrival time; :meth:`grab` waits for a frame that
    arrived ``latency_s`` or more after it was called, i.e. one exposed after the hand
    stopped, never one from OpenCV's buffer. ``last_arrival`` is that frame's arrival
    (``time.monotonic``)."""

    def __init__(self, config: CameraConfig):
        import cv2

        super().__init__(config)
        self._cap = cv2.VideoCapture(config.device)
        if not self._cap.isOpened():
            raise CameraFault(f"cannot open camera {config.device!r} (camera.device)")
        self._cap.set(cv2.CAP_PROP_FRAME_WIDTH, config.width_px)
        self._cap.set(cv2.CAP_PROP_FRAME_HEIGHT, config.height_px)
        if config.exposure is not None:
            self._cap.set(cv2.CAP_PROP_EXPOSURE, float(config.exposure))
        self.last_arrival = None
        self._reader = None
        if config.latency_s is not None:
            import threading
            self._cond = threading.Condition()
            self._latest = None                 # (arrival, frame)
            self._failures = 0
            self._closing = False
            self._reader = threading.Thread(target=self._read_loop, name="opencv-camera-reader", daemon=True)
            self._reader.start()

    def _read_loop(self) -> None:
        while not self._closing:
            ok, frame = self._cap.read()
            now = time.monotonic()
            with self._cond:
                if ok and frame is not None:
                    self._latest, self._failures = (now, frame), 0
                else:
                    self._failures += 1
                self._cond.notify_all()
            if not ok:
                time.sleep(0.02)

    def _fresh(self) -> np.ndarray | None:
        """The first frame to arrive ``latency_s`` after now (None on a timeout)."""
        asked = time.monotonic()
        due, deadline = asked + self.config.latency_s, asked + self.config.grab_timeout_s
        with self._cond:
            while True:
                if self._latest is not None and self._latest[0] >= due:
                    self.last_arrival = self._latest[0]
                    return self._latest[1]
                left = deadline - time.monotonic()
                if left <= 0 or self._failures > 50:
                    return None
                self._cond.wait(min(left, 0.1))

    def grab(self) -> np.ndarray:
        import cv2

        for attempt in range(self.config.grab_retries + 1):
            if self._reader is not None:
                frame = self._fresh()
                if frame is not None:
                    return frame if frame.ndim == 2 else cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY)
                log.warning("camera: no fresh frame within %.1f s (attempt %d of %d)", self.config.grab_timeout_s,
                            attempt + 1, self.config.grab_retries + 1)
                continue
            ok, frame = self._cap.read()
            if ok and frame is not None:
                return frame if frame.ndim == 2 else cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY)
            log.warning("camera grab failed (attempt %d of %d)", attempt + 1, self.config.grab_retries + 1)
            time.sleep(0.05)
        raise CameraFault(f"camera {self.config.device!r}: {self.config.grab_retries + 1} grabs failed in a row")

    def probe(self) -> np.ndarray | None:
        """A look that is not part of the record (a suspender asking whether the light is
        back); by default a grab."""
        return self.grab()

    def calibration_frame(self) -> np.ndarray | None:
        if self.config.calibration_frame != "ask":
            return None
        if would_prompt_without_terminal(self.config):
            raise CameraFault(ASK_NEEDS_A_TERMINAL)
        input("Lay the checkerboard flat on the object plane, rows along the hand's x axis; press Enter ")
        frame = self.grab()
        input("Remove the checkerboard; press Enter to start the run ")
        return frame

    def _close(self) -> None:
        if self._reader is not None:
            self._closing = True
            self._reader.join(timeout=self.config.grab_timeout_s + 1)
        self._cap.release()


#: backend name → "module:class"
CAMERA_BACKENDS = {"opencv": "hardware.camera:OpenCVCamera", "sim": "hardware.sim.rig:SimCamera"}


def camera_class(name: str):
    module, _, cls = CAMERA_BACKENDS[name].partition(":")
    return getattr(importlib.import_module(module), cls)
