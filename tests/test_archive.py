"""lmee archive: a finished run again with its frames as lossless WebP (format v4) — every
message and metadata record kept, in the same chunks; refusals leave nothing behind."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest

from lmee.cli import main
from lmee.errors import InputError
from lmee.runfile import RunFileError, RunReader, RunWriter, image_protobuf
from lmee.runfile.archive import archive_run
from lmee.runfile.schema import compressed_image_schema

T = 1_000_000_000
HERE = os.path.dirname(__file__)


def _frame(rng, k):
    """A camera-like frame: shaded background, a dark square, sensor noise."""
    y, x = np.mgrid[0:60, 0:80]
    img = 180 + 0.3 * x - 0.2 * y
    img[20:40, 10 + k:30 + k] = 40
    return np.clip(img + rng.normal(0, 2, img.shape), 0, 255).astype(np.uint8)


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    """A small v3 run: joints, CAN frames, events (each ends a chunk), frames, a calibration
    frame, and a metadata record written in the middle of it."""
    rng = np.random.default_rng(5)
    path = tmp_path_factory.mktemp("archive") / "run.mcap"
    frames = {}
    with RunWriter(path, metadata={"rig": {"kind": "sim"}, "run": {"run_id": "r-archive"}}, chunk_size=20_000) as w:
        w.log_image(_frame(rng, 0), T, topic="/camera/calibration_image")
        for i in range(30):
            t = T + (i + 1) * 10_000_000
            w.log("/hand/joint_state", {"theta_r_deg": 0.1 * i, "theta_l_deg": -0.1 * i}, t)
            w.log("/can/frames", {"arbitration_id": 0x181, "is_extended_id": False, "is_remote_frame": False,
                                  "dlc": 2, "data": "0a0b", "direction": "rx", "channel": "vcan0"}, t + 1)
            frames[t + 2] = _frame(rng, i % 20)
            w.log_image(frames[t + 2], t + 2, frame_id="cam0")
            if i % 10 == 0:
                w.log_event("op_start", f"op {i // 10}", t + 3, op=i // 10, cycle=0)
            if i == 15:
                w.add_metadata("calibration", {"method": "marker", "mm_per_px": 0.2})
    return path, frames


@pytest.fixture(scope="module")
def archived(recorded, tmp_path_factory):
    path, _ = recorded
    os.chmod(path, 0o444)
    dst = tmp_path_factory.mktemp("archive-out") / "run.mcap"
    return archive_run(path, dst, threads=2)


def _layout(path):
    """Per chunk its messages (topic, log time, sequence), and each metadata record's name with
    the number of chunks before it."""
    r = RunReader(path)
    table = r.chunk_table()
    chunks, metadata = table.chunks, table.metadata_records
    per_chunk = [[(t, lt, rec.sequence) for t, lt, _, rec in r.chunk_records([ci])] for ci in chunks]
    where = [(m.name, sum(ci.chunk_start_offset < off for ci in chunks)) for off, m in metadata]
    return per_chunk, where


def test_an_archive_keeps_every_record_and_the_frames_pixels(recorded, archived):
    from mcap.reader import make_reader

    from runs import message_json, official_validators

    src, frames = recorded
    rep = archived
    assert rep.frames == 30 and rep.messages == sum(RunReader(src).expected_counts().values())
    a, s = RunReader(rep.path), RunReader(src)
    got, want = list(a.messages()), list(s.messages())
    assert len(got) == len(want)
    for g, m in zip(got, want):
        assert (g.topic, g.log_time_ns) == (m.topic, m.log_time_ns)
        if g.topic.startswith("/camera/"):
            assert g.data["data"] == m.data["data"]                       # the same pixels
            assert {k: g.data[k] for k in ("timestamp", "frame_id", "width", "height", "encoding")} == \
                   {k: m.data[k] for k in ("timestamp", "frame_id", "width", "height", "encoding")}
            assert g.data["format"] == "webp"
        else:
            assert g.data == m.data
    # the same chunks holding the same messages, the metadata between the same chunks
    assert _layout(rep.path) == _layout(src)
    meta = a.metadata
    assert meta["run"]["format_version"] == 4 and meta["run"]["archived"]["source"] == "run.mcap"
    assert meta["run"]["archived"]["source_format_version"] == 3
    assert {k: v for k, v in meta["run"].items() if k not in ("format_version", "archived")} == \
           {k: v for k, v in s.metadata["run"].items() if k != "format_version"}
    assert {k: v for k, v in meta.items() if k != "run"} == {k: v for k, v in s.metadata.items() if k != "run"}
    assert oct(os.stat(rep.path).st_mode & 0o777) == oct(os.stat(src).st_mode & 0o777)
    # Foxglove's CompressedImage with the official schema, each message valid by its JSON Schema
    validator = official_validators("CompressedImage")["CompressedImage"]
    with open(rep.path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        for schema, channel, message in reader.iter_messages():
            if channel.topic.startswith("/camera/"):
                assert (schema.name, schema.encoding, channel.message_encoding) == \
                       ("foxglove.CompressedImage", "protobuf", "protobuf")
                assert schema.data == compressed_image_schema() and channel.metadata["lmee_format_version"] == "4"
                validator.validate(message_json(schema, channel, message.data))
    assert {c.topic for c in summary.channels.values()} == {c.topic for c in make_reader(open(src, "rb")).get_summary().channels.values()}


def test_extraction_of_an_archive_gives_the_recorded_poses(tmp_path):
    """The v2 fixture archived: the same pose table, column for column."""
    from lmee.vision.extract import extract_poses

    src = os.path.join(HERE, "data", "lmee-run-v2.mcap")
    rep = archive_run(src, tmp_path / "v2.mcap", threads=1)
    assert RunReader(rep.path).scan().metadata["run"]["archived"]["source_format_version"] == 2
    a, s = extract_poses(rep.path).table, extract_poses(src).table
    assert len(a) == 27 and a.equals(s)


def test_archive_refuses_and_leaves_nothing_behind(recorded, archived, tmp_path, monkeypatch):
    import lmee.runfile.archive as arc

    src, _ = recorded
    before = sorted(os.listdir(tmp_path))
    kept = archived.path.read_bytes()
    with pytest.raises(InputError, match="exists; an archive never overwrites"):
        archive_run(src, archived.path)
    assert archived.path.read_bytes() == kept
    with pytest.raises(InputError, match="does not exist"):
        archive_run(src, tmp_path / "no-such-folder" / "run.mcap")
    with pytest.raises(RunFileError, match="already archived"):
        archive_run(archived.path, tmp_path / "again.mcap")
    with pytest.raises(RunFileError, match="format version 1 cannot be archived"):
        archive_run(os.path.join(HERE, "data", "lmee-run-v1.mcap"), tmp_path / "v1.mcap")
    part = tmp_path / "cut.mcap"
    part.write_bytes(src.read_bytes()[: src.stat().st_size // 2])
    with pytest.raises(RunFileError, match="not a finished run file"):
        archive_run(part, tmp_path / "cut-archive.mcap")
    # a frame WebP would not give back (an encoder that changed one pixel): nothing written
    real = arc.webp_lossless

    def lossy(gray, method=arc.WEBP_METHOD):
        g = gray.copy()
        g[0, 0] ^= 1
        return real(g, method)

    monkeypatch.setattr(arc, "webp_lossless", lossy)
    with pytest.raises(RunFileError, match="does not decode from WebP to the same pixels"):
        archive_run(src, tmp_path / "lossy.mcap")
    monkeypatch.undo()
    # a frame without pixels (what a broken camera may send) cannot be archived: the run stays
    broken = tmp_path / "broken.mcap"
    with RunWriter(broken) as w:
        w.log("/hand/joint_state", {"theta_r_deg": 0.0, "theta_l_deg": 0.0}, T)
        w._log_bytes("/camera/image", image_protobuf(None, T + 1, width=8, height=8, step=8, encoding="mono8",
                                                      data=b""), T + 1)
    with pytest.raises(RunFileError, match="cannot be decoded .* this run stays as it is"):
        archive_run(broken, tmp_path / "broken-archive.mcap")
    assert sorted(os.listdir(tmp_path)) == sorted(before + ["cut.mcap", "broken.mcap"])    # no archive, no temporary


def test_archive_cli(recorded, tmp_path, capsys):
    src, _ = recorded
    out = tmp_path / "kept"
    assert main(["archive", str(src), "-o", str(out), "--threads", "1"]) == 0
    line = capsys.readouterr().out
    assert f"{out / 'run.mcap'}: 30 frames as lossless WebP" in line and "every message read back" in line
    assert main(["archive", str(src), "-o", str(out)]) == 0                          # again: skipped, kept
    assert "exists; skipped" in capsys.readouterr().out
    assert main(["archive", os.path.join(HERE, "data", "lmee-run-v1.mcap"), "-o", str(out)]) == 1
    assert "format version 1 cannot be archived" in capsys.readouterr().err
    other = tmp_path / "other" / "run.mcap"
    other.parent.mkdir()
    other.write_bytes(src.read_bytes())
    assert main(["archive", str(src), str(other), "-o", str(tmp_path / "k2")]) == 2
    assert "the same file name as" in capsys.readouterr().err and not (tmp_path / "k2").exists()
    assert json.loads(json.dumps(RunReader(out / "run.mcap").scan().metadata["run"]["archived"]))["frames"].startswith(
        "foxglove.CompressedImage webp")


def test_an_archive_reanalysis_says_which_rigs_recorded_its_runs(recorded, archived, tmp_path):
    """Every output of a reanalysis of archived runs says plainly where the data came from: a
    SIMULATED rig when each file says so (a v3 recording and its v4 archive alike), and the count
    of each kind when the runs are mixed or a file cannot be read."""
    from lmee.campaign import archive_rig_kinds, plan_runs
    from lmee.provenance import SIMULATED_RIG_SHORT, provenance_line

    lab = tmp_path / "lab-2.mcap"
    with RunWriter(lab, metadata={"rig": {"kind": "lab", "name": "lab-2"}}) as w:
        w.log("/hand/joint_state", {"theta_r_deg": 0.0, "theta_l_deg": 0.0}, T)
    junk = tmp_path / "junk.mcap"                        # cannot be read: fails its own job, uses no output
    junk.write_bytes(b"\x89MCAP0\r\n" + b"\x00" * 40)
    unsaid = tmp_path / "unsaid.mcap"                    # an lmee run whose file does not say its rig
    with RunWriter(unsaid) as w:
        w.log("/hand/joint_state", {"theta_r_deg": 0.0, "theta_l_deg": 0.0}, T)

    def line(*paths):
        runs = plan_runs({"archive": {"runs": [str(p) for p in paths]}})
        return provenance_line({"rig": "archive", "archive_rigs": archive_rig_kinds(runs), "lmee_version": "x"})

    assert line(recorded[0], archived.path) == f"data: archived runs of a {SIMULATED_RIG_SHORT} | lmee x"
    assert line(lab) == "data: archived runs of a lab rig (physical hand) | lmee x"
    assert line(archived.path, junk) == line(archived.path)
    assert line(archived.path, lab, unsaid, junk) == ("data: archived runs: 1 of a rig not said in the file, 1 of a lab "
                                                      f"rig (physical hand), 1 of a {SIMULATED_RIG_SHORT} | lmee x")
