"""Helpers for tests: synthetic run files rendered through the simulated camera."""

from __future__ import annotations

import math

import numpy as np

from hardware.sim.camera import PinholeCamera, render_checkerboard, render_marker
from lmee.runfile import RunWriter

T0 = 1_700_000_000_000_000_000
FRAME_NS = 33_333_333


def synthetic_poses(n: int = 30):
    """A smooth path in Σ_R: (x, y, θ) with the start at the camera's look-at point."""
    s = np.linspace(0.0, 1.0, n)
    x = 28.0 * np.sin(2 * math.pi * s)
    y = 82.0 - 3.0 * np.sin(math.pi * s) ** 2
    th = 25.0 * np.sin(2 * math.pi * s) + 8.0 * s
    return np.c_[x, y, th]


def write_synthetic_run(path, poses, camera: PinholeCamera | None = None, seed: int = 0,
                        board=(9, 7, 8.0), bad: dict | None = None, chunk_size: int = 1 << 20,
                        metadata: dict | None = None, next_state_ns: int | None = None, events: dict | None = None):
    """Write a run file: a checkerboard frame, then per pose a joint command/state and a frame.

    ``next_state_ns``: also log the *next* pose's joint state that many ns after each frame
    (nearer in time than the frame's own, as when the next move is quick).

    ``bad`` maps frame index → 'black' | 'white' | 'empty' to spoil a frame; ``events`` frame
    index → [(kind, message, fields)] logged on /rig/event just before it (e.g. a hold).
    Returns the final path.
    """
    cam = camera or PinholeCamera()
    rng = np.random.default_rng(seed)
    bad = bad or {}
    meta = {"run": {"run_id": "test", "seed": seed, "start_ns": T0}, "rig": {"kind": "test"}}
    meta.update(metadata or {})
    with RunWriter(path, metadata=meta, chunk_size=chunk_size) as w:
        if board is not None:
            w.log_image(render_checkerboard(cam, *board, rng=rng), T0, topic="/camera/calibration_image")
        n = len(poses)
        for i, (x, y, th) in enumerate(poses):
            t = T0 + (i + 1) * FRAME_NS
            op = 1 + (4 * i) // n
            if i == 0 or op != 1 + (4 * (i - 1)) // n:
                w.log_event("op_start", f"operation {op}", t - 1000, op=op, cycle=0)
            w.log("/hand/joint_command", {"theta_r_deg": 0.1 * i, "theta_l_deg": -0.1 * i, "op": op,
                                          "cycle": 0, "step": i}, t - 2000)
            w.log("/hand/joint_state", {"theta_r_deg": 0.1 * i, "theta_l_deg": -0.1 * i}, t - 500)
            for kind, message, fields in (events or {}).get(i, ()):
                w.log_event(kind, message, t - 400, **fields)
            img = render_marker(cam, x, y, th, rng=rng)
            kind = bad.get(i)
            if kind == "black":
                img[:] = 0
            elif kind == "white":
                img[:] = 255
            elif kind == "empty":
                img = np.zeros((0, 0), np.uint8)
            if img.size == 0:
                w.log("/camera/image", {"width": 0, "height": 0, "encoding": "mono8", "step": 0,
                                        "data": "", "frame_id": "camera"}, t)
            else:
                w.log_image(img, t)
            w.log("/sim/truth", {"x_mm": x - poses[0][0], "y_mm": y - poses[0][1],
                                 "theta_obj_deg": th - poses[0][2]}, t)
            if next_state_ns is not None:
                w.log("/hand/joint_state", {"theta_r_deg": 0.1 * (i + 1), "theta_l_deg": -0.1 * (i + 1)},
                      t + next_state_ns)
    return w.path


def assert_is_figure(path, min_hw=(300, 400)) -> None:
    """A rendered figure: a PNG that decodes, larger than ``min_hw`` (rows, columns), with many
    colours and plotted colour on it (not a blank page, not arbitrary bytes)."""
    import cv2

    from pathlib import Path

    path = Path(path)
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", path
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    assert img is not None and img.shape[0] > min_hw[0] and img.shape[1] > min_hw[1], (path, None if img is None
                                                                                        else img.shape)
    colours = len(np.unique(img.reshape(-1, 3)[::7], axis=0))
    coloured = np.mean(np.ptp(img.astype(int), axis=2) > 60)          # not grey: plotted data
    assert colours > 50 and coloured > 0.001, (path, colours, coloured)


class busy_cores:
    """``with busy_cores(3):`` — that many processes spinning on one core (another reanalysis on
    the rig PC), each ending itself after ``seconds`` whatever happens to the test; this process
    (every thread of it) and what it starts inside the block run on that core too. Three on one
    core load the test's rig as six on the machine's two did, and leave the other core to the rest
    of the suite: six on both cores had starved other tests' emulated drives (a heartbeat of
    test_hand's lost, 657 ms against 300, in a CI run) and taken a share of every test's CPU."""

    def __init__(self, n: int = 3, seconds: float = 120.0):
        self.n, self.seconds, self.procs = n, seconds, []

    @staticmethod
    def _pin(cpus) -> None:
        import os
        for tid in os.listdir("/proc/self/task"):
            try:
                os.sched_setaffinity(int(tid), cpus)
            except OSError:                   # (a thread that ended meanwhile)
                pass

    def __enter__(self):
        import os
        import subprocess
        import sys
        self.cpus = os.sched_getaffinity(0)
        core = {max(self.cpus)}
        self._pin(core)
        code = f"import time\nend = time.time() + {self.seconds}\nwhile time.time() < end: pass"
        self.procs = [subprocess.Popen([sys.executable, "-c", code], stdin=subprocess.DEVNULL) for _ in range(self.n)]
        return self

    def __exit__(self, *exc):
        for p in self.procs:
            p.kill()
        for p in self.procs:
            p.wait(timeout=10)
        self._pin(self.cpus)


def foxglove_json(msg) -> dict:
    """A decoded protobuf message of a Foxglove schema as the JSON its official JSON Schema
    describes: every field (a protobuf reader sees the defaults of those not sent), times as
    ``{sec, nsec}``, bytes base64, enums as numbers."""
    import base64

    from google.protobuf.descriptor import FieldDescriptor as F

    def one(f, x):
        if f.type == F.TYPE_MESSAGE:
            if f.message_type.full_name in ("google.protobuf.Timestamp", "google.protobuf.Duration"):
                return {"sec": x.seconds, "nsec": x.nanos}
            return foxglove_json(x)
        if f.type == F.TYPE_BYTES:
            return base64.b64encode(x).decode()
        return int(x) if f.type == F.TYPE_ENUM else x

    out = {}
    for f in msg.DESCRIPTOR.fields:
        v = getattr(msg, f.name)
        repeated = f.is_repeated if hasattr(f, "is_repeated") else f.label == F.LABEL_REPEATED
        out[f.name] = [one(f, x) for x in v] if repeated else one(f, v)
    return out


def message_json(schema, channel, data: bytes) -> dict:
    """An MCAP message as the JSON its official Foxglove JSON Schema describes: a JSON channel's
    text as it is, a protobuf channel's message decoded by the file's own schema record (a
    FileDescriptorSet) and then :func:`foxglove_json`."""
    import json

    if channel.message_encoding != "protobuf":
        return json.loads(data)
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

    pool = descriptor_pool.DescriptorPool()
    for fd in descriptor_pb2.FileDescriptorSet.FromString(schema.data).file:
        pool.Add(fd)
    return foxglove_json(message_factory.GetMessageClass(pool.FindMessageTypeByName(schema.name)).FromString(data))


def official_validators(*names):
    """name (e.g. "Log") -> a JSON Schema validator of the official foxglove.<name> schema
    (tests/data/foxglove-jsonschema, from foxglove-sdk)."""
    import json
    from pathlib import Path

    from jsonschema import Draft202012Validator

    base = Path(__file__).resolve().parent / "data" / "foxglove-jsonschema"
    return {n: Draft202012Validator(json.loads((base / f"{n}.json").read_text())) for n in names}


def postgres_bin() -> str | None:
    """The folder of PostgreSQL's server programs (Debian: /usr/lib/postgresql/<v>/bin), or None."""
    import glob
    import shutil
    from pathlib import Path

    found = shutil.which("initdb")
    if found:
        return str(Path(found).resolve().parent)
    hits = sorted(glob.glob("/usr/lib/postgresql/*/bin/initdb"))
    return str(Path(hits[-1]).parent) if hits else None


class PostgresServer:
    """A PostgreSQL server of the test's own: initdb in a fresh folder of the temporary
    directory, listening on 127.0.0.1 at a free port (and a socket in the folder), trust
    auth, stopped and removed by :meth:`stop`. As root it runs as the ``postgres`` user (the
    server refuses root; pytest's own folders are closed to it). Every wait is bounded."""

    def __init__(self):
        import os
        import pwd
        import socket
        import subprocess
        import tempfile
        from pathlib import Path

        self.bin = Path(postgres_bin())
        folder = self.folder = tempfile.mkdtemp(prefix="lmee-pg-")
        self.dir = Path(folder) / "pgdata"
        self.prefix: list[str] = []
        if os.geteuid() == 0:
            self.prefix = ["runuser", "-u", "postgres", "--"]
            pw = pwd.getpwnam("postgres")
            os.chown(folder, pw.pw_uid, pw.pw_gid)
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            self.port = s.getsockname()[1]
        run = lambda *a: subprocess.run([*self.prefix, *a], capture_output=True, text=True, timeout=60,  # noqa: E731
                                        stdin=subprocess.DEVNULL)
        p = run(str(self.bin / "initdb"), "-D", str(self.dir), "-U", "postgres", "--auth=trust", "-E", "UTF8")
        assert p.returncode == 0, p.stderr[-2000:]
        p = run(str(self.bin / "pg_ctl"), "-D", str(self.dir), "-l", str(Path(folder) / "pg.log"), "-w", "-t", "30",
                "-o", f"-h 127.0.0.1 -p {self.port} -k {folder} -c fsync=off", "start")
        assert p.returncode == 0, p.stderr[-2000:] + (Path(folder) / "pg.log").read_text()[-2000:]
        self._run = run
        self.url = f"postgresql+psycopg://postgres@127.0.0.1:{self.port}/postgres"

    def pg_ctl(self, *args: str) -> None:
        """``pg_ctl ARGS`` on this server (``restart -m fast``, ``stop -m immediate``, ``start``), waited for."""
        from pathlib import Path

        opts = ["-o", f"-h 127.0.0.1 -p {self.port} -k {self.folder} -c fsync=off"] if args[0] in ("start", "restart") \
            else []
        p = self._run(str(self.bin / "pg_ctl"), "-D", str(self.dir), "-l", str(Path(self.folder) / "pg.log"), "-w",
                      "-t", "30", *opts, *args)
        assert p.returncode == 0, (args, p.stderr[-2000:])

    def stop(self) -> None:
        import shutil

        try:
            self._run(str(self.bin / "pg_ctl"), "-D", str(self.dir), "-m", "fast", "-w", "-t", "30", "stop")
        finally:
            shutil.rmtree(self.folder, ignore_errors=True)


def postgres_server(plain: bool = False):
    """A generator for a fixture: a PostgreSQL server of the test's own (:class:`PostgresServer`),
    yielding its URL (``plain``: ``postgresql://…``, as a lab writes it, not SQLAlchemy's
    ``postgresql+psycopg://…``) and stopped after; skipped where PostgreSQL is not installed, a
    failure instead on CI (``LMEE_REQUIRE_POSTGRES``)."""
    for server in postgres_servers():
        yield server.url.replace("postgresql+psycopg://", "postgresql://") if plain else server.url


def postgres_servers():
    """As :func:`postgres_server`, yielding the :class:`PostgresServer` itself (a test that
    restarts it: ``server.pg_ctl("restart", "-m", "fast")``)."""
    import os

    import pytest

    if postgres_bin() is None:
        if os.environ.get("LMEE_REQUIRE_POSTGRES"):
            pytest.fail("LMEE_REQUIRE_POSTGRES is set but no PostgreSQL server is installed (ci/pg-install.sh)")
        pytest.skip("no PostgreSQL server here (ci/pg-install.sh installs Debian's)")
    server = PostgresServer()
    try:
        yield server
    finally:
        server.stop()

