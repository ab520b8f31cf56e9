"""measure_blob against scikit-image regionprops, and bad frames."""

import math

import cv2
import numpy as np
import pytest
from skimage.filters import threshold_otsu
from skimage.measure import label, regionprops

from lmee.vision.blob import VisionSettings, blob_region, darkness_weights, measure_blob, unwrap_orientation_deg


def render(kind, cx, cy, a, b, angle_deg, noise=8.0, seed=0, shape=(480, 640)):
    """A dark rectangle or ellipse (anti-aliased) on a light background, with noise.

    ``angle_deg`` is the major axis' angle counter-clockwise on screen.
    """
    img = np.full(shape, 210, np.uint8)
    if kind == "rect":
        box = cv2.boxPoints(((cx, cy), (a, b), -angle_deg))     # OpenCV's angle turns clockwise
        cv2.fillPoly(img, [np.round(box * 16).astype(np.int32)], 30, lineType=cv2.LINE_AA, shift=4)
    else:
        cv2.ellipse(img, (round(cx * 16), round(cy * 16)), (round(a * 8), round(b * 8)), -angle_deg,
                    0, 360, 30, thickness=-1, lineType=cv2.LINE_AA, shift=4)
    rng = np.random.default_rng(seed)
    return np.clip(img + rng.normal(0, noise, shape), 0, 255).astype(np.uint8)


def skimage_reference(img, threshold):
    """Largest dark region by scikit-image, in measure_blob's conventions."""
    region = max(regionprops(label(img < threshold)), key=lambda r: r.area)
    row, col = region.centroid
    # regionprops: angle from the row axis to the major axis; ours: from the column axis,
    # counter-clockwise on screen, in (−90, 90].
    theta = math.degrees(region.orientation) + 90.0
    if theta > 90.0:
        theta -= 180.0
    return col, row, theta, region.area


def angle_diff(a, b):
    return abs((a - b + 90.0) % 180.0 - 90.0)


@pytest.mark.parametrize("kind", ["rect", "ellipse"])
def test_agrees_with_scikit_image(kind):
    rng = np.random.default_rng(42)
    for i in range(25):
        cx, cy = rng.uniform(200, 440), rng.uniform(150, 330)
        a, b = rng.uniform(60, 180), rng.uniform(25, 55)
        ang = rng.uniform(-89.9, 90.0)
        img = render(kind, cx, cy, a, b, ang, noise=rng.uniform(2, 12), seed=i)
        # The same binarisation on both sides, so that what is compared is the component
        # selection, the centroid and the orientation.
        m = measure_blob(img, VisionSettings(threshold=120))
        col, row, theta, area = skimage_reference(img, 120)
        assert m.ok, m.reason
        assert abs(m.cx_px - col) < 0.05 and abs(m.cy_px - row) < 0.05
        assert angle_diff(m.theta_deg, theta) < 0.05
        assert -90.0 < m.theta_deg <= 90.0
        assert m.area_px == area
        # Otsu's threshold (OpenCV's) lands on the same blob as scikit-image's Otsu.
        o = measure_blob(img)
        col, row, theta, _ = skimage_reference(img, threshold_otsu(img))
        assert abs(o.cx_px - col) < 0.05 and abs(o.cy_px - row) < 0.05 and angle_diff(o.theta_deg, theta) < 0.1
        # and both are close to the drawn pose (anti-aliasing and noise only).
        assert abs(m.cx_px - cx) < 0.5 and abs(m.cy_px - cy) < 0.5 and angle_diff(m.theta_deg, ang) < 0.5


def test_largest_blob_wins_and_specks_do_not_count():
    img = render("rect", 320, 240, 160, 80, 30.0)
    cv2.circle(img, (60, 60), 12, 20, -1)           # a smaller dark blob elsewhere
    img[300:303, 480:483] = 0                       # a speck
    m = measure_blob(img)
    assert m.ok and abs(m.cx_px - 320) < 0.3 and abs(m.cy_px - 240) < 0.3 and angle_diff(m.theta_deg, 30) < 0.5


def test_fixed_threshold():
    img = render("rect", 300, 200, 120, 60, -15.0, noise=3)
    m = measure_blob(img, VisionSettings(threshold=120))
    assert m.ok and angle_diff(m.theta_deg, -15.0) < 0.5


@pytest.mark.parametrize("frame, words", [
    (np.zeros((0, 0), np.uint8), "too small"),
    (np.zeros((480, 640), np.uint8), "touches the frame edge"),        # all black
    (np.full((480, 640), 255, np.uint8), "no dark pixels"),             # all white
    (np.zeros((480, 640), np.float32), "dtype float32"),
    (np.zeros((480, 640, 3), np.uint8), "not a 2-D mono frame"),
    ([[0, 1], [2, 3]], "not an image array"),
])
def test_bad_frames_are_not_ok_and_never_raise(frame, words):
    m = measure_blob(frame)
    assert not m.ok and words in m.reason


def test_square_marker_has_no_orientation_and_cut_marker_is_rejected():
    sq = measure_blob(render("rect", 320, 240, 100, 100, 10.0))
    assert not sq.ok and "isotropic" in sq.reason and abs(sq.cx_px - 320) < 0.3
    cut = measure_blob(render("rect", 20, 240, 160, 80, 0.0))
    assert not cut.ok and "edge" in cut.reason
    tiny = measure_blob(render("ellipse", 320, 240, 20, 8, 0.0, noise=1))
    assert not tiny.ok and "min_area_px" in tiny.reason


def test_settings_are_validated():
    for bad in ({"threshold": "mean"}, {"threshold": 300}, {"threshold": True}, {"min_area_px": 0},
                {"min_axis_ratio": 0.5}):
        with pytest.raises(ValueError, match="vision."):
            VisionSettings(**bad)


def test_orientation_is_unwrapped_through_a_run():
    true = np.linspace(-60, 250, 200)                       # a marker turning past ±90
    wrapped = (true + 90) % 180 - 90
    wrapped[[5, 50]] = np.nan                               # bad frames
    out = unwrap_orientation_deg(wrapped)
    good = np.isfinite(wrapped)
    assert np.allclose(out[good] - out[good][0], true[good] - true[good][0], atol=1e-9)
    assert np.isnan(out[[5, 50]]).all()


def _affine_calibration(scale=0.2, angle_deg=20.0, t=(3.0, -7.0)):
    from lmee.vision.calibration import Calibration

    a = np.radians(angle_deg)
    # image (u right, v down) -> Σ_R (x right, y up), rotated and scaled: an affine homography
    H = np.array([[scale * np.cos(a), scale * np.sin(a), t[0]],
                  [scale * np.sin(a), -scale * np.cos(a), t[1]],
                  [0.0, 0.0, 1.0]])
    return Calibration(method="test", homography=tuple(map(tuple, H))), H


def test_plane_moments_against_moments_computed_here():
    """An affine calibration: every pixel has the same area on the plane, so the plane moments
    are the weighted moments of the pixel centres mapped by H, computed here by hand."""
    from skimage.draw import polygon

    cal, H = _affine_calibration()
    rows, cols = 120, 160
    rng = np.random.default_rng(4)
    w = np.zeros((rows, cols))
    rr, cc = polygon([30, 40, 95, 80], [20, 130, 120, 25], (rows, cols))
    w[rr, cc] = rng.uniform(0.5, 1.0, len(rr))                  # a weighted, irregular blob
    x0, y0 = 7, 5
    sub = w[y0:y0 + 100, x0:x0 + 140]
    xc, yc, theta, area = cal.plane_moments(sub, x0, y0, (rows, cols))
    v, u = np.nonzero(sub)
    q = H @ np.vstack([u + x0, v + y0, np.ones(len(u))])
    X, Y, m = q[0], q[1], sub[v, u]
    px_area = abs(np.linalg.det(H[:2, :2]))
    assert area == pytest.approx(m.sum() * px_area, rel=1e-9)
    ex, ey = (m * X).sum() / m.sum(), (m * Y).sum() / m.sum()
    assert (xc, yc) == (pytest.approx(ex, abs=1e-9), pytest.approx(ey, abs=1e-9))
    mu20, mu02 = (m * (X - ex) ** 2).sum() / m.sum(), (m * (Y - ey) ** 2).sum() / m.sum()
    mu11 = (m * (X - ex) * (Y - ey)).sum() / m.sum()
    expected = 0.5 * np.degrees(np.arctan2(2 * mu11, mu20 - mu02))
    assert theta == pytest.approx(expected, abs=1e-7)


def test_darkness_weights_measure_the_marker_area_to_a_fraction_of_a_pixel():
    """A rectangle rendered with exact sub-pixel coverage (independent of the threshold): the
    weights' sum is its true area, where the binary mask is off by a good part of its perimeter."""
    rows, cols = 100, 140
    x_lo, x_hi, y_lo, y_hi = 30.3, 101.65, 25.7, 61.2            # edges between pixel centres
    u = np.arange(cols) + 0.5
    v = np.arange(rows) + 0.5
    cov_u = np.clip(np.minimum(u + 0.5, x_hi) - np.maximum(u - 0.5, x_lo), 0, 1)
    cov_v = np.clip(np.minimum(v + 0.5, y_hi) - np.maximum(v - 0.5, y_lo), 0, 1)
    coverage = np.outer(cov_v, cov_u)
    paper, marker = 220.0, 30.0
    gray = np.round(paper + (marker - paper) * coverage).astype(np.uint8)
    m, mask, x0, y0 = blob_region(gray, VisionSettings(threshold=125, reject_border=False))
    assert m.ok
    weights, wx, wy = darkness_weights(gray, mask, x0, y0)
    true_area = (x_hi - x_lo) * (y_hi - y_lo)
    assert weights.sum() == pytest.approx(true_area, abs=0.5)       # grey levels are rounded: ~0.1 px² here
    assert abs((mask != 0).sum() - true_area) > 5 * abs(weights.sum() - true_area)
    # the weighted centroid is the rectangle's centre (pixel centres at +0.5)
    vv, uu = np.mgrid[wy:wy + weights.shape[0], wx:wx + weights.shape[1]]
    cx = (weights * (uu + 0.5)).sum() / weights.sum()
    cy = (weights * (vv + 0.5)).sum() / weights.sum()
    assert cx == pytest.approx((x_lo + x_hi) / 2, abs=0.02) and cy == pytest.approx((y_lo + y_hi) / 2, abs=0.02)


def test_blob_outline_follows_the_mask_border():
    from lmee.vision.blob import blob_outline

    mask = np.zeros((40, 60), np.uint8)
    mask[10:30, 5:50] = 255
    o = blob_outline(mask, 100, 200)
    assert {tuple(p) for p in o} == {(105, 210), (149, 210), (149, 229), (105, 229)}   # the corners, offset
    assert len(blob_outline(np.zeros((5, 5), np.uint8), 0, 0)) == 0


# -- the fast paths give the same results (issue 23)

def _frames_with_specks():
    """Marker frames as a run has them, and the awkward ones: specks far from the marker, a
    marker cut by the frame's edge, a speck on the edge, no dark pixel at all."""
    rng = np.random.default_rng(11)
    out = [render("rect", 320 + 9 * k, 240 - 5 * k, 160, 80, 7.0 * k, noise=3, seed=k) for k in range(6)]
    for k in range(6):
        img = render("rect", rng.uniform(150, 490), rng.uniform(120, 360), 150, 70, rng.uniform(-90, 90), seed=20 + k)
        for _ in range(k):
            cv2.circle(img, (int(rng.integers(0, 640)), int(rng.integers(0, 480))), int(rng.integers(1, 8)), 20, -1)
        out.append(img)
    out.append(render("rect", 25, 240, 160, 80, 10.0))               # cut by the left edge
    edge = render("rect", 320, 240, 160, 80, 30.0)
    edge[0:3, 600:603] = 10                                          # a speck on the top edge
    out += [edge, np.full((480, 640), 200, np.uint8)]
    return out


def test_the_near_hint_never_changes_the_result():
    """blob_region with any ``near`` (the previous blob's box, boxes elsewhere, off the frame,
    empty) gives exactly what it gives without one; and a good hint is used (the outlines are
    traced in the part of the frame around it)."""
    from lmee.vision.blob import _dark_part, blob_box

    rng = np.random.default_rng(3)
    used = 0
    for s in (VisionSettings(), VisionSettings(threshold=100), VisionSettings(reject_border=False, min_area_px=1)):
        for img in _frames_with_specks():
            m, mask, x0, y0 = blob_region(img, s)
            own = blob_box(mask, x0, y0)
            hints = [own, (-40, -40, 30, 30), (630, 470, 50, 50), (300, 200, 0, 0), (0, 0, 640, 480)]
            hints += [tuple(int(v) for v in rng.integers(-60, 600, 4)) for _ in range(4)]
            for near in filter(None, hints):
                m2, mask2, x2, y2 = blob_region(img, s, near)
                assert repr(m2) == repr(m) and (x2, y2) == (x0, y0), (s, near)
                assert (mask is None and mask2 is None) or np.array_equal(mask, mask2)
            if own is not None:
                _, binary = cv2.threshold(img, 0, 255, cv2.THRESH_BINARY_INV | cv2.THRESH_OTSU) \
                    if s.threshold == "otsu" else cv2.threshold(img, s.threshold - 1, 255, cv2.THRESH_BINARY_INV)
                used += _dark_part(binary, own)[0].size < binary.size
    assert used >= 10                  # the marker alone in view: traced near it


def test_darkness_rings_from_smaller_kernels_are_the_same_pixels():
    """disk(3) = disk(2) ⊕ cross and disk(5) = disk(3) ⊕ disk(2) ∪ four points, on masks of
    every kind, touching the box's edges too (darkness_weights relies on both)."""
    from lmee.vision.blob import _CROSS, _DISK5_REST, _disk

    rng = np.random.default_rng(8)
    for _ in range(400):
        h, w = (int(v) for v in rng.integers(3, 50, 2))
        m = (rng.random((h, w)) < rng.uniform(0.01, 0.3)).astype(np.uint8)
        if rng.random() < 0.5:
            m[:] = 0
            box = cv2.boxPoints(((rng.uniform(-5, w + 5), rng.uniform(-5, h + 5)), tuple(rng.uniform(1, 40, 2)),
                                 rng.uniform(0, 180)))
            cv2.fillPoly(m, [np.round(box).astype(np.int32)], 1)
        near = cv2.dilate(m, _disk(2))
        grown = cv2.dilate(near, _CROSS)
        assert np.array_equal(grown, cv2.dilate(m, _disk(3)))
        assert np.array_equal(np.maximum(cv2.dilate(grown, _disk(2)), cv2.dilate(m, _DISK5_REST)), cv2.dilate(m, _disk(5)))


def _darkness_weights_plainly(gray, mask, x0, y0, band_px=2):
    """darkness_weights' definition, written out with the disks themselves, pixel by pixel."""
    rows, cols = gray.shape
    h, w = mask.shape
    pad = band_px + 4
    r0, c0 = max(y0 - pad, 0), max(x0 - pad, 0)
    r1, c1 = min(y0 + h + pad, rows), min(x0 + w + pad, cols)
    sub = gray[r0:r1, c0:c1].astype(np.float64)
    m = np.zeros(sub.shape, np.uint8)
    m[y0 - r0:y0 - r0 + h, x0 - c0:x0 - c0 + w] = mask != 0
    disk = lambda r: cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))   # noqa: E731
    near = cv2.dilate(m, disk(band_px))
    ring = cv2.dilate(m, disk(pad - 1)) - cv2.dilate(m, disk(band_px + 1))
    inner = cv2.erode(m, disk(band_px))
    ring_v, inner_v = sub[ring != 0], sub[inner != 0]
    hi = float(np.median(ring_v[:: max(1, ring_v.size // 2000)]))
    lo = float(np.median(inner_v[:: max(1, inner_v.size // 2000)]))
    return (hi - sub) * (near * (1.0 / (hi - lo))), c0, r0


def test_darkness_weights_are_their_definition_to_the_bit():
    for img in _frames_with_specks()[:12]:
        m, mask, x0, y0 = blob_region(img)
        if mask is None:
            continue
        got, gx, gy = darkness_weights(img, mask, x0, y0)
        want, wx, wy = _darkness_weights_plainly(img, mask, x0, y0)
        assert (gx, gy) == (wx, wy) and np.array_equal(got, want)


def _distorted_calibration():
    from lmee.vision.calibration import Calibration

    K = ((400.0, 0.0, 70.0), (0.0, 410.0, 60.0), (0.0, 0.0, 1.0))
    H = ((0.21, 0.03, -12.0), (0.02, -0.2, 9.0), (1e-5, 2e-5, 1.0))       # a tilted plane: perspective
    return Calibration(method="test", homography=H, camera_matrix=K, dist_coeffs=(-0.2, 0.05, 0.001, -0.002, 0.0))


def test_plane_maps_filled_in_tiles_are_the_whole_frames_maps():
    """Tiles filled in any order, or only those a region needs, hold the maps computed for the
    whole frame at once (here, from the definition: undistorted pixels through the homography,
    areas from numpy.gradient), on a frame whose sides are not multiples of the tile."""
    from lmee.vision.calibration import PLANE_TILE_PX

    rows, cols = 2 * PLANE_TILE_PX + 3, PLANE_TILE_PX + 69
    cal = _distorted_calibration()
    v, u = np.mgrid[0:rows, 0:cols].astype(np.float64)
    p = cal.undistort(np.c_[u.ravel(), v.ravel()])
    H = np.asarray(cal.homography)
    q = np.c_[p, np.ones(len(p))] @ H.T
    X, Y = (q[:, 0] / q[:, 2]).reshape(rows, cols), (q[:, 1] / q[:, 2]).reshape(rows, cols)
    Xv, Xu = np.gradient(X)
    Yv, Yu = np.gradient(Y)
    A = np.abs(Xu * Yv - Xv * Yu)
    ref = X[rows // 2, cols // 2], Y[rows // 2, cols // 2]
    X, Y = X - ref[0], Y - ref[1]
    want = (A, A * X, A * Y, A * X * X, A * Y * Y, A * X * Y)
    whole = cal.plane_maps(rows, cols)
    for got, w in zip(whole, want):
        assert np.allclose(got, w, rtol=1e-11, atol=1e-12 * np.abs(w).max())
    assert whole[6] == pytest.approx(ref, abs=1e-12)
    # tile by tile in a shuffled order, and a region only: the same doubles as all at once
    cal2, cal3 = _distorted_calibration(), _distorted_calibration()
    rng = np.random.default_rng(1)
    for r0, c0 in rng.permutation([(r, c) for r in range(0, rows, 40) for c in range(0, cols, 40)]):
        cal2.plane_maps(rows, cols, region=(r0, r0 + 40, c0, c0 + 40))
    part = cal3.plane_maps(rows, cols, region=(70, 100, 10, 60))
    assert cal3._maps[(rows, cols)].done.sum() < cal3._maps[(rows, cols)].done.size
    for a, b, c in zip(whole[:6], cal2.plane_maps(rows, cols)[:6], part[:6]):
        assert np.array_equal(a, b) and np.array_equal(a[70:100, 10:60], c[70:100, 10:60])
