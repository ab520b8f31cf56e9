"""What a person looks at in Foxglove: the camera image with the measured pose drawn on it,
the measured pose and the LMEE prediction in the hand's frame, their difference, the
transforms, the joints and the run's status — for the live view of a run in progress
(``lmee rig run --live``) and for review files of recorded runs (``lmee review``).

Every channel uses a Foxglove well-known schema (through the official ``foxglove-sdk``):

========================  ==========================  =========================================
topic                     schema                      what
========================  ==========================  =========================================
/camera/image             foxglove.RawImage           mono8 frames (at most ``max_image_hz``)
/camera/annotations       foxglove.ImageAnnotations   centroid, major axis, outline, x/y/θ text
/object/pose              foxglove.PoseInFrame        the measured pose, frame ``hand`` = Σ_R
/lmee/prediction          foxglove.PoseInFrame        LMEE at the current basic motion
/lmee/difference          foxglove.PoseInFrame        measured − predicted (position, rotation)
/tf                       foxglove.FrameTransforms    hand → object, camera, each fingertip
/hand/joint_command       foxglove.JointStates        the target of each basic motion (deg)
/hand/joint_state         foxglove.JointStates        the joints read back (deg)
/rig/status               foxglove.Log                op, cycle, step/total, suspended and why
========================  ==========================  =========================================

Positions are in metres (Foxglove's unit): Σ_R millimetres / 1000. The object's position
in ``hand`` is the LMEE start position plus the measured displacement from the run's first
usable frame — the same displacement ``lmee extract`` writes (the same code:
:func:`lmee.vision.extract.measure_frame` and :class:`~lmee.vision.extract.RelativePose`).
"""

from __future__ import annotations

import math
import os
import time
from pathlib import Path
from typing import Any

import numpy as np

from lmee.documents import check_document, checking

__all__ = ["TOPICS", "ViewPublisher"]

TOPICS = {
    "/camera/image": "foxglove.RawImage",
    "/camera/annotations": "foxglove.ImageAnnotations",
    "/object/pose": "foxglove.PoseInFrame",
    "/lmee/prediction": "foxglove.PoseInFrame",
    "/lmee/difference": "foxglove.PoseInFrame",
    "/tf": "foxglove.FrameTransforms",
    "/hand/joint_command": "foxglove.JointStates",
    "/hand/joint_state": "foxglove.JointStates",
    "/rig/status": "foxglove.Log",
}
#: the channels a review file carries: all of the live view's
REVIEW_TOPICS = tuple(TOPICS)

_MM = 1e-3


def _stamp(t_ns: int):
    from foxglove.messages import Timestamp
    return Timestamp(sec=int(t_ns // 1_000_000_000), nsec=int(t_ns % 1_000_000_000))


def _pose(t_ns, x_mm, y_mm, theta_deg, frame="hand"):
    from foxglove.messages import Pose, PoseInFrame, Quaternion, Vector3
    h = math.radians(theta_deg) / 2
    return PoseInFrame(timestamp=_stamp(t_ns), frame_id=frame,
                       pose=Pose(position=Vector3(x=x_mm * _MM, y=y_mm * _MM, z=0.0),
                                 orientation=Quaternion(x=0.0, y=0.0, z=math.sin(h), w=math.cos(h))))


class ViewPublisher:
    """Turns a run's documents (live from the runner, or replayed from a run file) into the
    view's channels in a ``foxglove.Context``; a WebSocket server or an MCAP file attached to
    that context receives them.

    ``handle(kind, t_ns, data)`` takes the runner's document kinds: start, metadata,
    calibration_frame, joint_command, joint_state, frame, event, progress, end. Frames are
    measured with ``settings`` (:class:`lmee.vision.extract.ExtractSettings`: the campaign's
    vision, marker and calibration sections) and the calibration
    :func:`lmee.vision.extract.choose_calibration` picks from the run's metadata and
    checkerboard frame — the poses ``lmee extract`` gives. ``replay``: the documents come
    from a recorded run (review files), so the status is paced by their log time and the
    caller says which frames carry their image.
    """

    def __init__(self, context, params, settings=None, max_image_hz: float | None = 10.0, topics=None,
                 clock=time.monotonic, max_pose_hz: float | None = None, replay: bool = False):
        import foxglove.channels as ch

        from lmee.vision.extract import CalibrationChooser, ExtractSettings

        self.settings = settings or ExtractSettings()       # the campaign's vision, marker, calibration
        self.params, self.vision = params, self.settings.vision
        self.max_image_hz, self.max_pose_hz, self.clock, self.replay = max_image_hz, max_pose_hz, clock, replay
        self._last_pose = -math.inf
        self._near = None                # the last blob's box: measure_frame's hint
        wanted = set(topics or TOPICS)
        make = {"foxglove.RawImage": ch.RawImageChannel, "foxglove.ImageAnnotations": ch.ImageAnnotationsChannel,
                "foxglove.PoseInFrame": ch.PoseInFrameChannel, "foxglove.FrameTransforms": ch.FrameTransformsChannel,
                "foxglove.JointStates": ch.JointStatesChannel, "foxglove.Log": ch.LogChannel}
        self.ch = {t: make[s](t, context=context) for t, s in TOPICS.items() if t in wanted}
        self.metadata: dict = {}                      # the run's records, from its metadata documents
        self.calibration = CalibrationChooser(self.settings, self.metadata, where="the live run")
        self.relative = None
        self.prediction = None           # (x_mm, y_mm, theta_deg) arrays per basic motion
        self.start_xy = (0.0, 0.0)
        self.step = -1                   # the basic motion the joints are at (-1: the start)
        self.joints = (0.0, 0.0)
        self.run: dict = {}
        self.status: dict = {"op": 0, "cycle": 0, "step": 0, "total": 0, "suspended": None}
        self._last_image = self._last_status = -math.inf
        self.poses = 0
        self.images = 0
        self._check_documents = checking()

    # -- documents
    def handle(self, kind: str, t_ns: int, data: dict) -> None:
        if self._check_documents:            # the test suite: live and replayed documents alike
            check_document(kind, data, t_ns)
        if kind == "start":
            self._start(data)
        elif kind == "metadata":
            self.metadata[data["name"]] = data["values"]   # decided at the first usable frame, as extract does
        elif kind == "calibration_frame":
            self.calibration.board = data["image"]
        elif kind in ("joint_command", "joint_state"):
            r, l = float(data["theta_r_deg"]), float(data["theta_l_deg"])
            if kind == "joint_command":
                self.step = int(data.get("step", self.step))
            else:
                self.joints = (r, l)
            self._joints(f"/hand/{kind}", t_ns, r, l)
        elif kind == "frame":
            if data.get("image") is not None:
                self.frame(t_ns, data["image"], measured=data.get("measured"), image=data.get("with_image"))
        elif kind == "event":
            if data["kind"] in ("suspended", "resumed"):
                self.status["suspended"] = data["message"] if data["kind"] == "suspended" else None
                self._status(t_ns, level=3 if data["kind"] == "suspended" else 2)
            elif data["kind"] == "op_start":
                self.status.update({k: data["fields"][k] for k in ("op", "cycle") if k in data.get("fields", {})})
                self._status(t_ns)
            elif data["kind"] == "frame_undecodable":
                self._status(t_ns, level=3, text=data["message"])
            elif data["kind"] in ("run_end", "fault", "run_failed"):
                self._status(t_ns, level=4 if data["kind"] in ("fault", "run_failed") else 2, text=data["message"])
        elif kind == "progress":
            self.status.update(step=data["done"], total=data["total"], op=data["op"], cycle=data["cycle"])
            now = t_ns / 1e9 if self.replay else self.clock()
            if now - self._last_status >= 0.5:           # the status at most twice a second
                self._last_status = now
                self._status(t_ns)
        elif kind == "end":
            self._status(t_ns, level=4 if "error" in data else 2, text=data.get("error") or "run ended")

    def _start(self, run: dict) -> None:
        from lmee.model.simulation import simulate_path
        from lmee.protocol import joint_path, paper_protocol, run_rotation_deg
        from lmee.vision.extract import RelativePose

        self.run = dict(run)
        self.relative = RelativePose()
        self.status["total"] = int(run.get("steps") or 0)
        g, step = run.get("grasp_angle_deg"), run.get("protocol_step_deg")
        if g is None or step is None:
            return
        rot = run_rotation_deg(run)
        t, res = simulate_path(joint_path(paper_protocol(float(g), rot), float(step)), self.params)
        self.prediction = (t["x_mm"].to_numpy(), t["y_mm"].to_numpy(), t["theta_obj_deg"].to_numpy())
        self.start_xy = (float(res.start[0]), float(res.start[1]))

    def _joints(self, topic, t_ns, r, l) -> None:
        from foxglove.messages import JointState, JointStates
        c = self.ch.get(topic)
        if c is not None:
            # foxglove.JointState's position is in radians for a revolute joint (its schema says so)
            c.log(JointStates(timestamp=_stamp(t_ns), joints=[JointState(name="theta_r", position=math.radians(r)),
                                                              JointState(name="theta_l", position=math.radians(l))]),
                  log_time=t_ns)

    def _status(self, t_ns, level=2, text=None) -> None:
        from foxglove.messages import Log, LogLevel
        c = self.ch.get("/rig/status")
        if c is None:
            return
        s = self.status
        msg = text or (f"op {s['op']} cycle {s['cycle']}, step {s['step']}/{s['total']}"
                       + (f" — SUSPENDED: {s['suspended']}" if s["suspended"] else ""))
        from lmee.lab import ITEM_ENV
        item = os.environ.get(ITEM_ENV)
        if item:
            msg += f" | queue item {item.rsplit('#', 1)[-1]}"
        lv = {2: LogLevel.Info, 3: LogLevel.Warning, 4: LogLevel.Error}.get(level, LogLevel.Info)
        c.log(Log(timestamp=_stamp(t_ns), level=lv, message=msg, name="lmee.rig",
                  file="", line=0), log_time=t_ns)

    # -- a frame
    def predicted(self) -> tuple[float, float, float]:
        if self.prediction is None or self.step < 0:
            return 0.0, 0.0, 0.0
        i = min(self.step, len(self.prediction[0]) - 1)
        return tuple(float(a[i]) for a in self.prediction)

    def frame(self, t_ns: int, img, measured=None, image: bool | None = None) -> tuple | None:
        """Measure one frame (unless ``measured`` = :func:`~lmee.vision.extract.measure_frame`'s
        result is given) and publish its pose, prediction, difference and transforms, and the
        image with its annotations when ``image`` (None: when due at ``max_image_hz``);
        returns the relative pose or None."""
        from lmee.vision.extract import measure_frame, next_near

        now = self.clock()
        if image is None:
            image = self.max_image_hz is None or now - self._last_image >= 1.0 / self.max_image_hz
        if (not image and self.max_pose_hz is not None and self.relative is not None and self.relative.origin
                is not None and now - self._last_pose < 1.0 / self.max_pose_hz):
            return None                     # live: a pose at most max_pose_hz (the run's frames come faster)
        self._last_pose = now
        if measured is None:
            measured = measure_frame(img, self.vision, self.calibration, self._near)
            self._near = next_near(measured, self._near)
        m, (xa, ya, ta), region = measured
        rel = self.relative(xa, ya, ta) if self.relative is not None and m.ok else None
        if image:
            self._last_image = now
            self._image(t_ns, img, m, region, rel)
        if rel is None:
            return None
        x, y, th = rel
        X, Y = self.start_xy[0] + x, self.start_xy[1] + y
        px, py, pt = self.predicted()
        PX, PY = self.start_xy[0] + px, self.start_xy[1] + py
        self._log("/object/pose", _pose(t_ns, X, Y, th), t_ns)
        self._log("/lmee/prediction", _pose(t_ns, PX, PY, pt), t_ns)
        self._log("/lmee/difference", _pose(t_ns, x - px, y - py, th - pt, frame="prediction"), t_ns)
        self._tf(t_ns, (X, Y, th), (PX, PY, pt))
        self.poses += 1
        return rel

    def _log(self, topic, msg, t_ns) -> None:
        c = self.ch.get(topic)
        if c is not None:
            c.log(msg, log_time=t_ns)

    def _tf(self, t_ns, measured, predicted) -> None:
        """hand → object (measured), prediction, camera, fingertips; poses as (x_mm, y_mm, θ_deg)."""
        from foxglove.messages import FrameTransform, FrameTransforms, Quaternion, Vector3
        from lmee.model.equations import fingertip_origins

        if "/tf" not in self.ch:
            return

        def tf(child, x_mm, y_mm, z_mm=0.0, yaw_deg=0.0, flip=False):
            h = math.radians(yaw_deg) / 2
            q = Quaternion(x=1.0, y=0.0, z=0.0, w=0.0) if flip else Quaternion(x=0.0, y=0.0, z=math.sin(h),
                                                                                w=math.cos(h))
            return FrameTransform(timestamp=_stamp(t_ns), parent_frame_id="hand", child_frame_id=child,
                                  translation=Vector3(x=x_mm * _MM, y=y_mm * _MM, z=z_mm * _MM), rotation=q)

        (rx, ry), (lx, ly) = fingertip_origins(self.params, math.radians(self.joints[0]), math.radians(self.joints[1]))
        (X, Y, th), (PX, PY, pt) = measured, predicted
        transforms = [tf("object", X, Y, yaw_deg=th), tf("prediction", PX, PY, yaw_deg=pt),
                      tf("camera", self.start_xy[0], self.start_xy[1], 400.0, flip=True),
                      tf("fingertip_r", rx, ry), tf("fingertip_l", lx, ly)]
        self.ch["/tf"].log(FrameTransforms(transforms=transforms), log_time=t_ns)

    def _image(self, t_ns, img, m, region, rel) -> None:
        from foxglove.messages import (CircleAnnotation, Color, ImageAnnotations, Point2, PointsAnnotation,
                                       PointsAnnotationType, RawImage, TextAnnotation)

        img = np.ascontiguousarray(img, dtype=np.uint8)
        rows, cols = img.shape
        c = self.ch.get("/camera/image")
        if c is not None:
            c.log(RawImage(timestamp=_stamp(t_ns), frame_id="camera", width=cols, height=rows, encoding="mono8",
                           step=cols, data=img.tobytes()), log_time=t_ns)
            self.images += 1
        a = self.ch.get("/camera/annotations")
        if a is None:
            return
        green, red = Color(r=0.1, g=0.9, b=0.2, a=1.0), Color(r=1.0, g=0.2, b=0.2, a=1.0)
        circles, points, texts = [], [], []
        if m.ok:
            circles.append(CircleAnnotation(timestamp=_stamp(t_ns), position=Point2(x=m.cx_px, y=m.cy_px),
                                            diameter=8.0, thickness=2.0, outline_color=green))
            half = 0.5 * math.sqrt(max(m.area_px, 1.0)) * 1.4
            c_, s_ = math.cos(math.radians(m.theta_deg)), -math.sin(math.radians(m.theta_deg))   # rows point down
            points.append(PointsAnnotation(timestamp=_stamp(t_ns), type=PointsAnnotationType.LineList,
                                           points=[Point2(x=m.cx_px - half * c_, y=m.cy_px - half * s_),
                                                   Point2(x=m.cx_px + half * c_, y=m.cy_px + half * s_)],
                                           outline_color=green, thickness=2.0))
            if region is not None:
                points.append(PointsAnnotation(timestamp=_stamp(t_ns), type=PointsAnnotationType.LineLoop,
                                               points=_outline(*region), outline_color=red, thickness=1.5))
            label = ("x {:+.2f} mm  y {:+.2f} mm  θ {:+.2f}°".format(*rel) if rel is not None else "")
            px, py, pt = self.predicted()
            texts.append(TextAnnotation(timestamp=_stamp(t_ns), position=Point2(x=10.0, y=24.0), font_size=18.0,
                                        text=f"{label}   LMEE x {px:+.2f} y {py:+.2f} θ {pt:+.2f}°",
                                        text_color=Color(r=1, g=1, b=1, a=1), background_color=Color(r=0, g=0, b=0,
                                                                                                        a=0.6)))
        else:
            texts.append(TextAnnotation(timestamp=_stamp(t_ns), position=Point2(x=10.0, y=24.0), font_size=18.0,
                                        text=f"no pose: {m.reason}", text_color=red,
                                        background_color=Color(r=0, g=0, b=0, a=0.6)))
        a.log(ImageAnnotations(circles=circles, points=points, texts=texts), log_time=t_ns)


def _outline(mask, x0: int, y0: int, max_points: int = 200) -> list:
    """The blob's outline as annotation points (at most ``max_points``)."""
    from foxglove.messages import Point2

    from lmee.vision.blob import blob_outline
    return [Point2(x=float(u), y=float(v)) for u, v in blob_outline(mask, x0, y0, max_points)]


def review_run(run_path, out_path, every: int = 1, progress=None, settings=None) -> dict[str, Any]:
    """``lmee review``: a Foxglove-ready file for a recorded run (only read): every
    ``every``-th frame with its annotations, and for every frame the pose, prediction,
    difference and transforms; metadata ``lmee.review``. ``settings``: the extraction's
    (:class:`lmee.vision.extract.ExtractSettings`, default its defaults), so the poses are
    ``lmee extract``'s with the same settings. Returns counts and timing."""
    from pathlib import Path

    import foxglove

    from lmee import __version__
    from lmee.errors import InputError
    from lmee.model.params import load_params, params_from_mapping
    from lmee.runfile import RunReader

    run_path, out_path = Path(run_path), Path(out_path)
    if out_path.exists():
        raise InputError(f"{out_path}: exists; a review file is never written over")
    if out_path.resolve() == run_path.resolve():
        raise InputError(f"{out_path}: give a new name; the run file is never modified")
    RunReader(run_path)                            # refuses what is not a run file, here
    t0 = time.perf_counter()
    items = _review_items(run_path, settings)      # forks before this process's SDK writer exists
    ctx = foxglove.Context()
    from foxglove.mcap import MCAPWriteOptions

    from lmee.files import new_file
    from lmee.runfile import RunFileError

    pub = None
    frames = undecodable = 0
    first_undecodable = None
    md: dict = {}
    complete = False
    try:
        # .NAME.writing under a lock (a killed review's leftover taken over, a live one's refused),
        # linked to its name only when complete: nothing half-written is left beside the run
        with new_file(out_path, "writing") as f:
            # zstd level 1: 2.3x the default's speed on camera frames, and no bigger (measured)
            writer = foxglove.open_mcap(f, context=ctx, writer_options=MCAPWriteOptions(compression_level=1))
            try:
                for kind, t, payload in items:
                    if kind == "metadata":
                        md = payload
                        continue
                    if kind == "complete":
                        complete = payload
                        continue
                    if pub is None:
                        hand = md.get("hand", {}).get("parameters")
                        params = _params_from_flat(hand, params_from_mapping) if hand else load_params()
                        pub = ViewPublisher(ctx, params, settings=settings, max_image_hz=None, topics=REVIEW_TOPICS,
                                            replay=True)
                        pub.handle("start", t, _replayed_start(md.get("run", {}), run_path, t))
                    if kind == "frame":
                        payload["with_image"] = every <= 1 or frames % every == 0
                        frames += 1
                        if progress is not None:
                            progress(frames, None)
                    elif kind == "progress":
                        payload["total"] = pub.status["total"]
                    elif kind == "event" and payload["kind"] == "frame_undecodable":
                        undecodable += 1
                        first_undecodable = first_undecodable or payload["message"]
                    pub.handle(kind, t, payload)
                writer.write_metadata("lmee.review", {"run_file": str(run_path.resolve()), "lmee_version": __version__,
                                                      "every": str(every), "frames": str(frames),
                                                      "undecodable_frames": str(undecodable),
                                                      "run_complete": str(complete).lower()})
            finally:
                writer.close()
            if not frames:
                raise RunFileError(f"{run_path}: no camera frames to review")
    except BaseException:
        getattr(items, "close", lambda: None)()    # the reading process stops now
        raise
    return {"frames": frames, "images": pub.images, "poses": pub.poses, "undecodable": undecodable,
            "first_undecodable": first_undecodable, "seconds": time.perf_counter() - t0}


def _review_items(run_path, settings=None, fork: bool | None = None):
    """The review's items in file order, ``(kind, log time, data)``, with ``("metadata", 0,
    the run's records as read so far)`` before an item whenever they changed. Read, decoded
    and measured in a forked process (the publisher's encoding and compression then run
    beside it on another core, which a thread cannot do: both need the GIL), or in a thread
    where fork is not available (``fork``: None = where available)."""
    from lmee.processes import fork_context
    from lmee.runfile import RunReader

    ctx = fork_context() if fork is not False else None
    if ctx is None:
        return _threaded_items(RunReader(run_path), settings)
    recv, send = ctx.Pipe(duplex=False)
    ring = _FrameRing(ctx)
    proc = ctx.Process(target=_review_child, args=(run_path, settings, send, ring), name="lmee-review-reader",
                       daemon=True)
    proc.start()
    send.close()
    return _Received(run_path, recv, proc, ring)


def _threaded_items(reader, settings):
    import queue
    import threading

    items: queue.Queue = queue.Queue(maxsize=64)
    worker = threading.Thread(target=_review_reader, args=(reader, items, settings), name="lmee-review-reader",
                              daemon=True)
    worker.start()
    while True:
        item = items.get()
        if item is None:
            return
        if isinstance(item, BaseException):
            raise item
        yield item


class _FrameRing:
    """Frames from the reading process to the publisher through shared memory: ``SLOTS``
    slots of ``SLOT_BYTES``, taken in turn; the reader waits for a free slot, the publisher
    frees one when it has published the frame. (Through the pipe, a 640x480 frame cost
    0.8 ms of the two processes' time; a frame larger than a slot still goes that way.)"""

    SLOTS, SLOT_BYTES = 8, 1 << 21

    def __init__(self, ctx):
        import mmap
        self.buf = mmap.mmap(-1, self.SLOTS * self.SLOT_BYTES)     # anonymous, shared across the fork
        self.free = ctx.Semaphore(self.SLOTS)
        self.next = 0

    def put(self, img: np.ndarray):
        """(reading process) ``img`` into the next slot: ``("slot", k, shape)``, or ``img`` itself
        when it does not fit; None when the publisher is gone."""
        if img.nbytes > self.SLOT_BYTES or img.dtype != np.uint8:
            return img
        parent = os.getppid()
        while not self.free.acquire(timeout=1.0):
            if os.getppid() != parent:
                return None
        k = self.next
        self.next = (k + 1) % self.SLOTS
        np.frombuffer(self.buf, np.uint8, img.size, k * self.SLOT_BYTES).reshape(img.shape)[...] = img
        return ("slot", k, img.shape)

    def get(self, ref) -> np.ndarray:
        """(publisher) the frame a :meth:`put` reference names, a view of its slot."""
        _, k, shape = ref
        return np.frombuffer(self.buf, np.uint8, int(np.prod(shape)), k * self.SLOT_BYTES).reshape(shape)


class _Received:
    """The reading process's items, in order (:func:`_review_items`); :meth:`close` (also at
    the end) stops the process."""

    def __init__(self, run_path, recv, proc, ring):
        self.run_path, self.recv, self.proc, self.ring = run_path, recv, proc, ring

    def __iter__(self):
        from lmee.runfile import RunFileError

        try:
            while True:
                try:
                    batch = self.recv.recv()
                except EOFError:
                    self.proc.join(timeout=5)
                    raise RunFileError(f"{self.run_path}: the review's reading process ended early "
                                       f"(exit code {self.proc.exitcode})") from None
                for item in batch:
                    if item is None:
                        return
                    if isinstance(item, BaseException):
                        raise item
                    ref = item[2].get("image") if item[0] == "frame" else None
                    if isinstance(ref, tuple):
                        item[2]["image"] = self.ring.get(ref)
                        yield item
                        self.ring.free.release()          # published: the slot may be written again
                    else:
                        yield item
        finally:
            self.close()

    def close(self) -> None:
        self.recv.close()
        self.proc.join(timeout=5)
        if self.proc.is_alive():
            self.proc.kill()
            self.proc.join()


def _review_child(run_path, settings, conn, ring) -> None:
    """The forked reading process: :func:`_review_reader`'s items to ``conn`` in batches, the
    frames through ``ring``."""
    from lmee.runfile import RunReader

    # (not cv2.setNumThreads here: after a fork, reconfiguring OpenCV's pool hangs)
    batch: list = []

    class _Batches:
        def put(self, item):
            if item is not None and not isinstance(item, BaseException) and item[0] == "frame":
                ref = ring.put(item[2]["image"])
                if ref is None:
                    raise SystemExit(0)              # the publisher is gone
                item[2]["image"] = ref
            batch.append(item)
            if item is None or isinstance(item, BaseException) or len(batch) >= 64 or item[0] == "frame":
                conn.send(batch)
                batch.clear()
    try:
        _review_reader(RunReader(run_path), _Batches(), settings)
    except BaseException as exc:             # e.g. the file cannot be opened
        try:
            conn.send([exc, None])
        except OSError:
            pass
    finally:
        conn.close()
        os._exit(0)


_REVIEW_READS = ("/camera/image", "/camera/calibration_image", "/hand/joint_command", "/hand/joint_state",
                 "/rig/event")


def _review_records(reader):
    """``(topic, log time, raw bytes, the run's metadata as read so far)`` of the topics a
    review uses, in file order (:meth:`RunReader.walk`: a finished file by its chunks' message
    indexes, the CAN frames and the rest not parsed). An entry of the metadata keeps its
    object until a record replaces it, so the reader sends the metadata on only when it changed."""
    for topic, t, raw, _, md in reader.walk(_REVIEW_READS):
        yield topic, t, raw, md


def _review_reader(reader, items, settings=None) -> None:
    """The review's reading thread: the run file as the runner's documents, ``(kind, log
    time, data, metadata)`` in file order, frames decoded and measured with ``settings`` and
    the calibration :func:`lmee.vision.extract.choose_calibration` picks (as ``lmee
    extract``); None at the end, an exception handed over."""
    import json as _json

    from lmee.documents import KINDS
    from lmee.runfile import stamp_ns
    from lmee.vision.extract import CalibrationChooser, ExtractSettings, measure_frame, next_near

    settings = settings or ExtractSettings()
    cal = CalibrationChooser(settings, where=str(reader.path))
    want_board = settings.calibration.source in ("auto", "checkerboard")
    seen = near = None
    try:
        for topic, t, raw, md in _review_records(reader):
            sig = tuple((k, id(v)) for k, v in md.items())     # a record read replaces its entry
            if sig != seen:
                seen = sig
                items.put(("metadata", 0, dict(md)))
            if topic == "/camera/image":
                try:
                    head, img = reader.image(topic, raw)
                except (ValueError, KeyError, TypeError) as exc:     # counted and said, not dropped silently
                    items.put(("event", t, _undecodable_event(t, exc)))
                    continue
                t = stamp_ns(head, t)                    # the exposure's start
                cal.metadata = md                        # the run's records as read so far
                measured = measure_frame(img, settings.vision, cal, near)
                near = next_near(measured, near)
                items.put(("frame", t, {"image": img, "truth": None, "measured": measured}))
            elif topic == "/camera/calibration_image" and want_board and cal.board is None:
                try:
                    cal.board = reader.image(topic, raw)[1].copy()
                except (ValueError, KeyError, TypeError) as exc:
                    items.put(("event", t, _undecodable_event(t, exc, topic)))
            elif topic in ("/hand/joint_command", "/hand/joint_state"):
                d = _json.loads(raw)
                t = stamp_ns(d, t)
                kind = topic.rsplit("/", 1)[-1]
                # the document the runner emitted: its declared fields (op and cycle 0 where an
                # older file has none), not the message's timestamp
                items.put((kind, t, {"op": 0, "cycle": 0, **{k: d[k] for k in KINDS[kind] if k in d}}))
                if topic == "/hand/joint_command" and "step" in d:
                    items.put(("progress", t, {"done": int(d["step"]) + 1, "op": int(d.get("op", 0)),
                                               "cycle": int(d.get("cycle", 0))}))
            elif topic == "/rig/event":
                d = _json.loads(raw)
                t = stamp_ns(d, t)
                items.put(("event", t, {"kind": d.get("kind", ""), "message": d.get("message", ""),
                                        "level": int(d.get("level", 2)), "file": str(d.get("file", "")),
                                        "line": int(d.get("line", 0)),
                                        "fields": {k: d[k] for k in ("op", "cycle") if k in d}}))
    except BaseException as exc:          # handed to the consumer
        items.put(exc)
    else:
        items.put(("complete", 0, reader.complete))
    items.put(None)


def _replayed_start(run: dict, run_path, t_ns: int) -> dict:
    """A recorded run's ``run`` record as the ``start`` document the runner emitted: its
    declared fields (not the file's own keys: format, created_utc, archived), with what an older
    or a synthetic file lacks filled in from the file (its name, its first time)."""
    from lmee.documents import KINDS

    doc = {k: v for k, v in run.items() if k in KINDS["start"]}
    doc.setdefault("run_id", str(run.get("run_id") or Path(run_path).name.removesuffix(".mcap")))
    doc.setdefault("plan", "protocol")
    doc.setdefault("steps", 0)
    doc.setdefault("start_ns", int(t_ns))
    return doc


def _undecodable_event(t_ns: int, exc: BaseException, topic: str = "/camera/image") -> dict:
    """The review's event for a recorded frame it cannot decode (counted, shown, in the file)."""
    return {"kind": "frame_undecodable", "message": f"{topic} frame logged at {t_ns} ns cannot be decoded ({exc})",
            "level": 3, "file": "lmee/view.py", "line": 0, "fields": {"topic": topic}}


def _params_from_flat(flat: dict, params_from_mapping):
    nested: dict = {}
    for k, v in flat.items():
        section, name = k.split(".", 1)
        nested.setdefault(section, {})[name] = v
    return params_from_mapping(nested, where="the run's hand metadata")
