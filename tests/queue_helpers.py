"""Helpers for tests that drive a queue and its worker as a lab does: the ``lmee`` command in
its own process, with the queue and the rig locks in the test's folder."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def queue_env(d: Path) -> dict:
    """The environment of the test's lab: its queue database and rig-lock folder in ``d``."""
    return {**os.environ, "LMEE_QUEUE": str(d / "q.sqlite"), "LMEE_RIG_LOCK_DIR": str(d)}


def lmee(d: Path, *args, check=True, timeout=120) -> subprocess.CompletedProcess:
    """``lmee ARGS`` (an AssertionError with its output when ``check`` and it fails)."""
    p = subprocess.run([sys.executable, "-m", "lmee.cli", *args], capture_output=True, text=True, timeout=timeout,
                       env=queue_env(d), stdin=subprocess.DEVNULL)
    if check and p.returncode != 0:
        raise AssertionError(f"lmee {' '.join(args)}: {p.returncode}\n{p.stdout}\n{p.stderr}")
    return p


def worker(d: Path, *args) -> subprocess.Popen:
    """The worker, its Snakemake working directory in the test's folder (not the checkout)."""
    return subprocess.Popen([sys.executable, "-m", "lmee.cli", "queue", "run", "--workdir", str(d / "wd"), *args],
                            env=queue_env(d), stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)


def run_status(d: Path) -> dict:
    """What the acquisition in progress says (the status file the worker's jobs write)."""
    try:
        return json.loads((d / "q.sqlite.d" / "status.json").read_text())
    except (OSError, ValueError):
        return {}


def history(d: Path) -> list:
    return json.loads(lmee(d, "queue", "history", "--json").stdout)


def sim_rig_file(d: Path, name: str, channel: str) -> Path:
    """A rig config of the simulated rig named ``name`` (its file's stem) on a CAN bus of its
    own: its own rig lock, not another test's."""
    text = (REPO / "config" / "rigs" / "sim.yaml").read_text()
    assert "channel: lmee-sim" in text
    p = d / f"{name}.yaml"
    p.write_text(text.replace("channel: lmee-sim", f"channel: {channel}"))
    return p


def wait_for(cond, timeout: float, what: str, state=None):
    """``cond()``'s first true value, looked at every 0.1 s for ``timeout`` seconds; else an
    AssertionError naming ``what`` (and ``state()``, what the test's lab looks like then)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        v = cond()
        if v:
            return v
        time.sleep(0.1)
    raise AssertionError(f"timed out waiting for {what}" + (f"; the queue: {state()}" if state else ""))


def last_controlwords(run_file) -> dict[int, int]:
    """The last controlword the master sent each drive in a run file (RPDO1, 0x200 + node: its
    first two bytes, little-endian): 0 is disable voltage, the hand stopped and disabled."""
    from lmee.runfile import RunReader

    last = {}
    for m in RunReader(run_file).messages(["/can/frames"]):
        if m.data["direction"] == "tx" and 0x201 <= m.data["arbitration_id"] <= 0x27F:
            last[m.data["arbitration_id"]] = int(m.data["data"][2:4] + m.data["data"][:2], 16)
    return last


#: a process on "another PC": its own hostname and pid namespace (it sees none of this PC's
#: processes), the queue's database its only link (as a lab's shared database is)
OTHER_PC = "lmee-other-pc"


def elsewhere_works() -> bool:
    """Whether this PC can start a process as on another PC (root: ``unshare``)."""
    import shutil

    if shutil.which("unshare") is None:
        return False
    p = subprocess.run(["unshare", "--uts", "--pid", "--fork", "--mount-proc", "sh", "-c",
                        f"hostname {OTHER_PC} && hostname"], capture_output=True, text=True, timeout=30)
    return p.returncode == 0 and p.stdout.strip() == OTHER_PC


def elsewhere(*cmd: str) -> list[str]:
    """``cmd`` as a command line run on "another PC" (:data:`OTHER_PC`; :func:`elsewhere_works`)."""
    return ["unshare", "--uts", "--pid", "--fork", "--kill-child", "--mount-proc", "sh", "-c", f'hostname {OTHER_PC} && exec "$@"',
            "sh", *cmd]


def fill(folder: Path) -> Path:
    """Another process's file filling ``folder``'s filesystem to its last byte (``FOLDER/filler``)."""
    import contextlib

    f = folder / "filler"
    fd = os.open(f, os.O_WRONLY | os.O_CREAT | os.O_APPEND)
    try:
        for size in (1 << 16, 512, 1):
            with contextlib.suppress(OSError):
                while os.write(fd, b"\0" * size):
                    pass
    finally:
        os.close(fd)
    return f
