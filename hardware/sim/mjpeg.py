"""The rendered camera as a live MJPEG-over-HTTP stream on 127.0.0.1, as an IP camera is.

:class:`MjpegServer` renders the twin *as it is now* at a fixed frame rate (default 30
frames/s): at each tick the exposure starts, the frame is rendered and JPEG-encoded, and it
is sent ``latency_s`` after the exposure's start (the sensor's read-out and the camera's
own pipeline) to every client of ``GET /stream`` (``multipart/x-mixed-replace``, one JPEG per
part, its exposure start in an ``X-Timestamp`` header). A slow client drops frames instead
of delaying the others. The lab's OpenCV backend reads it through ``cv2.VideoCapture(URL)``
unchanged.

The server remembers its recent exposures (sequence number, exposure start, the twin's true
pose) so that a test can tell which exposure a frame it kept came from (``exposures``,
matched by image content: each render has its own noise). ``show_board(True)`` makes the
scene the checkerboard (an operator laying the board on the object plane).
"""

from __future__ import annotations

import collections
import http.server
import logging
import queue
import socketserver
import threading
import time

import numpy as np

log = logging.getLogger(__name__)

__all__ = ["MjpegServer"]

BOUNDARY = "lmeeframe"


class _Handler(http.server.BaseHTTPRequestHandler):
    server_version = "lmee-sim-camera/1"

    def log_message(self, fmt, *args):          # quiet: the rig's log is the record
        log.debug("mjpeg: " + fmt, *args)

    def do_GET(self):
        owner: MjpegServer = self.server.owner
        if self.path.split("?")[0] != "/stream":
            self.send_error(404, "the stream is /stream")
            return
        self.send_response(200)
        self.send_header("Content-Type", f"multipart/x-mixed-replace; boundary={BOUNDARY}")
        self.send_header("Cache-Control", "no-cache")
        self.end_headers()
        box = owner._subscribe()
        try:
            while not owner._stop.is_set():
                try:
                    seq, t_exp, jpeg = box.get(timeout=1.0)
                except queue.Empty:   # nothing new yet
                    continue
                head = (f"--{BOUNDARY}\r\nContent-Type: image/jpeg\r\nContent-Length: {len(jpeg)}\r\n"
                        f"X-Timestamp: {t_exp:.6f}\r\nX-Sequence: {seq}\r\n\r\n").encode()
                self.wfile.write(head + jpeg + b"\r\n")
        except (BrokenPipeError, ConnectionResetError, OSError):
            pass
        finally:
            owner._unsubscribe(box)


class _Server(socketserver.ThreadingMixIn, http.server.HTTPServer):
    daemon_threads = True
    allow_reuse_address = True


class MjpegServer:
    """Serve ``render()`` (→ uint8 mono frame) at ``fps``; ``truth()`` (→ dict) is noted per
    exposure. ``url`` is the stream's address once started."""

    def __init__(self, render, truth=None, fps: float = 30.0, latency_s: float = 0.03, quality: int = 95,
                 host: str = "127.0.0.1", port: int = 0, board=None, keep: int = 256):
        if host not in ("127.0.0.1", "localhost", "::1"):
            raise ValueError(f"the simulated camera serves on the loopback only, not {host!r}")
        if not fps > 0 or latency_s < 0:
            raise ValueError(f"fps must be > 0 and latency_s >= 0, got {fps!r}, {latency_s!r}")
        self.render, self.truth, self.board = render, truth, board
        self.fps, self.latency_s, self.quality = float(fps), float(latency_s), int(quality)
        self._httpd = _Server((host, port), _Handler)
        self._httpd.owner = self
        self.url = f"http://{host}:{self._httpd.server_address[1]}/stream"
        self.exposures: collections.deque = collections.deque(maxlen=keep)   # (seq, t_exposure, truth, image)
        self._boxes: list = []
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._board = False
        self._threads: list[threading.Thread] = []
        self.sent = 0
        self.clock_offset_s = 0.0          # a drill: the camera's clock this far from the PC's (X-Timestamp)

    def show_board(self, on: bool) -> None:
        self._board = bool(on)

    def _subscribe(self):
        import queue
        box = queue.Queue(maxsize=2)
        with self._lock:
            self._boxes.append(box)
        return box

    def _unsubscribe(self, box) -> None:
        with self._lock:
            if box in self._boxes:
                self._boxes.remove(box)

    def _produce(self) -> None:
        import cv2

        period = 1.0 / self.fps
        next_t = time.monotonic()
        seq = 0
        pending: collections.deque = collections.deque()       # (due, seq, t_exp, jpeg)
        while not self._stop.is_set():
            now = time.monotonic()
            if now >= next_t:                                   # an exposure starts
                t_exp = time.time()
                img = self.board() if (self._board and self.board is not None) else self.render()
                truth = self.truth() if self.truth is not None else None
                ok, jpeg = (False, None) if img is None else cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY,
                                                                                      self.quality])
                if ok:
                    self.exposures.append((seq, t_exp, truth, img))
                    pending.append((now + self.latency_s, seq, t_exp + self.clock_offset_s, jpeg.tobytes()))
                    seq += 1
                next_t += period
                if next_t < now:                                # fell behind: skip, keep the rate
                    next_t = now + period
            while pending and pending[0][0] <= time.monotonic():
                _, s, t, data = pending.popleft()
                with self._lock:
                    boxes = list(self._boxes)
                for box in boxes:
                    if box.full():                              # a slow client loses its oldest frame
                        try:
                            box.get_nowait()
                        except queue.Empty:                     # its reader took it meanwhile
                            pass
                    box.put_nowait((s, t, data))
                self.sent += 1
            wake = min(next_t, pending[0][0] if pending else next_t)
            self._stop.wait(max(0.0, wake - time.monotonic()))

    def start(self) -> "MjpegServer":
        for name, target in (("http", self._httpd.serve_forever), ("frames", self._produce)):
            t = threading.Thread(target=target, name=f"sim-camera-{name}", daemon=True)
            t.start()
            self._threads.append(t)
        return self

    def exposure_of(self, img: np.ndarray):
        """The remembered exposure whose render ``img`` is (after JPEG): (seq, t_exposure,
        truth), by the least mean squared difference."""
        best, err = None, np.inf
        a = img.astype(np.float32)
        for seq, t, truth, ref in list(self.exposures):
            if ref.shape != img.shape:
                continue
            e = float(np.mean((a - ref) ** 2))
            if e < err:
                best, err = (seq, t, truth), e
        return best

    def stop(self) -> None:
        self._stop.set()
        self._httpd.shutdown()
        self._httpd.server_close()
        for t in self._threads:
            t.join(timeout=2)
