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


@dataclass(frozen=True)
class CameraConfig:
    """The ``camera`` section of a rig config.

    backend : ``opencv`` or ``sim``.
    device : OpenCV device index or stream URL.
    width_px, height_px : requested resolution; exposure : OpenCV exposure value (None: auto).
    frame_every_steps : a frame after every n-th basic motion.
    grab_retries : failed grabs in a row before the camera is declared faulty.
    calibration_frame : ``auto`` (the sim camera renders one; a lab camera: none),
        ``ask`` (prompt the operator to lay the board, then grab), or ``none``.
    """

    backend: str = "sim"
    device: int | str = 0
    width_px: int = 640
    height_px: int = 480
    exposure: float | None = None
    frame_every_steps: int = 1
    grab_retries: int = 3
    calibration_frame: str = "auto"

    def __post_init__(self):
        if self.backend not in CAMERA_BACKENDS:
            raise ValueError(f"camera.backend: unknown backend {self.backend!r}; known: {', '.join(CAMERA_BACKENDS)}")
        for k in ("width_px", "height_px", "frame_every_steps"):
            v = getattr(self, k)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"camera.{k} must be a positive integer, got {v!r}")
        if isinstance(self.grab_retries, bool) or not isinstance(self.grab_retries, int) or self.grab_retries < 0:
            raise ValueError(f"camera.grab_retries must be an integer >= 0, got {self.grab_retries!r}")
        if self.calibration_frame not in ("auto", "ask", "none"):
            raise ValueError(f"camera.calibration_frame must be auto, ask or none, got {self.calibration_frame!r}")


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
    """A camera through ``cv2.VideoCapture`` (USB device index or stream URL)."""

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

    def grab(self) -> np.ndarray:
        import cv2

        for attempt in range(self.config.grab_retries + 1):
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
        input("Lay the checkerboard flat on the object plane, rows along the hand's x axis; press Enter ")
        frame = self.grab()
        input("Remove the checkerboard; press Enter to start the run ")
        return frame

    def _close(self) -> None:
        self._cap.release()


#: backend name → "module:class"
CAMERA_BACKENDS = {"opencv": "hardware.camera:OpenCVCamera", "sim": "hardware.sim.rig:SimCamera"}


def camera_class(name: str):
    module, _, cls = CAMERA_BACKENDS[name].partition(":")
    return getattr(importlib.import_module(module), cls)
