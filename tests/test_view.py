"""The live view (a Foxglove WebSocket server on 127.0.0.1, a real client) and review files."""

from __future__ import annotations

import base64
import hashlib
import itertools
import json
import os
import struct
import threading
import time

import numpy as np
import pytest

from hardware.live import LiveView, parse_address
from hardware.rig import load_rig_config, run_protocol
from lmee.model.params import load_params
from lmee.runfile import RunReader
from lmee.vision.extract import extract_poses
from lmee.view import TOPICS
from runs import foxglove_json, official_validators

_ids = itertools.count()


def _cfg():
    return load_rig_config("sim", overrides={"can.channel": f"view-{os.getpid()}-{next(_ids)}", "sim.speed": 300,
                                             "sim.seed": 5, "camera.frame_every_steps": 2})


def _decoders(channels):
    """Protobuf message classes from each advertised channel's FileDescriptorSet (the
    schema the server sends; decoding by it is the check that messages match it)."""
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

    out = {}
    for c in channels:
        pool = descriptor_pool.DescriptorPool()
        fds = descriptor_pb2.FileDescriptorSet.FromString(base64.b64decode(c["schema"]))
        for f in fds.file:
            pool.Add(f)
        out[c["id"]] = message_factory.GetMessageClass(pool.FindMessageTypeByName(c["schemaName"]))
    return out


class _Client(threading.Thread):
    def __init__(self, port, topics=None, read=True):
        super().__init__(daemon=True)
        self.port, self.topics, self.read = port, topics, read
        self.channels, self.messages = {}, []
        self.ready, self.stop = threading.Event(), threading.Event()

    def run(self):
        from websockets.sync.client import connect

        # close_timeout: a client that stopped reading is not waited for 10 s (websockets' default)
        with connect(f"ws://127.0.0.1:{self.port}", subprotocols=["foxglove.sdk.v1"], open_timeout=10,
                     close_timeout=1,
                     max_size=None) as ws:
            assert ws.subprotocol == "foxglove.sdk.v1"
            deadline = time.monotonic() + 10
            while len(self.channels) < len(self.topics or TOPICS) and time.monotonic() < deadline:
                msg = json.loads(ws.recv(timeout=5))
                if msg.get("op") == "advertise":
                    for c in msg["channels"]:
                        if self.topics is None or c["topic"] in self.topics:
                            self.channels[c["id"]] = c
            subs = [{"id": i, "channelId": cid} for i, cid in enumerate(self.channels)]
            self.sub_to_channel = {s["id"]: s["channelId"] for s in subs}
            ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
            self.ready.set()
            if not self.read:
                self.stop.wait(120)                  # connected, subscribed, never reads
                return
            from websockets.exceptions import ConnectionClosed

            while not self.stop.is_set():
                try:
                    data = ws.recv(timeout=0.5)
                except TimeoutError:
                    continue
                except ConnectionClosed:
                    return
                if isinstance(data, bytes) and data[0] == 0x01:
                    sub, ts = struct.unpack_from("<IQ", data, 1)
                    self.messages.append((self.sub_to_channel[sub], ts, data[13:]))


def test_parse_address():
    assert parse_address("8765") == ("127.0.0.1", 8765) and parse_address("0.0.0.0:9000") == ("0.0.0.0", 9000)


def test_live_view_channels_poses_and_a_stalled_client(tmp_path):
    params = load_params()
    live = LiveView(params, "127.0.0.1", 0, max_image_hz=1000, max_pose_hz=None)     # every frame, to compare
    try:
        client = _Client(live.port)
        stalled = _Client(live.port, topics={"/camera/image"}, read=False)
        client.start()
        stalled.start()
        assert client.ready.wait(20) and stalled.ready.wait(20)
        got = {c["topic"]: c for c in client.channels.values()}
        assert {t: c["schemaName"] for t, c in got.items()} == TOPICS          # every advertised channel, its schema
        assert all(c["encoding"] == "protobuf" for c in got.values())
        run = run_protocol(_cfg(), tmp_path / "r.mcap", 4.8, step_deg=2.0, subscribers=[live])
        res = extract_poses(run.path)
        t = res.table[res.table["ok"]]
        pose_channel = next(cid for cid, c in client.channels.items() if c["topic"] == "/object/pose")
        deadline = time.monotonic() + 20                 # bounded: until the client has every pose
        while time.monotonic() < deadline and sum(m[0] == pose_channel for m in client.messages) < len(t):
            time.sleep(0.05)
    finally:
        client.stop.set()
        stalled.stop.set()
        live.close()
    dec = _decoders(client.channels.values())
    by_topic = {}
    for cid, ts, payload in client.messages:
        by_topic.setdefault(client.channels[cid]["topic"], []).append((ts, dec[cid].FromString(payload)))
    assert set(by_topic) == set(TOPICS), set(TOPICS) - set(by_topic)
    official = official_validators(*{s.removeprefix("foxglove.") for s in TOPICS.values()})
    for topic, msgs in by_topic.items():        # every message validates against its official JSON Schema
        v = official[TOPICS[topic].removeprefix("foxglove.")]
        for _, m in msgs:
            errors = [e.message for e in v.iter_errors(foxglove_json(m))]
            assert not errors, (topic, errors[:3])
    js = by_topic["/hand/joint_state"][-1][1].joints
    last = RunReader(run.path).messages(["/hand/joint_state"])
    *_, final = last
    assert abs(js[0].position - np.radians(final.data["theta_r_deg"])) < 1e-12       # radians, the schema's unit
    poses = by_topic["/object/pose"]
    start = RunReader(run.path).scan().metadata["run"]["start_ns"]
    assert len(poses) == len(t)
    p0 = poses[0][1].pose.position
    for (ts, msg), (_, row) in zip(poses, t.iterrows()):
        stamp = msg.timestamp.seconds * 1_000_000_000 + msg.timestamp.nanos
        assert abs(stamp - (start + row["t_s"] * 1e9)) < 1000                        # the same frame
        assert msg.frame_id == "hand"
        assert abs((msg.pose.position.x - p0.x) * 1000 - row["x_mm"]) < 1e-6
        assert abs((msg.pose.position.y - p0.y) * 1000 - row["y_mm"]) < 1e-6
        th = np.degrees(2 * np.arctan2(msg.pose.orientation.z, msg.pose.orientation.w))
        assert abs(th - row["theta_obj_deg"]) < 1e-6
    img = by_topic["/camera/image"][0][1]
    assert (img.width, img.height, img.encoding, len(img.data)) == (640, 480, "mono8", 640 * 480)
    tf = by_topic["/tf"][-1][1]
    assert {f.child_frame_id for f in tf.transforms} == {"object", "prediction", "camera", "fingertip_r", "fingertip_l"}
    ann = by_topic["/camera/annotations"][5][1]
    assert ann.circles and ann.points and "x " in ann.texts[0].text
    assert any("step" in m.message for _, m in by_topic["/rig/status"])
    assert run.frames > 0


@pytest.mark.slow          # in make test; test-fast keeps a sibling of it
def test_review_file_opens_with_mcap_validates_and_leaves_the_run_alone(tmp_path):
    from mcap.reader import make_reader

    from lmee.cli import main

    run = run_protocol(_cfg(), tmp_path / "r.mcap", 4.8, step_deg=2.0)
    before = hashlib.sha256(run.path.read_bytes()).hexdigest()
    out = tmp_path / "r.review.mcap"
    assert main(["review", str(run.path), "-o", str(out), "--every", "3"]) == 0
    assert hashlib.sha256(run.path.read_bytes()).hexdigest() == before
    assert main(["review", str(run.path), "-o", str(out)]) == 2                    # never written over
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

    counts, poses, meta = {}, [], {}
    official = official_validators(*{s.removeprefix("foxglove.") for s in TOPICS.values()})
    with open(out, "rb") as f:
        reader = make_reader(f)
        for schema, channel, message in reader.iter_messages():
            assert schema.name == TOPICS[channel.topic] and schema.encoding == "protobuf"
            pool = descriptor_pool.DescriptorPool()
            for fd in descriptor_pb2.FileDescriptorSet.FromString(schema.data).file:
                pool.Add(fd)
            msg = message_factory.GetMessageClass(pool.FindMessageTypeByName(schema.name)).FromString(message.data)
            errors = [e.message for e in official[schema.name.removeprefix("foxglove.")].iter_errors(
                foxglove_json(msg))]
            assert not errors, (channel.topic, errors[:3])          # the official JSON Schema of its schema
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
            if channel.topic == "/object/pose":
                poses.append(msg)
        f.seek(0)
        for rec in make_reader(f).iter_metadata():
            meta[rec.name] = rec.metadata
    res = extract_poses(run.path)
    t = res.table[res.table["ok"]]
    assert set(counts) == set(TOPICS)                                              # what the layout names
    assert counts["/object/pose"] == len(t) == counts["/tf"] == counts["/lmee/prediction"]
    assert counts["/camera/image"] == -(-res.frames // 3) == counts["/camera/annotations"]
    p0 = poses[0].pose.position
    x = np.array([(p.pose.position.x - p0.x) * 1000 for p in poses])
    assert np.abs(x - t["x_mm"].to_numpy()).max() < 1e-6
    assert meta["lmee.review"]["run_file"] == str(run.path.resolve()) and "lmee_version" in meta["lmee.review"]
    _review_ways_agree(run.path, out, tmp_path)


def _review_ways_agree(run_path, review, tmp_path):
    """The review's frames read, decoded and measured in a forked process and handed over in
    shared memory, through the pipe (frames larger than a slot), or in a thread: the same
    file, byte for byte. A reading process that dies is an error naming the run, and leaves
    no review file, not even a partial one."""
    import lmee.view as view
    from lmee.runfile import RunFileError

    want = review.read_bytes()
    for name, fork, slot in (("ring", True, view._FrameRing.SLOT_BYTES), ("pipe", True, 1024),
                             ("thread", False, view._FrameRing.SLOT_BYTES)):
        items, ring_bytes = view._review_items, view._FrameRing.SLOT_BYTES
        view._review_items = lambda p, s=None: items(p, s, fork=fork)
        view._FrameRing.SLOT_BYTES = slot
        try:
            view.review_run(run_path, tmp_path / f"{name}.mcap", every=3)
        finally:
            view._review_items, view._FrameRing.SLOT_BYTES = items, ring_bytes
        assert (tmp_path / f"{name}.mcap").read_bytes() == want, name
    reader = view._review_reader

    def dies(rd, out, settings=None):
        for n, (topic, *_rest) in enumerate(rd.records()):
            if n == 500:
                os._exit(3)
    view._review_reader = dies
    try:
        with pytest.raises(RunFileError, match=r"r\.mcap: the review's reading process ended early \(exit code 3\)"):
            view.review_run(run_path, tmp_path / "dead.mcap")
    finally:
        view._review_reader = reader
    assert not [p.name for p in tmp_path.iterdir() if "dead" in p.name]


def test_the_shipped_layout_names_only_topics_that_exist():
    from pathlib import Path

    layout = json.loads((Path(__file__).resolve().parents[1] / "docs" / "foxglove" / "lmee-layout.json").read_text())
    text = json.dumps(layout)
    import re
    named = set(re.findall(r'"(/[a-z_/]+)"', text)) | set(re.findall(r'"(/[a-z_]+/[a-z_]+)\.', text))
    assert named and named <= set(TOPICS), named - set(TOPICS)
    for topic in ("/camera/image", "/camera/annotations", "/object/pose", "/lmee/prediction", "/tf", "/rig/status"):
        assert topic in text


@pytest.mark.slow          # the CLI flag (the view itself: test_live_view_channels_poses_and_a_stalled_client)
def test_rig_run_live_flag(tmp_path):
    import subprocess
    import sys

    p = subprocess.run([sys.executable, "-m", "lmee.cli", "rig", "run", "--grasp-angle", "4.8", "--step", "2",
                        "--set", f"can.channel=view-cli-{os.getpid()}", "--set", "sim.speed=500", "--live", "0",
                        "-o", str(tmp_path / "r.mcap")], capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr
    assert "live view on ws://127.0.0.1:" in p.stderr and (tmp_path / "r.mcap").exists()


def _review_poses(path):
    """The /object/pose messages of a review file, decoded by their own schema."""
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
    from mcap.reader import make_reader

    out = []
    with open(path, "rb") as f:
        for schema, channel, message in make_reader(f).iter_messages(topics=["/object/pose"]):
            pool = descriptor_pool.DescriptorPool()
            for fd in descriptor_pb2.FileDescriptorSet.FromString(schema.data).file:
                pool.Add(fd)
            out.append(message_factory.GetMessageClass(pool.FindMessageTypeByName(schema.name)).FromString(
                message.data))
    return out


def _relative(poses):
    p0 = poses[0].pose.position
    x = np.array([(p.pose.position.x - p0.x) * 1000 for p in poses])
    y = np.array([(p.pose.position.y - p0.y) * 1000 for p in poses])
    th = np.array([np.degrees(2 * np.arctan2(p.pose.orientation.z, p.pose.orientation.w)) for p in poses])
    return x, y, th


@pytest.mark.slow        # a sim-lab run (slcan, MJPEG) with calibration: in make test, not test-fast
def test_on_the_lab_path_live_view_and_review_measure_as_extract_does(tmp_path, capsys):
    """sim-lab (a rig name that is not its kind: drives over slcan, the camera an MJPEG stream)
    with camera.calibration_frame: file from `lmee rig calibrate` and a campaign's own vision
    settings (a fixed threshold, not Otsu): the calibration reaches the live view as the run's
    metadata documents, and the view and the review file measure with the campaign's settings
    and extract's calibration rule — their poses are `lmee extract`'s to 1e-6 mm."""
    from lmee.cli import main
    from lmee.view import review_run
    from lmee.vision.extract import settings_from_mapping

    cal_file = tmp_path / "cal" / "lab.json"
    sets = {"sim.speed": 50, "sim.seed": 9, "sim.bad_frame_rate": 0, "camera.frame_every_steps": 2,
            "camera.calibration_file": str(cal_file)}
    assert main(["rig", "calibrate", "--rig", "sim-lab", *sum((["--set", f"{k}={v}"] for k, v in sets.items()),
                                                             [])]) == 0
    capsys.readouterr()
    cfg = load_rig_config("sim-lab", overrides={**sets, "camera.calibration_frame": "file"})
    settings = settings_from_mapping({"vision": {"threshold": 100}})          # the campaign's, not the default
    live = LiveView(load_params(), "127.0.0.1", 0, max_image_hz=1000, max_pose_hz=None,
                    settings=settings)
    try:
        client = _Client(live.port, topics={"/object/pose"})
        client.start()
        assert client.ready.wait(20)
        run = run_protocol(cfg, tmp_path / "lab.mcap", 4.8, step_deg=2.0, subscribers=[live])
        res = extract_poses(run.path, settings)
        t = res.table[res.table["ok"]]
        deadline = time.monotonic() + 20                 # bounded: until the client has every pose
        while time.monotonic() < deadline and len(client.messages) < len(t):
            time.sleep(0.05)
    finally:
        client.stop.set()
        live.close()
    assert res.calibration.method != "marker"                                   # the file's calibration
    assert res.calibration.mm_per_px == json.loads(cal_file.read_text())["record"]["mm_per_px"]
    default = extract_poses(run.path).table
    assert np.abs(default["x_mm"] - res.table["x_mm"]).max() > 1e-4           # the settings matter here
    dec = _decoders(client.channels.values())
    live_poses = [dec[cid].FromString(payload) for cid, _, payload in client.messages]
    review = tmp_path / "lab.review.mcap"
    review_run(run.path, review, settings=settings)
    for poses in (live_poses, _review_poses(review)):
        assert len(poses) == len(t) > 30
        x, y, th = _relative(poses)
        assert np.abs(x - t["x_mm"].to_numpy()).max() < 1e-6
        assert np.abs(y - t["y_mm"].to_numpy()).max() < 1e-6
        assert np.abs(th - t["theta_obj_deg"].to_numpy()).max() < 1e-6
