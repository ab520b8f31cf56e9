"""Benchmark: measure_blob, whole-run extraction, and the run file's image encodings.

1. measure_blob on 640x480 mono frames against full-image cv2.moments (one core), side by side.
2. `lmee extract` of a rendered run file, decode included (frames per second).
3. Per frame: size and encode/decode time of foxglove.RawImage mono8 as format v2 wrote it
   (base64 in JSON, zstd chunk) against foxglove.CompressedImage PNG the same way, on the same
   rendered frames (format v3's protobuf frames: benchmarks/runfile.py).
"""

from __future__ import annotations

import json
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from lmee.vision.blob import VisionSettings, measure_blob

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))


def frames(n=64, seed=0):
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        img = np.full((480, 640), 210, np.uint8)
        box = cv2.boxPoints(((rng.uniform(250, 390), rng.uniform(180, 300)), (160, 80), rng.uniform(-90, 90)))
        cv2.fillPoly(img, [np.round(box * 16).astype(np.int32)], 30, lineType=cv2.LINE_AA, shift=4)
        out.append(np.clip(img + rng.normal(0, 6, img.shape), 0, 255).astype(np.uint8))
    return out


def run_frames(n=64, seed=0):
    """Frames as a run has them: the marker moving a little from one to the next."""
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        img = np.full((480, 640), 210, np.uint8)
        box = cv2.boxPoints(((300 + 0.7 * i, 240 - 0.4 * i), (160, 80), 0.5 * i))
        cv2.fillPoly(img, [np.round(box * 16).astype(np.int32)], 30, lineType=cv2.LINE_AA, shift=4)
        out.append(np.clip(img + rng.normal(0, 6, img.shape), 0, 255).astype(np.uint8))
    return out


def measure_in_sequence(imgs, settings=None):
    """measure_blob frame after frame as extraction, the review and the live view call it: with
    the previous frame's blob as its ``near`` hint (the same results)."""
    from lmee.vision.blob import blob_box, blob_region

    near = None
    for img in imgs:
        _, mask, x0, y0 = blob_region(img, settings, near)
        near = blob_box(mask, x0, y0) or near


def full_image_moments_fixed(img, threshold=120):
    _, b = cv2.threshold(img, threshold - 1, 255, cv2.THRESH_BINARY_INV)
    m = cv2.moments(b, binaryImage=True)
    return m["m10"] / m["m00"], 0.5 * np.arctan2(2 * m["mu11"], m["mu20"] - m["mu02"])


def fps(fn, imgs, rounds=15):
    best = 0.0
    for _ in range(rounds):
        t0 = time.perf_counter()
        for img in imgs:
            fn(img)
        best = max(best, len(imgs) / (time.perf_counter() - t0))
    return best


def full_image_moments(img):
    _, b = cv2.threshold(img, 0, 255, cv2.THRESH_BINARY_INV | cv2.THRESH_OTSU)
    m = cv2.moments(b, binaryImage=True)
    return m["m10"] / m["m00"], 0.5 * np.arctan2(2 * m["mu11"], m["mu20"] - m["mu02"])


def bench_extract(n=600):
    from lmee.vision.extract import extract_poses
    from runs import synthetic_poses, write_synthetic_run

    with tempfile.TemporaryDirectory() as d:
        path = write_synthetic_run(Path(d) / "bench.mcap", synthetic_poses(n), seed=1)
        size = path.stat().st_size
        best = 0.0
        for _ in range(3):
            t0 = time.perf_counter()
            res = extract_poses(path)
            best = max(best, res.frames / (time.perf_counter() - t0))
        return best, size / n, res.ok_frames


def bench_encodings(n=40):
    import zstandard

    from hardware.sim.camera import PinholeCamera, render_marker
    from lmee.runfile import image_from_json, image_json

    cam, rng = PinholeCamera(), np.random.default_rng(2)
    imgs = [render_marker(cam, rng.uniform(-25, 25), 82 + rng.uniform(-4, 4), rng.uniform(-30, 30), rng=rng)
            for _ in range(n)]
    zc, zd = zstandard.ZstdCompressor(), zstandard.ZstdDecompressor()
    out = {}
    t0 = time.perf_counter()
    raws = [image_json(im, 0) for im in imgs]
    blob = zc.compress(b"".join(raws))
    t_enc = (time.perf_counter() - t0) / n
    t0 = time.perf_counter()
    data = zd.decompress(blob)
    for r in raws:
        image_from_json(r)
    t_dec = (time.perf_counter() - t0) / n
    out["RawImage mono8 as v2 wrote it (JSON, base64)"] = (len(blob) / n, t_enc, t_dec)
    import base64
    t0 = time.perf_counter()
    pngs = [json.dumps({"format": "png", "data": base64.b64encode(cv2.imencode(".png", im)[1]).decode()}).encode()
            for im in imgs]
    blob = zc.compress(b"".join(pngs))
    t_enc = (time.perf_counter() - t0) / n
    t0 = time.perf_counter()
    data = zd.decompress(blob)
    for p in pngs:
        cv2.imdecode(np.frombuffer(base64.b64decode(json.loads(p)["data"]), np.uint8), cv2.IMREAD_GRAYSCALE)
    t_dec = (time.perf_counter() - t0) / n
    out["CompressedImage png (JSON, base64)"] = (len(blob) / n, t_enc, t_dec)
    del data
    return out


def main():
    cv2.setNumThreads(1)           # one core, as the goal is stated
    imgs = frames()
    a = fps(measure_blob, imgs)
    b = fps(full_image_moments, imgs)
    print(f"measure_blob            {a:8.0f} frames/s  (goal >= 3000)")
    print(f"full-image cv2.moments  {b:8.0f} frames/s")
    print(f"ratio                   {a / b:8.2f} x  (goal >= 5x)")
    # the same results need Otsu's threshold of the whole frame: its histogram alone bounds the ratio
    o = fps(lambda im: cv2.threshold(im, 0, 255, cv2.THRESH_BINARY_INV | cv2.THRESH_OTSU), imgs)
    print(f"Otsu's threshold alone  {o:8.0f} frames/s: no measurement with the same threshold can pass "
          f"{o / b:5.2f} x")
    seq = run_frames()
    fixed = VisionSettings(threshold=120)
    for label, settings, base in (("Otsu", None, full_image_moments), ("fixed threshold 120", fixed,
                                                                       full_image_moments_fixed)):
        best = 0.0
        for _ in range(15):
            t0 = time.perf_counter()
            measure_in_sequence(seq, settings)
            best = max(best, len(seq) / (time.perf_counter() - t0))
        b2 = fps(base, seq)
        if settings is not None:
            a1, b1 = fps(lambda im: measure_blob(im, fixed), imgs), fps(base, imgs)
            print(f"{label}: measure_blob {a1:8.0f} frames/s against {b1:8.0f} (the same full-image moments "
                  f"with that threshold): {a1 / b1:5.2f} x")
        print(f"{label}, in a run's order (near the last blob) {best:8.0f} frames/s against {b2:8.0f}: {best / b2:5.2f} x")
    c, per_frame, ok = bench_extract()
    print(f"lmee extract (whole run, decode included) {c:8.0f} frames/s  (goal >= 500); "
          f"{per_frame / 1024:.0f} KiB per frame on disk, {ok} usable frames")
    for name, (size, enc, dec) in bench_encodings().items():
        print(f"{name:46s} {size / 1024:6.0f} KiB/frame after zstd, encode {enc * 1e3:5.2f} ms, "
              f"decode {dec * 1e3:5.2f} ms")


if __name__ == "__main__":
    main()
