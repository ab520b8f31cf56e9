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
import os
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
    from lmee import __version__
    from lmee.provenance import utc_iso

    src, dst = Path(src), Path(dst)
    t0 = time.perf_counter()
    if dst.exists():
        raise InputError(f"{dst}: exists; an archive never overwrites a file")
    if not dst.parent.is_dir():
        raise InputError(f"{dst}: the folder {dst.parent} does not exist")
    reader = RunReader(src)
    plan = reader.chunk_plan()
    if plan is None:
        raise RunFileError(f"{src}: not a finished run file (no summary): finish or `lmee recover` it first")
    run = reader.metadata.get("run", {})
    version = run.get("format_version")
    if version == ARCHIVE_FORMAT_VERSION:
        raise RunFileError(f"{src}: already archived (format version {version})")
    if version not in SOURCE_VERSIONS:
        raise RunFileError(f"{src}: format version {version!r} cannot be archived (only "
                           f"{', '.join(map(str, SOURCE_VERSIONS))}: in v1, log times may decrease)")
    counts = reader.expected_counts() or {}
    total = sum(n for t, n in counts.items() if t in IMAGE_TOPICS)
    chunks, metadata = plan
    header_library = reader.library
    written: list[tuple[str, int, int, int]] = []          # topic, log time, sequence, CRC-32 of the data
    frames = images = 0                     # frames: /camera/image's; images: with the calibration frame
    # written as .NAME.archiving (a killed archive's leftover is taken over), read back as every
    # reader reads it, then linked to its name
    with new_file(dst, "archiving", check=lambda tmp: _read_back(tmp, written, dst),
                  mode=stat.S_IMODE(src.stat().st_mode)) as out, \
            ThreadPoolExecutor(max(int(threads), 1), thread_name_prefix="lmee-archive") as pool:
        w = mcap_writer(out, chunk_size=CHUNK_SIZE)
        w.start(profile=reader._state.header_profile, library=f"{header_library}; archived by lmee {__version__}")
        state = reader._state
        channel_ids: dict[int, int] = {}
        schema_ids: dict[int, int] = {}
        image_sid = None                        # the CompressedImage schema's id, once registered

        def channel(cid: int) -> int:
            nonlocal image_sid
            if cid not in channel_ids:
                ch = state.channels[cid]
                if ch.topic in IMAGE_TOPICS:
                    if image_sid is None:
                        image_sid = w.register_schema("foxglove.CompressedImage", "protobuf",
                                                      compressed_image_schema())
                    meta = {**ch.metadata, "lmee_format_version": str(ARCHIVE_FORMAT_VERSION)}
                    channel_ids[cid] = w.register_channel(ch.topic, "protobuf", image_sid, meta)
                else:
                    new = copy_channel(w, ch, state.schemas, schema_ids)
                    if new is None:
                        raise RunFileError(f"{src}: channel {ch.topic} names schema {ch.schema_id}, which the "
                                           "file does not have; nothing archived")
                    channel_ids[cid] = new
            return channel_ids[cid]

        def add_metadata(rec) -> None:
            values = dict(rec.metadata)
            if rec.name == "run":
                values["format_version"] = json.dumps(ARCHIVE_FORMAT_VERSION)
                values["archived"] = json.dumps({
                    "source": src.name, "source_format_version": version, "frames": "foxglove.CompressedImage webp, lossless",
                    "webp_method": int(method), "lmee_version": __version__, "created_utc": utc_iso()}, sort_keys=True)
            w.add_metadata(rec.name, values)

        def encode(topic: str, t: int, raw) -> bytes:
            try:
                head, img = reader.image(topic, raw)
            except (ValueError, KeyError, TypeError) as exc:
                raise RunFileError(f"{src}: the frame on {topic} logged at {t} ns cannot be decoded ({exc}); an "
                                   "archive keeps every frame's pixels, so this run stays as it is") from None
            data = _lossless_frame(img, method)
            if data is None:
                raise RunFileError(f"{src}: the frame on {topic} logged at {t} ns does not decode from WebP to "
                                   "the same pixels; nothing archived")
            return compressed_image_protobuf(data, "webp", stamp_ns(head, t), str(head.get("frame_id", "")))

        def write(batch) -> None:
            nonlocal frames, images
            for rec, topic, item in batch:
                if hasattr(item, "result"):                   # a frame being encoded
                    item = item.result()
                    images += 1
                    frames += topic == "/camera/image"
                    if progress is not None:
                        progress(images, total or None)
                w.add_message(channel(rec.channel_id), rec.log_time, item, rec.publish_time, rec.sequence)
                written.append((topic, rec.log_time, rec.sequence, crc32(item)))
            w.flush()                                   # the source's chunk ends here: so does the archive's

        pending: deque = deque()                        # (a chunk's batch, its frames being encoded)
        in_flight = 0

        def write_oldest() -> None:
            nonlocal in_flight
            batch, n = pending.popleft()
            write(batch)
            in_flight -= n
        meta_iter = iter(metadata)
        next_meta = next(meta_iter, None)
        for ci, recs in reader.chunks_ahead(chunks, topics=None):
            batch = [(rec, topic, pool.submit(encode, topic, t, bytes(raw)) if topic in IMAGE_TOPICS
                      else bytes(raw)) for topic, t, raw, rec in recs]
            while next_meta is not None and next_meta[0] < ci.chunk_start_offset:
                # a metadata record of the source before this chunk: after every chunk before it
                while pending:
                    write_oldest()
                add_metadata(next_meta[1])
                next_meta = next(meta_iter, None)
            n = sum(1 for _, topic, _ in batch if topic in IMAGE_TOPICS)
            pending.append((batch, n))
            in_flight += n
            while pending and in_flight > 4 * max(int(threads), 1):
                write_oldest()
        while pending:
            write_oldest()
        while next_meta is not None:
            add_metadata(next_meta[1])
            next_meta = next(meta_iter, None)
        w.finish()
    return ArchiveReport(dst, frames, len(written), src.stat().st_size, dst.stat().st_size, time.perf_counter() - t0)


def _read_back(path: Path, written: list, name: Path) -> None:
    """Read the written file as every reader does (summary, chunks, CRCs) and check it holds
    exactly the messages written, in order; RunFileError naming ``name`` otherwise."""
    reader = RunReader(path)
    plan = reader.chunk_plan()
    if plan is None:
        raise RunFileError(f"{name}: the archive written has no summary; nothing archived")
    got = [(topic, t, rec.sequence, crc32(raw)) for topic, t, raw, rec in reader.chunk_records(plan[0])]
    for k, (a, b) in enumerate(zip(got, written)):
        if a != b:
            raise RunFileError(f"{name}: message {k} reads back as {a[:3]}, written as {b[:3]}; nothing archived")
    if len(got) != len(written):
        raise RunFileError(f"{name}: the archive written reads back {len(got)} of {len(written)} messages; "
                           "nothing archived")
    if reader.metadata.get("run", {}).get("format_version") != ARCHIVE_FORMAT_VERSION:
        raise RunFileError(f"{name}: the archive written has no run record of format version "
                           f"{ARCHIVE_FORMAT_VERSION}; nothing archived")
