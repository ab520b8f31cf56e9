"""The ``lmee-run`` format: topics and their JSON Schemas, file names, the image codec,
and the errors a reader raises (format documented in ``docs/runfile.md``)."""

from __future__ import annotations

import json
import os
import struct
from pathlib import Path
from typing import Iterable

import numpy as np
try:  # CRC-32 (zlib's polynomial, as MCAP's CRCs) by zlib-ng's SIMD code: the same value for
    # the same bytes, ~10x zlib's speed (11 against 111 us a 300 KB frame)
    from zlib_ng.zlib_ng import crc32
except ImportError:  # pragma: no cover
    from zlib import crc32

from lmee.errors import InputError

try:  # SIMD base64: ~14x faster than the standard library on a 640x480 frame
    from pybase64 import b64decode as _b64decode, b64encode as _b64encode
except ImportError:  # pragma: no cover
    from base64 import b64decode as _b64decode, b64encode as _b64encode

__all__ = ["FORMAT_VERSION", "ARCHIVE_FORMAT_VERSION", "NEWEST_FORMAT_VERSION", "LOSSLESS_IMAGE_FORMATS",
           "compressed_image_schema", "compressed_image_protobuf", "image_from_compressed", "PROFILE", "CHUNK_SIZE", "SCHEMAS", "TOPICS", "IMAGE_TOPICS", "METADATA_NAMES",
           "RunFileError", "crc32", "fast_mcap_crcs", "mcap_writer", "final_path_for", "part_path_for", "failed_path_for", "kept_failed_for", "image_json", "image_protobuf",
           "raw_image_schema", "image_from_message", "image_from_json", "image_from_protobuf", "stamp_ns",
           "LEVEL_INFO", "LEVEL_WARNING", "LEVEL_ERROR"]

#: the version a recording writes. 3: camera frames as protobuf ``foxglove.RawImage`` (binary
#: pixels); 2: JSON with base64
FORMAT_VERSION = 3
#: the version ``lmee archive`` writes: a v2 or v3 run whose camera frames are protobuf
#: ``foxglove.CompressedImage``, lossless WebP (every other record as recorded)
ARCHIVE_FORMAT_VERSION = 4
#: the newest version this lmee reads
NEWEST_FORMAT_VERSION = ARCHIVE_FORMAT_VERSION
#: the ``format`` values of a ``foxglove.CompressedImage`` frame this lmee decodes: lossless only
#: (a JPEG frame would not have the pixels the camera gave)
LOSSLESS_IMAGE_FORMATS = ("webp", "png")
PROFILE = "lmee-run"
CHUNK_SIZE = 1 << 20
#: zstd level of a run file's chunks. Camera frames are mostly sensor noise, for which level 1
#: is both smaller than zstandard's default 3 (2 % on a paper-step run) and cheaper: 3x
#: less CPU to compress while recording, 1.6x faster to decompress (benchmarks/runfile.py)
CHUNK_ZSTD_LEVEL = 1


class _FastCrcZlib:
    """zlib as mcap's modules see it, with :func:`crc32` for its ``crc32``."""

    crc32 = staticmethod(crc32)

    def __getattr__(self, name):
        import zlib
        return getattr(zlib, name)


def fast_mcap_crcs() -> None:
    """Let mcap's reader and writer compute their CRCs with :func:`crc32` (the same values;
    a chunk's CRC was 1/3 of reading it). Idempotent; run by :func:`mcap_writer` and
    :class:`lmee.runfile.RunReader`."""
    import mcap.data_stream
    import mcap.records
    import mcap.stream_reader
    import mcap.writer

    for mod in (mcap.data_stream, mcap.records, mcap.stream_reader, mcap.writer):
        if not isinstance(mod.zlib, _FastCrcZlib):
            mod.zlib = _FastCrcZlib()


def mcap_writer(stream, chunk_size: int = CHUNK_SIZE, level: int = CHUNK_ZSTD_LEVEL):
    """An ``mcap.writer.Writer`` whose zstd chunks are compressed at ``level`` (mcap 1.6
    compresses at zstandard's default and has no setting for it), its CRCs by :func:`crc32`."""
    from mcap.writer import CompressionType

    global _LEVEL_WRITER
    fast_mcap_crcs()
    if _LEVEL_WRITER is None:
        _LEVEL_WRITER = _level_writer_class()
    w = _LEVEL_WRITER(stream, chunk_size=chunk_size, compression=CompressionType.ZSTD)
    w.zstd_level = level
    return w


_LEVEL_WRITER = None


def _level_writer_class():
    """The writer class of :func:`mcap_writer`. mcap.writer compresses a chunk with
    ``zstandard.compress`` in its private ``__finalize_chunk``: the class overrides that to
    set the level for the call (a context variable, so other threads and other writers are
    untouched), and mcap.writer's ``zstandard`` becomes a stand-in whose ``compress`` reads
    it (and is zstandard's own when no level is set)."""
    import contextvars

    import mcap.writer
    import zstandard

    level = contextvars.ContextVar("lmee_mcap_zstd_level", default=None)

    class _Zstd:
        def __getattr__(self, name):
            return getattr(zstandard, name)

        @staticmethod
        def compress(data, *args):
            lv = level.get()
            if lv is None or args:
                return zstandard.compress(data, *args)
            return zstandard.ZstdCompressor(level=lv).compress(data)

    mcap.writer.zstandard = _Zstd()

    class _LevelWriter(mcap.writer.Writer):
        zstd_level: int | None = None

        def _Writer__finalize_chunk(self):
            token = level.set(self.zstd_level)
            try:
                return mcap.writer.Writer._Writer__finalize_chunk(self)
            finally:
                level.reset(token)

    return _LevelWriter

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

#: topic → JSON Schema of its messages (format versions 1 and 2: the same; the image topics,
#: :data:`IMAGE_TOPICS`, are protobuf ``foxglove.RawImage`` in version 3 and
#: ``foxglove.CompressedImage`` in an archive, version 4).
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
        "file": {"type": "string", "description": "source file that raised the event (foxglove.Log)"},
        "line": {"type": "integer", "minimum": 0, "description": "its line (foxglove.Log)"},
        "kind": {"type": "string", "description": "op_start, op_end, run_start, run_end, fault, ..."},
        **_OP,
        "node": {"type": "integer", "description": "CANopen node id a fault concerns"},
    }, ["level", "message", "kind"]),
    "/sim/truth": _schema("lmee.SimTruth", "Simulated rig only: the twin's true object pose", {
        "x_mm": {"type": "number"}, "y_mm": {"type": "number"}, "theta_obj_deg": {"type": "number"},
    }, ["x_mm", "y_mm", "theta_obj_deg"]),
}
TOPICS = tuple(SCHEMAS)
#: the image topics: protobuf ``foxglove.RawImage`` in format v3, ``foxglove.CompressedImage`` (lossless WebP)
#: in an archive (v4); JSON RawImage before v3
IMAGE_TOPICS = ("/camera/image", "/camera/calibration_image")
METADATA_NAMES = ("run", "rig", "hand", "calibration")
LEVEL_INFO, LEVEL_WARNING, LEVEL_ERROR = 2, 3, 4

# Everything the python reader may raise on a cut or damaged file.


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


def kept_failed_for(path, since_ns: int = 0) -> Path | None:
    """The failed run a writer kept for ``path`` most recently (``NAME.failed.mcap`` or
    ``NAME.failed-N.mcap``, the newest by mtime, written at or after ``since_ns``), or None:
    :func:`failed_path_for` names the *next* free one, so it cannot say where a failure was
    just kept."""
    p = final_path_for(path)
    stem = p.name[: -len(".mcap")] if p.name.endswith(".mcap") else p.name
    found = [q for q in p.parent.glob(f"{stem}.failed*.mcap")
             if (q.name == f"{stem}.failed.mcap" or q.name[len(stem) + len(".failed-"):-len(".mcap")].isdigit())
             and q.stat().st_mtime_ns >= since_ns]
    return max(found, key=lambda q: q.stat().st_mtime_ns) if found else None


def _stamp(t_ns: int) -> dict:
    return {"sec": int(t_ns // 1_000_000_000), "nsec": int(t_ns % 1_000_000_000)}


def stamp_ns(message: dict, default: int) -> int:
    """A message's own time, its ``timestamp`` {sec, nsec} in ns (the exposure's start for a
    frame), else ``default`` (its log time). In format v1 the two are equal; in v2 the log
    time is when the message was written, which for a frame is after its exposure."""
    ts = message.get("timestamp")
    try:
        return int(ts["sec"]) * 1_000_000_000 + int(ts["nsec"])
    except (TypeError, KeyError, ValueError):
        return int(default)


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


def raw_image_schema() -> bytes:
    """The official protobuf schema of ``foxglove.RawImage`` (a FileDescriptorSet, from the
    Foxglove SDK): the schema record of a v3 file's image channels."""
    from foxglove.messages import RawImage

    return RawImage.get_schema().data


def image_protobuf(gray: np.ndarray | None, t_ns: int, frame_id: str = "camera", **fields) -> bytes:
    """A ``foxglove.RawImage`` mono8 message in protobuf (format v3) for a uint8 (rows, cols)
    frame, encoded by the Foxglove SDK. ``gray=None``: a message of ``fields`` only (width,
    height, step, encoding, data) — what a broken camera may send."""
    from foxglove.messages import RawImage, Timestamp

    sec, nsec = divmod(int(t_ns), 1_000_000_000)
    if gray is not None:
        gray = np.ascontiguousarray(gray, dtype=np.uint8)
        if gray.ndim != 2:
            raise ValueError(f"image must be 2-D mono8, got shape {gray.shape}")
        rows, cols = gray.shape
        fields = {"width": cols, "height": rows, "encoding": "mono8", "step": cols, "data": gray.tobytes()}
    data = fields.get("data", b"")
    return RawImage(timestamp=Timestamp(sec, nsec), frame_id=frame_id, width=int(fields.get("width", 0)),
                    height=int(fields.get("height", 0)), encoding=str(fields.get("encoding", "")),
                    step=int(fields.get("step", 0)),
                    data=data.encode() if isinstance(data, str) else bytes(data)).encode()


_PROTO_CLASSES: dict[tuple[bytes, str], type] = {}


def _message_class(schema_data: bytes, name: str):
    """The protobuf message class of ``name`` (e.g. ``foxglove.RawImage``) from a file's own
    schema record (a FileDescriptorSet), built once per schema."""
    cls = _PROTO_CLASSES.get((schema_data, name))
    if cls is None:
        from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

        pool = descriptor_pool.DescriptorPool()
        for f in descriptor_pb2.FileDescriptorSet.FromString(schema_data).file:
            pool.Add(f)
        cls = _PROTO_CLASSES[(schema_data, name)] = message_factory.GetMessageClass(pool.FindMessageTypeByName(name))
    return cls


def _raw_image_class(schema_data: bytes):
    """The protobuf message class of ``foxglove.RawImage`` from a file's own schema record."""
    return _message_class(schema_data, "foxglove.RawImage")


def compressed_image_schema() -> bytes:
    """The official protobuf schema of ``foxglove.CompressedImage`` (a FileDescriptorSet, from
    the Foxglove SDK): the schema record of an archived run's (v4) image channels."""
    from foxglove.messages import CompressedImage

    return CompressedImage.get_schema().data


def compressed_image_protobuf(data: bytes, fmt: str, t_ns: int, frame_id: str = "camera") -> bytes:
    """A ``foxglove.CompressedImage`` message in protobuf (format v4), encoded by the Foxglove
    SDK: ``data`` the image file's bytes, ``fmt`` its format (``webp``)."""
    from foxglove.messages import CompressedImage, Timestamp

    sec, nsec = divmod(int(t_ns), 1_000_000_000)
    return CompressedImage(timestamp=Timestamp(sec, nsec), frame_id=frame_id, data=bytes(data), format=fmt).encode()


def image_from_compressed(raw, schema_data: bytes | None = None) -> tuple[dict, np.ndarray]:
    """Decode a protobuf ``foxglove.CompressedImage`` frame (format v4, lossless WebP or PNG)
    with the file's own schema (default: the SDK's) and OpenCV. Returns ``(fields, image)`` as
    :func:`image_from_protobuf` does (``width``, ``height``, ``encoding`` = mono8 and ``step``
    from the decoded image, ``format`` besides); raises ValueError on a bad message, a format
    that is not lossless, or data that does not decode."""
    import cv2
    from google.protobuf.message import DecodeError

    cls = _message_class(schema_data or compressed_image_schema(), "foxglove.CompressedImage")
    try:
        msg = cls.FromString(bytes(raw))
    except DecodeError as exc:
        raise ValueError(f"not a protobuf foxglove.CompressedImage ({exc})") from None
    if msg.format not in LOSSLESS_IMAGE_FORMATS:
        raise ValueError(f"image format {msg.format!r} is not one lmee reads ({', '.join(LOSSLESS_IMAGE_FORMATS)}: "
                         "lossless)")
    img = cv2.imdecode(np.frombuffer(msg.data, np.uint8), cv2.IMREAD_GRAYSCALE) if msg.data else None
    if img is None:
        raise ValueError(f"{msg.format} image data ({len(msg.data)} bytes) does not decode")
    rows, cols = img.shape
    head = {"timestamp": {"sec": int(msg.timestamp.seconds), "nsec": int(msg.timestamp.nanos)},
            "frame_id": msg.frame_id, "width": cols, "height": rows, "encoding": "mono8", "step": cols,
            "format": msg.format}
    return head, img


def image_from_protobuf(raw: bytes, schema_data: bytes | None = None) -> tuple[dict, np.ndarray]:
    """Decode a protobuf ``foxglove.RawImage`` (format v3) with the protobuf runtime and the
    file's own schema (default: the SDK's). Returns ``(fields without data, image)`` like
    :func:`image_from_json`; raises ValueError on a bad message."""
    from google.protobuf.message import DecodeError

    cls = _raw_image_class(schema_data or raw_image_schema())
    fast = _raw_image_wire(raw, cls)
    if fast is not None:
        head, (start, n) = fast
        return head, image_from_message({**head, "data": memoryview(raw)[start:start + n]})
    try:
        msg = cls.FromString(raw)
    except DecodeError as exc:
        raise ValueError(f"not a protobuf foxglove.RawImage ({exc})") from None
    head = {"timestamp": {"sec": int(msg.timestamp.seconds), "nsec": int(msg.timestamp.nanos)},
            "frame_id": msg.frame_id, "width": int(msg.width), "height": int(msg.height),
            "encoding": msg.encoding, "step": int(msg.step)}
    return head, image_from_message({**head, "data": msg.data})


_WIRE_PLANS: dict = {}
#: descriptor field type -> the wire type it must arrive in, and how it reads
_WIRE_TYPES = {7: (5, "fixed32"), 13: (0, "uint"), 3: (0, "int64"), 5: (0, "int32"), 9: (2, "str"),
               12: (2, "bytes"), 11: (2, "msg")}


def _wire_plan(cls):
    """RawImage's fields as the file's schema numbers them: ``{number: (name, wire type, kind)}``
    and the same for its timestamp; None when a field is of a type this reader does not take."""
    plan = _WIRE_PLANS.get(cls)
    if plan is None:
        def fields(desc):
            out = {}
            for f in desc.fields:
                if f.type not in _WIRE_TYPES:
                    return None
                out[f.number] = (f.name, *_WIRE_TYPES[f.type])
            return out
        d = cls.DESCRIPTOR
        ts = d.fields_by_name.get("timestamp")
        top = fields(d)
        stamp = fields(ts.message_type) if ts is not None and ts.message_type is not None else None
        needed = {"width", "height", "encoding", "step", "data", "frame_id", "timestamp"}
        ok = (top is not None and stamp is not None and needed <= {v[0] for v in top.values()}
              and {"seconds", "nanos"} <= {v[0] for v in stamp.values()})
        plan = _WIRE_PLANS[cls] = (top, stamp) if ok else False
    return plan or None


def _varint(buf, pos: int, end: int):
    """A protobuf varint at ``buf[pos]``: ``(value, next position)``, or None if cut or too long."""
    v, shift = 0, 0
    while pos < end and shift <= 63:
        b = buf[pos]
        pos += 1
        v |= (b & 0x7F) << shift
        if b < 0x80:
            return v, pos
        shift += 7
    return None


def _wire_read(buf, pos: int, end: int, fields: dict, out: dict) -> bool:
    """Read protobuf fields of ``buf[pos:end]`` into ``out`` by ``fields``; False when anything
    is not as the plan expects (the caller falls back to the protobuf runtime)."""
    while pos < end:
        tag = _varint(buf, pos, end)
        if tag is None:
            return False
        key, pos = tag
        number, wire = key >> 3, key & 7
        if wire == 0 or wire == 2:
            got = _varint(buf, pos, end)
            if got is None:
                return False
            val, pos = got
            if wire == 2:
                if pos + val > end:
                    return False
                val, pos = (pos, val), pos + val
        elif wire == 5 or wire == 1:
            n = 4 if wire == 5 else 8
            if pos + n > end:
                return False
            val, pos = int.from_bytes(buf[pos:pos + n], "little"), pos + n
        else:
            return False                              # groups: not in this schema
        spec = fields.get(number)
        if spec is None:
            continue                                  # an unknown field, skipped as protobuf does
        name, want, kind = spec
        if wire != want:
            return False
        if kind == "int64" or kind == "int32":
            val = val - (1 << 64) if val >= 1 << 63 else val
            if kind == "int32":
                val = ((val + (1 << 31)) % (1 << 32)) - (1 << 31)
        elif kind == "str":
            try:
                val = bytes(buf[val[0]:val[0] + val[1]]).decode("utf-8")
            except UnicodeDecodeError:
                return False
        elif kind == "msg" and name in out:
            return False                              # a repeated sub-message merges: the runtime's job
        out[name] = val
    return pos == end


def _raw_image_wire(raw, cls):
    """A protobuf ``foxglove.RawImage`` read straight from its wire format, by the field numbers
    and types of the file's own schema: ``(fields without data, (offset, length) of data)``, the
    pixels not copied; None when the message is anything but plain (the caller then uses the
    protobuf runtime, which gives the same fields: tested)."""
    plan = _wire_plan(cls)
    if plan is None:
        return None
    top, stamp = plan
    f: dict = {}
    if not _wire_read(raw, 0, len(raw), top, f):
        return None
    t = {}
    if "timestamp" in f and not _wire_read(raw, f["timestamp"][0], sum(f["timestamp"]), stamp, t):
        return None
    head = {"timestamp": {"sec": int(t.get("seconds", 0)), "nsec": int(t.get("nanos", 0))},
            "frame_id": f.get("frame_id", ""), "width": int(f.get("width", 0)), "height": int(f.get("height", 0)),
            "encoding": f.get("encoding", ""), "step": int(f.get("step", 0))}
    return head, f.get("data", (0, 0))


def image_from_message(msg: dict) -> np.ndarray:
    """The uint8 frame of a RawImage mono8 message (a bad message raises ValueError): ``data``
    base64 (JSON, format v1–v2) or the raw pixels (protobuf, v3: bytes of exactly step × height)."""
    if msg.get("encoding") != "mono8":
        raise ValueError(f"image encoding {msg.get('encoding')!r} is not mono8")
    w, h, step = int(msg["width"]), int(msg["height"]), int(msg["step"])
    data = msg["data"]
    if isinstance(data, (bytes, bytearray, memoryview)) and len(data) == step * h and step * h > 0:
        raw = data                      # raw pixels (a base64 text is never as long as its bytes)
    elif not isinstance(data, (str, bytes, bytearray, memoryview)):
        raise ValueError(f"image data is a {type(data).__name__}, not bytes (a damaged schema?)")
    else:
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



def _describe(exc: BaseException) -> str:
    text = str(exc).strip() or "unexpected end of data"
    return f"{type(exc).__name__}: {text}"


_READ_ERRORS = _read_errors()
