"""Disk space for runs: what a run is expected to take, whether a folder has it, and a full
disk said in one line.

A run's size is its frames times the bytes a frame takes — measured on the newest complete
run of the same folder (its file's size over its images, from the MCAP summary), else the
raw frame (mono8, width × height: zstd never makes one larger) — plus a margin for the CAN
traffic, the joint states and the file's own records. A full disk met while recording is an
``OSError`` with ``ENOSPC`` (or ``EDQUOT``) somewhere in an exception's chain
(:func:`is_disk_full`); it is said as ``disk full: PATH (N MB free)`` (:func:`disk_full_line`),
the line the queue worker recognises in a job's log (:data:`DISK_FULL_RE`).
"""

from __future__ import annotations

import errno
import os
import re
import shutil
from dataclasses import dataclass
from pathlib import Path

from lmee.errors import InputError

__all__ = ["is_disk_full", "free_bytes", "disk_full_line", "DISK_FULL_RE", "RunSpace", "run_space",
           "measured_frame_bytes", "check_space", "DiskFull", "MARGIN_BYTES", "MARGIN_FRACTION"]

#: the margin on top of the frames: a tenth of them, and 4 MB (CAN frames, joint states, events,
#: the summary and index: ~1.4 MB in a 570-move run of the simulated rig)
MARGIN_FRACTION = 0.10
MARGIN_BYTES = 4_000_000
#: what the acquisition logs and the worker looks for in an item's log
DISK_FULL_RE = re.compile(r"disk full: (?P<path>.+?) \((?P<mb>\d+) MB free\)")


class DiskFull(OSError):
    """A run (or a table, a report) met a full disk: an ``OSError`` with ``ENOSPC`` whose message
    is :func:`disk_full_line`'s, one line."""

    def __init__(self, line: str):
        super().__init__(errno.ENOSPC, line)

    def __str__(self) -> str:
        return self.strerror


def is_disk_full(exc: BaseException | None) -> bool:
    """Whether ``exc`` or an exception in its chain (cause, context) is a full disk or quota."""
    seen = set()
    while exc is not None and id(exc) not in seen:
        seen.add(id(exc))
        if isinstance(exc, DiskFull) or (isinstance(exc, OSError) and exc.errno in (errno.ENOSPC, errno.EDQUOT)):
            return True
        exc = exc.__cause__ or exc.__context__
    return False


def free_bytes(path: str | os.PathLike) -> int:
    """The bytes free for this user on the filesystem of ``path`` (its nearest existing folder)."""
    p = Path(path).absolute()
    while not p.exists() and p != p.parent:
        p = p.parent
    return shutil.disk_usage(p).free


def disk_full_line(path: str | os.PathLike) -> str:
    """``disk full: PATH (N MB free)``: one line for people and for the worker."""
    try:
        mb = free_bytes(path) // 1_000_000
    except OSError:
        mb = 0
    return f"disk full: {path} ({mb} MB free)"


def measured_frame_bytes(runs_dir: str | os.PathLike) -> tuple[int, str] | None:
    """The bytes a frame takes in the newest complete run of ``runs_dir`` (its file's size over
    its images, from the MCAP summary) and that run's name; None where there is none."""
    from mcap.reader import make_reader

    runs = sorted((p for p in Path(runs_dir).glob("*.mcap") if not re.search(r"\.(part|failed|crashed)(-\d+)?\.mcap$",
                                                                               p.name)),
                  key=lambda p: p.stat().st_mtime, reverse=True) if Path(runs_dir).is_dir() else []
    for p in runs[:3]:
        try:
            with open(p, "rb") as f:
                summary = make_reader(f).get_summary()
            counts = summary.statistics.channel_message_counts
            images = sum(n for cid, n in counts.items() if summary.channels[cid].topic == "/camera/image")
        except Exception:              # noqa: BLE001 - a file that does not say: the next one
            continue
        if images:
            return int(p.stat().st_size / images) + 1, p.name
    return None


@dataclass(frozen=True)
class RunSpace:
    """What runs are expected to take: ``frames`` × ``frame_bytes`` plus the margin."""
    frames: int
    frame_bytes: int
    measured_on: str | None            # the run the frame size was measured on (None: the raw frame)
    runs: int = 1

    @property
    def bytes(self) -> int:
        return int(self.frames * self.frame_bytes * (1 + MARGIN_FRACTION)) + self.runs * MARGIN_BYTES

    def describe(self) -> str:
        how = f"measured on {self.measured_on}" if self.measured_on else "raw, none recorded here yet"
        runs = f"{self.runs} runs, " if self.runs != 1 else ""
        return (f"{runs}{self.frames} frames x {self.frame_bytes / 1e3:.0f} kB ({how}) + margin = "
                f"{self.bytes / 1e6:.0f} MB")


def run_space(frames: int, width_px: int, height_px: int, runs_dir, runs: int = 1) -> RunSpace:
    """What ``runs`` runs of ``frames`` frames in all (``width_px`` × ``height_px`` mono8) will take
    in ``runs_dir``."""
    m = measured_frame_bytes(runs_dir)
    if m is not None:
        return RunSpace(int(frames), m[0], m[1], runs)
    return RunSpace(int(frames), int(width_px) * int(height_px) + 64, None, runs)   # (+ its protobuf header)


def check_space(folder: str | os.PathLike, need: RunSpace, what: str = "the run") -> None:
    """Refuse (:class:`lmee.errors.InputError`, one line) when ``folder``'s filesystem has less
    free space than ``need``."""
    free = free_bytes(folder)
    if free < need.bytes:
        raise InputError(f"{folder}: {free / 1e6:.0f} MB free, {what} needs about {need.describe()}; "
                         "free some space or record elsewhere")
