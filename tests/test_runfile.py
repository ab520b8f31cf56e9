"""Run files: round trip, naming and atomicity, schemas, truncation and corruption."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest

from lmee.cli import main
from lmee.errors import InputError
from lmee.runfile import (PROFILE, TOPICS, RunFileError, RunReader, RunWriter, image_from_json,
                          image_from_message, image_from_protobuf, image_json, recover_run, stamp_ns)
from lmee.runfile.schema import raw_image_schema

T = 1_000_000_000


def _sample_messages(rng):
    msgs = []
    for i in range(40):
        t = T + i * 10_000_000
        msgs.append(("/hand/joint_command", {"theta_r_deg": 0.1 * i, "theta_l_deg": -0.1 * i, "op": 2,
                                             "cycle": 0, "step": i}, t))
        msgs.append(("/hand/joint_state", {"theta_r_deg": 0.1 * i + 1e-3, "theta_l_deg": -0.1 * i}, t + 1))
        msgs.append(("/can/frames", {"arbitration_id": 0x181 + i % 2, "is_extended_id": False,
                                     "is_remote_frame": False, "dlc": 8, "data": bytes(range(i % 8, i % 8 + 8)).hex(),
                                     "direction": "rx", "channel": "vcan0"}, t + 2))
        if i % 5 == 0:
            msgs.append(("/camera/image", None, t + 3))   # filled with an image below
        if i % 10 == 0:
            msgs.append(("/rig/event", {"level": 2, "message": f"op {i // 10}", "name": "lmee.rig",
                                        "kind": "op_start", "op": i // 10, "cycle": 0}, t + 4))
    imgs = [rng.integers(0, 256, (48, 64), dtype=np.uint8) for _ in msgs if _[1] is None]
    return msgs, imgs


def _write(path, msgs, imgs, chunk_size=1 << 20):
    meta = {"rig": {"kind": "sim", "nodes": [1, 2]}, "hand": {"hand.L_mm": 81.99},
            "calibration": {"method": "marker", "mm_per_px": 0.2}}
    it = iter(imgs)
    with RunWriter(path, metadata=meta, chunk_size=chunk_size) as w:
        for topic, msg, t in msgs:
            if msg is None:
                w.log_image(next(it), t)
            else:
                w.log(topic, msg, t)
    return w.path


@pytest.fixture
def sample(tmp_path):
    rng = np.random.default_rng(3)
    msgs, imgs = _sample_messages(rng)
    path = _write(tmp_path / "run.mcap", msgs, imgs, chunk_size=4096)
    return path, msgs, imgs


def test_round_trip_returns_every_message_unchanged(sample):
    path, msgs, imgs = sample
    r = RunReader(path)
    got = list(r.messages())
    assert r.complete and r.problem == ""
    assert len(got) == len(msgs)
    it = iter(imgs)
    for (topic, msg, t), m in zip(msgs, got):
        assert (m.topic, m.log_time_ns) == (topic, t)
        if msg is None:
            np.testing.assert_array_equal(image_from_message(m.data), next(it))
        else:
            assert {k: v for k, v in m.data.items() if k != "timestamp"} == msg
            assert m.data["timestamp"] == {"sec": t // 10**9, "nsec": t % 10**9}
    assert r.metadata["rig"] == {"kind": "sim", "nodes": [1, 2]}
    assert r.metadata["hand"] == {"hand.L_mm": 81.99}
    assert r.metadata["run"]["format"] == PROFILE and r.metadata["run"]["format_version"] == 3
    counts = r.expected_counts()
    assert sum(counts.values()) == len(msgs)


def test_v3_frames_are_protobuf_and_every_decoder_agrees(sample):
    """Format v3: the camera frames are protobuf foxglove.RawImage with the official schema; the
    reader's decoder, the protobuf runtime with the Foxglove SDK's schema, and the v1–v2 JSON
    decoder on the same pixels written as JSON all give the same image."""
    from mcap.reader import make_reader

    path, _, imgs = sample
    r = RunReader(path)
    raws = [(topic, raw) for topic, _, raw, _ in r.records() if topic == "/camera/image"]
    assert len(raws) == len(imgs)
    for (topic, raw), img in zip(raws, imgs):
        fields, got = r.image(topic, raw)
        np.testing.assert_array_equal(got, img)
        np.testing.assert_array_equal(image_from_protobuf(raw)[1], img)      # the SDK's own schema
        assert fields["width"] == 64 and fields["height"] == 48 and fields["encoding"] == "mono8" and "data" not in fields
        t = stamp_ns(fields, -1)
        js = image_json(img, t)                                             # the same frame as v2 wrote it
        assert image_from_json(js)[0] == fields and np.array_equal(image_from_json(js)[1], img)
        np.testing.assert_array_equal(image_from_message(json.loads(js)), img)
    with open(path, "rb") as f:
        r2 = make_reader(f)
        channels = {c.topic: c for c in r2.get_summary().channels.values()}
        schemas = r2.get_summary().schemas
    cam = channels["/camera/image"]
    assert cam.message_encoding == "protobuf" and cam.metadata["lmee_format_version"] == "3"
    assert schemas[cam.schema_id].name == "foxglove.RawImage" and schemas[cam.schema_id].encoding == "protobuf"
    assert schemas[cam.schema_id].data == raw_image_schema()                  # the official schema, byte for byte
    import zstandard                                                          # chunks at zstd level 1
    from mcap.data_stream import ReadDataStream
    from mcap.records import Chunk
    from lmee.runfile.schema import CHUNK_ZSTD_LEVEL
    with open(path, "rb") as f:
        for ci in r.chunk_table().chunks:
            f.seek(ci.chunk_start_offset + 1 + 8)
            chunk = Chunk.read(ReadDataStream(f))
            assert chunk.compression == "zstd" and CHUNK_ZSTD_LEVEL == 1
            plain = zstandard.decompress(chunk.data, chunk.uncompressed_size)
            assert zstandard.ZstdCompressor(level=1).compress(plain) == chunk.data


def test_the_wire_reader_of_raw_images_agrees_with_the_protobuf_runtime():
    """RawImage read straight from its wire format (no copy of the pixels) gives what the
    protobuf runtime gives, on messages the runtime writes in every shape a writer may use:
    fields in any order, written twice (the last counts), unknown fields, defaults left out,
    negative and large numbers, odd sizes; what it does not take (a bad or cut message, a
    timestamp written twice, which merges) goes to the runtime, which decides as before."""
    import random

    from google.protobuf.internal.encoder import _VarintBytes

    from lmee.runfile import schema as sc

    cls = sc._raw_image_class(raw_image_schema())
    rng = random.Random(7)

    def runtime(raw):
        try:
            m = cls.FromString(raw)
        except Exception:
            return "error"
        head = {"timestamp": {"sec": m.timestamp.seconds, "nsec": m.timestamp.nanos}, "frame_id": m.frame_id,
                "width": m.width, "height": m.height, "encoding": m.encoding, "step": m.step}
        return head, bytes(m.data)

    def field(number, wire, payload):
        return _VarintBytes(number << 3 | wire) + payload

    fast_used = 0
    for case in range(400):
        msg = cls()
        h, w = rng.randint(0, 5), rng.randint(0, 7)
        step = w + rng.choice([0, 0, 3])
        msg.width, msg.height, msg.step = w, h, step
        msg.encoding = rng.choice(["mono8", "mono8", "rgb8", ""])
        msg.frame_id = rng.choice(["camera", "", "κάμερα"])
        msg.timestamp.seconds = rng.choice([0, 1797446107, -5, 2**62])
        msg.timestamp.nanos = rng.choice([0, 636517359, 999_999_999])
        msg.data = bytes(rng.randrange(256) for _ in range(step * h + rng.choice([0, 0, 2])))
        parts = [msg.SerializeToString()]
        if case % 4 == 1:                                     # fields in another order, one written twice
            one = cls(width=rng.randint(0, 9))
            parts = [one.SerializeToString(), parts[0]] if rng.random() < .5 else [parts[0], one.SerializeToString()]
        if case % 4 == 2:                                     # unknown fields of each wire type
            parts.append(field(99, 0, _VarintBytes(12345)) + field(98, 2, _VarintBytes(3) + b"abc")
                         + field(97, 5, b"\x01\x02\x03\x04") + field(96, 1, bytes(8)))
        raw = b"".join(parts)
        if case % 4 == 3:                                     # cut, or a byte changed
            raw = raw[:rng.randrange(len(raw))] if rng.random() < .5 else raw[:3] + b"\xff" + raw[4:]
        want = runtime(raw)
        fast = sc._raw_image_wire(raw, cls)
        if fast is not None:
            fast_used += 1
            head, (start, n) = fast
            assert want != "error", case
            assert (head, raw[start:start + n]) == want, case
        try:
            head, img = image_from_protobuf(raw)
        except ValueError:
            # as before: not mono8, or the pixels not exactly step x height (v3 writes them so)
            assert want == "error" or want[0]["encoding"] != "mono8" or len(want[1]) != want[0]["step"] * want[0]["height"] \
                or want[0]["step"] * want[0]["height"] == 0 or want[0]["step"] < want[0]["width"]
        else:
            assert want != "error" and head == want[0]
            assert img.tobytes() == b"".join(want[1][r * want[0]["step"]:r * want[0]["step"] + want[0]["width"]]
                                             for r in range(want[0]["height"]))
    twice = cls(width=2, height=1, step=2, encoding="mono8", data=b"ab")
    twice.timestamp.seconds = 1
    raw = twice.SerializeToString() + field(1, 2, _VarintBytes(2) + b"\x10\x05")      # a second timestamp
    assert sc._raw_image_wire(raw, cls) is None and image_from_protobuf(raw)[0]["timestamp"] == {"sec": 1, "nsec": 5}
    assert fast_used > 200


def test_messages_validate_against_their_registered_schemas(sample):
    """JSON channels against the JSON Schema in the file; the protobuf camera channel, decoded
    by its own schema, against the official foxglove.RawImage JSON Schema (foxglove-sdk)."""
    import jsonschema
    from mcap.reader import make_reader

    from runs import message_json, official_validators

    raw_image = official_validators("RawImage")["RawImage"]
    path, _, _ = sample
    with open(path, "rb") as f:
        seen = set()
        for schema, channel, message in make_reader(f).iter_messages():
            if channel.message_encoding == "protobuf":
                raw_image.validate(message_json(schema, channel, message.data))
            else:
                assert schema.encoding == "jsonschema" and channel.message_encoding == "json"
                jsonschema.validate(json.loads(message.data), json.loads(schema.data))
            seen.add((channel.topic, schema.name, channel.message_encoding))
    assert ("/camera/image", "foxglove.RawImage", "protobuf") in seen
    assert ("/rig/event", "foxglove.Log", "json") in seen


def test_writer_names_part_final_and_failed_files(tmp_path):
    target = tmp_path / "r1.mcap"
    w = RunWriter(target)
    assert (tmp_path / "r1.part.mcap").exists() and not target.exists()
    w.log("/hand/joint_state", {"theta_r_deg": 0.0, "theta_l_deg": 0.0}, T)
    assert w.close() == target and target.exists() and not (tmp_path / "r1.part.mcap").exists()
    with pytest.raises(InputError, match="exists; it is never overwritten"):
        RunWriter(target)
    before = target.read_bytes()

    with pytest.raises(RuntimeError, match="drive fault"):
        with RunWriter(tmp_path / "r2.mcap") as w2:
            w2.log("/hand/joint_state", {"theta_r_deg": 1.0, "theta_l_deg": 0.0}, T)
            raise RuntimeError("drive fault")
    failed = tmp_path / "r2.failed.mcap"
    assert failed.exists() and not (tmp_path / "r2.mcap").exists()
    events = [m.data for m in RunReader(failed).messages(["/rig/event"])]
    assert events[-1]["kind"] == "run_failed" and "drive fault" in events[-1]["message"]
    assert target.read_bytes() == before


def test_writer_refuses_a_stale_part_file(tmp_path):
    (tmp_path / "r.part.mcap").write_bytes(b"left by a crash")
    with pytest.raises(InputError, match="unfinished run"):
        RunWriter(tmp_path / "r.mcap")
    assert (tmp_path / "r.part.mcap").read_bytes() == b"left by a crash"


def test_unknown_topic_is_refused(tmp_path):
    with RunWriter(tmp_path / "r.mcap") as w:
        with pytest.raises(ValueError, match="unknown run-file topic"):
            w.log("/nope", {})


def _prefix_ok(got, msgs):
    assert len(got) <= len(msgs)
    for (topic, _, t), m in zip(msgs, got):
        assert (m.topic, m.log_time_ns) == (topic, t)


def test_cut_files_are_read_up_to_the_last_complete_chunk_or_rejected(sample, tmp_path):
    path, msgs, _ = sample
    data = path.read_bytes()
    rng = np.random.default_rng(0)
    cuts = sorted(set(rng.integers(1, len(data), 120).tolist()) | {1, 7, 8, 9, 20, 100, len(data) - 1})
    read_counts = []
    for i, cut in enumerate(cuts):
        cut_path = tmp_path / f"cut{i}.mcap"
        cut_path.write_bytes(data[:cut])
        try:
            r = RunReader(cut_path)
            got = list(r.messages())
        except RunFileError as exc:
            assert str(cut_path) in str(exc)
            read_counts.append(None)
            continue
        _prefix_ok(got, msgs)
        assert not r.complete and r.problem.startswith("truncated")
        read_counts.append(len(got))
        fixed = tmp_path / f"fixed{i}.mcap"
        try:
            rep = recover_run(cut_path, fixed)
        except RunFileError:
            assert len(got) == 0
            continue
        assert rep.kept_messages == len(got)
        r2 = RunReader(fixed)
        again = list(r2.messages())
        assert r2.complete and len(again) == len(got)
        _prefix_ok(again, msgs)
    # the cut points spread over the file, so the recovered amounts grow with the cut
    counts = [c for c in read_counts if c is not None]
    assert counts == sorted(counts) and counts[-1] > len(msgs) // 2 and counts[0] == 0


def test_corrupted_bytes_never_crash_nor_return_wrong_data(sample, tmp_path):
    """Whatever a damaged file gives back is the original's messages, unchanged and in order
    (the chunk CRCs are checked); what cannot be read raises RunFileError naming the file."""
    path, msgs, _ = sample
    original = list(RunReader(path).messages())
    data = bytearray(path.read_bytes())
    rng = np.random.default_rng(1)
    read_whole = 0
    for i in range(40):
        bad = bytearray(data)
        at = int(rng.integers(8, len(bad) - 8))
        bad[at:at + 4] = rng.integers(0, 256, 4, dtype=np.uint8).tobytes()
        p = tmp_path / f"bad{i}.mcap"
        p.write_bytes(bytes(bad))
        got = []
        try:
            for m in RunReader(p).messages():
                got.append(m)
        except RunFileError as exc:
            assert str(p) in str(exc)
        assert got == original[:len(got)]
        read_whole += len(got) == len(original)
        try:
            recover_run(p, tmp_path / f"rec{i}.mcap")
        except RunFileError as exc:
            assert str(p) in str(exc)
        else:
            rec = list(RunReader(tmp_path / f"rec{i}.mcap").messages())
            assert rec == original[:len(rec)]
    assert read_whole < 40                     # the damage was seen somewhere


def test_a_damaged_summary_or_message_index_never_gives_wrong_data(sample, tmp_path):
    """The partial readers (``lmee extract --workers``, review, contact sheets) find chunks and
    messages by the summary and the message indexes, which no chunk CRC covers: a damaged
    summary (its footer CRC) sends the reader back to the linear scan, a damaged message index
    is a damaged chunk (RunFileError naming the file); what they give is the original's."""
    path, _, _ = sample
    r0 = RunReader(path)
    original = [(t, lt, r0.image(t, raw)[1].tobytes() if t == "/camera/image" else raw)
                for t, lt, raw, _ in r0.records()]
    topics = sorted({t for t, _, _ in original})
    data = bytearray(path.read_bytes())
    summary_start = int.from_bytes(data[-8 - 29 + 9:-8 - 29 + 17], "little")
    rng = np.random.default_rng(5)
    outcomes = {"scan": 0, "error": 0, "whole": 0, "part": 0}
    for i in range(60):
        bad = bytearray(data)
        # half in the summary, half anywhere before it (chunks, message indexes, metadata)
        at = int(rng.integers(summary_start, len(bad) - 8 - 4)) if i % 2 else int(rng.integers(8, summary_start))
        bad[at] ^= int(rng.integers(1, 256))
        p = tmp_path / f"bad{i}.mcap"
        p.write_bytes(bytes(bad))
        try:
            r = RunReader(p)
            plan = r.chunk_table()
        except RunFileError as exc:
            assert str(p) in str(exc)
            outcomes["error"] += 1
            continue
        if plan is None:
            outcomes["scan"] += 1
            continue
        got = []
        try:
            for t, lt, raw, _ in r.chunk_records(plan.chunks, topics=topics):
                got.append((t, lt, r.image(t, raw)[1].tobytes() if t == "/camera/image" else raw))
        except (RunFileError, ValueError) as exc:
            assert isinstance(exc, RunFileError) or "image" in str(exc) or "protobuf" in str(exc)
            outcomes["error"] += 1
        else:
            outcomes["whole" if len(got) == len(original) else "part"] += 1
        assert got == original[:len(got)], (i, at)
    assert outcomes["scan"] >= 20 and outcomes["error"] >= 1, outcomes     # the damage was seen
    # a message index pointing elsewhere in its chunk, or at another time: a damaged chunk
    plan = r0.chunk_table()
    ci = next(c for c in plan.chunks if len(c.message_index_offsets) > 1)
    cid, off = sorted(ci.message_index_offsets.items())[-1]
    pair = off + 1 + 8 + 2 + 4                                     # the first (timestamp, offset)
    for field, delta in ((8, 1), (0, 1)):
        bad = bytearray(data)
        v = int.from_bytes(bad[pair + field:pair + field + 8], "little") + delta
        bad[pair + field:pair + field + 8] = v.to_bytes(8, "little")
        p = tmp_path / f"index{field}.mcap"
        p.write_bytes(bytes(bad))
        r = RunReader(p)
        with pytest.raises(RunFileError, match=f"{p.name}: corrupt chunk"):
            list(r.chunk_records(r.chunk_table().chunks, topics=topics))


def test_foreign_and_newer_files_are_rejected_clearly(tmp_path):
    txt = tmp_path / "notes.mcap"
    txt.write_text("hello")
    with pytest.raises(RunFileError, match="not an MCAP file"):
        RunReader(txt)
    from mcap.writer import Writer
    other = tmp_path / "other.mcap"
    with open(other, "wb") as f:
        w = Writer(f)
        w.start(profile="ros2", library="x")
        w.finish()
    with pytest.raises(RunFileError, match="not an LMEE run file"):
        RunReader(other)
    newer = tmp_path / "newer.mcap"
    with RunWriter(newer, metadata={"run": {"format_version": 99}}):
        pass
    with pytest.raises(RunFileError, match="newer"):
        RunReader(newer).scan()


def test_recover_cli_exit_codes(sample, tmp_path, capsys):
    path, msgs, _ = sample
    assert main(["recover", str(path), "-o", str(tmp_path / "same.mcap")]) == 0
    assert f"kept {len(msgs)} of {len(msgs)} messages" in capsys.readouterr().out
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(path.read_bytes()[: int(os.path.getsize(path) * 0.6)])
    assert main(["recover", str(cut), "-o", str(tmp_path / "fixed.mcap")]) == 3
    out = capsys.readouterr().out
    assert "unfinished" in out and "bytes after the last complete record discarded" in out
    garbage = tmp_path / "garbage.mcap"
    garbage.write_bytes(b"\x89MCAP0\r\n" + b"\x00" * 5)
    assert main(["recover", str(garbage), "-o", str(tmp_path / "g2.mcap")]) == 1
    assert "nothing could be read" in capsys.readouterr().err
    assert not (tmp_path / "g2.mcap").exists()
    # never overwrites
    before = (tmp_path / "fixed.mcap").read_bytes()
    assert main(["recover", str(cut), "-o", str(tmp_path / "fixed.mcap")]) == 2
    assert (tmp_path / "fixed.mcap").read_bytes() == before
    # the recovered file holds the original's first messages, unchanged, and the metadata
    rec, orig = RunReader(tmp_path / "fixed.mcap"), RunReader(path)
    got = list(rec.messages())
    assert 0 < len(got) < len(msgs) and got == list(orig.messages())[:len(got)]
    assert rec.metadata == orig.metadata and {m.topic for m in got} <= set(TOPICS)


def test_a_message_older_than_the_last_is_logged_in_order_with_its_own_timestamp(tmp_path):
    """Format v2: log times never decrease; the sample time stays in ``timestamp``."""
    from mcap.reader import make_reader

    from lmee.runfile import stamp_ns

    img = np.zeros((8, 8), np.uint8)
    with RunWriter(tmp_path / "r.mcap") as w:
        w.log("/can/frames", {"arbitration_id": 1, "data": "00", "direction": "rx"}, 2_000)
        w.log_image(img, 1_000)                       # a frame whose exposure began earlier
        w.log("/sim/truth", {"x_mm": 0.0, "y_mm": 0.0, "theta_obj_deg": 0.0}, 1_000)
        w.log("/hand/joint_state", {"theta_r_deg": 0.0, "theta_l_deg": 0.0}, 3_000)
    with open(w.path, "rb") as f:
        got = [(ch.topic, m.log_time) for _, ch, m in make_reader(f).iter_messages(log_time_order=False)]
    assert got == [("/can/frames", 2_000), ("/camera/image", 2_000), ("/sim/truth", 2_000),
                   ("/hand/joint_state", 3_000)]
    stamps = [(m.topic, m.t_ns) for m in RunReader(w.path).messages()]
    assert stamps == [("/can/frames", 2_000), ("/camera/image", 1_000), ("/sim/truth", 1_000),
                      ("/hand/joint_state", 3_000)]
    assert stamp_ns({}, 7) == 7 and stamp_ns({"timestamp": {"sec": 1, "nsec": 5}}, 7) == 1_000_000_005


def test_chosen_frames_are_read_from_their_chunks_alone(sample, tmp_path):
    """RunReader.frames: the k-th frames of a finished file from only the chunks that hold them
    (found by the message indexes) — the same images as a scan; an unfinished file is scanned."""
    path, _, imgs = sample
    got = RunReader(path).frames([0, 3, 7])
    assert sorted(got) == [0, 3, 7] and all(np.array_equal(got[k], imgs[k]) for k in got)
    cut = tmp_path / "cut.part.mcap"
    cut.write_bytes(path.read_bytes()[: path.stat().st_size * 2 // 3])
    part = RunReader(cut).frames([0, 1, 7])
    assert 0 in part and np.array_equal(part[0], imgs[0]) and 7 not in part


def test_crcs_are_zlibs_and_mcap_checks_them_with_ours(sample, tmp_path):
    """lmee's CRC-32 (zlib-ng) is zlib's, running values too; mcap's reader and writer use it
    once a run is read, and a flipped byte inside a chunk is still caught."""
    import zlib

    import mcap.stream_reader

    from lmee.runfile.schema import crc32

    rng = np.random.default_rng(0)
    for n in (0, 1, 7, 64, 4095, 300_001):
        data = rng.integers(0, 256, n, dtype=np.uint8).tobytes()
        assert crc32(data) == zlib.crc32(data) and crc32(data, 12345) == zlib.crc32(data, 12345)
    path, _, _ = sample
    list(RunReader(path).records())
    assert mcap.stream_reader.zlib.crc32 is crc32 and mcap.stream_reader.zlib.compress is zlib.compress
    r = RunReader(path)
    ci = r.chunk_table().chunks[0]
    raw = bytearray(path.read_bytes())
    raw[ci.chunk_start_offset + ci.chunk_length - 100] ^= 0x40         # inside the compressed records
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(raw))
    with pytest.raises(RunFileError, match="bad.mcap"):
        list(RunReader(bad).records())


def test_chunk_records_give_camera_frames_as_views_of_their_chunk(sample):
    """Read by topic, a protobuf camera frame is a memoryview into its chunk (no 300 KB copy)
    and decodes to the same image; JSON messages stay bytes."""
    path, _, imgs = sample
    r = RunReader(path)
    kinds, k = set(), 0
    for topic, _, raw, _ in r.chunk_records(r.chunk_table().chunks, topics=["/camera/image", "/hand/joint_state"]):
        kinds.add((topic, type(raw)))
        if topic == "/camera/image":
            assert np.array_equal(r.image(topic, raw)[1], imgs[k])
            k += 1
        else:
            json.loads(raw)
    assert kinds == {("/camera/image", memoryview), ("/hand/joint_state", bytes)} and k == len(imgs)


def test_chunks_ahead_and_metadata_at_read_as_chunk_records_and_a_scan_do(sample, tmp_path):
    """RunReader.chunks_ahead gives each chunk's records as chunk_records does (read in a
    thread; a damaged chunk raises RunFileError in the caller), ChunkTable.metadata_at the
    metadata a linear scan has read at each chunk (the records before it), the same dict
    while no record comes between; walk the same messages and metadata, finished or not."""
    from lmee.runfile.reader import _decode_metadata

    path, _, _ = sample
    r = RunReader(path)
    plan = r.chunk_table()
    topics = ["/camera/image", "/hand/joint_state", "/rig/event"]
    n = 0
    for ci, records in r.chunks_ahead(plan.chunks, topics=topics):
        assert ci is plan.chunks[n]
        want = list(r.chunk_records([ci], topics=topics))
        assert [(t, lt, bytes(raw)) for t, lt, raw, _ in records] == [(t, lt, bytes(raw)) for t, lt, raw, _ in want]
        before = {m.name: _decode_metadata(m.metadata) for off, m in plan.metadata_records if off < ci.chunk_start_offset}
        assert plan.metadata_at(ci.chunk_start_offset) == before
        n += 1
    assert n == len(plan.chunks)
    ends = [ci.chunk_start_offset for ci in plan.chunks]
    assert plan.metadata_at(ends[-1] + 1) == RunReader(path).scan().metadata
    same = [a for a, b in zip(ends, ends[1:]) if not any(a < off < b for off, _ in plan.metadata_records)]
    assert same and all(plan.metadata_at(a) is plan.metadata_at(a + 1) for a in same)
    # walk: the finished file by its chunks, the same file without its summary by the scan
    finished = [(t, lt, bytes(raw)) for t, lt, raw, _, _ in RunReader(path).walk(topics)]
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(path.read_bytes()[:ends[-1]])             # up to its last chunk: no summary
    rc = RunReader(cut)
    assert rc.chunk_table() is None
    walked = list(rc.walk(topics))
    assert [(t, lt, bytes(raw)) for t, lt, raw, _, _ in walked] == finished[:len(walked)] and walked
    assert walked[-1][4] == plan.metadata_at(ends[-1])
    raw = bytearray(path.read_bytes())
    last = plan.chunks[-1]
    raw[last.chunk_start_offset + last.chunk_length - 50] ^= 0x10
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(raw))
    rb = RunReader(bad)
    with pytest.raises(RunFileError, match="bad.mcap: corrupt chunk"):
        for _ in rb.chunks_ahead(rb.chunk_table().chunks, topics=topics):
            pass
