"""Writing a new file that never overwrites one, and who holds a lock.

:func:`new_file` is the one way a command writes a file that must appear whole or not at
all (an archive, a recovered run): it writes ``.NAME.<purpose>`` beside ``NAME``, holding an
``flock`` on it, and links it to ``NAME`` only when the writer is done (a hard link fails
rather than overwrite). A leftover temporary file of a killed command (``kill -9``, a power
cut) is one no live process holds: it is taken over, and said so. One that a live process
holds is that process's work in progress: a one-line refusal names the file and the holder.
"""

from __future__ import annotations

import contextlib
import fcntl
import logging
import os
from pathlib import Path
from typing import BinaryIO, Callable, Iterator

from lmee.errors import InputError

log = logging.getLogger(__name__)

__all__ = ["new_file", "flock_holders", "describe_pid", "FileBusy"]


class FileBusy(InputError):
    """Another live process is writing the file."""


def flock_holders(path: str | os.PathLike) -> set[int]:
    """The pids that hold an ``flock`` on ``path``'s file now, read from Linux's
    ``/proc/locks`` (empty where it cannot be read: not Linux, or no such file).

    Why ``/proc/locks``: these locks are ``flock`` locks, which POSIX ``F_GETLK`` does not see
    on Linux, and a holder's descriptor does not reach the processes that need to know
    (Snakemake starts each job with ``close_fds``); the kernel's own table of locks names the
    holder's pid directly."""
    try:
        st = os.stat(path)
        with open("/proc/locks") as f:
            lines = f.read().splitlines()
    except OSError:
        return set()
    key = f"{os.major(st.st_dev):02x}:{os.minor(st.st_dev):02x}:{st.st_ino}"
    out = set()
    for line in lines:      # "1: FLOCK  ADVISORY  WRITE 2749 fe:00:9978861 0 EOF"; a waiter's: "1: -> FLOCK ..."
        parts = line.split()
        if len(parts) >= 6 and parts[1] == "FLOCK" and parts[5] == key:
            try:
                out.add(int(parts[4]))
            except ValueError:
                pass
    return out


def describe_pid(pid: int) -> str:
    """``pid N (its command line)`` on one line (a ``python -c`` script has newlines)."""
    try:
        with open(f"/proc/{pid}/cmdline", "rb") as f:
            words = f.read().replace(b"\0", b" ").decode(errors="replace").split()
    except OSError:
        words = []
    line = " ".join(words) or "no command line"
    return f"pid {pid} ({line if len(line) <= 100 else line[:99] + '…'})"


def _take(tmp: Path) -> int:
    """Create ``tmp`` exclusively and lock it; take over a leftover no live process holds."""
    for _ in range(3):
        try:
            fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
        except FileExistsError:
            pass
        else:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError:             # another process opened and locked it in between
                os.close(fd)
                continue
            return fd
        try:
            probe = os.open(tmp, os.O_RDONLY)
        except FileNotFoundError:       # its holder finished meanwhile
            continue
        try:
            try:
                fcntl.flock(probe, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError:
                holders = sorted(flock_holders(tmp))
                who = ", ".join(describe_pid(p) for p in holders) or "another process"
                raise FileBusy(f"{tmp}: being written by {who}; wait for it or stop it") from None
            # nobody holds it: a killed command's leftover (it cannot be finished: start again)
            log.warning("%s: left by a command that was killed; taken over", tmp)
            os.unlink(tmp)
        finally:
            os.close(probe)
    raise FileBusy(f"{tmp}: could not be created (other processes keep creating it)")


@contextlib.contextmanager
def new_file(dst: str | os.PathLike, purpose: str, check: Callable[[Path], None] | None = None,
             mode: int | None = None) -> Iterator[BinaryIO]:
    """Write ``dst`` whole or not at all, never over an existing file::

        with new_file("out/r.mcap", "archiving") as f:
            f.write(...)

    The bytes go to ``.NAME.<purpose>`` (locked while written); on a clean exit they are
    flushed to disk, ``check(temporary path)`` may refuse them (by raising), the file gets
    ``mode`` (permission bits) and is linked to ``dst``. Any error leaves neither file.
    Raises :class:`InputError` when ``dst`` exists, :class:`FileBusy` when a live process is
    writing the same temporary file."""
    dst = Path(dst)
    if dst.exists():
        raise InputError(f"{dst}: exists; it is never overwritten")
    tmp = dst.with_name(f".{dst.name}.{purpose}")
    fd = _take(tmp)
    try:
        with os.fdopen(fd, "wb") as out:
            yield out
            out.flush()
            os.fsync(out.fileno())
            if check is not None:
                check(tmp)
            if mode is not None:
                os.fchmod(out.fileno(), mode)
            try:
                os.link(tmp, dst)               # fails rather than overwrite
            except FileExistsError:
                raise InputError(f"{dst}: appeared while it was written; it is never overwritten") from None
    finally:
        tmp.unlink(missing_ok=True)
