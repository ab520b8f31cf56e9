"""Nothing lost, nothing swallowed (issue 35): every CAN frame to the hand's close, one `end`
per run, crash leftovers, the lock proven by the lock. On `sim` and on a lab-like rig: the
sim-lab config under a name that is not its kind (`bench-3`), drives behind the emulated slcan
adapter in a process of their own; the lab-like runs are marked slow (`make test` runs them)."""

from __future__ import annotations

import itertools
from pathlib import Path
import os
import shutil
import threading

import pytest

from hardware.cia402 import state_of
from hardware.rig import default_rig_file, home_rig, load_rig_config, run_protocol
from hardware.runner import Runner
from lmee.runfile import RunReader

_ids = itertools.count()
STEP = 2.0
NODES = (1, 2)


@pytest.fixture(params=["sim", pytest.param("bench-3", marks=pytest.mark.slow)])
def rig_config(request, tmp_path_factory):
    """The rig config of a test: ``sim`` (in-process virtual bus), or sim-lab's file copied to
    ``bench-3.yaml`` (slcan, drives in their own process, a rig name that is not its kind)."""
    base = {"sim.speed": 500, "sim.seed": 3, "sim.bad_frame_rate": 0.0, "camera.frame_every_steps": 50}

    def make(**over):
        if request.param == "sim":
            return load_rig_config("sim", overrides={"can.channel": f"lost-{os.getpid()}-{next(_ids)}", **base,
                                                     **over})
        path = tmp_path_factory.mktemp("rigs") / "bench-3.yaml"
        shutil.copy(default_rig_file("sim-lab"), path)
        return load_rig_config(path=path, overrides={**base, **over})

    return make


def _frames(path):
    """(log time, frame) of every /can/frames message, and the log time of the last event."""
    r = RunReader(path)
    frames = [(m.log_time_ns, m.data) for m in r.messages(["/can/frames"])]
    events = [(m.log_time_ns, m.data) for m in r.messages(["/rig/event"])]
    return frames, events


def assert_shutdown_recorded(path):
    """The run file holds the hand's shutdown, after the run's last event: NMT pre-operational
    (COB-ID 0, command 0x80) to every node is the last frame the master sent."""
    frames, events = _frames(path)
    last_event = events[-1][0]
    tx = [(t, d) for t, d in frames if d["direction"] == "tx"]
    assert [(d["arbitration_id"], d["data"]) for _, d in tx[-len(NODES):]] == [(0, f"80{n:02x}") for n in NODES]
    assert all(t >= last_event for t, _ in tx[-len(NODES):])


def last_states(path) -> dict[int, str]:
    """node -> the CiA 402 state of its last TPDO1 (statusword) in the file."""
    frames, _ = _frames(path)
    out = {}
    for _, d in frames:
        if d["direction"] == "rx" and d["arbitration_id"] - 0x180 in NODES and len(d["data"]) >= 4:
            out[d["arbitration_id"] - 0x180] = state_of(int.from_bytes(bytes.fromhex(d["data"])[:2], "little"))
    return out


def test_a_homing_file_ends_with_the_hands_shutdown(rig_config, tmp_path):
    h = home_rig(rig_config(), tmp_path / "home.mcap")
    assert h.path.name == "home.mcap" and all(h.homed.values())
    assert_shutdown_recorded(h.path)


def test_a_failed_bring_up_keeps_the_sdo_abort_and_names_its_code(rig_config, tmp_path):
    """Node 2 answers the write of its profile acceleration (0x6083) with SDO abort 0x06090031:
    the error names the code, and the .failed.mcap holds the exchange — the request and the
    abort frame (command 0x80, the index, the code) — then the shutdown."""
    from hardware.hand import HandFault

    cfg = rig_config(**{"sim.faults": "{sdo_abort: {2: [0x6083, 0x06090031]}}"})
    with pytest.raises(HandFault, match=r"node 2 .*0x6083.*0x06090031"):
        run_protocol(cfg, tmp_path / "r.mcap", 4.8, step_deg=STEP)
    failed = tmp_path / "r.failed.mcap"
    assert failed.exists() and not (tmp_path / "r.mcap").exists()
    frames, events = _frames(failed)
    sdo = [(d["direction"], d["data"]) for _, d in frames if d["arbitration_id"] in (0x602, 0x582)]
    request = next(i for i, (way, data) in enumerate(sdo) if way == "tx" and data[2:6] == "8360")
    assert sdo[request + 1] == ("rx", "8083600031000906")          # abort, 0x6083:0, code 0x06090031 (LE)
    assert events[-1][1]["kind"] == "run_failed" and "0x06090031" in events[-1][1]["message"]
    assert_shutdown_recorded(failed)


class _LateFault:
    """A critical subscriber (as the recorder is) that fails on the CAN receive thread after the
    plan's last step, before the runner decides how the run ended: at ``run_end`` it waits
    (bounded) until the bus thread's next frame has made it fail."""

    critical = True
    thread_safe = True          # called by the main thread and the bus thread at once

    def __init__(self):
        self.armed, self.failed = threading.Event(), threading.Event()

    def __call__(self, doc):
        if doc.kind == "event" and doc.data["kind"] == "run_end":
            self.armed.set()
            assert self.failed.wait(10), "no CAN frame arrived after the last step"
        elif (doc.kind == "message" and self.armed.is_set() and not self.failed.is_set()
              and threading.current_thread() is not threading.main_thread()):
            self.failed.set()
            raise OSError(5, "Input/output error (injected after the last step)")


def test_a_fault_between_the_last_step_and_the_end_gives_one_failed_end(rig_config, tmp_path):
    docs = []
    runner = Runner(subscribers=[docs.append])
    late = _LateFault()
    with pytest.raises(OSError, match="injected after the last step"):
        run_protocol(rig_config(), tmp_path / "r.mcap", 4.8, step_deg=STEP, runner=runner, subscribers=[late])
    assert late.failed.is_set()
    ends = [d for d in docs if d.kind == "end"]
    assert len(ends) == 1 and "injected after the last step" in ends[0].data["error"]
    failed = tmp_path / "r.failed.mcap"
    assert failed.exists() and not (tmp_path / "r.mcap").exists()
    _, events = _frames(failed)
    kinds = [e["kind"] for _, e in events]
    assert kinds.count("run_failed") == 1 and kinds[-1] == "run_failed"
    assert last_states(failed) == {1: "SWITCH ON DISABLED", 2: "SWITCH ON DISABLED"}
    assert_shutdown_recorded(failed)          # and the file runs on to the hand's close


# ----------------------------------------------------------------------------- the rig lock

_HOLD = """
import fcntl, os, sys, time
fd = os.open(sys.argv[1], os.O_RDWR | os.O_CREAT)
fcntl.flock(fd, fcntl.LOCK_EX)
print("held", flush=True)
time.sleep(60)
"""


def _third_holder(path):
    """A process of its own holding the flock (without writing its name into the file: another
    tool, or a holder between its flock and its write)."""
    import subprocess
    import sys

    p = subprocess.Popen([sys.executable, "-c", _HOLD, str(path)], stdout=subprocess.PIPE, text=True)
    assert p.stdout.readline().strip() == "held"
    return p


def test_the_rig_lock_is_inherited_only_from_a_process_that_holds_it_now(rig_config, tmp_path, monkeypatch):
    """A job whose LMEE_RIG_LOCK_OWNER names a live process that does not hold the lock (its
    pid still in the lock file's text, as after a kill -9) goes ahead only by taking the lock;
    while a third process holds it, the job is refused naming that holder. The owner holding
    it: the job (a child of it) goes ahead."""
    import subprocess
    import sys

    from lmee.lab import riglock

    lock = riglock.rig_lock_path(riglock.rig_identity(rig_config().raw))
    lock.parent.mkdir(parents=True, exist_ok=True)
    owner = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])     # alive, holds nothing
    third = None
    try:
        lock.write_text(f"pid {owner.pid} (lmee queue worker of q, item 1)\n")     # its stale text
        monkeypatch.setenv(riglock.OWNER_ENV, str(owner.pid))
        third = _third_holder(lock)
        with pytest.raises(riglock.RigBusy, match=rf"held by pid {third.pid} \(") as e:
            with riglock.hold(lock, "lmee rig run r.mcap"):
                pass
        assert "\n" not in str(e.value)
        # the holder named, but no ancestor of this process: refused all the same
        monkeypatch.setenv(riglock.OWNER_ENV, str(third.pid))
        with pytest.raises(riglock.RigBusy, match=rf"held by pid {third.pid} \("):
            with riglock.hold(lock, "lmee rig run r.mcap"):
                pass
        third.kill()
        third.wait(10)
        with riglock.hold(lock, "lmee rig run r.mcap") as fd:        # nobody holds it: the job takes it
            assert fd is not None and riglock.flock_holders(lock) == {os.getpid()}
    finally:
        for p in (owner, third):
            if p is not None:
                p.kill()
                p.wait(10)
    # the owner (this process) holds it: its child goes ahead without taking it
    code = ("import sys; from lmee.lab import riglock\n"
            "with riglock.hold(sys.argv[1], 'a job') as fd: print('ahead' if fd is None else 'took it')")
    with riglock.hold(lock, "lmee queue worker of q, item 2", inherit=False):
        monkeypatch.setenv(riglock.OWNER_ENV, str(os.getpid()))
        child = subprocess.run([sys.executable, "-c", code, str(lock)], capture_output=True, text=True, timeout=60)
        assert child.returncode == 0 and child.stdout.strip() == "ahead", child.stderr


# ----------------------------------------------------------------------------- crash leftovers


@pytest.fixture(scope="module")
def big_run(tmp_path_factory):
    """A finished run whose archive takes long enough to be killed mid-way (30 noisy VGA frames)."""
    import numpy as np

    from lmee.runfile import RunWriter

    rng = np.random.default_rng(7)
    path = tmp_path_factory.mktemp("big") / "run.mcap"
    with RunWriter(path, metadata={"rig": {"kind": "sim"}, "run": {"run_id": "big"}}) as w:
        for i in range(30):
            t = 1_000_000_000 + i * 10_000_000
            w.log("/hand/joint_state", {"theta_r_deg": 0.1 * i, "theta_l_deg": -0.1 * i}, t)
            w.log_image(rng.integers(0, 255, (480, 640), dtype=np.uint8), t + 1)
    return path


def _contents(path):
    """Every message (topic, log time, data) and every metadata record, the archive's own time left out."""
    import json

    r = RunReader(path)
    messages = [(m.topic, m.log_time_ns, json.dumps(m.data, sort_keys=True, default=str)) for m in r.messages()]
    meta = {k: dict(v) for k, v in r.metadata.items()}       # read by the scan
    meta["run"]["archived"] = {k: v for k, v in meta["run"]["archived"].items() if k != "created_utc"}
    return messages, meta


@pytest.mark.slow          # make test; test-fast keeps its module's other tests (its 90 s)
def test_a_killed_archive_leaves_nothing_that_blocks_the_next(big_run, tmp_path, capsys, caplog):
    """kill -9 during `lmee archive` leaves its .NAME.archiving; archiving again takes it over,
    says so, and writes the same archive as an uninterrupted one. A temporary file that a live
    process holds is refused in one line naming the file and the holder."""
    import signal
    import subprocess
    import sys
    import time

    from lmee.cli import main
    from lmee.runfile.archive import archive_run

    out = tmp_path / "out"
    out.mkdir()
    leftover = out / ".run.mcap.archiving"
    proc = subprocess.Popen([sys.executable, "-m", "lmee.cli", "-q", "archive", str(big_run), "-o", str(out),
                             "--threads", "1"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and proc.poll() is None and not (leftover.exists()
                                                                     and leftover.stat().st_size > 0):
        time.sleep(0.005)
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=10)
    assert proc.returncode == -signal.SIGKILL and leftover.exists() and not (out / "run.mcap").exists()
    capsys.readouterr()
    assert main(["archive", str(big_run), "-o", str(out)]) == 0
    assert f"{leftover}: left by a command that was killed; taken over" in caplog.text
    assert not leftover.exists()
    reference = archive_run(big_run, tmp_path / "ref.mcap").path
    assert _contents(out / "run.mcap") == _contents(reference)
    # a live process writing it: refused, naming the file and the holder; nothing touched
    (out / "run.mcap").unlink()
    holder = _third_holder(leftover)
    try:
        assert main(["archive", str(big_run), "-o", str(out)]) == 1
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and str(leftover) in err[0] and f"pid {holder.pid} (" in err[0], err
        assert leftover.exists() and not (out / "run.mcap").exists()
    finally:
        holder.kill()
        holder.wait(10)


def test_a_killed_recovery_leaves_nothing_that_blocks_the_next_and_no_traceback(big_run, tmp_path, capsys,
                                                                                 caplog):
    from lmee.cli import main

    (tmp_path / ".fixed.mcap.recovering").write_bytes(b"\x89MCAP0\r\n half")      # a killed recover's leftover
    assert main(["recover", str(big_run), "-o", str(tmp_path / "fixed.mcap")]) == 0
    assert "taken over" in caplog.text and (tmp_path / "fixed.mcap").exists()
    capsys.readouterr()
    assert not (tmp_path / ".fixed.mcap.recovering").exists()
    # an OSError (a folder that cannot hold files) is one line naming the file, exit 1
    assert main(["recover", str(big_run), "-o", "/proc/fixed.mcap"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "/proc/.fixed.mcap.recovering" in err[0] and "Traceback" not in err[0], err


# ----------------------------------------------------------------------------- no error swallowed


def test_feasible_says_no_for_what_the_model_refuses_and_lets_a_bug_through(monkeypatch):
    import lmee.model.simulation as sim
    from lmee.analysis.design import feasible
    from lmee.model.params import load_params

    p = load_params()
    assert feasible(p, 4.8, 0.5) and not feasible(p, 4.8, 0.0)        # a step the model refuses: not a run

    def broken(*a, **k):
        raise ZeroDivisionError("a bug in the model")

    monkeypatch.setattr(sim, "simulate_path", broken)
    with pytest.raises(ZeroDivisionError, match="a bug in the model"):   # not "no candidate within reach"
        feasible(p, 4.8, 0.5)


def test_an_archived_run_that_cannot_be_read_is_none_and_a_wrong_record_names_the_file(tmp_path, monkeypatch):
    import lmee.campaign as campaign
    from lmee.runfile import RunFileError, RunWriter

    (tmp_path / "garbage.mcap").write_text("garbage\n")
    assert campaign._read_archived(tmp_path / "garbage.mcap") == (None, 20.0, None)
    bad = tmp_path / "bad.mcap"
    with RunWriter(bad, metadata={"run": {"grasp_angle_deg": "four"}, "rig": {"kind": "sim"}}) as w:
        w.log("/hand/joint_state", {"theta_r_deg": 0.0, "theta_l_deg": 0.0}, 1)
    with pytest.raises(RunFileError, match=rf"{bad}: its run record's grasp_angle_deg 'four'"):
        campaign._read_archived(bad)

    class Broken:
        def __init__(self, path):
            raise MemoryError("not a reading problem")

    import lmee.runfile as runfile
    monkeypatch.setattr(runfile, "RunReader", Broken)
    with pytest.raises(MemoryError):
        campaign._read_archived(bad)


def test_no_input_is_validated_by_assert():
    """`python -O` removes asserts: the library (lmee/, hardware/, workflow/) has none, and
    parse_candidates refuses what it refused with them."""
    import ast
    from pathlib import Path

    from lmee.analysis.design import parse_candidates

    root = Path(__file__).resolve().parents[1]
    found = [f"{p.relative_to(root)}:{n.lineno}" for d in ("lmee", "hardware", "workflow") for p in (root / d).rglob("*.py")
             for n in ast.walk(ast.parse(p.read_text())) if isinstance(n, ast.Assert)]
    assert not found, found
    for spec in ("grasp_angle_deg=5:1:1", "grasp_angle_deg=1:5:0", "hand.L_mm=1:2:1",
                 "grasp_angle_deg=1:2:1 grasp_angle_deg=1:2:1", "grasp_angle_deg=1:x:1"):
        with pytest.raises(ValueError, match="--candidates"):
            parse_candidates(spec)


def test_the_review_counts_and_says_the_frames_it_cannot_decode(tmp_path, caplog):
    from mcap.reader import make_reader

    from hardware.sim.camera import PinholeCamera, render_marker
    from lmee.cli import main
    from lmee.runfile import RunWriter, image_protobuf

    run = tmp_path / "r.mcap"
    cam = PinholeCamera()
    with RunWriter(run, metadata={"run": {"run_id": "r"}, "rig": {"kind": "sim"}}) as w:
        for i in range(6):
            t = 1_000_000_000 + i * 10_000_000
            w.log("/hand/joint_state", {"theta_r_deg": 0.1 * i, "theta_l_deg": -0.1 * i}, t)
            if i == 3:           # a frame without its pixels
                w._log_bytes("/camera/image", image_protobuf(None, t + 1, width=8, height=8, step=8,
                                                              encoding="mono8", data=b""), t + 1)
            else:
                w.log_image(render_marker(cam, 0.0, 82.0, 2.0 * i), t + 1)
    out = tmp_path / "r.review.mcap"
    assert main(["review", str(run), "-o", str(out)]) == 0
    assert f"{run}: 1 recorded frame(s) could not be decoded" in caplog.text
    with open(out, "rb") as f:
        meta = {m.name: m.metadata for m in make_reader(f).iter_metadata()}
        f.seek(0)
        said = [m.data for _, ch, m in make_reader(f).iter_messages(topics=["/rig/status"])
                if b"cannot be decoded" in m.data]
    assert meta["lmee.review"]["frames"] == "5" and meta["lmee.review"]["undecodable_frames"] == "1"
    assert len(said) == 1


# ----------------------------------------------------------------------------- documents declared once


def test_documents_are_checked_as_they_are_emitted_in_the_suite():
    from lmee.documents import CHECK_ENV, DocumentError

    assert os.environ.get(CHECK_ENV) == "1"           # conftest: the whole suite, its subprocesses too
    r = Runner()
    with pytest.raises(DocumentError, match="progress: missing field 'total'"):
        r.emit("progress", {"done": 1, "op": 1, "cycle": 0})
    with pytest.raises(DocumentError, match="event: missing field 'level'"):
        r.emit("event", {"kind": "x", "message": "", "file": "f", "line": 1, "fields": {}})


def test_the_run_file_schemas_agree_with_the_documents_declaration():
    """/hand/* and /rig/event are declared in lmee.documents; the run file's JSON Schemas of
    them (lmee.runfile.schema) name the same fields with the same types, and require no field
    the declaration leaves optional."""
    from lmee.documents import KINDS
    from lmee.runfile.schema import SCHEMAS

    json_type = {int: "integer", float: "number", (int, float): "number", str: "string", bool: "boolean"}
    for topic, kind in (("/hand/joint_command", "joint_command"), ("/hand/joint_state", "joint_state")):
        props = {k: v for k, v in SCHEMAS[topic]["properties"].items() if k != "timestamp"}
        assert set(props) == set(KINDS[kind]), topic
        for name, f in KINDS[kind].items():
            assert props[name]["type"] == json_type[f.type], (topic, name)
        required = {n for n, f in KINDS[kind].items() if f.required}
        assert set(SCHEMAS[topic]["required"]) - {"timestamp"} <= required, topic
    event = SCHEMAS["/rig/event"]
    for name in ("kind", "message", "level", "file", "line"):
        assert event["properties"][name]["type"] == json_type[KINDS["event"][name].type], name
    assert set(event["required"]) - {"timestamp"} <= {n for n, f in KINDS["event"].items() if f.required}


# ----------------------------------------------------------------------------- the catalogue compares what it stores


def test_the_catalogue_knows_a_run_given_by_a_relative_path_and_a_vanished_file_is_missing(tmp_path, monkeypatch):
    from runs import synthetic_poses, write_synthetic_run

    from lmee.catalog import Catalog

    run = write_synthetic_run(tmp_path / "r.mcap", synthetic_poses(4))
    other = write_synthetic_run(tmp_path / "o.mcap", synthetic_poses(4), seed=1)
    cat = Catalog(f"sqlite:///{tmp_path / 'cat.sqlite'}")
    monkeypatch.chdir(tmp_path)
    assert cat.index([Path("r.mcap"), Path("o.mcap")])["added"] == 2
    again = cat.index([Path("r.mcap")])                   # relative again: the same row, not re-read
    assert again["unchanged"] == 1 and again["added"] == again["updated"] == 0
    assert [r["path"] for r in cat.query()] == sorted([str(run), str(other)])
    import lmee.catalog as catalog
    real = catalog.run_row

    def vanishing(p, **kw):                               # the file goes while the index reads it
        os.unlink(p)
        return real(p, **kw)

    st = other.stat()
    os.utime(other, ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))      # changed: it will be read again
    monkeypatch.setattr(catalog, "run_row", vanishing)
    got = cat.index([Path("o.mcap"), tmp_path / "never.mcap"])         # and one never there at all
    assert got["missing"] == 2 and got["added"] == got["updated"] == 0
    rows = {Path(r["path"]).name: r["state"] for r in cat.query()}
    assert rows == {"r.mcap": "complete", "o.mcap": "missing"}


_ACQUIRE_DRIVER = '''
import logging, os, runpy, signal, sys, types
from pathlib import Path
REPO, d = Path(sys.argv[1]), Path(sys.argv[2])
sys.path[:0] = [str(REPO / "workflow" / "scripts"), str(REPO)]
from lmee.campaign import plan_runs, validate_campaign
cfg = validate_campaign({"campaign": "t", "rig": "sim", "grasp_angles_deg": [2.4], "repetitions": 1,
                         "protocol_step_deg": 2.0, "frame_every_steps": 4, "params": str(REPO / "config" / "hand.yaml"),
                         "rig_set": {"sim.speed": 200, "can.channel": sys.argv[3]}},
                        REPO / "workflow" / "schemas" / "config.schema.yaml")
cfg["_provenance"] = {"rig": "sim", "simulated": True}
run_id = plan_runs(cfg)[0].run_id
snakemake = types.SimpleNamespace(config=cfg, wildcards=types.SimpleNamespace(run=run_id),
                                  output=types.SimpleNamespace(run=str(d / "run.mcap")), log=[str(d / "acquire.log")])
info = logging.Logger.info
def stopped_as_it_says_what_it_recorded(self, *a, **k):     # the run's file is final by then
    if self.name == "acquire":
        os.kill(os.getpid(), signal.SIGTERM)
    return info(self, *a, **k)
logging.Logger.info = stopped_as_it_says_what_it_recorded
runpy.run_path(str(REPO / "workflow" / "scripts" / "acquire.py"), init_globals={"snakemake": snakemake})
'''


@pytest.mark.slow          # a rig run in a process of its own: make test
def test_a_stop_once_the_run_is_recorded_leaves_the_acquire_job_done(tmp_path):
    """The workflow's acquire script, its run file final, is not killed by a stop (a worker's
    SIGTERM for an abort that comes in the run's last moment): it ends 0, so Snakemake keeps the
    complete run. (Killed then, Snakemake removed the finished file as a failed job's output.)"""
    import subprocess
    import sys

    repo = Path(__file__).resolve().parents[1]
    driver = tmp_path / "driver.py"
    driver.write_text(_ACQUIRE_DRIVER)
    p = subprocess.run([sys.executable, str(driver), str(repo), str(tmp_path), f"lmee-stop-late-{os.getpid()}"],
                       capture_output=True, text=True, timeout=120, stdin=subprocess.DEVNULL)
    assert p.returncode == 0, (p.returncode, p.stderr[-2000:])
    r = RunReader(tmp_path / "run.mcap")
    assert r.scan().metadata["run"]["run_id"] == "g2.4deg_r1" and "moves" in (tmp_path / "acquire.log").read_text()
