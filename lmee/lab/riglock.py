"""One process drives the rig at a time: a lock file held (``fcntl.flock``) by the queue
worker and by every acquisition alike. A second one is refused with one line naming the
holder. The worker's own acquisition jobs inherit its hold (``LMEE_RIG_LOCK_OWNER``).

Path: ``$LMEE_RIG_LOCK``, else ``$XDG_RUNTIME_DIR/lmee-rig.lock``, else
``/tmp/lmee-rig-<uid>.lock``.
"""

from __future__ import annotations

import contextlib
import fcntl
import os
from pathlib import Path

from lmee.errors import InputError

__all__ = ["RigBusy", "rig_lock_path", "hold", "OWNER_ENV"]

OWNER_ENV = "LMEE_RIG_LOCK_OWNER"


class RigBusy(InputError):
    """The lock is held by another process."""


def rig_lock_path() -> Path:
    if os.environ.get("LMEE_RIG_LOCK"):
        return Path(os.environ["LMEE_RIG_LOCK"])
    run = os.environ.get("XDG_RUNTIME_DIR")
    return Path(run) / "lmee-rig.lock" if run else Path(f"/tmp/lmee-rig-{os.getuid()}.lock")


def _holder(path: Path) -> str:
    try:
        return path.read_text().strip() or "an unknown process"
    except OSError:
        return "an unknown process"


@contextlib.contextmanager
def hold(path: str | os.PathLike, what: str, inherit: bool = True):
    """Hold the lock at ``path`` for ``what`` (e.g. "lmee queue worker"); RigBusy if taken.

    ``inherit``: a process started by the holder (``LMEE_RIG_LOCK_OWNER`` = the holder's
    pid, as the worker sets for its jobs) goes ahead without taking it again.
    """
    path = Path(path)
    owner = os.environ.get(OWNER_ENV)
    if inherit and owner and _holder(path).startswith(f"pid {owner} "):
        yield None
        return
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o666)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            raise RigBusy(f"{path}: held by {_holder(path)}; one process drives it at a time") from None
        os.ftruncate(fd, 0)
        os.write(fd, f"pid {os.getpid()} ({what})\n".encode())
        try:
            yield fd
        finally:
            os.ftruncate(fd, 0)
    finally:
        os.close(fd)
