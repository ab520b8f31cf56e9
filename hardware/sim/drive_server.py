"""The emulated drives in a process of their own, behind an emulated slcan USB–CAN adapter.

    python -m hardware.sim.drive_server '{"node_ids": [1, 2], "speed": 20, ...}'

starts :class:`hardware.sim.drives.DriveEmulator` on a virtual bus private to this process
and :class:`hardware.sim.slcan.SlcanAdapter` on it, prints one JSON line
``{"interface": "slcan", "channel": "/dev/pts/N", "pid": ...}`` and then answers requests
on standard input, one JSON line each (the twin reads the drives' positions through it,
as physics would; the master never does): ``{"op": "positions"}``, ``{"op": "drives"}``
(state and mode per node), ``{"op": "warn", "node": n, "seconds": s}``, ``{"op": "stop"}``.
It exits on ``stop`` or when standard input closes (its parent is gone), so it never
outlives the run. :func:`remote_drives` is the parent's side.
"""

from __future__ import annotations

import contextlib
import json
import os
import queue
import subprocess
import sys
import threading
from types import SimpleNamespace
from typing import Iterator

__all__ = ["RemoteDrives", "remote_drives", "main"]


def main(argv=None) -> int:
    from hardware.sim.drives import DriveEmulator
    from hardware.sim.slcan import SlcanAdapter

    settings = json.loads((argv or sys.argv[1:])[0])
    node_ids = settings.pop("node_ids")
    for k, v in settings.items():          # JSON object keys are strings; node ids are ints
        if isinstance(v, dict):
            settings[k] = {int(n): x for n, x in v.items()}
    channel = f"lmee-slcan-{os.getpid()}"
    emu = DriveEmulator(channel, node_ids, **settings)
    adapter = SlcanAdapter(channel).start()
    emu.start()
    out = sys.stdout
    out.write(json.dumps({"interface": "slcan", "channel": adapter.path, "pid": os.getpid()}) + "\n")
    out.flush()
    try:
        for line in sys.stdin:
            req = json.loads(line)
            op = req.get("op")
            if op == "positions":
                reply = {"positions": {str(k): v for k, v in emu.positions().items()}}
            elif op == "drives":
                reply = {"drives": {str(n): {"state": d.state, "mode": d.mode, "moving": d.motion.moving}
                                    for n, d in emu.drives.items()}}
            elif op == "warn":
                emu.warn(int(req["node"]), float(req["seconds"]))
                reply = {}
            elif op == "adapter":
                reply = {"frames": adapter.frames, "errors": adapter.errors, "bitrate": adapter.bitrate,
                         "open": adapter.open}
            elif op == "stop":
                break
            else:
                reply = {"error": f"unknown op {op!r}"}
            out.write(json.dumps(reply) + "\n")
            out.flush()
    finally:
        emu.stop()
        adapter.stop()
    return 0


class RemoteDrives:
    """The parent's handle on a drive server: the same reading API as
    :class:`~hardware.sim.drives.DriveEmulator` (``positions()``, ``drives``, ``warn()``),
    plus ``interface``/``channel`` for the master's bus config."""

    def __init__(self, node_ids, timeout_s: float = 20.0, **settings):
        cmd = [sys.executable, "-m", "hardware.sim.drive_server", json.dumps({"node_ids": list(node_ids), **settings})]
        from lmee.lab import ITEM_ENV
        from lmee.processes import die_with_parent

        # the drives stand for the hand's own: not a process of the queue item, which the worker's
        # abort path signals (a drive that went away first could not be disabled); they end
        # when the run stops them, or with the process that started them
        env = {k: v for k, v in os.environ.items() if k != ITEM_ENV}
        root = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
        env["PYTHONPATH"] = root + os.pathsep + env.get("PYTHONPATH", "")
        self.proc = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, env=env,
                                     preexec_fn=die_with_parent)
        self._lock = threading.Lock()
        self._lines: queue.Queue = queue.Queue()
        threading.Thread(target=self._read_lines, name="drive-server-replies", daemon=True).start()
        hello = self._readline(timeout_s)
        if not hello:
            self.stop()
            raise RuntimeError(f"the emulated drive server did not start (exit {self.proc.poll()})")
        info = json.loads(hello)
        self.interface, self.channel, self.pid = info["interface"], info["channel"], info["pid"]

    def _read_lines(self) -> None:
        with self.proc.stdout:
            for line in self.proc.stdout:       # until the server exits
                self._lines.put(line)
        self._lines.put("")

    def _readline(self, timeout_s: float) -> str:
        try:
            return self._lines.get(timeout=timeout_s)
        except queue.Empty:
            return ""

    def _ask(self, req: dict) -> dict:
        with self._lock:
            if self.proc.poll() is not None:
                raise RuntimeError(f"the emulated drive server has exited ({self.proc.returncode})")
            self.proc.stdin.write(json.dumps(req) + "\n")
            self.proc.stdin.flush()
            line = self._readline(10.0)
        if not line:
            raise RuntimeError("the emulated drive server did not answer")
        return json.loads(line)

    def positions(self) -> dict[int, int]:
        return {int(k): v for k, v in self._ask({"op": "positions"})["positions"].items()}

    @property
    def drives(self) -> dict:
        """A snapshot per node: ``state``, ``mode``, ``motion.moving``."""
        return {int(k): SimpleNamespace(state=v["state"], mode=v["mode"], motion=SimpleNamespace(moving=v["moving"]))
                for k, v in self._ask({"op": "drives"})["drives"].items()}

    def warn(self, node_id: int, seconds: float) -> None:
        self._ask({"op": "warn", "node": int(node_id), "seconds": float(seconds)})

    def adapter(self) -> dict:
        return self._ask({"op": "adapter"})

    def kick(self) -> None:
        pass

    def stop(self) -> None:
        if self.proc.poll() is None:
            with contextlib.suppress(OSError, ValueError):
                self.proc.stdin.write(json.dumps({"op": "stop"}) + "\n")
                self.proc.stdin.close()
            try:
                self.proc.wait(timeout=5)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=5)


@contextlib.contextmanager
def remote_drives(node_ids, **settings) -> Iterator[RemoteDrives]:
    """Run the drives in a drive server process until exit (see the module docstring)."""
    rd = RemoteDrives(node_ids, **settings)
    try:
        yield rd
    finally:
        rd.stop()


if __name__ == "__main__":
    sys.exit(main())
