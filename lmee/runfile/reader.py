"""Reading a run by a linear scan (unfinished files too), and recovering a broken one
from the same scan."""

from __future__ import annotations

import bisect
import contextlib
import json
import os
import struct
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, Iterator

from lmee.files import new_file
from lmee.errors import InputError
from lmee.runfile.schema import (_READ_ERRORS, NEWEST_FORMAT_VERSION, PROFILE, RunFileError, _describe, crc32,
                                 fast_mcap_crcs, image_from_compressed, image_from_json, image_from_protobuf,
                                 mcap_writer, stamp_ns)

__all__ = ["RunReader", "RunMessage", "ChunkTable", "RecoveryReport", "recover_run", "truth_table"]

@dataclass(frozen=True)
class RunMessage:
    topic: str
    log_time_ns: int
    data: dict

    @property
    def t_ns(self) -> int:
        """The message's own time (its ``timestamp``; the log time when it has none)."""
        return stamp_ns(self.data, self.log_time_ns)


def truth_table(reader: "RunReader"):
    """The simulated rig's ``/sim/truth`` as a DataFrame: t_ns, x_mm, y_mm, theta_obj_deg."""
    import pandas as pd

    msgs = (RunMessage(t, lt, json.loads(raw)) for t, lt, raw, _, _ in reader.walk(["/sim/truth"]))
    rows = [{"t_ns": m.t_ns, "x_mm": m.data["x_mm"], "y_mm": m.data["y_mm"],
             "theta_obj_deg": m.data["theta_obj_deg"]} for m in msgs]
    return pd.DataFrame(rows, columns=["t_ns", "x_mm", "y_mm", "theta_obj_deg"])


@dataclass(frozen=True)
class ChunkTable:
    """Where a finished run's parts are, from its summary (:meth:`RunReader.chunk_table`): its
    chunks in file order (mcap ``ChunkIndex`` records) and its metadata records with their
    offsets, in file order, for reading parts of the file on their own."""
    chunks: list
    metadata_records: list                   # (offset, mcap Metadata record)
    _known: list = field(default_factory=lambda: [{}], repr=False, compare=False)

    def metadata_at(self, offset: int) -> dict:
        """The run's metadata as a linear scan has read it at ``offset`` (the records before it),
        each record decoded once; the same dict for offsets with no record between them."""
        k = bisect.bisect_left([o for o, _ in self.metadata_records], offset)
        while len(self._known) <= k:
            rec = self.metadata_records[len(self._known) - 1][1]
            self._known.append({**self._known[-1], rec.name: _decode_metadata(rec.metadata)})
        return self._known[k]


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
    by_topic: dict = field(default_factory=dict)
    metadata: dict = field(default_factory=dict)
    header_profile: str | None = None
    complete: bool = False
    problem: str = ""
    truncated: bool = False
    messages: int = 0
    good_end: int = 0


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
        fast_mcap_crcs()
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

    @property
    def profile(self) -> str | None:
        """The MCAP header's profile (``lmee``)."""
        return self._state.header_profile

    @property
    def channels(self) -> dict:
        """The channels read so far (id → mcap ``Channel``): all of them after
        :meth:`chunk_table` of a finished file or a whole scan."""
        return self._state.channels

    @property
    def schemas(self) -> dict:
        """The schemas read so far (id → mcap ``Schema``), as :attr:`channels`."""
        return self._state.schemas

    def expected_counts(self) -> dict[str, int] | None:
        """Messages per topic from the summary of a finished file, else None (cheap)."""
        try:
            summary = self._summary()
        except _READ_ERRORS:
            return None
        if summary is None or summary.statistics is None:
            return None
        counts = summary.statistics.channel_message_counts
        return {summary.channels[cid].topic: n for cid, n in counts.items() if cid in summary.channels}

    def _summary(self):
        """The file's summary section (mcap's ``Summary``; None without one), read once for
        the file as it is now (its size and modification time)."""
        from mcap.reader import SeekingReader

        st = os.stat(self.path)
        key = (st.st_size, st.st_mtime_ns)
        if getattr(self, "_summary_of", (None,))[0] != key:
            with open(self.path, "rb") as f:
                self._summary_of = (key, SeekingReader(f, record_size_limit=max(st.st_size, 1024)).get_summary())
        return self._summary_of[1]

    def _scan(self, prefetch: bool = True) -> Iterator[object]:
        """Every complete MCAP record in file order. A cut or damaged tail ends the scan,
        setting :attr:`problem` (``truncated ...`` or ``corrupt ...``) and, when read without
        prefetch, ``good_end`` (the offset after the last complete record)."""
        from mcap.exceptions import EndOfFile, RecordLengthLimitExceeded
        from mcap.records import Message

        st = self._state = _ScanState(header_profile=self._state.header_profile)
        with open(self.path, "rb") as f:
            records = self._stream_reader(f).records
            it = _prefetched(records) if prefetch else iter(records)
            with contextlib.closing(it) if prefetch else contextlib.nullcontext():
                while True:
                    try:
                        rec = next(it)
                    except StopIteration:
                        st.complete = True
                        st.good_end = f.tell() if not prefetch else st.good_end
                        return
                    except _READ_ERRORS as exc:
                        # A record running past the end of the file (its length exceeds what is
                        # left) is what a cut looks like; anything else is damage.
                        st.truncated = isinstance(exc, (EndOfFile, struct.error, EOFError,
                                                        RecordLengthLimitExceeded))
                        st.problem = (f"{'truncated' if st.truncated else 'corrupt'} after {st.messages} "
                                      f"messages ({_describe(exc)})")
                        return
                    if not prefetch:
                        st.good_end = f.tell()
                    if isinstance(rec, Message):
                        st.messages += 1
                    yield rec

    def records(self) -> Iterator[tuple[str, int, bytes, object]]:
        """Yield ``(topic, log_time_ns, raw_json_bytes, message_record)`` in file order.

        Stops quietly at a truncated tail (setting :attr:`problem`); raises
        :class:`RunFileError` on corruption.
        """
        from mcap.records import Channel, Message, Metadata, Schema

        for rec in self._scan():
            st = self._state
            if isinstance(rec, Message):
                ch = st.channels.get(rec.channel_id)
                if ch is None:
                    raise RunFileError(f"{self.path}: message on unknown channel {rec.channel_id}")
                yield ch.topic, rec.log_time, rec.data, rec
            elif isinstance(rec, Schema):
                st.schemas[rec.id] = rec
            elif isinstance(rec, Channel):
                st.channels[rec.id] = st.by_topic[rec.topic] = rec
            elif isinstance(rec, Metadata):
                st.metadata[rec.name] = _decode_metadata(rec.metadata)
                self._check_version(rec)
        if self._state.problem and not self._state.truncated:
            raise RunFileError(f"{self.path}: {self._state.problem}")

    def _check_version(self, rec) -> None:
        if rec.name != "run":
            return
        version = self._state.metadata["run"].get("format_version")
        if isinstance(version, int) and version > NEWEST_FORMAT_VERSION:
            raise RunFileError(f"{self.path}: run format version {version} is newer than this lmee "
                               f"reads ({NEWEST_FORMAT_VERSION}); update lmee")

    def image(self, topic: str, raw: bytes):
        """A camera message of :meth:`records` (on ``topic``) as ``(fields without data, uint8
        image)``, whatever its format: protobuf ``foxglove.RawImage`` (v3, decoded with the
        file's own schema), protobuf ``foxglove.CompressedImage`` (v4, lossless WebP: an
        archived run) or JSON with base64 (v1–v2). A bad message raises ValueError."""
        ch = self._state.by_topic.get(topic)
        if ch is not None and ch.message_encoding == "protobuf":
            schema = self._state.schemas.get(ch.schema_id)
            if schema is not None and schema.name == "foxglove.CompressedImage":
                return image_from_compressed(raw, schema.data)
            return image_from_protobuf(raw, schema.data if schema is not None else None)
        return image_from_json(raw)

    def messages(self, topics: Iterable[str] | None = None) -> Iterator[RunMessage]:
        """Decoded messages on ``topics`` (all when None), in file order: JSON → dict; a
        protobuf camera frame (v3) → the same fields as a dict, ``data`` the raw pixels."""
        wanted = None if topics is None else set(topics)
        for topic, t, raw, rec in self.records():
            if wanted is not None and topic not in wanted:
                continue
            ch = self._state.channels.get(rec.channel_id)
            try:
                if ch.message_encoding == "protobuf":
                    head, img = self.image(topic, raw)
                    data = {**head, "data": img.tobytes() if img.size else b""}
                else:
                    data = json.loads(raw)
            except ValueError as exc:
                raise RunFileError(f"{self.path}: message on {topic} at {t} ns cannot be decoded as "
                                   f"{ch.message_encoding} ({exc})") from None
            yield RunMessage(topic, t, data)

    def chunk_table(self) -> ChunkTable | None:
        """For a finished file with a summary: its :class:`ChunkTable`, for reading parts of the
        file on their own (:meth:`chunk_records`; ``lmee extract --workers``). None when the
        file has no summary or chunk index (an unfinished file: :meth:`walk` and
        :meth:`records` read it). Fills the channels, schemas and metadata from the summary
        (and refuses a newer format)."""
        from mcap.data_stream import ReadDataStream
        from mcap.records import Metadata

        try:
            summary = self._summary()
            with open(self.path, "rb") as f:
                if summary is None or not summary.chunk_indexes or not _summary_intact(f, self.size):
                    return None                        # (a damaged summary: the linear scan decides)
                metadata = []
                for idx in summary.metadata_indexes:
                    f.seek(idx.offset + 1 + 8)                 # the opcode and the record's length
                    metadata.append((idx.offset, Metadata.read(ReadDataStream(f))))
        except _READ_ERRORS:
            return None
        st = self._state
        st.channels.update(summary.channels)
        st.by_topic.update({c.topic: c for c in summary.channels.values()})
        st.schemas.update(summary.schemas)
        metadata.sort(key=lambda m: m[0])
        for _, rec in metadata:                  # what a whole scan would have read
            st.metadata[rec.name] = _decode_metadata(rec.metadata)
            self._check_version(rec)
        st.complete = True
        return ChunkTable(sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset), metadata)

    def chunks_ahead(self, chunks, topics: Iterable[str] | None = None, ahead: int = 4):
        """Per chunk of ``chunks`` (a :class:`ChunkTable`'s), in order: ``(ChunkIndex, list of
        its records as chunk_records gives them)``, read up to ``ahead`` chunks ahead in a thread:
        decompression and CRCs release the GIL, so on two cores they overlap the caller's work."""
        def read():
            for ci in chunks:
                yield ci, list(self.chunk_records([ci], topics=topics))

        return _prefetched(read(), depth=ahead)

    def walk(self, topics: Iterable[str] | None = None) -> Iterator[tuple[str, int, bytes, object, dict]]:
        """Every message on ``topics`` (all when None) in file order, finished file or not, as
        ``(topic, log_time_ns, raw bytes, message record, the run's metadata known there)``.
        A finished file is read chunk by chunk (a thread reading ahead; with ``topics``, by the
        chunks' message indexes: the other messages are not parsed) and the metadata is
        :meth:`ChunkTable.metadata_at` each chunk; an unfinished one is scanned, the metadata
        the scan's own (one dict, filled as the scan reads records)."""
        table = self.chunk_table()
        if table is None:
            wanted = None if topics is None else set(topics)
            for topic, t, raw, rec in self.records():
                if wanted is None or topic in wanted:
                    yield topic, t, raw, rec, self._state.metadata
            return
        for ci, records in self.chunks_ahead(table.chunks, topics=topics):
            md = table.metadata_at(ci.chunk_start_offset)
            for topic, t, raw, rec in records:
                yield topic, t, raw, rec, md

    def channel_id(self, topic: str) -> int | None:
        """The id of ``topic``'s channel as read so far (None: not seen)."""
        ch = self._state.by_topic.get(topic)
        return None if ch is None else ch.id

    def chunk_records(self, chunks, topics: Iterable[str] | None = None) -> Iterator[tuple[str, int, bytes, object]]:
        """``(topic, log_time_ns, raw bytes, message record)`` of the given chunks (a
        :class:`ChunkTable`'s), in file order, CRCs checked; only ``topics`` when given (their
        messages found by the chunks' message indexes, the others not parsed; then a
        protobuf message's raw bytes are a memoryview into its chunk, not a copy: a camera
        frame is 300 KB). A damaged chunk raises :class:`RunFileError` naming the file."""
        from mcap.data_stream import ReadDataStream
        from mcap.stream_reader import breakup_chunk
        from mcap.records import Chunk, Message

        st = self._state
        names = None if topics is None else set(topics)
        wanted = None if names is None else {cid for cid, c in st.channels.items() if c.topic in names}
        binary = {cid for cid, c in st.channels.items() if c.message_encoding == "protobuf"}
        with open(self.path, "rb") as f:
            for ci in chunks:
                try:
                    f.seek(ci.chunk_start_offset + 1 + 8)
                    chunk = Chunk.read(ReadDataStream(f))
                    if wanted is None:
                        for rec in breakup_chunk(chunk, validate_crc=True):
                            if isinstance(rec, Message):
                                yield st.channels[rec.channel_id].topic, rec.log_time, rec.data, rec
                        continue
                    offsets = []
                    for cid, off in ci.message_index_offsets.items():
                        if cid in wanted:
                            offsets += [(o, t, cid) for t, o in _message_index(f, off, cid, self.size)]
                    data = _chunk_data(chunk)
                    view = memoryview(data)
                    for off, t, cid in sorted(offsets):
                        # the message indexes are outside the chunk's CRC: each must name a
                        # message of its channel at its time, or the chunk is read as damaged
                        rec = _message_at(data, off, view if cid in binary else None)
                        if rec.channel_id != cid or rec.log_time != t:
                            raise ValueError(f"the message index at offset {off} does not match its message")
                        yield st.channels[rec.channel_id].topic, rec.log_time, rec.data, rec
                except _READ_ERRORS as exc:
                    raise RunFileError(f"{self.path}: corrupt chunk at offset {ci.chunk_start_offset} "
                                       f"({_describe(exc)})") from None

    def frames(self, wanted, topic: str = "/camera/image") -> dict:
        """The ``wanted`` frames (indices among the topic's messages, in file order) as
        ``{index: uint8 image}``. A finished file reads only the chunks that hold them (found
        by the chunks' message indexes); an unfinished one is scanned."""
        wanted = set(int(k) for k in wanted)
        out: dict = {}
        table = self.chunk_table()
        if table is None:
            for k, (_, _, raw, _, _) in enumerate(self.walk([topic])):
                if k in wanted:
                    out[k] = self.image(topic, raw)[1].copy()
            return out
        ch = self._state.by_topic.get(topic)
        if ch is None:
            return out
        first, picks = 0, []
        with open(self.path, "rb") as f:
            for ci in table.chunks:
                off = ci.message_index_offsets.get(ch.id)
                n = 0
                if off is not None:
                    try:
                        n = len(_message_index(f, off, ch.id, self.size))
                    except _READ_ERRORS as exc:
                        raise RunFileError(f"{self.path}: corrupt message index of the chunk at offset "
                                           f"{ci.chunk_start_offset} ({_describe(exc)})") from None
                if any(first <= k < first + n for k in wanted):
                    picks.append((ci, first))
                first += n
        for ci, k in picks:
            for _, _, raw, _ in self.chunk_records([ci], topics=[topic]):
                if k in wanted:
                    out[k] = self.image(topic, raw)[1].copy()
                k += 1
        return out

    def verify(self, table: ChunkTable | None = None) -> str | None:
        """Why the file is not intact (None: it is): every chunk read and decompressed and its
        CRC checked, without parsing its messages — what ``lmee runs index --verify`` and a
        frozen archive selection ask. ``table``: the :meth:`chunk_table` the caller has read
        already. An unfinished file is read by the linear scan (which checks the CRCs it reads)."""
        from mcap.data_stream import ReadDataStream
        from mcap.records import Chunk

        table = table if table is not None else self.chunk_table()
        try:
            if table is None:
                self.scan()
                return None
            with open(self.path, "rb") as f:
                for ci in table.chunks:
                    try:
                        f.seek(ci.chunk_start_offset + 1 + 8)
                        _chunk_data(Chunk.read(ReadDataStream(f)))
                    except _READ_ERRORS as exc:
                        return f"corrupt chunk at offset {ci.chunk_start_offset} ({_describe(exc)})"
        except RunFileError as exc:
            return str(exc).removeprefix(f"{self.path}: ")
        return None

    def scan(self) -> "RunReader":
        """Read the whole file once (metadata, completeness); returns self."""
        for _ in self.records():
            pass
        return self


def _summary_intact(f, size: int) -> bool:
    """Whether the file's summary section matches its footer's CRC (MCAP: from the summary's
    start through the footer's summary_offset_start); True when the writer wrote no CRC."""
    if size < 8 + 29 + 8:
        return False
    f.seek(size - 8 - 29)
    footer = f.read(29)
    if len(footer) != 29 or footer[0] != 0x02:
        return False
    summary_start, _, crc = struct.unpack_from("<QQI", footer, 9)
    if crc == 0:
        return True
    if summary_start == 0 or summary_start > size - 8 - 29:
        return False
    f.seek(summary_start)
    body = f.read(size - 8 - 29 - summary_start)
    return crc32(footer[:25], crc32(body)) == crc


def _chunk_data(chunk) -> bytes:
    """A chunk's records, decompressed and their CRC checked (as mcap's
    ``get_chunk_data_stream``, without its copy of the whole chunk)."""
    from mcap.stream_reader import CRCValidationError, get_chunk_data_stream

    if chunk.compression == "zstd":
        import zstandard
        data = zstandard.ZstdDecompressor().decompress(chunk.data, max_output_size=chunk.uncompressed_size)
    elif chunk.compression == "":
        data = bytes(chunk.data)
    else:
        stream, _ = get_chunk_data_stream(chunk, validate_crc=True)
        return stream.read(chunk.uncompressed_size)
    if chunk.uncompressed_crc != 0 and (actual := crc32(data)) != chunk.uncompressed_crc:
        raise CRCValidationError(expected=chunk.uncompressed_crc, actual=actual, record=chunk)
    return data


def _message_index(f, offset: int, channel_id: int, size: int) -> list[tuple[int, int]]:
    """The ``(log_time, offset)`` entries of the MessageIndex record at ``offset`` of file ``f``
    (``size`` bytes; mcap's ``MessageIndex.read``, parsed in one go); ValueError unless it is a
    whole one of ``channel_id``."""
    f.seek(offset)
    head = f.read(15)
    if len(head) != 15:
        raise ValueError(f"message index at offset {offset} runs past the end of the file")
    op, length, cid, n = struct.unpack("<BQHI", head)
    if op != 0x07 or cid != channel_id or n % 16 or n != length - 6:
        raise ValueError(f"no message index of channel {channel_id} at offset {offset}")
    if offset + 15 + n > size:                                  # (a damaged length: read no more)
        raise ValueError(f"message index at offset {offset} runs past the end of the file")
    body = f.read(n)
    if len(body) != n:
        raise ValueError(f"message index at offset {offset} runs past the end of the file")
    return list(struct.iter_unpack("<QQ", body))


_MESSAGE_HEAD = struct.Struct("<BQHIQQ")          # opcode, length, channel, sequence, log and publish time


def _message_at(data: bytes, offset: int, view: memoryview | None = None):
    """The Message record at ``offset`` of a chunk's records (mcap's ``Message.read``, parsed
    in one go); ValueError unless a whole message record starts there. With ``view`` (of
    ``data``) its data is a slice of that, not a copy."""
    from mcap.records import Message

    if offset < 0 or offset + _MESSAGE_HEAD.size > len(data):
        raise ValueError(f"no message record at index offset {offset}")
    op, length, cid, seq, log_time, publish_time = _MESSAGE_HEAD.unpack_from(data, offset)
    end = offset + 9 + length
    if op != 0x05 or length < 22 or end > len(data):
        raise ValueError(f"no message record at index offset {offset}")
    return Message(channel_id=cid, sequence=seq, log_time=log_time, publish_time=publish_time,
                   data=(data if view is None else view)[offset + _MESSAGE_HEAD.size:end])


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


def copy_channel(w, channel, schemas: dict, schema_ids: dict) -> int | None:
    """Register an MCAP ``channel`` record of one file with writer ``w`` of another, and its
    schema (from ``schemas``, by id) once (``schema_ids``: the source's schema id -> the
    writer's, kept by the caller): the writer's channel id, None when the schema is missing."""
    sid = 0
    if channel.schema_id:
        s = schemas.get(channel.schema_id)
        if s is None:
            return None
        if s.id not in schema_ids:
            schema_ids[s.id] = w.register_schema(s.name, s.encoding, s.data)
        sid = schema_ids[s.id]
    return w.register_channel(channel.topic, channel.message_encoding, sid, channel.metadata)


def recover_run(src, dst) -> RecoveryReport:
    """Rewrite every complete message and metadata record of ``src`` into a new file ``dst``.

    Raises :class:`RunFileError` when nothing can be read (not MCAP, cut inside the
    header) and :class:`InputError` when ``dst`` exists. ``dst`` is written to a
    temporary name and appears only when finished.
    """
    from mcap.records import Channel, DataEnd, Header, Message, Metadata, Schema, Statistics

    src, dst = Path(src), Path(dst)
    if not src.is_file():
        raise RunFileError(f"{src}: no such file")
    if dst.exists():
        raise InputError(f"{dst}: exists; recovery never overwrites a file")
    if src.resolve() == dst.resolve():
        raise InputError(f"{dst}: give a new name for the recovered file")
    size = src.stat().st_size
    try:
        reader = RunReader(src)
    except RunFileError as exc:
        raise RunFileError(f"{src}: nothing could be read ({str(exc).removeprefix(f'{src}: ')})") from None
    records = list(reader._scan(prefetch=False))
    problem, complete, good_end = reader._state.problem, reader._state.complete, reader._state.good_end
    summary = next((k for k, r in enumerate(records) if isinstance(r, DataEnd)), None)
    if summary is not None:
        # the summary's copies of schemas and channels are not under a chunk's CRC: a damaged
        # byte there must not replace the data section's (checked) records
        records = [r for k, r in enumerate(records) if k < summary or not isinstance(r, (Schema, Channel))]
    header = next((r for r in records if isinstance(r, Header)), None)
    if header is None:
        raise RunFileError(f"{src}: nothing could be read ({problem or 'no MCAP header'})")
    stats = next((r for r in records if isinstance(r, Statistics)), None)
    messages = [r for r in records if isinstance(r, Message)]
    metadata = [r for r in records if isinstance(r, Metadata)]
    if not messages and not metadata:
        raise RunFileError(f"{src}: nothing could be read ({problem or 'no messages'})")

    with new_file(dst, "recovering") as out:      # whole or not at all; a killed one's leftover taken over
        w = mcap_writer(out)
        w.start(profile=header.profile, library=header.library)
        schema_ids, channel_ids = {}, {}
        schemas = {r.id: r for r in records if isinstance(r, Schema)}
        for rec in records:
            if isinstance(rec, Channel):
                cid = copy_channel(w, rec, schemas, schema_ids)
                if cid is not None:
                    channel_ids[rec.id] = cid
            elif isinstance(rec, Message) and rec.channel_id in channel_ids:
                w.add_message(channel_ids[rec.channel_id], rec.log_time, rec.data, rec.publish_time, rec.sequence)
            elif isinstance(rec, Metadata):
                w.add_metadata(rec.name, rec.metadata)
        w.finish()
    kept = sum(1 for r in messages if r.channel_id in channel_ids)
    return RecoveryReport(kept, len(metadata), stats.message_count if stats else None, complete,
                          0 if complete else max(size - good_end, 0), problem)
