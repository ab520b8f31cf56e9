"""Calibration as its own step: `lmee rig calibrate` writes the calibration file; a run with
camera.calibration_frame: file embeds it without prompting and refuses a stale one, one from
another camera, or none; `ask` never waits on a run without a terminal."""

from __future__ import annotations

import json

import pytest
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from lmee.cli import main
from lmee.runfile import RunReader

REPO = Path(__file__).resolve().parents[1]


def _sets(tmp_path, *more):
    out = []
    for s in (f"can.channel=calib-{os.getpid()}", f"camera.calibration_file={tmp_path / 'cal' / 'sim.json'}",
              "sim.speed=50", *more):
        out += ["--set", s]
    return out


@pytest.mark.slow          # in make test; test-fast keeps a sibling of it
def test_calibrate_then_runs_embed_the_file_and_refuse_stale_or_foreign_ones(tmp_path, capsys):
    from lmee.vision.extract import extract_poses

    assert main(["rig", "calibrate", "--rig", "sim", *_sets(tmp_path)]) == 0
    assert "RMS" in capsys.readouterr().out
    path = tmp_path / "cal" / "sim.json"
    doc = json.loads(path.read_text())
    assert doc["format"] == "lmee-calibration" and doc["rms_px"] < 0.2 and doc["camera"].startswith("sim:0:640x480")
    assert (path.parent / doc["frame"]).exists() and "homography" in doc["record"]
    run = tmp_path / "r.mcap"
    args = ["rig", "run", "--grasp-angle", "4.8", "--step", "2", *_sets(tmp_path, "camera.calibration_frame=file")]
    assert main([*args, "-o", str(run)]) == 0
    r = RunReader(run).scan()
    cal = r.metadata["calibration"]
    assert cal["file"] == str(path) and cal["homography"] == doc["record"]["homography"]
    assert not list(r.messages(["/camera/calibration_image"]))             # no board in the run: the file's
    res = extract_poses(run)
    assert res.calibration.mm_per_px == doc["record"]["mm_per_px"] and res.table["ok"].sum() > 100
    # another camera: the same file is refused, in one line, and nothing is recorded
    capsys.readouterr()
    assert main([*args, "--set", "sim.camera.f_px=1700", "-o", str(tmp_path / "other.mcap")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "made with another camera" in err[0] and "lmee rig calibrate" in err[0]
    # too old
    time.sleep(0.05)
    assert main([*args, "--set", "camera.calibration_max_age_h=0.00001", "-o", str(tmp_path / "old.mcap")]) == 2
    err = capsys.readouterr().err
    assert "h old" in err and "camera.calibration_max_age_h" in err
    assert not any((tmp_path / n).exists() for n in ("other.mcap", "old.mcap", "other.failed.mcap",
                                                      "old.failed.mcap"))
    # a new calibration keeps the previous one
    assert main(["rig", "calibrate", "--rig", "sim", *_sets(tmp_path)]) == 0
    kept = [p for p in path.parent.glob("sim.*.json")]
    assert len(kept) == 1 and json.loads(kept[0].read_text())["created_utc"] == doc["created_utc"]


def test_no_calibration_file_is_one_line(tmp_path, capsys):
    rc = main(["rig", "run", "--grasp-angle", "4.8", "--step", "2",
               *_sets(tmp_path, "camera.calibration_frame=file"), "-o", str(tmp_path / "r.mcap")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "no calibration file; record one with `lmee rig calibrate`" in err[0]


def test_ask_never_waits_on_a_run_without_a_terminal(tmp_path):
    """The OpenCV camera's `ask` (here on the sim-lab stream) with no terminal: refused at once."""
    env = {**os.environ, "LMEE_RIG_LOCK_DIR": str(tmp_path)}
    p = subprocess.run([sys.executable, "-m", "lmee.cli", "-q", "rig", "run", "--rig", "sim-lab", "--grasp-angle",
                        "4.8", "--step", "2", "--set", "camera.calibration_frame=ask", "-o", str(tmp_path / "r.mcap")],
                       cwd=REPO, env=env, stdin=subprocess.DEVNULL, capture_output=True, text=True, timeout=60)
    assert p.returncode == 2 and "needs an operator at a terminal" in p.stderr, p.stderr
    assert not list(tmp_path.glob("r*.mcap"))                  # (a wait on stdin would hit the timeout)


def test_check_calibration_is_pure():
    from hardware.calibfile import check_calibration

    doc = {"camera": "opencv:0:640x480", "created_unix": 1000.0, "created_utc": "x"}
    assert check_calibration(doc, "opencv:0:640x480", 1000.0 + 3600 * 23, 24.0) is None
    assert "25.0 h old" in check_calibration(doc, "opencv:0:640x480", 1000.0 + 3600 * 25, 24.0)
    assert check_calibration(doc, "opencv:0:640x480", 1e12, None) is None
    assert "another camera" in check_calibration(doc, "opencv:1:640x480", 1000.0, 24.0)
    assert np.isfinite(doc["created_unix"])
