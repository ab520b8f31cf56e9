"""Archiving a finished run: the same file with its camera frames as lossless WebP (format v4).

A run's frames are mostly sensor noise. zstd on raw pixels (format v3) reaches their order-0
entropy at best; a coder that predicts each pixel from its neighbours goes below it, and
lossless WebP is the one Foxglove shows (``foxglove.CompressedImage``) that compresses these
frames most: ~127 against ~150 KiB a 640×480 frame, 29 % smaller than format v2 at the same
content. It costs ~40 ms a frame to encode and ~2.5 ms to decode (against ~0.3 ms for v3), so
it is for runs kept, not for runs being analysed: ``lmee archive`` writes it, every reader of
lmee reads it (:meth:`RunReader.image`).

The archive keeps every other record as it was — the same messages (bytes, log and publish
times, sequence numbers) in the same chunks, the same metadata between the same chunks —
except the ``run`` record's ``format_version`` (4) and its ``archived`` note. Each frame is
decoded again right after it is encoded and must give the source's pixels exactly; the
finished file is read back and must hold exactly the messages written (CRC-32 of each). Only
then does it appear under its name; the source is never changed.
"""

from __future__ import annotations

import io
import json
import stat
import time
from collections import deque
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from lmee.errors import InputError
from lmee.files import new_file
from lmee.runfile.reader import RunReader, copy_channel
from lmee.runfile.schema import (ARCHIVE_FORMAT_VERSION, CHUNK_SIZE, IMAGE_TOPICS, RunFileError, compressed_image_protobuf,
                                 compressed_image_schema, crc32, mcap_writer, stamp_ns)

__all__ = ["ArchiveReport", "archive_run", "webp_lossless", "WEBP_METHOD"]

#: libwebp's effort (0-6) for lossless WebP. On the simulated camera's frames: 0 gives 161 KiB
#: a frame in 20 ms, 1 127 KiB in 41 ms, 4 126 KiB in 69 ms, 6 122 KiB in 2 s (Pillow 13, libwebp
#: 1.6, one core); 1 is where the size stops paying for the time
WEBP_METHOD = 1
#: the formats an archive may be made from: v2 (JSON frames) and v3 (RawImage), whose log times
#: never decrease; v1's may, which v4 does not allow
SOURCE_VERSIONS = (2, 3)


def webp_lossless(gray: np.ndarray, method: int = WEBP_METHOD) -> bytes:
    """A uint8 (rows, cols) frame as a lossless WebP file (Pillow: libwebp with its effort
    ``method``, which OpenCV does not set). Decoded as grey (``cv2.IMREAD_GRAYSCALE``), it
    gives the same pixels: grey in, R = G = B stored."""
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(gray, dtype=np.uint8)).save(buf, format="WEBP", lossless=True,
                                                                       method=int(method), quality=10, exact=True)
    return buf.getvalue()


def _lossless_frame(gray: np.ndarray, method: int) -> bytes | None:
    """:func:`webp_lossless`, checked: None when the WebP file does not decode to ``gray``."""
    import cv2

    data = webp_lossless(gray, method)
    back = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_GRAYSCALE)
    return data if back is not None and np.array_equal(back, gray) else None


@dataclass(frozen=True)
class ArchiveReport:
    path: Path
    frames: int                  # on /camera/image (the calibration frame besides)
    messages: int
    source_bytes: int
    archive_bytes: int
    seconds: float

    @property
    def saved(self) -> float:
        """The fraction of the source's size the archive saves."""
        return 1.0 - self.archive_bytes / max(self.source_bytes, 1)


def archive_run(src, dst, threads: int = 2, method: int = WEBP_METHOD, progress=None) -> ArchiveReport:
    """Write ``dst``, the finished run ``src`` with its camera frames as lossless WebP (format v4).

    ``threads`` encode frames side by side (libwebp releases the GIL); ``progress(done, total)``
    is called per frame. Raises :class:`InputError` when ``dst`` exists (never overwritten) and
    :class:`RunFileError` when ``src`` is not a finished v2/v3 run, a frame cannot be decoded or
    does not survive the encoding, or the written file does not read back the same; then
    nothing is left at ``dst``.
    """
    src, dst = Path(src), Path(dst)
    t0 = time.perf_counter()
    if dst.exists():
        raise InputError(f"{dst}: exists; an archive never overwrites a file")
    if not dst.parent.is_dir():
        raise InputError(f"{dst}: the folder {dst.parent} does not exist")
    reader = RunReader(src)
    table = reader.chunk_table()
    if table is None:
        raise RunFileError(f"{src}: not a finished run file (no summary): finish or `lmee recover` it first")
    version = reader.metadata.get("run", {}).get("format_version")
    if version == ARCHIVE_FORMAT_VERSION:
        raise RunFileError(f"{src}: already archived (format version {version})")
    if version not in SOURCE_VERSIONS:
        raise RunFileError(f"{src}: format version {version!r} cannot be archived (only "
                           f"{', '.join(map(str, SOURCE_VERSIONS))}: in v1, log times may decrease)")
    total = sum(n for t, n in (reader.expected_counts() or {}).items() if t in IMAGE_TOPICS)
    threads = max(int(threads), 1)
    written: list[tuple[str, int, int, int]] = []          # topic, log time, sequence, CRC-32 of the data
    # written as .NAME.archiving (a killed archive's leftover is taken over), read back as every
    # reader reads it, then linked to its name
    with new_file(dst, "archiving", check=lambda tmp: _read_back(tmp, written, dst),
                  mode=stat.S_IMODE(src.stat().st_mode)) as out, \
            ThreadPoolExecutor(threads, thread_name_prefix="lmee-archive") as pool:
        arch = _ArchiveWriter(reader, out, version, method, written, progress, total)
        pending: deque = deque()                        # (a chunk's batch, its frames being encoded)
        in_flight = 0
        metadata = iter(table.metadata_records)
        next_meta = next(metadata, None)
        for ci, recs in reader.chunks_ahead(table.chunks, topics=None):
            batch = [(rec, topic, pool.submit(arch.encode, topic, t, bytes(raw)) if topic in IMAGE_TOPICS
                      else bytes(raw)) for topic, t, raw, rec in recs]
            while next_meta is not None and next_meta[0] < ci.chunk_start_offset:
                # a metadata record of the source before this chunk: after every chunk before it
                while pending:
                    in_flight -= arch.write(*pending.popleft())
                arch.add_metadata(next_meta[1])
                next_meta = next(metadata, None)
            n = sum(1 for _, topic, _ in batch if topic in IMAGE_TOPICS)
            pending.append((batch, n))
            in_flight += n
            while pending and in_flight > 4 * threads:
                in_flight -= arch.write(*pending.popleft())
        while pending:
            arch.write(*pending.popleft())
        while next_meta is not None:
            arch.add_metadata(next_meta[1])
            next_meta = next(metadata, None)
        arch.finish()
    return ArchiveReport(dst, arch.frames, len(written), src.stat().st_size, dst.stat().st_size,
                         time.perf_counter() - t0)


class _ArchiveWriter:
    """The archive's MCAP writer: the source's channels and schemas registered as first used
    (camera topics as ``foxglove.CompressedImage``), its metadata records copied (the ``run``
    record marked archived), frames encoded and checked, a source chunk's messages written
    as one chunk; ``written`` collects each message's (topic, log time, sequence, CRC-32)."""

    def __init__(self, reader: RunReader, out, version, method: int, written: list, progress, total: int):
        from lmee import __version__

        self.reader, self.version, self.method = reader, version, int(method)
        self.written, self.progress, self.total = written, progress, total
        self.w = mcap_writer(out, chunk_size=CHUNK_SIZE)
        self.w.start(profile=reader.profile, library=f"{reader.library}; archived by lmee {__version__}")
        self.channel_ids: dict[int, int] = {}
        self.schema_ids: dict[int, int] = {}
        self.image_sid = None                   # the CompressedImage schema's id, once registered
        self.frames = self.images = 0           # frames: /camera/image's; images: with the calibration frame

    def channel(self, cid: int) -> int:
        """The archive's channel id for the source's ``cid``, registered on first use."""
        if cid not in self.channel_ids:
            ch = self.reader.channels[cid]
            if ch.topic in IMAGE_TOPICS:
                if self.image_sid is None:
                    self.image_sid = self.w.register_schema("foxglove.CompressedImage", "protobuf",
                                                            compressed_image_schema())
                meta = {**ch.metadata, "lmee_format_version": str(ARCHIVE_FORMAT_VERSION)}
                self.channel_ids[cid] = self.w.register_channel(ch.topic, "protobuf", self.image_sid, meta)
            else:
                new = copy_channel(self.w, ch, self.reader.schemas, self.schema_ids)
                if new is None:
                    raise RunFileError(f"{self.reader.path}: channel {ch.topic} names schema {ch.schema_id}, "
                                       "which the file does not have; nothing archived")
                self.channel_ids[cid] = new
        return self.channel_ids[cid]

    def add_metadata(self, rec) -> None:
        from lmee import __version__
        from lmee.provenance import utc_iso

        values = dict(rec.metadata)
        if rec.name == "run":
            values["format_version"] = json.dumps(ARCHIVE_FORMAT_VERSION)
            values["archived"] = json.dumps({
                "source": self.reader.path.name, "source_format_version": self.version,
                "frames": "foxglove.CompressedImage webp, lossless", "webp_method": self.method,
                "lmee_version": __version__, "created_utc": utc_iso()}, sort_keys=True)
        self.w.add_metadata(rec.name, values)

    def encode(self, topic: str, t: int, raw) -> bytes:
        """A camera message as a CompressedImage with its frame as lossless WebP, checked to
        decode to the same pixels (runs in the encoding threads)."""
        src = self.reader.path
        try:
            head, img = self.reader.image(topic, raw)
        except (ValueError, KeyError, TypeError) as exc:
            raise RunFileError(f"{src}: the frame on {topic} logged at {t} ns cannot be decoded ({exc}); an "
                               "archive keeps every frame's pixels, so this run stays as it is") from None
        data = _lossless_frame(img, self.method)
        if data is None:
            raise RunFileError(f"{src}: the frame on {topic} logged at {t} ns does not decode from WebP to "
                               "the same pixels; nothing archived")
        return compressed_image_protobuf(data, "webp", stamp_ns(head, t), str(head.get("frame_id", "")))

    def write(self, batch, n_frames: int) -> int:
        """One source chunk's messages (frames waited for), ended as one chunk; returns
        ``n_frames``, the frames it held."""
        for rec, topic, item in batch:
            if hasattr(item, "result"):                   # a frame being encoded
                item = item.result()
                self.images += 1
                self.frames += topic == "/camera/image"
                if self.progress is not None:
                    self.progress(self.images, self.total or None)
            self.w.add_message(self.channel(rec.channel_id), rec.log_time, item, rec.publish_time, rec.sequence)
            self.written.append((topic, rec.log_time, rec.sequence, crc32(item)))
        self.w.flush()                                  # the source's chunk ends here: so does the archive's
        return n_frames

    def finish(self) -> None:
        self.w.finish()


def _read_back(path: Path, written: list, name: Path) -> None:
    """Read the written file as every reader does (summary, chunks, CRCs) and check it holds
    exactly the messages written, in order; RunFileError naming ``name`` otherwise."""
    reader = RunReader(path)
    table = reader.chunk_table()
    if table is None:
        raise RunFileError(f"{name}: the archive written has no summary; nothing archived")
    got = [(topic, t, rec.sequence, crc32(raw)) for topic, t, raw, rec in reader.chunk_records(table.chunks)]
    for k, (a, b) in enumerate(zip(got, written)):
        if a != b:
            raise RunFileError(f"{name}: message {k} reads back as {a[:3]}, written as {b[:3]}; nothing archived")
    if len(got) != len(written):
        raise RunFileError(f"{name}: the archive written reads back {len(got)} of {len(written)} messages; "
                           "nothing archived")
    if reader.metadata.get("run", {}).get("format_version") != ARCHIVE_FORMAT_VERSION:
        raise RunFileError(f"{name}: the archive written has no run record of format version "
                           f"{ARCHIVE_FORMAT_VERSION}; nothing archived")
