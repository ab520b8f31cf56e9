"""Benchmark: measure_blob on 640x480 mono frames against full-image cv2.moments.

Prints frames per second of both, side by side, on the same frames, and their ratio.
(Whole-run extraction joins this benchmark when `lmee extract` exists.)
"""

from __future__ import annotations

import time

import cv2
import numpy as np

from lmee.vision import measure_blob


def frames(n=64, seed=0):
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        img = np.full((480, 640), 210, np.uint8)
        box = cv2.boxPoints(((rng.uniform(250, 390), rng.uniform(180, 300)), (160, 80), rng.uniform(-90, 90)))
        cv2.fillPoly(img, [np.round(box * 16).astype(np.int32)], 30, lineType=cv2.LINE_AA, shift=4)
        out.append(np.clip(img + rng.normal(0, 6, img.shape), 0, 255).astype(np.uint8))
    return out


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


def main():
    cv2.setNumThreads(1)           # one core, as the goal is stated
    imgs = frames()
    a = fps(measure_blob, imgs)
    b = fps(full_image_moments, imgs)
    print(f"measure_blob            {a:8.0f} frames/s  (goal >= 3000)")
    print(f"full-image cv2.moments  {b:8.0f} frames/s")
    print(f"ratio                   {a / b:8.2f} x")


if __name__ == "__main__":
    main()
