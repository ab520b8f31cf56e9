"""Refused before, not failed after (issue 36): what a new lab user meets first. Each bad input
is one line naming the file and key, before anything is queued, moved or recorded; on `sim` and
on a lab-like rig (sim-lab's config under a name that is not its kind)."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest
import yaml

from hardware.rig import default_rig_file
from lmee.cli import main

REPO = Path(__file__).resolve().parents[1]


def _campaign(tmp_path, name="c", **keys) -> Path:
    p = tmp_path / f"{name}.yaml"
    p.write_text(yaml.safe_dump({"campaign": name, "grasp_angles_deg": [4.8], **keys}))
    return p


def _long_fingered_hand(tmp_path) -> Path:
    """config/hand.yaml with L = 120 mm: its fingertips reach past their radius beyond 9.66 deg."""
    doc = yaml.safe_load((REPO / "config" / "hand.yaml").read_text())
    doc["hand"]["L_mm"]["value"] = 120.0
    p = tmp_path / "long-hand.yaml"
    p.write_text(yaml.safe_dump(doc))
    return p


def _bench(tmp_path) -> Path:
    p = tmp_path / "bench-3.yaml"
    shutil.copy(default_rig_file("sim-lab"), p)
    return p


def _one_error(capsys) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    return err[0]


def _queued(tmp_path) -> int:
    from lmee.lab.queue import Queue

    with Queue(tmp_path / "q.sqlite") as q:
        return len(q.items())


@pytest.mark.parametrize("rig", ["sim", pytest.param("bench-3", marks=pytest.mark.slow)])
def test_queue_add_checks_what_the_worker_will_check(tmp_path, capsys, rig):
    queue = ["--queue", str(tmp_path / "q.sqlite")]
    where = {"rig": "sim"} if rig == "sim" else {"rig_config": str(_bench(tmp_path))}
    rig_file = "sim.yaml" if rig == "sim" else "bench-3.yaml"
    typo = _campaign(tmp_path, "typo", rig_set={"sim.sped": 50}, **where)
    assert main(["queue", *queue, "add", str(typo)]) == 2
    line = _one_error(capsys)
    assert line.startswith(f"lmee queue: error: {typo}: rig_set (on {rig_file}): unknown key sim.sped"), line
    assert main(["schedule", *queue, "add", "--cron", "0 2 * * *", str(typo)]) == 2       # a schedule's add too
    assert f"{typo}: rig_set (on {rig_file}): unknown key sim.sped" in _one_error(capsys)
    # a grasp angle the configured hand cannot do (L = 120 mm: its range ends at 9.66 deg)
    far = _campaign(tmp_path, "far", grasp_angles_deg=[4.8, 12.0], params=str(_long_fingered_hand(tmp_path)), **where)
    assert main(["queue", *queue, "add", str(far)]) == 2
    line = _one_error(capsys)
    assert f"{far}: grasp angle 12 deg is out of range (0, 9.66) deg" in line, line
    # the joints' limits, narrowed by the campaign's rig_set
    narrow = _campaign(tmp_path, "narrow", rig_set={"hand.limits_deg.right": "[-5, 10]"}, **where)
    assert main(["queue", *queue, "add", str(narrow)]) == 2
    line = _one_error(capsys)
    assert f"{narrow}: grasp angle 4.8 deg: right needs" in line and "limits [-5, 10]" in line, line
    # a rig that is not there
    nowhere = _campaign(tmp_path, "nowhere", rig_config=str(tmp_path / "lab-9.yaml"))
    assert main(["queue", *queue, "add", str(nowhere)]) == 2
    assert f"rig_config: {tmp_path / 'lab-9.yaml'}: no such rig config" in _one_error(capsys)
    assert _queued(tmp_path) == 0                                     # nothing was queued
    # --set rig_set.KEY=VALUE on the command line: one rig setting, checked the same way
    ok = _campaign(tmp_path, "ok", **where)
    assert main(["queue", *queue, "add", str(ok), "--set", "rig_set.sim.speedy=3"]) == 2
    assert "rig_set (on" in _one_error(capsys)
    assert main(["queue", *queue, "add", str(ok), "--set", "can.channel=x"]) == 2
    assert "a rig setting goes in rig_set: --set rig_set.can.KEY=VALUE" in _one_error(capsys)
    assert main(["queue", *queue, "add", str(ok), "--set", "rig_set.sim.speed=50"]) == 0
    from lmee.lab.queue import Queue
    with Queue(tmp_path / "q.sqlite") as q:
        (item,) = q.items()
    assert item.config["rig_set"]["sim.speed"] == 50


@pytest.mark.parametrize("angle", ["-5", "14.9", "50"])
@pytest.mark.parametrize("rig", ["sim", "bench-3"])
def test_a_grasp_angle_the_hand_cannot_do_is_refused_before_anything_moves(tmp_path, capsys, angle, rig):
    where = ["--rig", "sim"] if rig == "sim" else ["--config", str(_bench(tmp_path))]
    out = tmp_path / "r.mcap"
    assert main(["rig", "run", *where, "--grasp-angle", angle, "--step", "2", "-o", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    line = err[-1]
    assert f"grasp angle {float(angle):g} deg is out of range (0, 14.34) deg" in line, err
    assert [p.name for p in tmp_path.iterdir() if p.name != "bench-3.yaml"] == []     # nothing recorded


def _damaged_copy(run: Path, dst: Path, keep_mtime: bool = False) -> Path:
    """``run`` copied with 100 zeroed bytes in the middle of its largest chunk (the summary
    intact: only the chunk's CRC tells)."""
    import os

    from lmee.runfile import RunReader

    if dst != run:
        shutil.copy(run, dst)
    chunks = RunReader(dst).chunk_table().chunks
    big = max(chunks, key=lambda c: c.chunk_length)
    st = dst.stat()
    with open(dst, "r+b") as f:
        f.seek(big.chunk_start_offset + big.chunk_length // 2)
        f.write(bytes(100))
    if keep_mtime:
        os.utime(dst, ns=(st.st_atime_ns, st.st_mtime_ns))
    return dst


def test_complete_means_intact(tmp_path, capsys):
    """A run with 100 zeroed bytes in a chunk is `corrupt` with its reason, not `complete`: by
    default (the CRCs of every file read are checked), by `--verify` for a file damaged in place
    (size and mtime kept), and when an archive query's selection is frozen; `--no-verify`
    catalogues it complete (the check is what tells). The command names the file, exit 1."""
    from runs import synthetic_poses, write_synthetic_run

    from lmee.campaign import frozen_selection
    from lmee.catalog import Catalog

    good = write_synthetic_run(tmp_path / "good.mcap", synthetic_poses(12), chunk_size=200_000)
    bad = _damaged_copy(good, tmp_path / "bad.mcap")
    url = f"sqlite:///{tmp_path / 'cat.sqlite'}"
    assert main(["runs", "index", str(good), str(bad), "--catalog", url]) == 1     # the option after the action
    err = capsys.readouterr().err
    assert f"lmee runs index: {bad}: corrupt: corrupt chunk at offset" in err and str(good) + ":" not in err
    states = {Path(r["path"]).name: (r["state"], r["reason"]) for r in Catalog(url).query()}
    assert states["good.mcap"] == ("complete", None) and states["bad.mcap"][0] == "corrupt"
    assert "corrupt chunk at offset" in states["bad.mcap"][1]
    # indexed without the check: complete; then damaged in place (same size, same mtime)
    url2 = f"sqlite:///{tmp_path / 'cat2.sqlite'}"
    assert main(["runs", "--catalog", url2, "index", "--no-verify", str(good), str(bad)]) == 0
    assert {r["state"] for r in Catalog(url2).query()} == {"complete"}
    # a frozen selection reads each file for its hash: its CRCs too; the damaged one is left out
    cfg = {"results": str(tmp_path / "results"), "campaign": "again",
           "archive": {"query": ["state=complete"], "catalog": url2}}
    picked = frozen_selection(cfg)
    assert [Path(e["path"]).name for e in picked] == ["good.mcap"]
    assert {Path(r["path"]).name: r["state"] for r in Catalog(url2).query()}["bad.mcap"] == "corrupt"
    capsys.readouterr()
    rotting = tmp_path / "rotting.mcap"
    shutil.copy(good, rotting)
    assert main(["runs", "--catalog", url2, "index", str(rotting)]) == 0          # intact when indexed
    _damaged_copy(rotting, rotting, keep_mtime=True)                               # then the disk rots
    assert main(["runs", "index", str(rotting), "--catalog", url2]) == 0           # unchanged: not read again
    assert main(["runs", "index", "--verify", str(rotting), "--catalog", url2]) == 1
    assert {Path(r["path"]).name: r["state"] for r in Catalog(url2).query()}["rotting.mcap"] == "corrupt"


def test_group_options_after_the_action(tmp_path, capsys):
    q = str(tmp_path / "q.sqlite")
    assert main(["queue", "list", "--queue", q]) == 0
    assert "(the queue is empty)" in capsys.readouterr().out
    assert main(["schedule", "list", "--queue", q]) == 0


def test_an_unquoted_filter_is_told_the_shell_took_it(tmp_path):
    """Typed at a real shell: `lmee runs list grasp_angle_deg>=4.8` makes a file `=4.8` and
    reaches lmee as the filter `grasp_angle_deg`; the refusal says to quote it."""
    import subprocess
    import sys

    url = f"sqlite:///{tmp_path / 'cat.sqlite'}"
    cmd = f"{sys.executable} -m lmee.cli runs list grasp_angle_deg>=4.8 --catalog {url}"
    p = subprocess.run(["bash", "-c", cmd], cwd=tmp_path, capture_output=True, text=True, timeout=60)
    assert p.returncode == 2 and (tmp_path / "=4.8").exists()
    line = p.stderr.strip().splitlines()[-1]
    assert "the shell took an unquoted > or <" in line and "quote the filter, e.g. 'grasp_angle_deg>=4.8'" in line


def test_design_designs_for_the_runs_it_was_given(tmp_path, capsys, caplog):
    """fit.json records each fitted run's step and frame spacing; `lmee design` without a
    campaign designs runs like them (the same half-widths as told --step 1 --frame-every 1, not
    the paper's 0.1 deg), and says so; a fit that does not record them is an assumption said."""
    import json

    import numpy as np

    from lmee.analysis.identify import run_data_from_poses, run_protocol_record
    from lmee.model.params import load_params
    from lmee.model.simulation import simulate

    t = simulate(4.8, load_params(), 1.0)
    last = t.groupby(["op", "cycle"]).tail(1).index           # a frame every 2 basic motions, and at each op's end
    t = t[(np.arange(len(t)) % 2 == 1) | t.index.isin(last)].copy()
    t["ok"] = True
    rec = run_protocol_record(run_data_from_poses(t, "g4.8", step_deg=1.0))
    assert rec == {"grasp_angle_deg": 4.8, "protocol_step_deg": 1.0, "frame_every_steps": 2, "frames": len(t)}

    fit = {"keys": ["hand.L_mm", "hand.d_fi_mm"], "estimate": {"hand.L_mm": 82.0, "hand.d_fi_mm": 10.0},
           "ci_jacobian": {"hand.L_mm": [81.8, 82.2], "hand.d_fi_mm": [9.4, 10.6]},
           "correlation": [[1.0, -0.2], [-0.2, 1.0]], "goodness": {"reduced": 1.0, "noise_mm": 0.1, "noise_deg": 0.2},
           "runs": {f"g{g}": {"grasp_angle_deg": g, "protocol_step_deg": 1.0, "frame_every_steps": 1, "frames": 290}
                    for g in (2.4, 4.8, 7.2)}}
    path = tmp_path / "fit.json"
    path.write_text(json.dumps({"fit": fit}))
    args = ["design", str(path), "--candidates", "grasp_angle_deg=2.4:7.2:2.4", "--runs", "1", "--json"]
    caplog.set_level("INFO", logger="lmee")

    def designed(*more):
        capsys.readouterr()
        assert main([*args, *more]) == 0
        return json.loads(capsys.readouterr().out)["proposed"][0]["half_width_after"]

    assert designed() == designed("--step", "1", "--frame-every", "1") != designed("--step", "0.1", "--frame-every", "2")
    assert "designing runs at 1 deg basic motions, a frame every 1 (the fit's 3 runs)" in caplog.text
    del fit["runs"]
    path.write_text(json.dumps({"fit": fit}))
    designed()
    assert "a frame every 2 (ASSUMED: the fit does not record its runs'" in caplog.text


def test_the_fit_s_words_agree_with_its_numbers():
    """A fit that does not explain its runs says what its intervals are: with three runs or more
    they carry the model error; with two they are the Jacobian's and do not."""
    import numpy as np

    from lmee.analysis.identify import fit_goodness

    bad = np.full(400, 3.0)                                   # residuals 3x the stated noise
    assert "carry the model error (the between-runs spread)" in fit_goodness(bad, 2, 0.1, 0.2, n_runs=3)["line"]
    two = fit_goodness(bad, 2, 0.1, 0.2, n_runs=2)["line"]
    assert "does NOT explain" in two and "with only 2 run(s) the intervals are the Jacobian's" in two
    assert "carry the model error (the" not in two


def _banners(caplog) -> list[str]:
    return [r.getMessage() for r in caplog.records if "SIMULATED" in r.getMessage()]


@pytest.mark.parametrize("rig", ["sim", "sim-lab"])
def test_the_simulated_banner_names_the_rig_s_own_transports_once(tmp_path, caplog, rig):
    """One line, once (a whole run says it once too: the calibration test below), naming what
    the rig is made of; a refusal gets the same one line before it."""
    caplog.set_level("INFO", logger="lmee")
    out = tmp_path / "r.mcap"
    assert main(["rig", "run", "--rig", rig, "--step", "2", "--grasp-angle", "50", "-o", str(out)]) == 2
    said = _banners(caplog)
    assert len(said) == 1, said
    if rig == "sim":
        assert "python-can virtual bus in this process" in said[0] and "OpenCV" not in said[0]
    else:
        assert "slcan USB-CAN adapter" in said[0] and "lmee's mjpeg backend" in said[0] and "OpenCV" not in said[0]


@pytest.mark.slow          # make test; test-fast keeps its module's other tests (its 90 s)
def test_calibrate_writes_the_file_its_help_names_and_a_run_says_which_it_used(tmp_path, monkeypatch, caplog):
    """`lmee rig calibrate` writes <rig>.json, the rig by its name (a copy of sim.yaml named
    bench-3: bench-3.json, not its bus's identity); a run with calibration_frame: file names the
    file it used in its log and in its calibration record."""
    monkeypatch.setenv("LMEE_CALIBRATION_DIR", str(tmp_path / "cal"))
    caplog.set_level("INFO", logger="hardware")
    rig = tmp_path / "bench-3.yaml"
    shutil.copy(default_rig_file("sim"), rig)
    sets = ["--set", f"can.channel=bench-3-{id(rig)}", "--set", "sim.speed=500"]
    assert main(["rig", "calibrate", "--config", str(rig), *sets]) == 0
    made = tmp_path / "cal" / "bench-3.json"
    assert made.exists() and [p.name for p in (tmp_path / "cal").glob("*.json")] == ["bench-3.json"]
    run = tmp_path / "r.mcap"
    caplog.set_level("INFO", logger="lmee")
    caplog.clear()
    assert main(["rig", "run", "--config", str(rig), *sets, "--set", "camera.calibration_frame=file",
                 "--grasp-angle", "4.8", "--step", "2", "-o", str(run)]) == 0
    assert f"calibration: {made} (made " in caplog.text
    (banner,) = _banners(caplog)                               # a whole run: the banner once
    assert banner.startswith("SIMULATED rig bench-3: ") and "virtual bus in this process" in banner
    from lmee.runfile import RunReader
    assert RunReader(run).scan().metadata["calibration"]["file"] == str(made)


def test_extract_leaves_only_its_table_and_the_descriptor(tmp_path):
    from runs import synthetic_poses, write_synthetic_run

    run = write_synthetic_run(tmp_path / "r.mcap", synthetic_poses(6))
    out = tmp_path / "out"
    out.mkdir()
    assert main(["extract", str(run), "-o", str(out / "x.csv")]) == 0
    assert sorted(p.name for p in out.iterdir()) == ["datapackage.json", "x.csv"]       # no .lock, no temporary
