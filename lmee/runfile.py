"""Run files: one experiment run = one MCAP file (DESIGN.md §6).

Format ``lmee-run`` version 1 (documented in ``docs/runfile.md``):

* MCAP header profile ``lmee-run``; zstd-compressed chunks; every channel has
  ``message_encoding = "json"`` and a JSON Schema (``schema encoding = "jsonschema"``).
  Where a Foxglove well-known schema fits, its name and fields are used, so a run opens
  in Foxglove: ``/camera/image`` is ``foxglove.RawImage`` (mono8), ``/rig/event`` is
  ``foxglove.Log`` with extra fields.
* Metadata records ``run``, ``rig``, ``hand``, ``calibration``: MCAP metadata are string
  maps, so every value is stored JSON-encoded (``"40"``, ``"\\"sim\\""``, ``"[1, 2]"``)
  and the reader decodes it back.
* The writer writes ``NAME.part.mcap`` and, on :meth:`RunWriter.close`, finishes the
  file (summary, indexes), fsyncs it and links it to ``NAME.mcap`` — never over an
  existing file. On an exception inside ``with RunWriter(...)`` it records the fault as an
  event, finishes the file and keeps it as ``NAME.failed.mcap``. A crash (kill, power)
  leaves ``NAME.part.mcap``; :func:`recover_run` rewrites its complete chunks.
* The reader scans the file linearly, so it reads unfinished files without a summary;
  a truncated tail ends the scan and is reported (:attr:`RunReader.problem`), corrupt
  input raises :class:`RunFileError` naming the file.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import struct
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, Iterator

import numpy as np

from lmee.errors import InputError

try:  # SIMD base64: ~14x faster than the standard library on a 640x480 frame
    from pybase64 import b64decode as _b64decode, b64encode as _b64encode
except ImportError:  # pragma: no cover
    from base64 import b64decode as _b64decode, b64encode as _b64encode

log = logging.getLogger(__name__)

__all__ = [
    "FORMAT_VERSION", "PROFILE", "TOPICS", "RunFileError", "RunWriter", "RunReader",
    "RunMessage", "Frame", "RecoveryReport", "recover_run", "image_json", "image_from_message",
    "image_from_json",
    "final_path_for", "part_path_for", "failed_path_for",
]

FORMAT_VERSION = 1
PROFILE = "lmee-run"
CHUNK_SIZE = 1 << 20

_TIME = {
    "type": "object", "title": "time",
    "properties": {"sec": {"type": "integer", "minimum": 0},
                   "nsec": {"type": "integer", "minimum": 0, "maximum": 999_999_999}},
    "required": ["sec", "nsec"],
}


def _schema(title: str, description: str, properties: dict, required: Iterable[str]) -> dict:
    return {"title": title, "description": description, "type": "object",
            "properties": {"timestamp": {**_TIME, "description": "time of the sample"}, **properties},
            "required": ["timestamp", *required]}


_JOINTS = {
    "theta_r_deg": {"type": "number", "description": "right joint angle, deg, inward positive"},
    "theta_l_deg": {"type": "number", "description": "left joint angle, deg, inward positive"},
}
_OP = {
    "op": {"type": "integer", "minimum": 0, "description": "protocol operation (paper §V), 0 = none"},
    "cycle": {"type": "integer", "minimum": 0,
              "description": "repetition of Op 3/4 (1, 2, 3), 1 for the others, 0 before Op 1"},
}
_IMAGE = _schema("foxglove.RawImage", "A raw image (LMEE: mono8 camera frames)", {
    "frame_id": {"type": "string", "description": "camera frame of reference"},
    "width": {"type": "integer", "minimum": 0, "description": "image width, px"},
    "height": {"type": "integer", "minimum": 0, "description": "image height, px"},
    "encoding": {"type": "string", "description": "encoding of the raw data (mono8)"},
    "step": {"type": "integer", "minimum": 0, "description": "bytes per row"},
    "data": {"type": "string", "contentEncoding": "base64", "description": "raw image data"},
}, ["width", "height", "encoding", "step", "data"])

#: topic → JSON Schema of its messages (format version 1).
SCHEMAS: dict[str, dict] = {
    "/hand/joint_command": _schema("lmee.JointCommand", "Joint target sent to the hand",
                                   {**_JOINTS, **_OP, "step": {"type": "integer", "minimum": 0,
                                                               "description": "basic motion index"}},
                                   ["theta_r_deg", "theta_l_deg"]),
    "/hand/joint_state": _schema("lmee.JointState", "Actual joint angles read from the drives",
                                 {**_JOINTS, **_OP}, ["theta_r_deg", "theta_l_deg"]),
    "/can/frames": _schema("lmee.CanFrame", "One CAN frame on the hand's bus", {
        "arbitration_id": {"type": "integer", "minimum": 0},
        "is_extended_id": {"type": "boolean"},
        "is_remote_frame": {"type": "boolean"},
        "dlc": {"type": "integer", "minimum": 0, "maximum": 64},
        "data": {"type": "string", "description": "payload, hex"},
        "direction": {"enum": ["rx", "tx"], "description": "as seen by the rig"},
        "channel": {"type": "string"},
    }, ["arbitration_id", "data", "direction"]),
    "/camera/image": _IMAGE,
    "/camera/calibration_image": {**_IMAGE, "description": "Calibration target frame (checkerboard)"},
    "/rig/event": _schema("foxglove.Log", "Rig event: operation boundaries, faults (foxglove.Log + fields)", {
        "level": {"type": "integer", "minimum": 0, "maximum": 5,
                  "description": "1 debug, 2 info, 3 warning, 4 error, 5 fatal"},
        "message": {"type": "string"},
        "name": {"type": "string", "description": "emitter"},
        "kind": {"type": "string", "description": "op_start, op_end, run_start, run_end, fault, ..."},
        **_OP,
        "node": {"type": "integer", "description": "CANopen node id a fault concerns"},
    }, ["level", "message", "kind"]),
    "/sim/truth": _schema("lmee.SimTruth", "Simulated rig only: the twin's true object pose", {
        "x_mm": {"type": "number"}, "y_mm": {"type": "number"}, "theta_obj_deg": {"type": "number"},
    }, ["x_mm", "y_mm", "theta_obj_deg"]),
}
TOPICS = tuple(SCHEMAS)
METADATA_NAMES = ("run", "rig", "hand", "calibration")
LEVEL_INFO, LEVEL_WARNING, LEVEL_ERROR = 2, 3, 4

# Everything the python reader may raise on a cut or damaged file.
_READ_ERRORS: tuple[type[BaseException], ...]


def _read_errors():
    from mcap.exceptions import McapError
    errors = [McapError, struct.error, EOFError, ValueError, KeyError, IndexError,
              UnicodeDecodeError, MemoryError, OverflowError]
    try:
        import zstandard
        errors.append(zstandard.ZstdError)
    except ImportError:  # pragma: no cover
        pass
    return tuple(errors)


class RunFileError(InputError):
    """A run file that cannot be read: foreign, corrupt, or from a newer format."""


def final_path_for(path: os.PathLike | str) -> Path:
    """``X.mcap`` for any of ``X.mcap``, ``X.part.mcap``, ``X.failed.mcap``."""
    p = Path(path)
    name = p.name
    for suffix in (".part.mcap", ".failed.mcap"):
        if name.endswith(suffix):
            return p.with_name(name[: -len(suffix)] + ".mcap")
    return p


def part_path_for(path) -> Path:
    p = final_path_for(path)
    return p.with_name(p.name[: -len(".mcap")] + ".part.mcap") if p.name.endswith(".mcap") \
        else p.with_name(p.name + ".part.mcap")


def failed_path_for(path) -> Path:
    p = final_path_for(path)
    stem = p.name[: -len(".mcap")] if p.name.endswith(".mcap") else p.name
    candidate = p.with_name(stem + ".failed.mcap")
    n = 1
    while candidate.exists():
        candidate = p.with_name(f"{stem}.failed-{n}.mcap")
        n += 1
    return candidate


def _stamp(t_ns: int) -> dict:
    return {"sec": int(t_ns // 1_000_000_000), "nsec": int(t_ns % 1_000_000_000)}


def image_json(gray: np.ndarray, t_ns: int, frame_id: str = "camera") -> bytes:
    """A ``foxglove.RawImage`` mono8 message (JSON bytes) for a uint8 (rows, cols) frame.

    Assembled directly: the base64 text needs no escaping, and ``json.dumps`` of 400 kB
    costs a millisecond.
    """
    gray = np.ascontiguousarray(gray, dtype=np.uint8)
    if gray.ndim != 2:
        raise ValueError(f"image must be 2-D mono8, got shape {gray.shape}")
    rows, cols = gray.shape
    head = json.dumps({"timestamp": _stamp(t_ns), "frame_id": frame_id, "width": cols, "height": rows,
                       "encoding": "mono8", "step": cols}, separators=(",", ":"))
    return head[:-1].encode() + b',"data":"' + _b64encode(gray.data) + b'"}'


def image_from_message(msg: dict) -> np.ndarray:
    """The uint8 frame of a RawImage mono8 message (a bad message raises ValueError)."""
    if msg.get("encoding") != "mono8":
        raise ValueError(f"image encoding {msg.get('encoding')!r} is not mono8")
    w, h, step = int(msg["width"]), int(msg["height"]), int(msg["step"])
    data = msg["data"]
    raw = _b64decode(data.encode("ascii") if isinstance(data, str) else data, validate=True)
    if step < w or len(raw) < step * h:
        raise ValueError(f"image data has {len(raw)} bytes, expected {step}x{h}")
    return np.frombuffer(raw, np.uint8, count=step * h).reshape(h, step)[:, :w]


_DATA_KEY = b'"data":"'


def image_from_json(raw: bytes) -> tuple[dict, np.ndarray]:
    """Decode a RawImage JSON message without parsing its big base64 string as JSON.

    Returns ``(fields without data, image)``; raises ValueError on a bad message.
    """
    i = raw.find(_DATA_KEY)
    j = raw.find(b'"', i + len(_DATA_KEY)) if i >= 0 else -1
    if i < 0 or j < 0 or raw.find(b"\\", i, j) >= 0:   # unusual layout: the slow, general way
        msg = json.loads(raw)
        return {k: v for k, v in msg.items() if k != "data"}, image_from_message(msg)
    head = raw[:i] + b'"data":""' + raw[j + 1:]
    msg = json.loads(head)
    msg["data"] = raw[i + len(_DATA_KEY):j]
    img = image_from_message(msg)
    del msg["data"]
    return msg, img


# ----------------------------------------------------------------------------- writer


class RunWriter:
    """Write one run. Use as a context manager::

        with RunWriter("results/c/runs/r1.mcap", metadata={"run": {...}}) as w:
            w.log("/hand/joint_state", {...}, t_ns)
            w.log_image(frame, t_ns)

    The file is ``r1.part.mcap`` while open, ``r1.mcap`` after a clean exit and
    ``r1.failed.mcap`` after an exception (which is recorded as a fault event and
    re-raised). Opening refuses to touch an existing run or a crashed part file.
    """

    def __init__(self, path, metadata: dict[str, dict] | None = None, chunk_size: int = CHUNK_SIZE,
                 clock_ns=time.time_ns, on_stale: str = "refuse", background: bool = True):
        from mcap.writer import CompressionType, Writer

        if on_stale not in ("refuse", "keep_aside"):
            raise ValueError(f"on_stale must be 'refuse' or 'keep_aside', got {on_stale!r}")
        self.final_path = final_path_for(path)
        if not self.final_path.name.endswith(".mcap"):
            raise InputError(f"{path}: a run file's name must end in .mcap")
        if not self.final_path.parent.is_dir():
            raise InputError(f"{path}: directory {self.final_path.parent} does not exist")
        if self.final_path.exists():
            raise InputError(f"{self.final_path}: a run with this name exists; it is never overwritten")
        self.part_path = part_path_for(self.final_path)
        self.set_aside: Path | None = None
        fd = self._create_part(on_stale)
        self._file = os.fdopen(fd, "wb")
        self._clock = clock_ns
        self._writer = Writer(self._file, chunk_size=chunk_size, compression=CompressionType.ZSTD)
        from lmee import __version__
        self._writer.start(profile=PROFILE, library=f"lmee {__version__}")
        self._channels: dict[str, int] = {}
        self._sequence: dict[str, int] = {}
        self._lock = threading.RLock()     # the hand logs CAN frames from its bus thread
        self.closed = False
        self.path = self.part_path
        self.counts: dict[str, int] = {}
        # Encoding and compressing frames (zstd releases the GIL) happen in a writer thread,
        # in submission order, so recording overlaps with the rig's own work.
        self._error: BaseException | None = None
        self._queue = None
        self._thread = None
        if background:
            import queue
            self._queue = queue.Queue(maxsize=64)
            self._thread = threading.Thread(target=self._work, name="lmee-run-writer", daemon=True)
            self._thread.start()
        meta = {k: dict(v) for k, v in (metadata or {}).items()}
        run = meta.setdefault("run", {})
        run.setdefault("format", PROFILE)
        run.setdefault("format_version", FORMAT_VERSION)
        run.setdefault("lmee_version", __version__)
        run.setdefault("created_utc", time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()))
        for name, values in meta.items():
            self.add_metadata(name, values)

    def _create_part(self, on_stale: str) -> int:
        """Create NAME.part.mcap exclusively and lock it; deal with a stale one."""
        import fcntl

        for _ in range(2):
            try:
                fd = os.open(self.part_path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
            except FileExistsError:
                pass
            else:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                return fd
            # it exists: a run in progress holds its lock; a crashed one does not
            probe = os.open(self.part_path, os.O_RDONLY)
            try:
                fcntl.flock(probe, fcntl.LOCK_EX | fcntl.LOCK_NB)
                stale = True
            except OSError:
                stale = False
            finally:
                os.close(probe)
            if not stale:
                raise InputError(f"{self.part_path}: another run is recording to this name right now")
            if on_stale == "refuse":
                raise InputError(f"{self.part_path}: an unfinished run with this name exists (a crash); "
                                 "recover it with `lmee recover` or move it")
            stem = self.final_path.name[: -len(".mcap")]
            aside = self.final_path.with_name(f"{stem}.crashed.mcap")
            n = 1
            while aside.exists():
                aside = self.final_path.with_name(f"{stem}.crashed-{n}.mcap")
                n += 1
            os.rename(self.part_path, aside)
            self.set_aside = aside
            log.warning("%s: an earlier run crashed while recording; its data is kept as %s "
                        "(`lmee recover %s -o FIXED.mcap`)", self.part_path, aside, aside)
        raise InputError(f"{self.part_path}: could not create the run file")

    # -- the writer thread
    def _work(self) -> None:
        while True:
            item = self._queue.get()
            if item is None:
                return
            if self._error is None:
                try:
                    item()
                except BaseException as exc:   # reported on the next call
                    self._error = exc

    def _submit(self, fn) -> None:
        if self._error is not None:
            err, self._error = self._error, None
            raise err
        if self._queue is None:
            fn()
        else:
            self._queue.put(fn)

    # -- recording
    def _channel(self, topic: str) -> int:
        cid = self._channels.get(topic)
        if cid is None:
            schema = SCHEMAS[topic]
            sid = self._writer.register_schema(schema["title"], "jsonschema",
                                               json.dumps(schema, sort_keys=True).encode())
            cid = self._writer.register_channel(topic, "json", sid, {"lmee_format_version": str(FORMAT_VERSION)})
            self._channels[topic] = cid
        return cid

    def _add(self, topic: str, t: int, data: bytes, seq: int) -> None:
        self._writer.add_message(self._channel(topic), log_time=t, data=data, publish_time=t, sequence=seq)

    def _log_bytes(self, topic: str, data: bytes, t: int) -> None:
        if topic not in SCHEMAS:
            raise ValueError(f"unknown run-file topic {topic!r}; known: {', '.join(TOPICS)}")
        with self._lock:
            if self.closed:
                raise ValueError(f"{self.final_path}: run writer is closed")
            seq = self._sequence.get(topic, 0)
            self._sequence[topic] = seq + 1
            self.counts[topic] = self.counts.get(topic, 0) + 1
            self._submit(lambda: self._add(topic, t, data, seq))

    def log(self, topic: str, message: dict, t_ns: int | None = None) -> None:
        """Record one message; ``t_ns`` (log time, ns) defaults to now. Adds ``timestamp``.

        Thread-safe (the hand logs received CAN frames from its bus thread).
        """
        t = self._clock() if t_ns is None else int(t_ns)
        if "timestamp" not in message:
            message = {"timestamp": _stamp(t), **message}
        self._log_bytes(topic, json.dumps(message, separators=(",", ":")).encode(), t)

    def log_image(self, gray: np.ndarray, t_ns: int | None = None, topic: str = "/camera/image",
                  frame_id: str = "camera") -> None:
        """Record a mono8 frame as ``foxglove.RawImage`` (:func:`image_json`)."""
        t = self._clock() if t_ns is None else int(t_ns)
        self._log_bytes(topic, image_json(gray, t, frame_id), t)

    def log_event(self, kind: str, message: str = "", t_ns: int | None = None, level: int = LEVEL_INFO,
                  **fields) -> None:
        """An event on ``/rig/event`` (``op_start``/``op_end`` with op, cycle; ``fault`` …).

        Events flush the current chunk, so a crash loses at most what followed the last one.
        """
        msg = {"level": int(level), "message": message, "name": "lmee.rig", "kind": kind}
        msg.update({k: v for k, v in fields.items() if v is not None})
        self.log("/rig/event", msg, t_ns)
        self.flush()

    def add_metadata(self, name: str, values: dict) -> None:
        """A metadata record; values are stored JSON-encoded."""
        record = {str(k): json.dumps(v, sort_keys=True) for k, v in values.items()}
        with self._lock:
            self._submit(lambda: self._writer.add_metadata(name, record))

    def flush(self) -> None:
        """Close the current chunk and write it out (so a crash cannot lose it)."""
        def _flush():
            self._writer.flush()
        with self._lock:
            if not self.closed:
                self._submit(_flush)

    # -- ending
    def _finish(self) -> None:
        with self._lock:
            if self.closed:
                return
            self.closed = True
            try:
                self._submit(self._writer.finish)
            finally:
                if self._thread is not None:
                    self._queue.put(None)
                    self._thread.join()
        if self._error is not None:
            err, self._error = self._error, None
            self._file.close()
            raise err
        self._file.flush()
        os.fsync(self._file.fileno())
        self._file.close()

    def _move(self, target: Path) -> Path:
        try:
            os.link(self.part_path, target)      # fails rather than overwrite
            os.unlink(self.part_path)
        except FileExistsError:
            raise InputError(f"{target}: appeared while the run was recorded; "
                             f"the run stays in {self.part_path}") from None
        except OSError:                          # no hard links on this file system
            if target.exists():
                raise InputError(f"{target} exists; the run stays in {self.part_path}") from None
            os.rename(self.part_path, target)
        self.path = target
        return target

    def close(self) -> Path:
        """Finish the file and give it its final name; returns that path."""
        if self.closed:
            return self.path
        self._finish()
        return self._move(self.final_path)

    def abort(self, reason: str) -> Path:
        """Record ``reason`` as a fault, finish, and keep the file as ``NAME.failed.mcap``."""
        if self.closed:
            return self.path
        try:
            self.log_event("run_failed", reason, level=LEVEL_ERROR)
            self._finish()
        except Exception:  # the writer itself failed: leave the .part file for recover
            log.exception("could not finish %s", self.part_path)
            self.closed = True
            if self._thread is not None and self._thread.is_alive():
                self._queue.put(None)
            return self.part_path
        return self._move(failed_path_for(self.final_path))

    def __enter__(self) -> "RunWriter":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        else:
            reason = f"{exc_type.__name__}: {exc}" if str(exc) else exc_type.__name__
            where = self.abort(reason)
            log.error("run failed (%s); partial run kept as %s", reason, where)


# ----------------------------------------------------------------------------- reader


@dataclass(frozen=True)
class RunMessage:
    topic: str
    log_time_ns: int
    data: dict


@dataclass(frozen=True)
class Frame:
    index: int              # position on its topic, from 0
    log_time_ns: int
    image: np.ndarray | None  # None when the message could not be decoded
    problem: str = ""


def _decode_metadata(values: dict[str, str]) -> dict:
    out = {}
    for k, v in values.items():
        try:
            out[k] = json.loads(v)
        except ValueError:
            out[k] = v           # written by someone else: keep the raw string
    return out


@dataclass
class _ScanState:
    schemas: dict = field(default_factory=dict)
    channels: dict = field(default_factory=dict)
    metadata: dict = field(default_factory=dict)
    header_profile: str | None = None
    complete: bool = False
    problem: str = ""
    messages: int = 0


class RunReader:
    """Read a run file by a linear scan (works on unfinished files too).

    ``metadata``, ``complete`` and ``problem`` are filled as the scan proceeds; use
    :meth:`scan` once and then the attributes, or :meth:`messages` for a stream.
    A file that is not MCAP, not an LMEE run, or of a newer format raises
    :class:`RunFileError` when opened.
    """

    def __init__(self, path):
        self.path = Path(path)
        if not self.path.is_file():
            raise RunFileError(f"{self.path}: no such run file")
        self.size = self.path.stat().st_size
        with open(self.path, "rb") as f:
            head = f.read(8)
        if head != b"\x89MCAP0\r\n":
            raise RunFileError(f"{self.path}: not an MCAP file (bad magic {head[:8]!r})")
        self._state = _ScanState()
        self._check_header()

    def _stream_reader(self, f):
        from mcap.stream_reader import StreamReader
        return StreamReader(f, validate_crcs=True, record_size_limit=max(self.size, 1024))

    def _check_header(self) -> None:
        from mcap.records import Header
        with open(self.path, "rb") as f:
            try:
                first = next(iter(self._stream_reader(f).records))
            except _READ_ERRORS as exc:
                raise RunFileError(f"{self.path}: unreadable MCAP header ({_describe(exc)})") from None
        if not isinstance(first, Header):
            raise RunFileError(f"{self.path}: MCAP file does not start with a header")
        if first.profile != PROFILE:
            raise RunFileError(f"{self.path}: not an LMEE run file (MCAP profile {first.profile!r}, "
                               f"expected {PROFILE!r})")
        self._state.header_profile = first.profile
        self.library = first.library

    @property
    def metadata(self) -> dict[str, dict]:
        return self._state.metadata

    @property
    def complete(self) -> bool:
        """True when the scan reached the footer (the file was finished)."""
        return self._state.complete

    @property
    def problem(self) -> str:
        """Why the scan ended early ('' when it did not)."""
        return self._state.problem

    @property
    def message_count(self) -> int:
        return self._state.messages

    def expected_counts(self) -> dict[str, int] | None:
        """Messages per topic from the summary of a finished file, else None (cheap)."""
        from mcap.reader import SeekingReader
        try:
            with open(self.path, "rb") as f:
                summary = SeekingReader(f, record_size_limit=max(self.size, 1024)).get_summary()
        except _READ_ERRORS:
            return None
        if summary is None or summary.statistics is None:
            return None
        counts = summary.statistics.channel_message_counts
        return {summary.channels[cid].topic: n for cid, n in counts.items() if cid in summary.channels}

    def records(self) -> Iterator[tuple[str, int, bytes, object]]:
        """Yield ``(topic, log_time_ns, raw_json_bytes, message_record)`` in file order.

        Stops quietly at a truncated tail (setting :attr:`problem`); raises
        :class:`RunFileError` on corruption followed by more data.
        """
        from mcap.exceptions import EndOfFile, RecordLengthLimitExceeded
        from mcap.records import Channel, DataEnd, Footer, Message, Metadata, Schema

        st = self._state = _ScanState(header_profile=self._state.header_profile)
        with open(self.path, "rb") as f, contextlib.closing(_prefetched(self._stream_reader(f).records)) as it:
            while True:
                try:
                    rec = next(it)
                except StopIteration:
                    st.complete = True
                    return
                except _READ_ERRORS as exc:
                    # A record running past the end of the file (its length exceeds what is
                    # left) is what a cut looks like; anything else is damage.
                    truncated = isinstance(exc, (EndOfFile, struct.error, EOFError, RecordLengthLimitExceeded))
                    st.problem = (f"{'truncated' if truncated else 'corrupt'} after {st.messages} "
                                  f"messages ({_describe(exc)})")
                    if not truncated:
                        raise RunFileError(f"{self.path}: {st.problem}") from None
                    return
                if isinstance(rec, Message):
                    ch = st.channels.get(rec.channel_id)
                    if ch is None:
                        raise RunFileError(f"{self.path}: message on unknown channel {rec.channel_id}")
                    st.messages += 1
                    yield ch.topic, rec.log_time, rec.data, rec
                elif isinstance(rec, Schema):
                    st.schemas[rec.id] = rec
                elif isinstance(rec, Channel):
                    st.channels[rec.id] = rec
                elif isinstance(rec, Metadata):
                    st.metadata[rec.name] = _decode_metadata(rec.metadata)
                    self._check_version(rec)
                elif isinstance(rec, (DataEnd, Footer)):
                    pass

    def _check_version(self, rec) -> None:
        if rec.name != "run":
            return
        version = self._state.metadata["run"].get("format_version")
        if isinstance(version, int) and version > FORMAT_VERSION:
            raise RunFileError(f"{self.path}: run format version {version} is newer than this lmee "
                               f"reads ({FORMAT_VERSION}); update lmee")

    def messages(self, topics: Iterable[str] | None = None) -> Iterator[RunMessage]:
        """Decoded messages (JSON → dict) on ``topics`` (all when None), in file order."""
        wanted = None if topics is None else set(topics)
        for topic, t, raw, _ in self.records():
            if wanted is not None and topic not in wanted:
                continue
            try:
                data = json.loads(raw)
            except ValueError as exc:
                raise RunFileError(f"{self.path}: message on {topic} at {t} ns is not JSON ({exc})") from None
            yield RunMessage(topic, t, data)

    def scan(self) -> "RunReader":
        """Read the whole file once (metadata, completeness); returns self."""
        for _ in self.records():
            pass
        return self


def _prefetched(records: Iterator, depth: int = 64) -> Iterator:
    """Run a record iterator in a background thread, ``depth`` records ahead.

    Chunk decompression (zstd) and CRC checks release the GIL, so on a multi-core
    machine they overlap with the consumer's work (decoding and measuring frames).
    Exceptions are re-raised in the consumer, in order; stopping early stops the thread.
    """
    import queue
    import threading

    q: queue.Queue = queue.Queue(maxsize=depth)
    stop = threading.Event()
    _END = object()

    def put(item) -> bool:
        while not stop.is_set():
            try:
                q.put(item, timeout=0.1)
                return True
            except queue.Full:
                continue
        return False

    def work():
        try:
            for rec in records:
                if not put((None, rec)):
                    return
            put((None, _END))
        except BaseException as exc:  # handed over to the consumer
            put((exc, None))

    t = threading.Thread(target=work, name="lmee-runfile-reader", daemon=True)
    t.start()
    try:
        while True:
            exc, rec = q.get()
            if exc is not None:
                raise exc
            if rec is _END:
                return
            yield rec
    finally:
        stop.set()
        t.join(timeout=5)


def _describe(exc: BaseException) -> str:
    text = str(exc).strip() or "unexpected end of data"
    return f"{type(exc).__name__}: {text}"


_READ_ERRORS = _read_errors()


# ----------------------------------------------------------------------------- recovery


@dataclass(frozen=True)
class RecoveryReport:
    kept_messages: int
    kept_metadata: int
    expected_messages: int | None   # from the file's own statistics, when it had them
    complete: bool                  # the input was a finished file
    lost_bytes: int                 # input bytes after the last complete record
    problem: str

    @property
    def lost_something(self) -> bool:
        """Bytes after the last complete record, or fewer messages than the file's statistics."""
        if self.lost_bytes > 0:
            return True
        return self.expected_messages is not None and self.kept_messages < self.expected_messages


def recover_run(src, dst) -> RecoveryReport:
    """Rewrite every complete message and metadata record of ``src`` into a new file ``dst``.

    Raises :class:`RunFileError` when nothing can be read (not MCAP, cut inside the
    header) and :class:`InputError` when ``dst`` exists. ``dst`` is written to a
    temporary name and appears only when finished.
    """
    from mcap.records import Channel, DataEnd, Footer, Header, Message, Metadata, Schema, Statistics
    from mcap.stream_reader import StreamReader
    from mcap.writer import CompressionType, Writer

    src, dst = Path(src), Path(dst)
    if not src.is_file():
        raise RunFileError(f"{src}: no such file")
    if dst.exists():
        raise InputError(f"{dst}: exists; recovery never overwrites a file")
    if src.resolve() == dst.resolve():
        raise InputError(f"{dst}: give a new name for the recovered file")
    size = src.stat().st_size
    records, problem, complete, good_end = [], "", False, 0
    with open(src, "rb") as f:
        reader = StreamReader(f, validate_crcs=True, record_size_limit=max(size, 1024))
        it = iter(reader.records)
        while True:
            try:
                rec = next(it)
            except StopIteration:
                complete = True
                good_end = f.tell()
                break
            except _READ_ERRORS as exc:
                problem = _describe(exc)
                break
            records.append(rec)
            good_end = f.tell()
    header = next((r for r in records if isinstance(r, Header)), None)
    if header is None:
        raise RunFileError(f"{src}: nothing could be read ({problem or 'no MCAP header'})")
    stats = next((r for r in records if isinstance(r, Statistics)), None)
    messages = [r for r in records if isinstance(r, Message)]
    metadata = [r for r in records if isinstance(r, Metadata)]
    if not messages and not metadata:
        raise RunFileError(f"{src}: nothing could be read ({problem or 'no messages'})")

    tmp = dst.with_name(f".{dst.name}.recovering")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
    try:
        with os.fdopen(fd, "wb") as out:
            w = Writer(out, compression=CompressionType.ZSTD)
            w.start(profile=header.profile, library=header.library)
            schema_ids, channel_ids = {}, {}
            schemas = {r.id: r for r in records if isinstance(r, Schema)}
            for rec in records:
                if isinstance(rec, Channel):
                    sid = 0
                    if rec.schema_id:
                        s = schemas.get(rec.schema_id)
                        if s is None:
                            continue
                        if s.id not in schema_ids:
                            schema_ids[s.id] = w.register_schema(s.name, s.encoding, s.data)
                        sid = schema_ids[s.id]
                    channel_ids[rec.id] = w.register_channel(rec.topic, rec.message_encoding, sid, rec.metadata)
                elif isinstance(rec, Message) and rec.channel_id in channel_ids:
                    w.add_message(channel_ids[rec.channel_id], rec.log_time, rec.data, rec.publish_time, rec.sequence)
                elif isinstance(rec, Metadata):
                    w.add_metadata(rec.name, rec.metadata)
                elif isinstance(rec, (DataEnd, Footer)):
                    pass
            w.finish()
            out.flush()
            os.fsync(out.fileno())
        os.link(tmp, dst)
    finally:
        tmp.unlink(missing_ok=True)
    kept = sum(1 for r in messages if r.channel_id in channel_ids)
    return RecoveryReport(kept, len(metadata), stats.message_count if stats else None, complete,
                          0 if complete else max(size - good_end, 0), problem)
