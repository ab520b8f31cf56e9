"""Benchmark: run format v3 (camera frames as protobuf foxglove.RawImage) against v2 (JSON
with base64), at the same content, side by side in one run.

A run recorded now (v3) is rewritten as v2 — every record the same, the camera messages
re-encoded as v2 wrote them (``lmee.runfile.image_json``, the JSON schema) — and both are
measured: file size, whole-run extraction (frames/s, decode included; best of 5), and the
peak memory of ``lmee extract`` in a fresh process; and the same run archived (``lmee archive``:
format v4, the frames as lossless WebP): its size, the time to archive it, its extraction. The run: ``--run FILE`` (any v3 run,
e.g. results/paper/runs/*.mcap once recorded by this lmee), else one recorded here on the
simulated rig (4.8 deg, 0.5 deg basic motions, a frame per motion, camera noise on).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def record(path: Path) -> Path:
    subprocess.run([sys.executable, "-m", "lmee.cli", "rig", "run", "--rig", "sim", "--grasp-angle", "4.8",
                    "--step", "0.5", "--set", "sim.speed=50", "--set", "can.channel=lmee-bench-runfile",
                    "-o", str(path)], check=True, capture_output=True, timeout=600)
    return path


def as_v2(src: Path, dst: Path) -> None:
    """The same run in format v2: camera frames as JSON RawImage with base64 pixels."""
    from mcap.reader import make_reader
    from mcap.writer import CompressionType, Writer

    from lmee.runfile import IMAGE_TOPICS, SCHEMAS, image_from_protobuf, image_json
    from lmee.runfile.schema import CHUNK_SIZE

    with open(src, "rb") as f, open(dst, "wb") as out:
        r = make_reader(f)
        header = r.get_header()
        w = Writer(out, chunk_size=CHUNK_SIZE, compression=CompressionType.ZSTD)
        w.start(profile=header.profile, library=header.library)
        chans = {}
        for schema, ch, m in r.iter_messages(log_time_order=False):
            if ch.topic not in chans:
                meta = {**ch.metadata, "lmee_format_version": "2"}
                if ch.topic in IMAGE_TOPICS:
                    s = SCHEMAS[ch.topic]
                    sid = w.register_schema(s["title"], "jsonschema", json.dumps(s, sort_keys=True).encode())
                    chans[ch.topic] = w.register_channel(ch.topic, "json", sid, meta)
                else:
                    sid = w.register_schema(schema.name, schema.encoding, schema.data)
                    chans[ch.topic] = w.register_channel(ch.topic, ch.message_encoding, sid, meta)
            data = m.data
            if ch.topic in IMAGE_TOPICS:
                head, img = image_from_protobuf(m.data, schema.data)
                t = head["timestamp"]["sec"] * 1_000_000_000 + head["timestamp"]["nsec"]
                data = image_json(img, t, head["frame_id"])
            w.add_message(chans[ch.topic], log_time=m.log_time, data=data, publish_time=m.publish_time,
                          sequence=m.sequence)
        for md in r.iter_metadata():
            values = dict(md.metadata)
            if md.name == "run":
                values["format_version"] = "2"
            w.add_metadata(md.name, values)
        w.finish()


#: extraction timings: the best of this many (both sides; the machine is noisy)
ROUNDS = 5


def extract_fps(path: Path, workers: int = 1) -> tuple[float, object]:
    from lmee.vision.extract import extract_poses

    best, res = 0.0, None
    for _ in range(ROUNDS):
        t0 = time.perf_counter()
        res = extract_poses(path, workers=workers)
        best = max(best, res.frames / (time.perf_counter() - t0))
    return best, res


#: the code `lmee extract` ran when issue 23 was filed ("today" in its goals)
FILING_DAY = "c7f6fd9"


def filing_day_fps(v2: Path, rev: str = FILING_DAY) -> float | None:
    """Frames/s of ``lmee extract`` as it was at ``rev`` (one process, as it then was), on the
    v2 file, best of 5 in a fresh process: the code taken from git (``git archive``) into a
    temporary directory. None without the repository's history."""
    with tempfile.TemporaryDirectory() as d:
        arch = subprocess.run(["git", "-C", str(REPO), "archive", rev, "lmee"], capture_output=True)
        if arch.returncode:
            return None
        subprocess.run(["tar", "-x", "-C", d], input=arch.stdout, check=True)
        code = ("import sys, time, cv2; cv2.setNumThreads(1); sys.path.insert(0, sys.argv[1]);"
                "from lmee.vision.extract import extract_poses; best = 0.0\n"
                f"for _ in range({ROUNDS}):\n t0 = time.perf_counter(); r = extract_poses(sys.argv[2]);"
                " best = max(best, r.frames / (time.perf_counter() - t0))\n"
                "import lmee; assert lmee.__file__.startswith(sys.argv[1]), lmee.__file__\nprint(best)")
        p = subprocess.run([sys.executable, "-c", code, d, str(v2)], capture_output=True, text=True, timeout=600,
                           cwd=d, env={**os.environ, "PYTHONPATH": d})
        if p.returncode:
            print(p.stderr[-2000:], file=sys.stderr)
            return None
        return float(p.stdout.strip().splitlines()[-1])


def peak_mb(path: Path) -> float:
    """Peak resident memory of `lmee extract` on the file, in a fresh process."""
    with tempfile.TemporaryDirectory() as d:
        # VmHWM (the process's own peak; ru_maxrss would carry the parent's over the fork)
        code = ("import sys; from lmee.cli import main; rc = main(['extract', sys.argv[1], '--workers', '1', '-o', sys.argv[2]]);"
                "print([l.split()[1] for l in open('/proc/self/status') if l.startswith('VmHWM')][0])")
        p = subprocess.run([sys.executable, "-c", code, str(path), os.path.join(d, "p.csv")], capture_output=True,
                           text=True, check=True, timeout=600)
        return int(p.stdout.strip().splitlines()[-1]) / 1024


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run", type=Path, help="a v3 run file (default: record one on the simulated rig)")
    a = ap.parse_args(argv)
    from lmee.vision.extract import settle_process
    settle_process()                 # as `lmee extract` sets itself up (one OpenCV thread)
    with tempfile.TemporaryDirectory() as d:
        v3 = a.run or record(Path(d) / "v3.mcap")
        v2 = Path(d) / "v2.mcap"
        as_v2(v3, v2)
        s3, s2 = v3.stat().st_size, v2.stat().st_size
        f3, r3 = extract_fps(v3)
        f2, r2 = extract_fps(v2)
        from lmee.cli import usable_cores
        workers = min(usable_cores(), 4)
        fw, rw = extract_fps(v3, workers)
        same = r3.table.equals(r2.table) and rw.table.equals(r3.table)
        print(f"run: {r3.frames} frames of 640x480 mono8 ({'given' if a.run else 'recorded here'}), load "
              f"{os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")
        print(f"file size      v2 {s2 / 2**20:7.1f} MiB   v3 {s3 / 2**20:7.1f} MiB   v3/v2 {s3 / s2:5.2f}  "
              f"({100 * (1 - s3 / s2):.0f} % smaller: a recording)")
        print(f"extraction     v2 {f2:7.0f} fr/s   v3 {f3:7.0f} fr/s   v3/v2 {f3 / f2:5.2f}x  (one process)")
        print(f"               v3 with {workers} workers (lmee extract's default) {fw:7.0f} fr/s   against v2 today "
              f"{fw / f2:5.2f}x  (goal >= 2x); the same pose tables: {same}")
        fd = filing_day_fps(v2)
        if fd is None:
            print(f"               (lmee extract as at {FILING_DAY}, when the issue was filed: not measured, no git history)")
        else:
            print(f"               lmee extract as at {FILING_DAY} (when the issue was filed; one process) on the v2 file "
                  f"{fd:7.0f} fr/s: v3 with {workers} workers {fw / fd:5.2f}x that")
        from lmee.runfile.archive import archive_run
        rep = archive_run(v3, Path(d) / "v4.mcap", threads=workers)
        s4 = rep.archive_bytes
        f4, r4 = extract_fps(rep.path, workers)
        print(f"archived       v4 {s4 / 2**20:7.1f} MiB   (lmee archive: lossless WebP frames)   v4/v2 {s4 / s2:5.2f}  "
              f"({100 * (1 - s4 / s2):.0f} % smaller; goal >= 25 %), v4/v3 {s4 / s3:5.2f}; archiving "
              f"{1e3 * rep.seconds / max(rep.frames, 1):.1f} ms/frame with {workers} threads")
        print(f"               v4 extraction with {workers} workers {f4:7.0f} fr/s ({f4 / f2:5.2f}x v2 in one process); "
              f"the same pose tables: {r4.table.equals(r3.table)}")
        m3, m2, m4 = peak_mb(v3), peak_mb(v2), peak_mb(rep.path)
        print(f"peak memory of lmee extract (one process)   v2 {m2:6.0f} MB   v3 {m3:6.0f} MB   v4 {m4:6.0f} MB  "
              "(goal <= 200 MB)")
        size_bound(v3, s2)


def size_bound(v3: Path, v2_bytes: int, every: int = 30) -> None:
    """How small the run's frames can get: their order-0 entropy (what a coder of bytes one
    by one, such as zstd on RawImage pixels, can reach at best), against lossless PNG and WebP
    (foxglove.CompressedImage's formats), which predict each pixel from its neighbours and so
    go below it (the background's slow shading is removed; the sensor noise stays), with
    their decode time, on every ``every``-th frame; and the whole file if its frames were so
    coded, the other topics as zstd compresses them."""
    import cv2
    import numpy as np
    import zstandard

    from lmee.runfile import RunReader

    r = RunReader(v3)
    imgs, other, count = [], bytearray(), 0
    for topic, _, raw, _ in r.records():
        if topic == "/camera/image":
            if count % every == 0:
                imgs.append(r.image(topic, raw)[1].copy())
            count += 1
        else:
            other += raw
    other_bytes = sum(len(zstandard.compress(bytes(other[k:k + (1 << 20)])))
                      for k in range(0, len(other), 1 << 20))
    bits = []
    for im in imgs:
        p = np.bincount(im.ravel(), minlength=256) / im.size
        p = p[p > 0]
        bits.append(float(-(p * np.log2(p)).sum()))
    rows = [("order-0 entropy (byte-wise bound)", np.mean(bits) * imgs[0].size / 8, None)]
    for name, ext, params in (("PNG (OpenCV's default)", ".png", []),
                              ("PNG, Huffman coding only", ".png", [cv2.IMWRITE_PNG_STRATEGY,
                                                                    cv2.IMWRITE_PNG_STRATEGY_HUFFMAN_ONLY]),
                              ("WebP lossless", ".webp", [cv2.IMWRITE_WEBP_QUALITY, 101])):
        enc = [cv2.imencode(ext, im, params)[1] for im in imgs]
        t0 = time.perf_counter()
        for e in enc:
            cv2.imdecode(e, cv2.IMREAD_GRAYSCALE)
        rows.append((name, float(np.mean([e.size for e in enc])), (time.perf_counter() - t0) / len(enc)))
    print(f"how small the frames can be ({len(imgs)} of {count} frames, {np.mean(bits):.2f} bits/pixel of "
          f"order-0 entropy); the file if every frame were so coded (the other topics {other_bytes / 2**20:.1f} MiB):")
    for name, per, dec in rows:
        whole = other_bytes + per * count
        print(f"  {name:34s} {per / 1024:6.1f} KiB/frame -> {whole / 2**20:6.1f} MiB, "
              f"{100 * (1 - whole / v2_bytes):4.1f} % smaller than v2"
              + (f"; decode {dec * 1e3:.2f} ms/frame" if dec is not None else ""))


if __name__ == "__main__":
    sys.path.insert(0, str(REPO))
    main()
