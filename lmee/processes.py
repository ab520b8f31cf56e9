"""Process control, at the edge of the library: everything of lmee that reads Linux's
``/proc``, asks the kernel for a parent-death signal (``prctl``) or forks workers. The rest
of ``lmee/`` is pure functions and file formats; what here is Linux-specific says what it
does elsewhere (nothing, or a thread instead of a fork).

- who holds an ``flock`` (:func:`flock_holders`, from ``/proc/locks``) and who a pid is
  (:func:`describe_pid`): the one-line refusals of the rig lock and of :mod:`lmee.files`;
- this process's ancestry (:func:`ancestry`): whether a rig lock is held by a parent;
- processes by an environment variable (:func:`processes_with_env`), alive or not
  (:func:`pid_alive`), and :func:`die_with_parent`: the queue worker's item processes; the
  Snakemakes working in a folder, anyone's (:func:`snakemakes_in`): whether a workflow lock
  there is a dead workflow's;
- :func:`fork_context`: the fork start method where there is one (extraction's workers,
  the review's reading process, which share memory with their parent).
"""

from __future__ import annotations

import os
import signal
from pathlib import Path

__all__ = ["flock_holders", "describe_pid", "ancestry", "is_zombie", "pid_alive", "processes_with_env",
           "die_with_parent", "fork_context", "snakemakes_in"]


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


def ancestry() -> set[int]:
    """This process's pid and its ancestors' (``/proc/<pid>/status``'s PPid, up to init)."""
    pids, pid = set(), os.getpid()
    while pid > 1 and pid not in pids:
        pids.add(pid)
        try:
            with open(f"/proc/{pid}/status") as f:
                pid = next(int(line.split()[1]) for line in f if line.startswith("PPid:"))
        except (OSError, StopIteration, ValueError):
            break
    return pids


def is_zombie(pid) -> bool:
    """True for a process that has exited but not been reaped (or is gone): it holds nothing."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[-1].split()[0] == "Z"
    except OSError:
        return True


def _environs():
    """(pid, its environment's ``NAME=VALUE`` entries, its /proc folder) of every process whose
    environment this process may read."""
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            env = (d / "environ").read_bytes()
        except OSError:
            continue
        yield int(d.name), env.split(b"\0"), d


def processes_with_env(name: str, value: str) -> list[int]:
    """Pids of live processes whose environment has ``name=value``."""
    want = f"{name}={value}".encode()
    return [pid for pid, env, d in _environs() if want in env and not is_zombie(d.name)]


def snakemakes_in(workdir: str | os.PathLike) -> list[int]:
    """Pids of live Snakemake processes of this host working in ``workdir`` — anyone's: a
    queue item's, or a person's ``snakemake`` / ``python -m snakemake`` — by their command
    line's ``--directory``/``-d`` (relative to the process's own folder), else that folder; a
    ``snakemake --unlock`` holds no lock and is not counted. A
    Snakemake whose folder this process may not read (another user's) counts as working there:
    a lock is cleared only where no live workflow can hold it."""
    want = Path(workdir).resolve()
    out = []
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            cmd = [a.decode(errors="replace") for a in (d / "cmdline").read_bytes().split(b"\0") if a]
        except OSError:
            continue
        if not any(a == "snakemake" or Path(a).name == "snakemake" for a in cmd[:3]) or is_zombie(d.name):
            continue
        if "--unlock" in cmd:               # (clearing the locks, not holding one: no workflow of its own)
            continue
        given = None
        for i, a in enumerate(cmd):
            if a in ("--directory", "-d") and i + 1 < len(cmd):
                given = cmd[i + 1]
            elif a.startswith("--directory="):
                given = a.split("=", 1)[1]
        try:
            cwd = (d / "cwd").resolve(strict=True)
        except OSError:                     # (another user's, or gone)
            if d.exists() and not (given and Path(given).is_absolute() and Path(given).resolve() != want):
                out.append(int(d.name))
            continue
        if (cwd / given if given else cwd).resolve() == want:
            out.append(int(d.name))
    return out


def pid_alive(pid: int | None) -> bool:
    """Whether ``pid`` is a live process of this host (not a zombie)."""
    if not pid:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return not is_zombie(pid)


def die_with_parent() -> None:
    """A ``preexec_fn``: the child gets SIGTERM when its parent dies (``kill -9`` of the queue
    worker: the workflow then stops its jobs). Nothing where ``prctl`` is not there."""
    try:
        import ctypes
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)   # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass


def fork_context():
    """``multiprocessing``'s fork context, or None where the platform has no fork."""
    import multiprocessing as mp

    return mp.get_context("fork") if "fork" in mp.get_all_start_methods() else None

