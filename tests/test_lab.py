"""Lab operations without the workflow: the queue database, schedules under an injected
clock, notifications to real servers on 127.0.0.1, the rig lock, suspenders on the
simulated rig."""

from __future__ import annotations

import datetime as dt
import http.server
import itertools
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import yaml

from lmee.cli import main
from lmee.errors import InputError
from lmee.lab.notify import NotifySettings, notify
from lmee.lab.queue import Queue
from lmee.lab.schedule import due, item_name, next_occurrence

REPO = Path(__file__).resolve().parents[1]
_ids = itertools.count()


def _campaign_file(tmp_path, name="c1", **extra):
    cfg = {"campaign": name, "results": str(tmp_path / "results"), "grasp_angles_deg": [4.8],
           "protocol_step_deg": 2.0, **extra}
    p = tmp_path / f"{name}.yaml"
    p.write_text(yaml.safe_dump(cfg))
    return p


def test_queue_add_validates_orders_and_lists(tmp_path, capsys):
    q = str(tmp_path / "q.sqlite")
    c = _campaign_file(tmp_path)
    assert main(["queue", "--queue", q, "add", str(c), "--name", "first"]) == 0
    first = int(capsys.readouterr().out)
    assert main(["queue", "--queue", q, "add", str(c), "--set", "repetitions=2", "--on-failure", "continue",
                 "--retries", "2"]) == 0
    second = int(capsys.readouterr().out)
    # a bad key or value is refused at add, naming it; nothing is queued
    assert main(["queue", "--queue", q, "add", str(c), "--set", "vision.treshold=3"]) == 2
    assert "vision.treshold" in capsys.readouterr().err
    assert main(["queue", "--queue", q, "add", str(c), "--set", "repetitions=0"]) == 2
    assert "repetitions" in capsys.readouterr().err
    assert main(["queue", "--queue", q, "list", "--json"]) == 0
    items = json.loads(capsys.readouterr().out)
    assert [i["id"] for i in items] == [first, second] and items[0]["name"] == "first"
    assert items[1]["overrides"] == {"repetitions": "2"} and items[1]["on_failure"] == "continue"
    with Queue(q) as qq:
        assert qq.get(second).config["repetitions"] == 2                     # merged and validated
        with qq.engine.connect() as c:
            assert c.exec_driver_sql("PRAGMA journal_mode").scalar() == "wal"
        assert qq.get(second).rig == "sim"                                   # the rig its campaign drives
    assert main(["queue", "--queue", q, "move", str(second), "--to", "1"]) == 0
    assert main(["queue", "--queue", q, "list", "--json"]) == 0
    assert [i["id"] for i in json.loads(capsys.readouterr().out)] == [second, first]
    assert main(["queue", "--queue", q, "remove", str(first)]) == 0
    assert main(["queue", "--queue", q, "remove", "99"]) == 2
    assert "queue item 99" in capsys.readouterr().err
    assert main(["queue", "--queue", q, "history", "--json"]) == 0
    assert json.loads(capsys.readouterr().out) == []


@pytest.mark.slow          # ~12 s of processes killed and restarted: make test (test-fast keeps the queue's own tests)
def test_queue_survives_kill_9_during_writes(tmp_path):
    q = tmp_path / "q.sqlite"
    Queue(q).close()
    code = ("import sys; from lmee.lab.queue import Queue\n"
            "q = Queue(sys.argv[1])\n"
            "for i in range(100000):\n"
            "    a = q.add({'campaign': f'c{i}'}, 'x')\n"
            "    q.set_flag('n', i)\n")
    p = subprocess.Popen([sys.executable, "-c", code, str(q)])
    deadline = time.monotonic() + 20
    while time.monotonic() < deadline:
        time.sleep(0.2)
        with Queue(q) as qq:
            if len(qq.items(("pending",))) > 50:
                break
    p.send_signal(signal.SIGKILL)
    p.wait(10)
    with Queue(q) as qq:
        assert qq.integrity() == "ok"
        n = len(qq.items(("pending",)))
        assert n > 50 and qq.flag("n") in (n - 1, n - 2)          # each add and flag was a transaction


def test_schedule_occurrences_and_catch_up():
    berlin = "Europe/Berlin"
    t0 = dt.datetime(2026, 3, 27, 12, 0, tzinfo=dt.timezone.utc).timestamp()
    first = next_occurrence("0 2 * * *", berlin, t0)
    # 02:00 in Berlin on 28 March is 01:00 UTC (CET); on 30 March, after the change to CEST, 00:00 UTC
    assert dt.datetime.fromtimestamp(first, dt.timezone.utc) == dt.datetime(2026, 3, 28, 1, 0, tzinfo=dt.timezone.utc)
    later = next_occurrence("0 2 * * *", berlin, first + 2 * 86400)
    assert dt.datetime.fromtimestamp(later, dt.timezone.utc).hour == 0
    assert due("0 2 * * *", berlin, t0, first - 1) == []
    assert due("0 2 * * *", berlin, t0, first + 5) == [first]
    # a week without a worker: one catch-up item (the latest occurrence), never seven
    week = due("0 2 * * *", berlin, t0, t0 + 7 * 86400)
    assert len(week) == 1 and week[0] > t0 + 6 * 86400
    assert due("0 2 * * *", berlin, t0, t0 + 7 * 86400, catchup="none") == []
    assert item_name("nightly-{date:%Y%m%d}", first, berlin) == "nightly-20260328"
    with pytest.raises(InputError, match="cron"):
        from lmee.lab.schedule import check_cron
        check_cron("every night")


def test_worker_fires_each_occurrence_once_under_an_injected_clock(tmp_path):
    from lmee.lab.worker import Worker

    now = [dt.datetime(2026, 1, 5, 23, 0, tzinfo=dt.timezone.utc).timestamp()]
    q = Queue(tmp_path / "q.sqlite", clock=lambda: now[0])
    cfg = {"campaign": "x", "grasp_angles_deg": [4.8]}
    sid = q.add_schedule("30 1 * * *", "UTC", cfg, "x.yaml", {}, "nightly-{date:%Y%m%d}", "one")
    w = Worker(q, REPO, clock=lambda: now[0])
    assert w.fire_schedules() == []
    now[0] += 3 * 3600                     # 02:00: the 01:30 occurrence is due
    added = w.fire_schedules()
    assert len(added) == 1 and q.get(added[0]).config["campaign"] == "nightly-20260106"
    assert w.fire_schedules() == []        # once
    now[0] += 4 * 86400                    # no worker for four days: one catch-up item
    added = w.fire_schedules()
    assert len(added) == 1 and q.get(added[0]).name == "nightly-20260110"
    q.update_schedule(sid, enabled=0)
    now[0] += 86400
    assert w.fire_schedules() == []
    assert [i.schedule_id for i in q.items(("pending",))] == [sid, sid]


class _Hook(http.server.BaseHTTPRequestHandler):
    received: list = []

    def do_POST(self):
        body = self.rfile.read(int(self.headers["Content-Length"]))
        _Hook.received.append((self.path, self.headers["Content-Type"], json.loads(body)))
        self.send_response(204)
        self.end_headers()

    def log_message(self, *a):
        pass


def test_notifications_arrive_at_local_servers_and_a_failure_is_only_recorded(tmp_path):
    from aiosmtpd.controller import Controller

    class Handler:
        def __init__(self):
            self.messages = []

        async def handle_DATA(self, server, session, envelope):
            self.messages.append((envelope.mail_from, envelope.rcpt_tos, envelope.content.decode()))
            return "250 OK"

    import socket

    with socket.socket() as s0:                   # a free port on the loopback
        s0.bind(("127.0.0.1", 0))
        port = s0.getsockname()[1]
    h = Handler()
    smtp = Controller(h, hostname="127.0.0.1", port=port)
    smtp.start()
    web = http.server.HTTPServer(("127.0.0.1", 0), _Hook)
    threading.Thread(target=web.serve_forever, daemon=True).start()
    try:
        out = tmp_path / "cmd.txt"
        s = NotifySettings(email_to="lab@example.org", smtp_host="127.0.0.1", smtp_port=port,
                           webhook=f"http://127.0.0.1:{web.server_address[1]}/lmee",
                           command=f"echo \"$LMEE_NAME $LMEE_STATUS $LMEE_REPORT\" > {out}", timeout_s=5)
        event = {"item": 3, "name": "nightly-1", "status": "completed", "report": "/r/report.html", "failed_jobs": []}
        results = notify(s, event)
        assert [(c, ok) for c, ok, _ in results] == [("email", True), ("webhook", True), ("command", True)]
        sender, rcpt, text = h.messages[0]
        assert rcpt == ["lab@example.org"] and "Subject: lmee: nightly-1 completed" in text
        assert "report: /r/report.html" in text
        assert _Hook.received[-1] == ("/lmee", "application/json", event)
        assert out.read_text().strip() == "nightly-1 completed /r/report.html"
        # nobody listening: recorded as failed, nothing raised
        bad = NotifySettings(webhook="http://127.0.0.1:9/none", timeout_s=2)
        assert notify(bad, event)[0][:2] == ("webhook", False)
    finally:
        smtp.stop()
        web.shutdown()


@pytest.mark.slow          # two `lmee rig run` subprocesses; the refusal in process: the test below
def test_the_rig_lock_refuses_a_second_driver_naming_the_holder(tmp_path, monkeypatch, capsys):
    from lmee.lab import riglock

    monkeypatch.setenv("LMEE_RIG_LOCK_DIR", str(tmp_path))
    monkeypatch.delenv(riglock.OWNER_ENV, raising=False)
    lock = riglock.rig_lock_path("sim-virtual-lmee-sim")          # config/rigs/sim.yaml's bus
    assert riglock.rig_identity_of_campaign({"rig": "sim"}, REPO) == "sim-virtual-lmee-sim"
    assert riglock.rig_identity_of_campaign({"rig": "sim", "rig_set": {"can.channel": "x"}}, REPO) == "sim-virtual-x"
    with riglock.hold(lock, "lmee queue worker of q"):
        p = subprocess.run([sys.executable, "-m", "lmee.cli", "-q", "rig", "run", "--grasp-angle", "4.8",
                            "-o", str(tmp_path / "r.mcap")], capture_output=True, text=True, timeout=60,
                           env={**os.environ, "LMEE_RIG_LOCK_DIR": str(tmp_path)})
        assert p.returncode == 2
        err = p.stderr.strip().splitlines()
        assert len(err) == 1 and f"held by pid {os.getpid()} (lmee queue worker of q)" in err[0], err
        assert not (tmp_path / "r.mcap").exists() and not (tmp_path / "r.part.mcap").exists()
        # a simulated rig on another virtual bus is another rig: it runs
        p2 = subprocess.run([sys.executable, "-m", "lmee.cli", "-q", "rig", "run", "--grasp-angle", "4.8", "--step",
                             "2", "--set", "can.channel=other-bus", "--set", "sim.speed=500", "-o",
                             str(tmp_path / "r2.mcap")], capture_output=True, text=True, timeout=120,
                            env={**os.environ, "LMEE_RIG_LOCK_DIR": str(tmp_path)})
        assert p2.returncode == 0, p2.stderr
        # the holder's own children (the worker's jobs) go ahead
        monkeypatch.setenv(riglock.OWNER_ENV, str(os.getpid()))
        with riglock.hold(lock, "a job") as fd:
            assert fd is None
    with riglock.hold(lock, "next"):               # released
        pass


@pytest.mark.parametrize("rig", ["sim-lab", "lab-2"])
def test_a_rig_named_otherwise_than_its_kind_is_one_rig_for_every_holder(tmp_path, monkeypatch, capsys, rig):
    """The worker's lock is the one its acquisitions, `lmee rig home`, `calibrate` and `check`
    take, whatever the rig is called: `sim-lab` (a sim rig on slcan) and a lab's `lab-2` (a lab
    rig config of its own, kind lab). While the worker holds it, each is refused naming it."""
    from hardware.rig import load_rig_config
    from lmee.lab import riglock

    monkeypatch.setenv("LMEE_RIG_LOCK_DIR", str(tmp_path))
    monkeypatch.delenv(riglock.OWNER_ENV, raising=False)
    args = ["--rig", rig]
    campaign = {"rig": rig}
    if rig == "lab-2":
        text = (REPO / "config" / "rigs" / "lab.yaml").read_text().replace("channel: can0", "channel: can1")
        assert "channel: can1" in text
        (tmp_path / "lab-2.yaml").write_text(text)
        args += ["--config", str(tmp_path / "lab-2.yaml")]
        campaign["rig_config"] = str(tmp_path / "lab-2.yaml")
    cfg = load_rig_config(rig, campaign.get("rig_config"))
    ident = riglock.rig_identity_of_campaign(campaign, REPO)
    assert ident == riglock.rig_identity(cfg.raw) == {"sim-lab": "sim-slcan-auto", "lab-2": "lab-socketcan-can1"}[rig]
    with riglock.hold(riglock.rig_lock_path(ident), "lmee queue worker of q"):
        for cmd in (["rig", "home"], ["rig", "calibrate", "-o", str(tmp_path / "cal.json")],
                    ["rig", "run", "--grasp-angle", "4.8", "--step", "2", "-o", str(tmp_path / "r.mcap")]):
            assert main([*cmd, *args]) == 2, cmd
            err = capsys.readouterr().err.strip().splitlines()
            assert len(err) == 1 and f"held by pid {os.getpid()} (lmee queue worker of q)" in err[0], (cmd, err)
        assert not list(tmp_path.glob("r*.mcap")) and not (tmp_path / "cal.json").exists()


def test_a_second_worker_is_refused(tmp_path, monkeypatch):
    from lmee.lab.worker import Worker

    monkeypatch.setenv("LMEE_RIG_LOCK_DIR", str(tmp_path))
    q = tmp_path / "q.sqlite"
    Queue(q).close()
    first = subprocess.Popen([sys.executable, "-m", "lmee.cli", "queue", "--queue", str(q), "run"],
                             env={**os.environ, "LMEE_RIG_LOCK_DIR": str(tmp_path)},
                             stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 20
        while time.monotonic() < deadline and not Queue(q).flag("worker"):
            time.sleep(0.1)
        with pytest.raises(InputError, match=f"a worker already runs this queue: .*held by pid {first.pid}"):
            Worker(Queue(q), REPO).run(until_empty=True)
        assert main(["queue", "--queue", str(q), "stop"]) == 0
        assert first.wait(20) == 0
    finally:
        if first.poll() is None:
            first.kill()


# ----------------------------------------------------------------------------- suspenders


def _rig(**over):
    from hardware.rig import load_rig_config
    base = {"can.channel": f"lab-{os.getpid()}-{next(_ids)}", "sim.speed": 500, "sim.seed": 3,
            "sim.bad_frame_rate": 0.0, "camera.frame_every_steps": 3, "suspenders.poll_s": 0.05,
            "suspenders.resume_after_s": 0.2}
    return load_rig_config("sim", overrides={**base, **over})


class _Joints:
    """Records the drives' positions at every check while the run is suspended."""

    def __init__(self):
        self.while_suspended = []

    def __call__(self, state):
        if state.suspended:
            self.while_suspended.append(state.rig.emulator.positions())
        return None


def _run(tmp_path, name, cfg, **kw):
    from hardware.rig import run_protocol
    return run_protocol(cfg, tmp_path / f"{name}.mcap", 4.8, step_deg=2.0, **kw)


def _events(path):
    from lmee.runfile import RunReader
    return [m.data for m in RunReader(path).messages(["/rig/event"])]


@pytest.fixture(scope="module")
def plain_poses(tmp_path_factory):
    from lmee.vision.extract import extract_poses
    d = tmp_path_factory.mktemp("plain")
    return extract_poses(_run(d, "plain", _rig()).path).table


COLS = ["op", "cycle", "theta_r_deg", "theta_l_deg", "x_mm", "y_mm", "theta_obj_deg", "ok"]


@pytest.mark.parametrize("kind", [pytest.param("interlock_file", marks=pytest.mark.slow),     # test-fast: one of the three
                                  pytest.param("camera_dark", marks=pytest.mark.slow), "drive_warning"])
def test_each_suspender_holds_the_hand_and_the_run_is_unchanged(tmp_path, plain_poses, kind):
    from lmee.vision.extract import extract_poses

    joints = _Joints()
    door = tmp_path / "door-open"
    if kind == "interlock_file":
        cfg = _rig(**{"suspenders.interlock_file": str(door)})

        def open_door_at_step_10(state, t=[None]):
            if state.step == 10 and t[0] is None:
                door.touch()
                t[0] = time.monotonic()
                threading.Timer(0.6, door.unlink).start()
            return None
        checks = [open_door_at_step_10, joints]
    elif kind == "camera_dark":
        cfg = _rig(**{"suspenders.camera_dark_below": 60})

        def lights_off_at_step_10(state, done=[]):
            if state.step == 10 and not done:
                state.rig.camera.switch_lights_off(0.6)
                done.append(1)
        checks = [lights_off_at_step_10, joints]
    else:
        cfg = _rig(**{"suspenders.drive_warnings": True})

        def warn_at_step_10(state, done=[]):
            if state.step == 10 and not done:
                state.rig.emulator.warn(2, 0.6)      # EMCY 0x4210, error register 0, for 0.6 s
                done.append(1)
        checks = [warn_at_step_10, joints]
    run = _run(tmp_path, kind, cfg, checks=checks)
    events = _events(run.path)
    kinds = [e["kind"] for e in events if e["kind"] in ("suspended", "resumed")]
    assert kinds[:2] == ["suspended", "resumed"], kinds
    held = next(e for e in events if e["kind"] == "suspended")
    why = held["message"]
    # reaction: the interlock at the very next basic motion; the drive's EMCY within two
    assert held["step"] <= {"interlock_file": 11, "camera_dark": 13, "drive_warning": 12}[kind], held
    assert {"interlock_file": "interlock", "camera_dark": "camera dark", "drive_warning": "drive warning"}[kind] in why
    assert len(joints.while_suspended) >= 2 and all(p == joints.while_suspended[0] for p in joints.while_suspended)
    poses = extract_poses(run.path).table
    assert poses[COLS].equals(plain_poses[COLS])                  # same seed, same poses, to the last digit


def test_a_suspension_longer_than_max_suspend_aborts_the_run(tmp_path):
    from hardware.runner import RunAborted

    door = tmp_path / "door"
    door.touch()
    cfg = _rig(**{"suspenders.interlock_file": str(door), "suspenders.max_suspend_s": 0.5})
    with pytest.raises(RunAborted, match="suspended for more than 0.5 s .*interlock"):
        _run(tmp_path, "r", cfg)
    assert (tmp_path / "r.failed.mcap").exists() and not (tmp_path / "r.mcap").exists()
    assert _events(tmp_path / "r.failed.mcap")[-1]["kind"] == "run_failed"


def test_a_long_suspension_is_notified_once(tmp_path):
    from lmee.lab.queue import Item
    from lmee.lab.worker import Worker

    now = [1_000_000.0]
    q = Queue(tmp_path / "q.sqlite", clock=lambda: now[0])
    out = tmp_path / "said.txt"
    w = Worker(q, REPO, clock=lambda: now[0],
               notify_settings=NotifySettings(command=f"echo \"$LMEE_STATUS $LMEE_MESSAGE\" >> {out}",
                                              suspended_after_s=300))
    w.dir.mkdir(parents=True)
    item = Item(7, "nightly", "nightly", "x.yaml", {"campaign": "nightly"}, {}, "stop", 0, 0, 1.0, "running",
                now[0], None)
    status = {"pid": os.getpid(), "run_id": "g4.8deg_r1", "step": 40, "suspended": "interlock: door",
              "suspended_since": now[0] - 100}
    w.status_file.write_text(json.dumps(status))
    told = w._tell_long_suspension(item, None)
    assert told is None and not out.exists()                 # 100 s: not yet
    now[0] += 250
    told = w._tell_long_suspension(item, told)
    assert told == status["suspended_since"]
    assert out.read_text() == "suspended suspended for 350 s: interlock: door\n"
    now[0] += 600
    assert w._tell_long_suspension(item, told) == told and out.read_text().count("\n") == 1     # once
    assert [n["channel"] for n in q.notifications()] == ["command"]


def test_one_definition_of_a_dark_or_saturated_frame_for_the_preflight_and_the_suspender():
    """`lmee rig check`'s camera line and the camera suspender judge a frame by the same rule
    (lmee.vision.blob.exposure_problem): they agree on a lit, a dark, a saturated frame and on
    a dim one whose mean is dark but whose lit part is not (the old mean-grey rule differed)."""
    import numpy as np

    from hardware.check import exposure_line
    from hardware.suspenders import CameraLight, SuspenderSettings

    rng = np.random.default_rng(0)
    lit = rng.integers(150, 240, (48, 64), dtype=np.uint8)
    dark = (lit * 0.06).astype(np.uint8)
    white = lit.copy()
    white[:, :20] = 255
    dim = np.zeros((48, 64), np.uint8)
    dim[:, :4] = 200                               # mean 12.5, but a lit part
    light = CameraLight(SuspenderSettings(camera_dark_below=40, camera_saturated_above=255))
    verdicts = {}
    for name, img in (("lit", lit), ("dark", dark), ("white", white), ("dim", dim)):
        line = exposure_line(img)
        assert line.ok == (light.frame(img) is None), name
        verdicts[name] = line.ok
    assert verdicts == {"lit": True, "dark": False, "white": False, "dim": True}


def test_which_rig_is_simulated_is_its_config_kind_never_its_name(tmp_path):
    """A lab's own simulated rig named `bench`: loaded by that name, the campaign is
    simulated (its runs get a seed of their own), and the lock identity is a sim rig's."""
    import yaml

    from hardware.rig import load_rig_config
    from lmee.campaign import PlannedRun, acquire_settings, campaign_is_simulated
    from lmee.lab.riglock import rig_identity_of_campaign

    bench = tmp_path / "bench.yaml"
    bench.write_text((REPO / "config" / "rigs" / "sim.yaml").read_text())
    assert load_rig_config("bench", bench).kind == "sim"
    cfg = {"rig": "bench", "rig_config": str(bench), "rig_set": {"sim.seed": 5}, "frame_every_steps": 2}
    assert campaign_is_simulated(cfg)
    assert acquire_settings(cfg, PlannedRun("g4.8deg_r1", 4.8, 1))["sim.seed"] == 5 + 1000 + 48
    assert rig_identity_of_campaign(cfg, REPO).startswith("sim-virtual-")
    lab = tmp_path / "lab-2.yaml"
    lab.write_text(yaml.safe_dump({**yaml.safe_load((REPO / "config" / "rigs" / "lab.yaml").read_text())}))
    assert not campaign_is_simulated({"rig": "lab-2", "rig_config": str(lab), "rig_set": {}})
