"""Writing a run: ``NAME.part.mcap`` while recording, ``NAME.mcap`` when finished,
``NAME.failed.mcap`` after an exception; encoding and compression in a writer thread."""

from __future__ import annotations

import json
import logging
import os
import threading
import time
from pathlib import Path

import numpy as np

from lmee.errors import InputError
from lmee.files import FileBusy, create_locked, link_new
from lmee.runfile.schema import (CHUNK_SIZE, FORMAT_VERSION, IMAGE_TOPICS, LEVEL_ERROR, LEVEL_INFO, PROFILE,
                                 SCHEMAS, TOPICS, _stamp, failed_path_for, final_path_for, image_protobuf, mcap_writer,
                                 part_path_for, raw_image_schema, stamp_ns)

log = logging.getLogger(__name__)

__all__ = ["RunWriter"]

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
                 clock_ns=time.time_ns, on_stale: str = "refuse", background: bool = True,
                 deferred: bool = False):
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
        self.failure_recorded = False      # the run's failure is in the file already (its recorder's run_failed)
        # deferred: nothing exists on disk until begin() (a preflight refusal before it leaves
        # no file at all); what is recorded before is kept in memory and written first
        self._on_stale = on_stale
        self._file = _Deferred() if deferred else os.fdopen(self._create_part(on_stale), "wb")
        self._clock = clock_ns
        self._writer = mcap_writer(self._file, chunk_size=chunk_size)
        from lmee import __version__
        self._writer.start(profile=PROFILE, library=f"lmee {__version__}")
        self._channels: dict[str, int] = {}
        self._sequence: dict[str, int] = {}
        self._last_log_time = 0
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
        # a run record (with the file's own keys) beside the records given; metadata={}: no
        # record now, the caller adds every one (the runner's recorder, from its documents)
        records = {"run": {}} if metadata is None else dict(metadata)
        if records and "run" not in records:
            records = {"run": {}, **records}
        for name, values in records.items():
            self.add_metadata(name, values)

    def _create_part(self, on_stale: str) -> int:
        """Create NAME.part.mcap exclusively and lock it (:func:`lmee.files.create_locked`); a
        stale one (a crashed run's: no live process holds it) is data, never deleted: set aside
        as NAME.crashed.mcap, or refused (``on_stale="refuse"``)."""
        def busy(path):
            return InputError(f"{path}: another run is recording to this name right now")

        def stale(path):
            if on_stale == "refuse":
                raise InputError(f"{path}: an unfinished run with this name exists (a crash); "
                                 "recover it with `lmee recover` or move it")
            stem = self.final_path.name[: -len(".mcap")]
            aside = self.final_path.with_name(f"{stem}.crashed.mcap")
            n = 1
            while aside.exists():
                aside = self.final_path.with_name(f"{stem}.crashed-{n}.mcap")
                n += 1
            os.rename(path, aside)
            self.set_aside = aside
            log.warning("%s: an earlier run crashed while recording; its data is kept as %s "
                        "(`lmee recover %s -o FIXED.mcap`)", path, aside, aside)

        try:
            return create_locked(self.part_path, on_stale=stale, busy=busy)
        except FileBusy:
            raise InputError(f"{self.part_path}: could not create the run file") from None

    @property
    def begun(self) -> bool:
        """Whether the part file exists (always, unless ``deferred`` and before :meth:`begin`)."""
        return not isinstance(self._file, _Deferred)

    def begin(self) -> None:
        """Create ``NAME.part.mcap`` and write what was recorded so far (``deferred`` writers;
        a no-op otherwise). Raises the same refusals as opening a writer does."""
        if self.begun:
            return
        with self._lock:
            self._drain()
            f = os.fdopen(self._create_part(self._on_stale), "wb")
            self._file.attach(f)
            self._file = f

    def _drain(self) -> None:
        """Wait until the writer thread has done everything submitted so far."""
        if self._queue is not None:
            done = threading.Event()
            self._submit(done.set)
            done.wait()
        if self._error is not None:
            err, self._error = self._error, None
            raise err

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
            meta = {"lmee_format_version": str(FORMAT_VERSION)}
            if topic in IMAGE_TOPICS:         # v3: the official protobuf schema, binary pixels
                sid = self._writer.register_schema("foxglove.RawImage", "protobuf", raw_image_schema())
                cid = self._writer.register_channel(topic, "protobuf", sid, meta)
            else:
                schema = SCHEMAS[topic]
                sid = self._writer.register_schema(schema["title"], "jsonschema",
                                                   json.dumps(schema, sort_keys=True).encode())
                cid = self._writer.register_channel(topic, "json", sid, meta)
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
            # Format v2: log times never decrease in the file. A message whose own time is
            # earlier than one already written (a frame, stamped with the start of its
            # exposure, arrives after the CAN traffic of the exposure) is logged at the
            # latest log time so far; its own time stays in its ``timestamp``.
            t = self._last_log_time = max(t, self._last_log_time)
            seq = self._sequence.get(topic, 0)
            self._sequence[topic] = seq + 1
            self.counts[topic] = self.counts.get(topic, 0) + 1
            self._submit(lambda: self._add(topic, t, data, seq))

    def log(self, topic: str, message: dict, t_ns: int | None = None) -> None:
        """Record one message taken at ``t_ns`` (ns, default now), its ``timestamp`` unless it
        has one; logged at that time, or the latest log time so far if that is later.

        Thread-safe (the hand logs received CAN frames from its bus thread).
        """
        t = self._clock() if t_ns is None else int(t_ns)
        if topic in IMAGE_TOPICS:           # an image message given as fields (protobuf in v3)
            fields = {k: v for k, v in message.items() if k not in ("timestamp", "frame_id")}
            own = stamp_ns(message, t)
            self._log_bytes(topic, image_protobuf(None, own, message.get("frame_id", "camera"), **fields), t)
            return
        if "timestamp" not in message:
            message = {"timestamp": _stamp(t), **message}
        self._log_bytes(topic, json.dumps(message, separators=(",", ":")).encode(), t)

    def log_image(self, gray: np.ndarray, t_ns: int | None = None, topic: str = "/camera/image",
                  frame_id: str = "camera") -> None:
        """Record a mono8 frame as ``foxglove.RawImage``, protobuf (:func:`image_protobuf`).
        The encoding runs in the caller's thread (a copy of the pixels: the caller may reuse
        its buffer)."""
        if topic not in IMAGE_TOPICS:
            raise ValueError(f"{topic!r} is not an image topic ({', '.join(IMAGE_TOPICS)})")
        t = self._clock() if t_ns is None else int(t_ns)
        self._log_bytes(topic, image_protobuf(gray, t, frame_id), t)

    def log_event(self, kind: str, message: str = "", t_ns: int | None = None, level: int = LEVEL_INFO,
                  file: str | None = None, line: int | None = None, **fields) -> None:
        """An event on ``/rig/event`` (``op_start``/``op_end`` with op, cycle; ``fault`` …): a
        ``foxglove.Log`` with every field its official schema requires — ``file`` and ``line``
        the code that raised the event (default: this method's caller) — and lmee's fields.

        Events flush the current chunk, so a crash loses at most what followed the last one.
        """
        if file is None:
            file, line = source_location()
        msg = {"level": int(level), "message": message, "name": "lmee.rig", "file": file, "line": int(line or 0),
               "kind": kind}
        msg.update({k: v for k, v in fields.items() if v is not None})
        self.log("/rig/event", msg, t_ns)
        self.flush()

    def add_metadata(self, name: str, values: dict) -> None:
        """A metadata record; values are stored JSON-encoded. The ``run`` record gets the
        file's own keys (format, format_version, lmee_version, created_utc) where it has none."""
        if name == "run":
            from lmee import __version__
            from lmee.provenance import utc_iso
            values = {"format": PROFILE, "format_version": FORMAT_VERSION, "lmee_version": __version__,
                      "created_utc": utc_iso(), **values}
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
            link_new(self.part_path, target)
        except FileExistsError:
            raise InputError(f"{target}: appeared while the run was recorded; "
                             f"the run stays in {self.part_path}") from None
        self.part_path.unlink(missing_ok=True)   # (renamed already where there are no hard links)
        self.path = target
        return target

    def close(self) -> Path:
        """Finish the file and give it its final name; returns that path."""
        if self.closed:
            return self.path
        self.begin()
        self._finish()
        return self._move(self.final_path)

    def discard(self) -> None:
        """A deferred writer that never began: drop what it holds; no file is created."""
        with self._lock:
            self.closed = True
        if self._thread is not None and self._thread.is_alive():
            self._queue.put(None)
            self._thread.join()
        self._error = None

    def abort(self, reason: str | None) -> Path:
        """Record ``reason`` as a fault (None: the caller recorded it), finish, and keep the
        file as ``NAME.failed.mcap``."""
        if self.closed:
            return self.path
        try:
            self.begin()
            if reason is not None:
                self.log_event("run_failed", reason, level=LEVEL_ERROR)
            self._finish()
        except Exception as exc:  # the writer itself failed: leave the .part file for recover
            from lmee.diskspace import is_disk_full

            if is_disk_full(exc):            # (said once, in one line, by whoever ran the run)
                log.error("could not finish %s: %s; it is kept as it is for lmee recover", self.part_path,
                          os.strerror(28))
            else:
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
        elif not self.begun:              # refused before recording began: nothing to keep
            self.discard()
            log.info("run refused before recording began (%s: %s); no file was created", exc_type.__name__, exc)
        else:
            reason = f"{exc_type.__name__}: {exc}" if str(exc) else exc_type.__name__
            where = self.abort(None if self.failure_recorded else reason)   # (a recorder recorded it)
            log.error("run failed (%s); partial run kept as %s", reason, where)


class _Deferred:
    """The stream a deferred writer's MCAP writer holds: bytes in memory until the file exists,
    then that file."""

    def __init__(self):
        import io
        self._buf, self._file = io.BytesIO(), None

    def write(self, data) -> int:
        return (self._file or self._buf).write(data)

    def tell(self) -> int:
        return (self._file or self._buf).tell()

    def flush(self) -> None:
        if self._file is not None:
            self._file.flush()

    def close(self) -> None:
        if self._file is not None:
            self._file.close()

    def attach(self, f) -> None:
        f.write(self._buf.getvalue())
        self._buf, self._file = None, f


_PLUMBING = ("log_event", "event", "emit", "_call", "__call__", "abort", "__exit__")
_ROOT = Path(__file__).resolve().parents[2]


def source_location() -> tuple[str, int]:
    """(file, line) of the code an event comes from: the first caller outside the plumbing
    that carries events (the writer, the runner's ``event``/``emit``, its recorders); a file
    inside lmee's source tree is named relative to it (``hardware/runner.py``)."""
    import sys

    f = sys._getframe(1)
    while f is not None and f.f_code.co_name in _PLUMBING and f.f_back is not None:
        f = f.f_back
    path = Path(f.f_code.co_filename)
    try:
        name = path.resolve().relative_to(_ROOT).as_posix()
    except ValueError:
        name = path.name
    return name, f.f_lineno
