"""The camera above the hand: one small interface, backends chosen by name.

``grab()`` returns a mono8 frame (a 2-D uint8 array), or None for a frame the camera
dropped; a backend that cannot deliver frames at all raises :class:`CameraFault`.
``calibration_frame()`` returns a frame of the checkerboard (None when the camera cannot
provide one); the rig calibrates from it before the protocol starts.

Backends: ``opencv`` (cv2.VideoCapture, a device index or a URL), ``mjpeg`` (an
MJPEG-over-HTTP stream whose parts carry their exposure time, as IP cameras, mjpg-streamer
and µStreamer send them) and ``sim`` (the simulated rig's rendered camera,
:class:`hardware.sim.rig.SimCamera`). The streaming backends keep only frames shown exposed
after the grab was asked for (:class:`StreamCamera`); ``drop_reason`` says why a grab
returned None.
"""

from __future__ import annotations

import importlib
import logging
import time
from dataclasses import dataclass

import numpy as np


log = logging.getLogger(__name__)

__all__ = ["CameraFault", "CameraConfig", "Camera", "StreamCamera", "OpenCVCamera", "MjpegCamera", "CAMERA_BACKENDS", "open_camera",
           "camera_config_from_mapping"]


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

    backend : ``opencv`` (cv2.VideoCapture), ``mjpeg`` (an MJPEG-over-HTTP stream with
        per-frame time stamps) or ``sim``.
    device : OpenCV device index or stream URL; mjpeg: the stream's http:// URL.
    width_px, height_px : requested resolution; exposure : OpenCV exposure value (None: auto).
    frame_every_steps : a frame after every n-th basic motion.
    grab_retries : failed grabs in a row before the camera is declared faulty.
    calibration_frame : ``auto`` (the sim camera renders one; a lab camera: none),
        ``ask`` (prompt the operator to lay the board, then grab — at a terminal only),
        ``file`` (no frame: the run embeds the current calibration file of
        ``lmee rig calibrate``, see :mod:`hardware.calibfile`), or ``none``.
    calibration_file : that file (None: the default place, :func:`hardware.calibfile.calibration_path`).
    calibration_max_age_h : a run refuses an older calibration file (None: any age).
    frame_time : opencv, mjpeg: how a grab shows that a frame was exposed after it was asked
        for (after the hand settled). ``auto``: by the frame's own time stamp where the
        backend has one (OpenCV's V4L2 buffer time, the stream's ``X-Timestamp``), else by
        arrival; ``arrival``: by arrival only (a camera whose clock is not this PC's).
    latency_s : opencv, mjpeg, for frames without a time stamp: the longest time from an
        exposure's start to its frame's arrival (exposure, read-out, encoding, transport). A
        grab returns the first frame that arrives at least this long after the grab was
        asked for — exposed after it only if the pipeline is never slower (a loaded PC can
        break this; the rig's metadata says which rule a run used). None: a plain ``read()``,
        which may hand out a frame from before the last move.
    grab_timeout_s : opencv, mjpeg: how long a grab waits for a fresh frame; past it the frame
        is recorded as not usable, with the reason.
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
    frame_time: str = "auto"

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
        if self.frame_time not in ("auto", "arrival"):
            raise ValueError(f"camera.frame_time must be auto or arrival, got {self.frame_time!r}")
        if self.calibration_max_age_h is not None and (isinstance(self.calibration_max_age_h, bool) or not isinstance(
                self.calibration_max_age_h, (int, float)) or not self.calibration_max_age_h > 0):
            raise ValueError(f"camera.calibration_max_age_h must be hours > 0 or null, got "
                             f"{self.calibration_max_age_h!r}")


def camera_config_from_mapping(rig: dict | None, where: str = "rig config") -> CameraConfig:
    from lmee.config import dataclass_from_section

    return dataclass_from_section(CameraConfig, (rig or {}).get("camera"), "camera", where)


class Camera:
    """The camera interface the runner uses (a context manager; :meth:`close` idempotent).
    A backend implements :meth:`grab` and, where it has them, :meth:`calibration_frame` and
    ``_close``; after each grab the runner reads :attr:`drop_reason` (why it gave None) and
    :attr:`last_exposure_ns` (the frame's own exposure time stamp, None: the grab's time
    stands), and the run's metadata says :attr:`frame_time` (how a frame is shown fresh)."""

    #: why the last grab gave no frame (None: it gave one, or says nothing)
    drop_reason: str | None = None
    #: the last frame's own exposure time (ns, the runner's clock), None when it has none
    last_exposure_ns: int | None = None
    #: how a grab shows that its frame was exposed after it was asked for (the run's metadata)
    frame_time: str = "grabbed on request"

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


class StreamCamera(Camera):
    """A camera whose frames arrive on their own (a device streaming, a network stream): a
    reader thread keeps the newest frame with its arrival time and, where the backend has
    one, its own exposure time stamp. :meth:`grab` hands out only a frame that can be shown
    to have been exposed after the grab was asked for (after the hand settled):

    * by its own time stamp (``camera.frame_time: auto`` and the backend delivers one — the
      V4L2 buffer time through OpenCV, a stream's ``X-Timestamp`` header): exposed at or
      after the request. This holds however loaded the PC is.
    * else by arrival: arrived ``latency_s`` or more after the request, i.e. exposed after it
      *if* the camera's pipeline never takes longer than ``latency_s`` — an assumption that a
      loaded PC breaks; the rig's metadata says ``frame_time: arrival``.

    When frames arrive but none is shown fresh within ``grab_timeout_s``, the grab returns
    None (the frame is recorded as not usable) and :attr:`drop_reason` says why; when no
    frame arrives at all, it retries ``grab_retries`` times, then raises :class:`CameraFault`.
    ``latency_s: null``: no reader thread, a plain read per grab — whatever the device's
    buffers hand out next, fresh or not (shown stale in the tests).
    ``last_exposure_ns``: the kept frame's exposure (its own stamp, else None)."""

    #: how the kept frames are shown fresh: "exposure time stamp (...)", "arrival", "none"
    frame_time = "arrival"

    def __init__(self, config: CameraConfig):
        import threading

        super().__init__(config)
        self.last_arrival = self.last_exposure_ns = None
        self.drop_reason: str | None = None
        self._cond = threading.Condition()
        self._latest = None                 # (arrival wall s, exposure wall s | None, frame, seq)
        self._seq = 0
        self._failures = 0
        self._clock_error: str | None = None
        self._closing = False
        self._reader: threading.Thread | None = None

    def _start_reader(self) -> None:
        import threading
        if self.config.latency_s is None:       # a plain read per grab, from the device's own buffers
            return
        self._reader = threading.Thread(target=self._read_loop, name=f"{type(self).__name__}-reader", daemon=True)
        self._reader.start()

    def _read(self) -> tuple[np.ndarray | None, float | None]:
        """One frame from the device, blocking: (frame or None on failure, exposure wall time or None)."""
        raise NotImplementedError

    def _read_loop(self) -> None:
        while not self._closing:
            try:
                frame, exposed = self._read()
            except Exception as exc:            # a broken stream: a failed read, not a dead thread
                log.debug("camera read failed: %s", exc)
                frame, exposed = None, None
            now = time.time()
            if self.config.frame_time == "arrival":
                exposed = None
            with self._cond:
                if frame is not None:
                    if exposed is not None and not (now - 5.0 <= exposed <= now + 0.5):
                        self._clock_error = (f"camera {self.config.device!r}: its frame time stamps are "
                                             f"{exposed - now:+.1f} s from this PC's clock (arrival): sync the "
                                             "camera's clock or set camera.frame_time: arrival")
                    self._seq += 1
                    self._latest, self._failures = (now, exposed, frame, self._seq), 0
                else:
                    self._failures += 1
                self._cond.notify_all()
            if frame is None:
                time.sleep(0.02)

    def _fresh(self) -> np.ndarray | None:
        """The first frame shown exposed after now; None when there is none within
        ``grab_timeout_s`` (``drop_reason`` says why)."""
        asked = time.time()
        due, deadline = asked + (self.config.latency_s or 0.0), asked + self.config.grab_timeout_s
        seen = None
        with self._cond:
            while True:
                if self._clock_error:
                    raise CameraFault(self._clock_error)
                latest = self._latest
                if latest is not None:
                    arrived, exposed, frame, seq = latest
                    if exposed is not None:
                        fresh = exposed >= asked          # its own stamp: exposed after the request
                    else:
                        fresh = arrived >= due            # the arrival rule (an assumption)
                    if fresh:
                        self.last_arrival = arrived
                        self.last_exposure_ns = None if exposed is None else int(exposed * 1e9)
                        self.drop_reason = None
                        return frame
                    if seq != (seen[3] if seen else None) and arrived >= asked:
                        seen = latest                     # a frame arrived since the request, not fresh
                left = deadline - time.time()
                if left <= 0 or self._failures > 50:
                    if seen is not None:
                        _, exposed, _, _ = seen
                        how = (f"the newest was exposed {asked - exposed:.3f} s before it" if exposed is not None
                               else f"none arrived {self.config.latency_s:g} s (camera.latency_s) after it")
                        self.drop_reason = (f"no frame exposed after the request within "
                                            f"{self.config.grab_timeout_s:g} s ({how})")
                    return None
                self._cond.wait(min(left, 0.1))

    def grab(self) -> np.ndarray | None:
        for attempt in range(self.config.grab_retries + 1):
            self.drop_reason = None
            if self._reader is None:                # latency_s: null — whatever the device hands out next
                frame, exposed = self._read()
                if frame is not None:
                    self.last_arrival = time.time()
                    self.last_exposure_ns = None if exposed is None else int(exposed * 1e9)
                    return self._gray(frame)
                log.warning("camera grab failed (attempt %d of %d)", attempt + 1, self.config.grab_retries + 1)
                time.sleep(0.05)
                continue
            frame = self._fresh()
            if frame is not None:
                return self._gray(frame)
            if self.drop_reason is not None:       # frames came, none shown fresh: not usable, said why
                log.warning("camera: %s", self.drop_reason)
                return None
            log.warning("camera: no frame within %.1f s (attempt %d of %d)", self.config.grab_timeout_s,
                        attempt + 1, self.config.grab_retries + 1)
        raise CameraFault(f"camera {self.config.device!r}: {self.config.grab_retries + 1} grabs failed in a row")

    @staticmethod
    def _gray(frame: np.ndarray) -> np.ndarray:
        import cv2
        return frame if frame.ndim == 2 else cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY)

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
        self._closing = True
        if self._reader is not None:
            self._reader.join(timeout=self.config.grab_timeout_s + 1)


class OpenCVCamera(StreamCamera):
    """A camera through ``cv2.VideoCapture`` (a USB device index, or a stream URL that OpenCV's
    FFmpeg backend opens). On OpenCV's V4L2 backend each frame's own time is its driver
    buffer's time stamp (``CAP_PROP_POS_MSEC``, CLOCK_MONOTONIC; uvcvideo stamps the start of
    the exposure); other capture backends give none, so freshness is by arrival
    (:class:`StreamCamera`)."""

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
        try:
            self._v4l2 = self._cap.getBackendName() == "V4L2"
        except cv2.error:
            self._v4l2 = False
        self.frame_time = ("exposure time stamp (V4L2 buffer)" if self._v4l2 and config.frame_time == "auto"
                           else "arrival")
        self._start_reader()

    def _read(self):
        import cv2
        ok, frame = self._cap.read()
        if not ok or frame is None:
            return None, None
        exposed = None
        if self._v4l2:
            ms = self._cap.get(cv2.CAP_PROP_POS_MSEC)      # the buffer's CLOCK_MONOTONIC time
            if ms > 0:
                exposed = ms / 1000.0 + (time.time() - time.monotonic())
        return frame, exposed

    def _close(self) -> None:
        super()._close()
        self._cap.release()


class MjpegCamera(StreamCamera):
    """An MJPEG-over-HTTP stream (``multipart/x-mixed-replace``, one JPEG per part), as IP
    cameras, mjpg-streamer and µStreamer serve it; ``camera.device`` is its URL. Each part's
    ``X-Timestamp`` header (seconds since the epoch, as mjpg-streamer and µStreamer send the
    capture time) is the frame's own exposure time; a stream without it is read by arrival.
    JPEGs are decoded with OpenCV."""

    def __init__(self, config: CameraConfig):
        import http.client
        import urllib.parse

        super().__init__(config)
        url = urllib.parse.urlsplit(str(config.device))
        if url.scheme not in ("http", "https") or not url.hostname:
            raise CameraFault(f"camera.device: the mjpeg backend reads an http:// stream URL, got {config.device!r}")
        conn_cls = http.client.HTTPSConnection if url.scheme == "https" else http.client.HTTPConnection
        self._conn = conn_cls(url.hostname, url.port, timeout=max(config.grab_timeout_s, 1.0))
        try:
            self._conn.request("GET", (url.path or "/") + (f"?{url.query}" if url.query else ""))
            resp = self._conn.getresponse()
        except OSError as exc:
            raise CameraFault(f"cannot open camera {config.device!r} (camera.device): {exc}") from None
        ctype = resp.getheader("Content-Type", "")
        if resp.status != 200 or "multipart/x-mixed-replace" not in ctype or "boundary=" not in ctype:
            self._conn.close()
            raise CameraFault(f"camera {config.device!r}: not an MJPEG stream (HTTP {resp.status}, "
                              f"Content-Type {ctype or 'none'})")
        self._boundary = b"--" + ctype.split("boundary=", 1)[1].split(";")[0].strip().strip('"').removeprefix(
            "--").encode()
        self._resp, self._fp = resp, resp.fp          # the response owns the socket file: keep it
        self.frame_time = "arrival" if config.frame_time == "arrival" else "exposure time stamp (X-Timestamp)"
        self._stamped: bool | None = None
        self._start_reader()

    def _read(self):
        import cv2

        fp = self._fp
        line = fp.readline()
        while line and line.strip() != self._boundary:
            line = fp.readline()
        if not line:
            self._closing = True
            return None, None
        headers = {}
        while True:
            h = fp.readline()
            if not h or not h.strip():
                break
            k, _, v = h.decode("latin-1").partition(":")
            headers[k.strip().lower()] = v.strip()
        n = int(headers.get("content-length", "0") or 0)
        if n <= 0:
            raise CameraFault(f"camera {self.config.device!r}: a stream part without Content-Length")
        data = fp.read(n)
        frame = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
        stamp = headers.get("x-timestamp")
        if self._stamped is None:
            self._stamped = stamp is not None
            if not self._stamped and self.config.frame_time == "auto":
                self.frame_time = "arrival"
                log.warning("camera %r: the stream sends no X-Timestamp; frames are fresh by arrival "
                            "(camera.latency_s), an assumption", self.config.device)
        return frame, (float(stamp) if stamp else None)

    def _close(self) -> None:
        self._closing = True
        try:
            self._conn.sock and self._conn.sock.shutdown(2)
        except OSError:
            pass
        super()._close()
        self._conn.close()


#: backend name → "module:class"
CAMERA_BACKENDS = {"opencv": "hardware.camera:OpenCVCamera", "mjpeg": "hardware.camera:MjpegCamera",
                   "sim": "hardware.sim.rig:SimCamera"}


def camera_class(name: str):
    """The backend class of ``camera.backend`` ``name`` (imported on first use). Each is built
    by :func:`open_camera`; the simulated one needs its world (``world``, ``settings``)."""
    module, _, cls = CAMERA_BACKENDS[name].partition(":")
    return getattr(importlib.import_module(module), cls)


def open_camera(config: CameraConfig, **context) -> Camera:
    """The camera of ``config.backend``: ``context`` is what a backend needs besides its
    config (the simulated camera: ``world``, ``settings``, ``board``, ``marker``)."""
    return camera_class(config.backend)(config, **context)
