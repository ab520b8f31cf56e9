"""Benchmark: the queue's overhead per item, and the suspender's reaction time.

1. The same small campaign (simulated rig, one grasp angle, 2 deg basic motions) three
   times: once straight through Snakemake (workflow + report, as `make reproduce` does),
   then twice as queue items run by one `lmee queue run --until-empty`. The overhead per
   item is the worker's wall time per item minus the direct run's (goal < 2 s).
2. A run with an interlock file suspender: the file appears at basic motion 10; the time
   and the number of basic motions until the hand holds (goal: within one basic motion).
"""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

_here = os.path.dirname(os.path.abspath(__file__))
sys.path[:] = [p for p in sys.path if os.path.abspath(p or os.curdir) != _here]

import yaml  # noqa: E402

REPO = Path(__file__).resolve().parents[1]


def _campaign(d: Path, name: str) -> Path:
    cfg = {"campaign": name, "results": str(d / "results"), "rig": "sim",
           "rig_set": {"sim.speed": 200, "can.channel": f"bench-q-{name}", "sim.seed": 3},
           "grasp_angles_deg": [4.8], "protocol_step_deg": 2.0, "frame_every_steps": 2,
           "identify": {"bootstrap": 0}, "sensitivity": {"points": 3}}
    p = d / f"{name}.yaml"
    p.write_text(yaml.safe_dump(cfg))
    return p


def overhead() -> None:
    with tempfile.TemporaryDirectory() as tmp:
        d = Path(tmp)
        env = {**os.environ, "LMEE_QUEUE": str(d / "q.sqlite"), "LMEE_RIG_LOCK_DIR": str(d)}
        direct = _campaign(d, "direct")
        t0 = time.perf_counter()
        smk = [sys.executable, "-m", "snakemake", "--profile", "workflow/profiles/default", "--configfile", str(direct)]
        subprocess.run(smk, cwd=REPO, check=True, capture_output=True, env=env)
        subprocess.run([*smk, "--report", str(d / "results" / "direct" / "report.html")], cwd=REPO, check=True,
                       capture_output=True, env=env)
        t_direct = time.perf_counter() - t0
        for name in ("q1", "q2"):
            subprocess.run([sys.executable, "-m", "lmee.cli", "-q", "queue", "add", str(_campaign(d, name))],
                           check=True, capture_output=True, env=env)
        t0 = time.perf_counter()
        subprocess.run([sys.executable, "-m", "lmee.cli", "-q", "queue", "run", "--until-empty"], check=True,
                       capture_output=True, env=env)
        t_queue = (time.perf_counter() - t0) / 2
    print(f"campaign straight through Snakemake + report: {t_direct:.1f} s; per queue item: {t_queue:.1f} s; "
          f"overhead per item {t_queue - t_direct:+.1f} s (goal < 2 s)")


def reaction() -> None:
    from hardware.rig import load_rig_config, run_protocol
    from lmee.runfile import RunReader

    with tempfile.TemporaryDirectory() as tmp:
        d = Path(tmp)
        door = d / "door"
        cfg = load_rig_config("sim", overrides={"can.channel": "bench-susp", "sim.speed": 20, "sim.bad_frame_rate": 0,
                                                "suspenders.interlock_file": str(door),
                                                "suspenders.resume_after_s": 0.2})
        mark = {}

        def open_at_10(state):
            if state.step == 10 and "t" not in mark:
                door.touch()
                mark["t"] = time.time_ns()
                import threading
                threading.Timer(0.5, door.unlink).start()
            return None

        os.environ["LMEE_RIG_LOCK_DIR"] = str(d)
        s = run_protocol(cfg, d / "r.mcap", 4.8, step_deg=0.5, checks=[open_at_10])
        ev = [m for m in RunReader(s.path).messages(["/rig/event", "/hand/joint_command"])]
        held = next(m for m in ev if m.topic == "/rig/event" and m.data["kind"] == "suspended")
        cmds = [m.log_time_ns for m in ev if m.topic == "/hand/joint_command"]
        move = (cmds[-1] - cmds[0]) / (len(cmds) - 1) / 1e9
    print(f"suspender (interlock file): the hand held {(held.log_time_ns - mark['t']) / 1e6:.1f} ms and "
          f"{held.data['step'] - 10} basic motion(s) after the file appeared; a basic motion takes {move * 1e3:.1f} ms "
          "here (goal: within one)")


if __name__ == "__main__":
    reaction()
    overhead()
