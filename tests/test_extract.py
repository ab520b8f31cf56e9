"""Calibration and extraction: rendered frames at known poses come back in Σ_R."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from lmee.runfile.reader import ChunkTable

from hardware.sim.camera import PinholeCamera, render_checkerboard
from lmee.vision.calibration import Calibration, CalibrationSettings, calibrate_checkerboard
from lmee.cli import main
from lmee.tables import table_info
from lmee.vision.extract import POSE_COLUMNS, extract_poses, read_pose_header, settings_from_mapping
from lmee.errors import ConfigError
from runs import synthetic_poses, write_synthetic_run


@pytest.fixture(scope="module")
def run_file(tmp_path_factory):
    d = tmp_path_factory.mktemp("runs")
    poses = synthetic_poses(30)
    path = write_synthetic_run(d / "r.mcap", poses, bad={5: "black", 11: "white", 17: "empty"})
    return path, poses


def _truth(poses):
    return poses - poses[0]


def test_round_trip_through_a_distorted_tilted_camera(run_file):
    path, poses = run_file
    res = extract_poses(path)
    t = res.table
    assert list(t.columns) == list(POSE_COLUMNS)
    assert res.calibration.method == "checkerboard" and res.calibration.camera_matrix is not None
    good = t["ok"].to_numpy()
    assert good.sum() == len(poses) - 3
    truth = _truth(poses)
    err_x = np.abs(t["x_mm"].to_numpy()[good] - truth[good, 0])
    err_y = np.abs(t["y_mm"].to_numpy()[good] - truth[good, 1])
    err_t = np.abs(t["theta_obj_deg"].to_numpy()[good] - truth[good, 2])
    # the issue asks for 0.1 mm and 0.1 deg; plane moments of the sub-pixel coverage do ~10x better
    assert err_x.max() < 0.05 and err_y.max() < 0.05 and err_t.max() < 0.05, (err_x.max(), err_y.max(), err_t.max())


def test_bad_frames_are_rows_with_reasons(run_file):
    path, _ = run_file
    t = extract_poses(path).table
    for i in (5, 11, 17):
        row = t.iloc[i]
        assert not row["ok"] and row["reason"] and np.isnan(row["x_mm"])
    assert "no dark pixels" in t.iloc[11]["reason"]         # all white
    assert "touches the frame edge" in t.iloc[5]["reason"]  # all black: one blob, the whole frame
    assert t.iloc[17]["reason"] == "frame 0x0 is too small"           # an empty image message


def test_joint_state_op_and_time_columns(run_file):
    path, poses = run_file
    t = extract_poses(path).table
    np.testing.assert_allclose(t["theta_r_deg"], 0.1 * np.arange(len(poses)))
    np.testing.assert_allclose(t["theta_l_deg"], -0.1 * np.arange(len(poses)))
    assert list(t["op"]) == [1 + (4 * i) // len(poses) for i in range(len(poses))]
    assert (t["cycle"] == 0).all()
    np.testing.assert_allclose(t["t_s"], (np.arange(len(poses)) + 1) / 30.0, atol=1e-6)


def test_a_frame_takes_the_joints_read_back_before_it(tmp_path):
    """The next move's read-back may be nearer in time than the frame's own; the frame
    still shows the joints of the move before it."""
    poses = synthetic_poses(8)
    path = write_synthetic_run(tmp_path / "r.mcap", poses, board=None, next_state_ns=100)
    t = extract_poses(path).table
    np.testing.assert_allclose(t["theta_r_deg"], 0.1 * np.arange(len(poses)))


def test_marker_fallback_gets_the_scale(tmp_path):
    cam = PinholeCamera(k1=0.0, k2=0.0, tilt_x_deg=0.0, tilt_y_deg=0.0, yaw_deg=0.0)
    poses = synthetic_poses(12)
    path = write_synthetic_run(tmp_path / "r.mcap", poses, camera=cam, board=None)
    res = extract_poses(path)
    assert res.calibration.method == "marker"
    truth = _truth(poses)
    # scale from the marker's area: edges blurred and thresholded, so ~1 % off at most
    x = res.table["x_mm"].to_numpy()
    assert np.abs(x - truth[:, 0]).max() < 0.01 * np.abs(truth[:, 0]).max() + 0.1
    assert np.abs(res.table["theta_obj_deg"].to_numpy() - truth[:, 2]).max() < 0.1


def test_checkerboard_gives_scale_and_camera_yaw():
    for yaw in (-6.0, 0.0, 4.0):
        cam = PinholeCamera(yaw_deg=yaw, tilt_x_deg=0.0, tilt_y_deg=0.0, k1=0.0, k2=0.0)
        cal = calibrate_checkerboard(render_checkerboard(cam, 9, 7, 8.0), CalibrationSettings(distortion=False))
        assert cal.mm_per_px == pytest.approx(400.0 / 1800.0, rel=2e-3)
        # rotation_deg is the camera's yaw about its optical axis, with its sign: the homography
        # maps the image to Σ_R, so a sign error in it (or in the alignment) fails here
        assert cal.rotation_deg == pytest.approx(yaw, abs=0.05)
        assert cal.rms_px < 0.1
        rec = Calibration.from_record(cal.to_record())
        np.testing.assert_allclose(rec.to_mm([[100, 200]]), cal.to_mm([[100, 200]]))


def test_calibration_record_in_the_run_is_used(tmp_path):
    cam = PinholeCamera()
    poses = synthetic_poses(8)
    cal = calibrate_checkerboard(render_checkerboard(cam, 9, 7, 8.0))
    path = write_synthetic_run(tmp_path / "r.mcap", poses, board=None,
                               metadata={"calibration": cal.to_record()})
    res = extract_poses(path, settings_from_mapping({"calibration": {"source": "record"}}))
    assert res.calibration.method == "checkerboard"
    assert np.abs(res.table["x_mm"].to_numpy() - _truth(poses)[:, 0]).max() < 0.1
    from lmee.vision.calibration import CalibrationError
    with pytest.raises(CalibrationError, match="no /camera/calibration_image"):
        extract_poses(path, settings_from_mapping({"calibration": {"source": "checkerboard"}}))


def test_unfinished_run_is_extracted_up_to_its_last_chunk(run_file, tmp_path):
    path, poses = run_file
    data = path.read_bytes()
    cut = tmp_path / "cut.part.mcap"
    cut.write_bytes(data[: len(data) // 2])
    res = extract_poses(cut)
    assert not res.complete and 0 < res.frames < len(poses)
    full = extract_poses(path).table
    np.testing.assert_allclose(res.table["x_mm"], full["x_mm"][: res.frames])


def test_workers_give_the_same_table_as_one_process(tmp_path, monkeypatch, capsys):
    """``workers`` > 1 measures a finished file's chunks in forked processes: the table, the
    bad frames, the suspensions (a hold cut by the parts' boundaries included), the run's keys
    and the calibration are those of one process; an unfinished file is read in one."""
    import lmee.vision.extract as ex

    monkeypatch.setattr(ex, "PARALLEL_MIN_FRAMES", 1)
    holds = {6: [("suspended", "interlock open", {"step": 6})], 19: [("resumed", "", {})],
             25: [("suspended", "camera dark", {"step": 25})], 26: [("resumed", "", {})]}
    path = write_synthetic_run(tmp_path / "many-chunks.mcap", synthetic_poses(32), bad={3: "black", 20: "empty"},
                               chunk_size=64 * 1024, events=holds)
    one, two = extract_poses(path), extract_poses(path, workers=2)
    plan = ex.RunReader(path).chunk_table()
    assert len(plan.chunks) > 16                                    # parts of several chunks each
    assert one.table.equals(two.table) and one.frames == 32 and one.ok_frames == 30
    assert one.bad_reasons == two.bad_reasons and one.run == two.run and two.complete
    assert [h["seconds"] for h in one.suspensions] == pytest.approx([13 * 0.033333333, 0.033333333], rel=1e-6)
    assert one.suspensions == two.suspensions
    np.testing.assert_array_equal(one.calibration.homography, two.calibration.homography)
    cut = tmp_path / "cut.part.mcap"                            # no summary: one process, the same rows
    cut.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    part = extract_poses(cut, workers=2)
    assert not part.complete and part.table.equals(one.table.iloc[: part.frames])
    out = tmp_path / "p.csv"
    assert main(["extract", str(path), "--workers", "2", "-o", str(out)]) == 0
    got = pd.read_csv(out)                                      # the CLI's table, with two processes
    np.testing.assert_allclose(got["x_mm"], one.table["x_mm"], rtol=1e-8)      # (9 digits in the CSV)
    assert list(got["ok"]) == list(one.table["ok"])


def test_settings_validation_names_the_key():
    with pytest.raises(ConfigError, match="vision.nope"):
        settings_from_mapping({"vision": {"nope": 1}})
    with pytest.raises(ConfigError, match="vision.threshold"):
        settings_from_mapping(None, {"vision.threshold": "300"})
    with pytest.raises(ConfigError, match="square"):
        settings_from_mapping({"marker": {"width_mm": 30, "height_mm": 30}})
    s = settings_from_mapping({"other_section": {"x": 1}}, {"vision.threshold": "120", "marker.width_mm": "50"})
    assert s.vision.threshold == 120 and s.marker.width_mm == 50.0


def test_extract_cli(run_file, tmp_path, capsys):
    path, poses = run_file
    out = tmp_path / "poses.csv"
    assert main(["extract", str(path), "--set", "vision.threshold=110", "-o", str(out)]) == 0
    t = pd.read_csv(out)                                          # a plain CSV: no options needed
    assert list(t.columns) == list(POSE_COLUMNS) and len(t) == len(poses)
    assert not out.read_text().startswith("#")
    info = table_info(out)                                        # the provenance: in datapackage.json beside it
    assert info["provenance"]["source_run"] == str(path.resolve()) and "lmee_version" in info["provenance"]
    assert read_pose_header(out)["run_id"] == "test"             # what the synthetic run's metadata says
    from frictionless import validate
    report = validate(str(tmp_path / "datapackage.json"))
    assert report.valid, report.flatten(["type", "note"])
    assert main(["extract", str(path), "--set", "vision.threshold=abc", "-o", str(tmp_path / "x.csv")]) == 2
    assert "vision.threshold" in capsys.readouterr().err
    foreign = tmp_path / "foreign.mcap"
    foreign.write_bytes(b"PK\x03\x04 zip file")
    assert main(["extract", str(foreign), "-o", str(tmp_path / "y.csv")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and str(foreign) in err[0] and "not an MCAP file" in err[0]
    assert not (tmp_path / "y.csv").exists()


def test_the_default_workers_are_the_cores_this_process_may_use():
    """A SLURM job or a container gets a share of the host's cores: the default is its affinity."""
    import os

    from lmee.cli import build_parser, usable_cores

    assert usable_cores() == len(os.sched_getaffinity(0))
    args = build_parser().parse_args(["extract", "r.mcap", "-o", "p.csv"])
    assert args.workers == min(len(os.sched_getaffinity(0)), 4)
    before = os.sched_getaffinity(0)
    try:
        os.sched_setaffinity(0, {min(before)})
        assert build_parser().parse_args(["extract", "r.mcap", "-o", "p.csv"]).workers == 1
    finally:
        os.sched_setaffinity(0, before)


def test_a_calibration_record_before_the_first_frame_decides_before_any_frame(tmp_path, monkeypatch):
    """decided_by_record: the workers need no frame measured first when the run's one
    calibration record comes before its first frame (its choice is the one a frame would
    make: the same table as one process); a record after it, or a second one, is left to
    the frames, as a linear scan does; so is calibration.source=checkerboard."""
    import lmee.vision.extract as ex

    monkeypatch.setattr(ex, "PARALLEL_MIN_FRAMES", 1)
    cal = calibrate_checkerboard(render_checkerboard(PinholeCamera(), 9, 7, 8.0))
    path = write_synthetic_run(tmp_path / "rec.mcap", synthetic_poses(12), board=None, chunk_size=64 * 1024,
                               metadata={"calibration": cal.to_record()})
    r = ex.RunReader(path)
    plan = r.chunk_table()
    got = ex.decided_by_record(ex.ExtractSettings(), r, plan)
    assert got is not None and got.homography == cal.homography
    assert ex.decided_by_record(settings_from_mapping({"calibration": {"source": "checkerboard"}}), r, plan) is None
    measured = []
    real = ex.measure_frame
    monkeypatch.setattr(ex, "measure_frame", lambda *a, **k: measured.append(1) or real(*a, **k))
    two = extract_poses(path, workers=2)
    assert not measured                          # every frame measured in the workers, none first here
    monkeypatch.setattr(ex, "measure_frame", real)
    assert two.table.equals(extract_poses(path).table)
    first = next(c for c in plan.chunks if r.channel_id("/camera/image") in c.message_index_offsets)
    rec = next(m for _, m in plan.metadata_records if m.name == "calibration")
    again = plan.metadata_records + [(first.chunk_start_offset + 1, rec)]                 # a second record, later
    assert ex.decided_by_record(ex.ExtractSettings(), r, ChunkTable(plan.chunks, again)) is None
    moved = [(first.chunk_start_offset + 1 if m.name == "calibration" else o, m) for o, m in plan.metadata_records]
    assert ex.decided_by_record(ex.ExtractSettings(), r, ChunkTable(plan.chunks, moved)) is None          # after the first frame
