"""Writing files whole or not at all, and who holds a lock.

Every writer of lmee uses these, with one rule for its temporary file: it is created
exclusively and written under an ``flock`` (:func:`create_locked`), so a live writer's file is
told from a killed one's by the lock, not by its name or age.

- :func:`new_file`: a file that must appear whole and never over another (an archive, a
  recovered run, a review file): ``.NAME.<purpose>`` beside ``NAME``, linked to ``NAME`` when
  done (:func:`link_new`: a hard link fails rather than overwrite). A leftover temporary file
  of a killed command (``kill -9``, a power cut) is one no live process holds: it is taken
  over, and said so. One that a live process holds is that process's work in progress: a
  one-line refusal names the file and the holder.
- :func:`replace_file`: an output that is regenerated (a workflow's table, its descriptor),
  the same temporary file, then ``os.replace``: a reader sees the old file or the new one.
- A run being recorded (:class:`lmee.runfile.RunWriter`) is the exception by design: its
  ``NAME.part.mcap`` *is* the data until the run ends, so a stale one is set aside or refused,
  never deleted; it uses :func:`create_locked` with that policy and :func:`link_new`.
"""

from __future__ import annotations

import contextlib
import fcntl
import logging
import os
from pathlib import Path
from typing import BinaryIO, Callable, Iterator

from lmee.errors import InputError
from lmee.processes import describe_pid, flock_holders

log = logging.getLogger(__name__)

__all__ = ["new_file", "replace_file", "create_locked", "link_new", "FileBusy"]


class FileBusy(InputError):
    """Another live process is writing the file."""


def _busy(path: Path) -> FileBusy:
    holders = sorted(flock_holders(path))
    who = ", ".join(describe_pid(p) for p in holders) or "another process"
    return FileBusy(f"{path}: being written by {who}; wait for it or stop it")


def _discard(path: Path) -> None:
    """A temporary file no live process holds: a killed command's leftover (it cannot be
    finished: start again)."""
    log.warning("%s: left by a command that was killed; taken over", path)
    os.unlink(path)


def create_locked(path: str | os.PathLike, on_stale: Callable[[Path], None] = _discard,
                  busy: Callable[[Path], Exception] = _busy) -> int:
    """Create ``path`` exclusively and hold an ``flock`` on it; returns its descriptor. When it
    exists: held by a live process, ``busy(path)`` is raised (default :class:`FileBusy` naming
    the holder); held by none (its writer was killed), ``on_stale(path)`` removes or moves it
    (default: taken over, said so) or raises, and it is created again."""
    path = Path(path)
    for _ in range(3):
        try:
            fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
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
            probe = os.open(path, os.O_RDONLY)
        except FileNotFoundError:       # its holder finished meanwhile
            continue
        try:
            try:
                fcntl.flock(probe, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError:
                raise busy(path) from None
        finally:
            os.close(probe)
        on_stale(path)
    raise FileBusy(f"{path}: could not be created (other processes keep creating it)")


def link_new(src: str | os.PathLike, dst: str | os.PathLike) -> None:
    """Give ``src``'s file the name ``dst`` (``src`` stays), never over an existing file:
    :class:`FileExistsError` when ``dst`` exists. Where the file system has no hard links,
    ``src`` is renamed instead (after a check that ``dst`` does not exist)."""
    try:
        os.link(src, dst)                   # fails rather than overwrite
    except FileExistsError:
        raise
    except OSError:
        if os.path.lexists(dst):
            raise FileExistsError(dst) from None
        os.rename(src, dst)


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
    fd = create_locked(tmp)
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
                link_new(tmp, dst)
            except FileExistsError:
                raise InputError(f"{dst}: appeared while it was written; it is never overwritten") from None
    finally:
        tmp.unlink(missing_ok=True)


@contextlib.contextmanager
def replace_file(dst: str | os.PathLike, purpose: str = "writing", binary: bool = False) -> Iterator:
    """Write ``dst`` whole, replacing the file there (an output that is regenerated)::

        with replace_file("results/c/poses/r.csv") as f:
            table.to_csv(f)

    The same temporary file as :func:`new_file` (``.NAME.<purpose>``, created exclusively and
    locked, a killed writer's taken over), flushed to disk, then ``os.replace``: a reader sees
    the old file or the new one, never a part. Any error leaves the old file as it was."""
    dst = Path(dst)
    tmp = dst.with_name(f".{dst.name}.{purpose}")
    fd = create_locked(tmp)
    try:
        with os.fdopen(fd, "wb" if binary else "w", **({} if binary else {"encoding": "utf-8", "newline": ""})) as out:
            yield out
            out.flush()
            os.fsync(out.fileno())
            os.replace(tmp, dst)
    finally:
        tmp.unlink(missing_ok=True)
