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
