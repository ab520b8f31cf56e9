"""One process drives a rig at a time: a lock file per rig (``fcntl.flock``) held by the
queue worker while it runs an item on that rig and by every acquisition alike. A second one
is refused with one line naming the holder. The worker's own acquisition jobs inherit its
hold (``LMEE_RIG_LOCK_OWNER``) while the kernel's lock table shows the worker holding it.

A rig is its kind and its CAN bus (``lab-socketcan-can0``; a simulated rig is its virtual
channel, so simulated rigs on different channels run side by side). The lock files live in
``$LMEE_RIG_LOCK_DIR``, else ``$XDG_RUNTIME_DIR``, else ``/tmp``.
"""

from __future__ import annotations

import contextlib
import fcntl
import os
from pathlib import Path

from lmee.errors import InputError
from lmee.processes import ancestry, describe_pid, flock_holders
from lmee.lab import OWNER_ENV      # defined once, with the queue's other names

__all__ = ["RigBusy", "rig_identity", "rig_identity_of_campaign", "rig_lock_path", "hold", "inherited", "flock_holders",
           "OWNER_ENV"]


class RigBusy(InputError):
    """The lock is held by another process."""


def rig_identity(rig: dict) -> str:
    """``<kind>-<can.interface>-<can.channel>`` of a rig config mapping (a loaded rig config's
    ``raw``, or a file's mapping with its overrides): the one identity of a physical rig, used
    by every holder — the worker, an acquisition, ``lmee rig check``, ``home``, ``calibrate``.
    The kind is the config's ``kind:``, never the rig's name (``sim-lab`` is a sim rig on its
    own bus, a lab's ``lab-2`` a lab rig)."""
    rig = rig or {}
    can = rig.get("can") or {}
    return f"{rig.get('kind', '?')}-{can.get('interface', '?')}-{can.get('channel', '?')}"


def rig_identity_of_campaign(config: dict, repo) -> str:
    """The rig a campaign drives: its rig config file (``rig_config`` or
    ``config/rigs/<rig>.yaml``) with the campaign's ``rig_set`` overrides, as its
    acquisitions load it."""
    from lmee.campaign import campaign_rig_config

    return rig_identity(campaign_rig_config(config, repo))


def rig_lock_path(identity: str) -> Path:
    """The lock file of the rig ``identity`` (:func:`rig_identity`)."""
    folder = os.environ.get("LMEE_RIG_LOCK_DIR") or os.environ.get("XDG_RUNTIME_DIR") or "/tmp"
    safe = "".join(c if c.isalnum() or c in "-_." else "_" for c in identity)
    return Path(folder) / f"lmee-rig-{safe}-{os.getuid()}.lock"


def _holder(path: Path) -> str:
    """Who holds the lock: its file's text (written by the holder when it took it) when the
    kernel's lock table agrees, else the pid the table names and its command line."""
    try:
        text = path.read_text().strip()
    except OSError:
        text = ""
    pids = flock_holders(path)
    if not pids or any(text.startswith(f"pid {p} ") for p in pids):
        return text or "an unknown process"
    return describe_pid(min(pids))


def inherited(path: str | os.PathLike, owner: str | None) -> bool:
    """Whether this process may drive the rig under the hold of ``owner`` (a pid, from
    ``LMEE_RIG_LOCK_OWNER``): only when that process holds the lock *now* (the kernel says so)
    and is this process or one of its ancestors — not when the lock file's text merely names
    it (after a ``kill -9`` the text stays, and pids are reused)."""
    try:
        pid = int(owner or "")
    except ValueError:
        return False
    return pid in flock_holders(path) and pid in ancestry()


@contextlib.contextmanager
def hold(path: str | os.PathLike, what: str, inherit: bool = True):
    """Hold the lock at ``path`` for ``what`` (e.g. "lmee queue worker"); RigBusy if taken.

    ``inherit``: a process started by the holder (``LMEE_RIG_LOCK_OWNER`` = the holder's
    pid, as the worker sets for its jobs) goes ahead without taking it again, when that
    holder holds it now (:func:`inherited`); otherwise it takes the lock as any process does.
    """
    path = Path(path)
    if inherit and inherited(path, os.environ.get(OWNER_ENV)):
        yield None
        return
    path.parent.mkdir(parents=True, exist_ok=True)       # $LMEE_RIG_LOCK_DIR may name a new folder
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
