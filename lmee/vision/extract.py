"""Pose extraction: a run file's camera frames → the object's path in Σ_R (mm, deg).

For every ``/camera/image`` frame: :func:`lmee.vision.blob.measure_blob` in pixels, the
calibration to Σ_R millimetres, the origin at the marker's centre in the first usable
frame (the paper's graph origin), the orientation unwrapped through the run and taken
relative to that frame too. A frame's joint angles are the last ``/hand/joint_state``
read back at or before its timestamp (the start of its exposure): the protocol moves, reads
the joints back, then looks, so the nearest sample in time may be the *next* move's
(NaN before the first sample). ``op`` and ``cycle`` come from the ``op_start`` events on
``/rig/event`` in the same way.
"""

from __future__ import annotations

import json
import logging
import math
from dataclasses import dataclass, field
from typing import Any, Callable, Mapping

import numpy as np

from lmee.vision.calibration import (Calibration, CalibrationError, CalibrationSettings, MarkerSettings,
                              calibrate_checkerboard, calibrate_from_marker)
from lmee.errors import ConfigError
from lmee.config import apply_overrides, dataclass_from_section
from lmee.runfile import RunFileError, RunReader, stamp_ns
from lmee.processes import fork_context
from lmee.runfile.reader import ChunkTable
from lmee.vision.blob import (BlobMeasurement, VisionSettings, blob_box, blob_region, darkness_weights,
                             unwrap_orientation_deg)

log = logging.getLogger(__name__)

__all__ = ["ExtractSettings", "ExtractResult", "POSE_COLUMNS", "extract_poses", "settings_from_mapping",
           "choose_calibration", "CalibrationChooser",
           "load_extract_settings", "measure_frame", "next_near", "settle_process", "PartsMeasurer", "RelativePose", "write_poses", "read_pose_header"]

POSE_COLUMNS = ("t_s", "frame", "op", "cycle", "theta_r_deg", "theta_l_deg", "x_mm", "y_mm",
                "theta_obj_deg", "area_px", "ok", "reason")


@dataclass(frozen=True)
class ExtractSettings:
    vision: VisionSettings = VisionSettings()
    marker: MarkerSettings = MarkerSettings()
    calibration: CalibrationSettings = CalibrationSettings()


_SECTIONS = {"vision": VisionSettings, "marker": MarkerSettings, "calibration": CalibrationSettings}


def settings_from_mapping(data: Mapping | None, overrides: Mapping[str, Any] | None = None,
                          where: str = "config") -> ExtractSettings:
    """Build :class:`ExtractSettings` from the ``vision``, ``marker`` and ``calibration``
    sections of a config mapping (other sections are ignored) and dotted ``overrides``."""
    if data is not None and not isinstance(data, Mapping):
        raise ConfigError(f"{where}: expected a mapping of sections, got {type(data).__name__}")
    for key in (overrides or {}):
        name, _, field_name = key.partition(".")
        if name not in _SECTIONS or not field_name:
            raise ConfigError(f"--set {key}: unknown key; expected vision.*, marker.* or calibration.*")
    merged = apply_overrides({k: (data or {}).get(k) or {} for k in _SECTIONS}, overrides)
    return ExtractSettings(**{name: dataclass_from_section(cls, merged[name], name, where)
                              for name, cls in _SECTIONS.items()})


def load_extract_settings(path=None, overrides=None) -> ExtractSettings:
    """Read the extraction sections from a YAML config file (None: defaults only)."""
    data = None
    if path is not None:
        from lmee.config import load_yaml
        data = load_yaml(path, "config", mapping=False)
    return settings_from_mapping(data, overrides, where=str(path) if path else "--set")


@dataclass
class ExtractResult:
    table: Any                      # pandas.DataFrame with POSE_COLUMNS
    calibration: Calibration | None   # None when no frame had a usable marker
    complete: bool                  # the run file was finished
    problem: str                    # why reading stopped early, if it did
    frames: int
    ok_frames: int
    bad_reasons: dict
    run: dict = field(default_factory=dict)   # what the run file says of itself (RUN_KEYS)
    suspensions: list = field(default_factory=list)   # [{t_s, step, seconds, reason}] the hand held still


# written into a pose table's header, so that its analysis needs no outside knowledge
RUN_KEYS = ("run_id", "grasp_angle_deg", "protocol_step_deg", "rig_kind", "simulated", "lmee_version")


def write_poses(table, path, provenance: dict | None = None, run: Mapping | None = None,
                suspensions: list | None = None) -> None:
    """A pose table as plain CSV, described in its folder's ``datapackage.json``
    (:func:`lmee.tables.write_table`) with the provenance, the run's :data:`RUN_KEYS` and
    its suspensions (when, at which step, how long, why)."""
    from lmee.tables import write_table

    write_table(table, path, provenance=provenance, title="object poses per camera frame",
                run={k: run[k] for k in RUN_KEYS if k in (run or {})}, suspensions=list(suspensions or []))


def read_pose_header(path) -> dict:
    """What a pose table says of its run (:data:`RUN_KEYS`; {} when nothing)."""
    from lmee.tables import table_info

    return dict(table_info(path).get("run") or {})


def measure_frame(img, vision: VisionSettings, calibration, near=None) -> tuple[BlobMeasurement, tuple, tuple | None]:
    """One frame's pose in Σ_R, absolute (before the run's origin and unwrapping):
    (measurement, (x_mm, y_mm, theta_deg) or NaNs, (mask, x0, y0) or None). ``calibration``
    is a :class:`Calibration` or a function of the first usable measurement returning one;
    ``near``: where the blob likely is (:func:`lmee.vision.blob.blob_region`; the same result
    without it, found sooner with it: :func:`next_near` of the previous frame's).
    The one per-frame measurement of ``lmee extract``, the live view and review files."""
    m, mask, x0, y0 = blob_region(img, vision, near)
    if not m.ok:
        return m, (math.nan, math.nan, math.nan), None
    cal = calibration(m) if callable(calibration) else calibration
    return m, tuple(cal.plane_moments(*darkness_weights(img, mask, x0, y0), img.shape)[:3]), (mask, x0, y0)


def next_near(measured: tuple, near=None):
    """The ``near`` of the frame after one :func:`measure_frame` measured: its blob's box, or
    ``near`` again when it had none."""
    region = measured[2]
    return blob_box(*region) if region is not None else near


class RelativePose:
    """The run's origin (the first usable frame) and the orientation unwrapped through the
    run, frame by frame: the same numbers :func:`extract_poses` computes over the whole run."""

    def __init__(self):
        self.origin = None
        self._raw2 = None
        self._correction = 0.0

    def __call__(self, x: float, y: float, theta: float) -> tuple[float, float, float]:
        if not (math.isfinite(x) and math.isfinite(theta)):
            return math.nan, math.nan, math.nan
        r2 = float(np.radians(theta)) * 2.0                 # numpy.unwrap on 2θ, one step at a time
        if self._raw2 is not None:
            d = r2 - self._raw2
            dd = (d + math.pi) % (2 * math.pi) - math.pi
            if dd == -math.pi and d > 0:
                dd = math.pi
            if abs(d) >= math.pi:
                self._correction += dd - d
        self._raw2 = r2
        th = float(np.degrees((r2 + self._correction) / 2.0))
        if self.origin is None:
            self.origin = (x, y, th)
        x0, y0, t0 = self.origin
        return x - x0, y - y0, th - t0


def _bad_frame(reason: str) -> BlobMeasurement:
    return BlobMeasurement(math.nan, math.nan, math.nan, 0, False, reason)


class _Frames:
    """What extraction gathers from a run's records, in file order: each frame's time,
    measurement and absolute pose, the joint read-backs, the op_start events and the holds.
    Fed record by record (:meth:`feed`) from a linear scan or from a run of chunks; the
    parts of a file read apart are joined in file order (:meth:`extend`)."""

    def __init__(self, reader: RunReader, settings: ExtractSettings, chooser: CalibrationChooser):
        self.reader, self.s, self.chooser = reader, settings, chooser
        self.want_board = settings.calibration.source in ("auto", "checkerboard")
        self.times, self.blobs, self.poses = [], [], []
        self.joint_t, self.joint_r, self.joint_l = [], [], []
        self.ev_t, self.ev_op, self.ev_cycle = [], [], []
        self.held: list[dict] = []
        self.resumed_first = None      # a part's resume of a hold that began in an earlier part
        self.board = None
        self.t_first = None
        self.near = None               # the last blob's box (measure_frame's hint)

    def feed(self, topic: str, t: int, raw: bytes, metadata: Mapping) -> None:
        reader = self.reader
        if self.t_first is None or t < self.t_first:
            self.t_first = t
        if topic == "/camera/image":
            pose = (math.nan, math.nan, math.nan)
            t_frame = t
            try:
                head, img = reader.image(topic, raw)
                t_frame = stamp_ns(head, t)          # the exposure's start (v2 logs it later)
                self.chooser.board, self.chooser.metadata = self.board, metadata     # as read so far
                measured = measure_frame(img, self.s.vision, self.chooser, self.near)
                self.near = next_near(measured, self.near)
                m, pose, _ = measured
            except (ValueError, KeyError, TypeError) as exc:
                m = _bad_frame(f"undecodable frame ({exc})")
            self.times.append(t_frame)
            self.blobs.append(m)
            self.poses.append(pose)
        elif topic == "/hand/joint_state":
            d = _json(raw, reader, topic)
            self.joint_t.append(stamp_ns(d, t))
            self.joint_r.append(float(d.get("theta_r_deg", math.nan)))
            self.joint_l.append(float(d.get("theta_l_deg", math.nan)))
        elif topic == "/rig/event":
            d = _json(raw, reader, topic)
            t = stamp_ns(d, t)
            if d.get("kind") == "op_start":
                self.ev_t.append(t)
                self.ev_op.append(int(d.get("op", 0)))
                self.ev_cycle.append(int(d.get("cycle", 0)))
            elif d.get("kind") == "suspended":
                self.held.append({"t_ns": t, "step": d.get("step"), "reason": d.get("message", ""), "seconds": None})
            elif d.get("kind") == "resumed":
                if self.held and self.held[-1]["seconds"] is None:
                    self.held[-1]["seconds"] = (t - self.held[-1]["t_ns"]) / 1e9
                elif not self.held and self.resumed_first is None:
                    self.resumed_first = t
        elif topic == "/camera/calibration_image" and self.want_board and self.board is None:
            try:
                self.board = reader.image(topic, raw)[1].copy()
            except (ValueError, KeyError, TypeError):
                log.warning("%s: calibration frame is undecodable", reader.path)

    _LISTS = ("times", "blobs", "poses", "joint_t", "joint_r", "joint_l", "ev_t", "ev_op", "ev_cycle")

    def part(self) -> dict:
        """What this part gathered, to send back from a worker process."""
        return {**{k: getattr(self, k) for k in self._LISTS}, "held": self.held, "t_first": self.t_first,
                "resumed_first": self.resumed_first}

    def extend(self, part: dict) -> None:
        """Append a later part of the file (:meth:`part`)."""
        for k in self._LISTS:
            getattr(self, k).extend(part[k])
        r = part["resumed_first"]                   # a hold that the parts' boundary cut in two
        if r is not None and self.held and self.held[-1]["seconds"] is None:
            self.held[-1]["seconds"] = (r - self.held[-1]["t_ns"]) / 1e9
        self.held.extend(part["held"])
        if part["t_first"] is not None and (self.t_first is None or part["t_first"] < self.t_first):
            self.t_first = part["t_first"]


#: the topics extraction reads (a part read apart skips the rest: CAN frames, commands, truth)
_TOPICS = ("/camera/image", "/hand/joint_state", "/rig/event", "/camera/calibration_image")
#: a file with fewer frames than this is extracted in one process (the workers' start costs more)
PARALLEL_MIN_FRAMES = 200
_WORKER: dict = {}


def _extract_part(chunks) -> dict:
    """A worker process's share: its chunks measured with the parent's settings and decided
    calibration (inherited over fork, not pickled)."""
    w = _WORKER
    frames = _Frames(w["reader"], w["settings"], w["chooser"])
    for topic, t, raw, _ in w["reader"].chunk_records(chunks, topics=_TOPICS):
        frames.feed(topic, t, raw, w["metadata"])
    return frames.part()


def settle_process() -> None:
    """Set up a process that extracts or reviews runs, at its start and before any fork
    (``lmee extract``, ``lmee review``, the workflow's extract jobs): OpenCV without its own
    thread pool. The parallelism is the workers (one per core) and the reading thread;
    OpenCV's threads beside them only compete (2–5 % slower measured on two cores).
    Reconfiguring OpenCV's pool in a forked child hangs: hence before any fork."""
    import cv2

    cv2.setNumThreads(1)


def extract_poses(path, settings: ExtractSettings | None = None,
                  progress: Callable[[int, int | None], None] | None = None, workers: int = 1) -> ExtractResult:
    """Extract the object's path from a run file (see the module docstring).

    ``workers`` > 1: a finished file's chunks are measured in that many processes (after
    the calibration is decided on its first usable frame, in this one); the result is the
    same table as with one. Unfinished files and short runs are read in one process.

    Raises :class:`RunFileError` for foreign or corrupt files and
    :class:`CalibrationError` when no calibration can be made.
    """
    import pandas as pd

    s = settings or ExtractSettings()
    reader = RunReader(path)
    expected = reader.expected_counts() or {}
    total = expected.get("/camera/image")
    chooser = CalibrationChooser(s, where=str(path))
    frames = _Frames(reader, s, chooser)
    table = reader.chunk_table()
    if table is not None and workers > 1 and (total or 0) >= PARALLEL_MIN_FRAMES and fork_context() is not None:
        _extract_in_parts(reader, table, frames, workers, progress, total)
    else:                                   # extraction's topics, finished file or not
        for topic, t, raw, _, md in reader.walk(_TOPICS):
            n = len(frames.blobs)
            frames.feed(topic, t, raw, md)
            if progress is not None and len(frames.blobs) > n:
                progress(len(frames.blobs), total)
    times, blobs, poses = frames.times, frames.blobs, frames.poses
    joint_t, joint_r, joint_l = frames.joint_t, frames.joint_r, frames.joint_l
    ev_t, ev_op, ev_cycle, held = frames.ev_t, frames.ev_op, frames.ev_cycle, frames.held
    board, cal, t_first = frames.board, chooser.calibration, frames.t_first
    if not reader.complete:
        log.warning("%s: run file is unfinished (%s); extracted the %d frames of its complete part",
                    path, reader.problem or "no footer", len(blobs))
    if not blobs:
        raise RunFileError(f"{path}: no camera frames on /camera/image")
    if cal is None:
        if s.calibration.source in ("record", "checkerboard"):
            choose_calibration(s, reader.metadata, board, None, where=str(path))   # raises the reason
        log.warning("%s: no usable marker in any of its %d frames", path, len(blobs))

    ok = np.array([b.ok for b in blobs])
    x, y, theta = (np.array(v, float) for v in zip(*poses))
    theta = unwrap_orientation_deg(theta)
    if ok.any():
        i0 = int(np.argmax(ok))
        x, y, theta = x - x[i0], y - y[i0], theta - theta[i0]
    t = np.asarray(times, dtype=np.int64)
    t0 = int(reader.metadata.get("run", {}).get("start_ns", t_first if t_first is not None else t[0]))
    table = pd.DataFrame({
        "t_s": (t - t0) / 1e9,
        "frame": np.arange(len(blobs)),
        "op": _last_before(ev_t, ev_op, t, 0).astype(int),
        "cycle": _last_before(ev_t, ev_cycle, t, 0).astype(int),
        "theta_r_deg": _last_before(joint_t, joint_r, t, math.nan),
        "theta_l_deg": _last_before(joint_t, joint_l, t, math.nan),
        "x_mm": x, "y_mm": y, "theta_obj_deg": theta,
        "area_px": [b.area_px for b in blobs],
        "ok": ok,
        "reason": [b.reason for b in blobs],
    }, columns=list(POSE_COLUMNS))
    reasons: dict[str, int] = {}
    for b in blobs:
        if not b.ok:
            key = b.reason.split(" (")[0]
            reasons[key] = reasons.get(key, 0) + 1
    run = reader.metadata.get("run", {})
    suspensions = [{"t_s": (h.pop("t_ns") - t0) / 1e9, **h} for h in held]
    return ExtractResult(table, cal, reader.complete, reader.problem, len(blobs), int(ok.sum()), reasons,
                         {k: run[k] for k in RUN_KEYS if k in run}, suspensions)


class PartsMeasurer:
    """A finished run's frames measured in parts: in this process until the calibration is
    decided (the first usable frame, with the metadata a linear scan would have read by
    then), the rest of its chunks in ``workers`` forked processes. :meth:`parts` yields
    what each part gathered (:meth:`_Frames.part`) in file order, as the workers finish
    them; create it before any thread is started (it forks). (``lmee review`` reads and
    measures in one forked process of its own, :func:`lmee.view._review_items`.)"""

    def __init__(self, reader: RunReader, table: ChunkTable, frames: _Frames, workers: int):
        chunks = table.chunks
        k = 0
        if frames.chooser.calibration is None and chunks:
            frames.chooser.calibration = decided_by_record(frames.s, reader, table)
        while k < len(chunks) and frames.chooser.calibration is None:
            md = table.metadata_at(chunks[k].chunk_start_offset)
            for topic, t, raw, _ in reader.chunk_records([chunks[k]]):
                frames.feed(topic, t, raw, md)
            k += 1
        self.head = frames.part()
        rest = chunks[k:]
        self.pool, self.results = None, iter(())
        if rest:
            # metadata written after the calibration was decided cannot change a pose: the
            # chooser decides once, so every later frame sees the same as here
            n_parts = min(len(rest), 16 * workers)      # small parts: the last one ends soon after the others
            bounds = [round(i * len(rest) / n_parts) for i in range(n_parts + 1)]
            parts = [rest[bounds[i]:bounds[i + 1]] for i in range(n_parts)]
            _WORKER.update(reader=reader, settings=frames.s, chooser=frames.chooser,
                           metadata=table.metadata_at(rest[0].chunk_start_offset))
            try:
                self.pool = fork_context().Pool(workers)
            finally:
                _WORKER.clear()                 # the workers have their copy
            self.results = self.pool.imap(_extract_part, parts)

    def parts(self):
        """The parts after the head (which the ``frames`` given already hold), in order."""
        try:
            yield from self.results
        finally:
            self.close()

    def close(self) -> None:
        if self.pool is not None:
            self.pool.terminate()
            self.pool.join()
            self.pool = None


def _extract_in_parts(reader: RunReader, table: ChunkTable, frames: _Frames, workers: int, progress, total) -> None:
    """:func:`extract_poses` over a finished file's chunks in ``workers`` processes (:class:`PartsMeasurer`)."""
    measurer = PartsMeasurer(reader, table, frames, workers)
    if progress is not None:
        progress(len(frames.blobs), total)
    for part in measurer.parts():
        frames.extend(part)
        if progress is not None:
            progress(len(frames.blobs), total)


def _json(raw: bytes, reader: RunReader, topic: str) -> dict:
    try:
        d = json.loads(raw)
    except ValueError:
        raise RunFileError(f"{reader.path}: a message on {topic} is not JSON") from None
    if not isinstance(d, dict):
        raise RunFileError(f"{reader.path}: a message on {topic} is not a JSON object")
    return d


def choose_calibration(s: ExtractSettings, metadata: Mapping, board, first_ok: BlobMeasurement | None,
                       where: str = "the run") -> Calibration:
    """The one rule that decides what a run's frames are measured with (``lmee extract``, the
    live view, ``lmee review``), by ``calibration.source``: the run's ``calibration`` record
    (from ``lmee rig calibrate``'s file or the rig's checkerboard frame), else the checkerboard
    frame ``board`` calibrated with ``s.calibration``, else the marker's size at the first
    usable frame ``first_ok`` (scale only). ``where`` names the run in errors."""
    path = where
    src = s.calibration.source
    record = metadata.get("calibration")
    # the run's calibration record, then its checkerboard frame: each the only source when
    # asked for by name (its failure an error), else tried in turn (its failure a warning)
    for kind, there, make, missing, next_step in (
            ("record", bool(record and "homography" in record), lambda: Calibration.from_record(record),
             "the run has no calibration record (calibration.source=record)", "calibrating again"),
            ("checkerboard", board is not None, lambda: calibrate_checkerboard(board, s.calibration),
             "the run has no /camera/calibration_image frame", "falling back to the marker size")):
        if src in ("auto", kind) and there:
            try:
                return make()
            except CalibrationError as exc:
                if src == kind:
                    raise CalibrationError(f"{path}: {exc}") from None
                log.warning("%s: %s; %s", path, exc, next_step)
        if src == kind:
            raise CalibrationError(f"{path}: {missing}")
    first = first_ok
    if first is None:
        raise CalibrationError(f"{path}: no usable marker in any frame: cannot calibrate from the marker size")
    log.warning("%s: calibrating from the marker size (%g x %g mm): scale only, no tilt or distortion",
                path, s.marker.width_mm, s.marker.height_mm)
    return calibrate_from_marker(first.area_px, s.marker)


def decided_by_record(s: ExtractSettings, reader: RunReader, table: ChunkTable) -> Calibration | None:
    """The calibration :func:`choose_calibration` picks at any frame of a finished file, when
    no frame can change it: the run's one ``calibration`` record, written before the chunk
    of its first frame, and ``calibration.source`` auto or record (the case of every run a rig records).
    None otherwise (then the first usable frame decides)."""
    records = [(off, m) for off, m in table.metadata_records if m.name == "calibration"]
    camera = reader.channel_id("/camera/image")
    first = next((c for c in table.chunks if camera in c.message_index_offsets), None)
    if s.calibration.source not in ("auto", "record") or len(records) != 1 or first is None:
        return None
    if records[0][0] >= first.chunk_start_offset:       # a frame before it is measured without it
        return None
    rec = table.metadata_at(first.chunk_start_offset).get("calibration")
    if not (rec and "homography" in rec):
        return None
    try:
        return Calibration.from_record(rec)
    except CalibrationError:
        return None                               # (choose_calibration warns, or raises, at a frame)


class CalibrationChooser:
    """A ``calibration(m)`` callable for :func:`measure_frame`: :func:`choose_calibration`,
    decided once, at the first usable frame. ``metadata`` (the run's records by name) and
    ``board`` may fill in until then; ``calibration`` is the decision (None before it)."""

    def __init__(self, settings: ExtractSettings | None = None, metadata: Mapping | None = None, board=None,
                 where: str = "the run"):
        self.settings = settings or ExtractSettings()
        self.metadata = {} if metadata is None else metadata
        self.board, self.where = board, where
        self.calibration: Calibration | None = None

    def __call__(self, m: BlobMeasurement) -> Calibration:
        if self.calibration is None:
            self.calibration = choose_calibration(self.settings, self.metadata, self.board, m, self.where)
        return self.calibration


def _last_before(ts: list, values: list, t: np.ndarray, before) -> np.ndarray:
    """The value of the last sample at or before each time (``before`` ahead of the first)."""
    if not ts:
        return np.full(len(t), before, dtype=float)
    order = np.argsort(np.asarray(ts), kind="stable")
    ts_a = np.asarray(ts, dtype=np.int64)[order]
    v = np.asarray(values, dtype=float)[order]
    j = np.searchsorted(ts_a, t, side="right") - 1
    return np.where(j >= 0, v[np.maximum(j, 0)], before)
