"""Pose of the black marker in a camera frame (paper §VI-B, Fig. 7).

The frame is binarised (a fixed threshold or Otsu's), the largest dark connected
component is kept (the black drawing paper on the object), and its centroid and the
orientation of its major axis come from the zeroth, first and second-order moments of
the binary image: θ = ½·atan2(2μ11, μ20 − μ02).

Speed: the moments are taken over the component's bounding box only (found from its
outer contour), not over the whole frame; given where the blob was (``near``, the previous
frame's box), the outlines are traced around it once every dark pixel is counted there —
Otsu's threshold over the whole frame stays the one full-frame pass. The same results with
or without (tested).

Image conventions: columns to the right (x), rows down (y); ``theta_deg`` is measured
counter-clockwise *as seen on screen* from the image's x axis, in (−90, 90].
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["VisionSettings", "BlobMeasurement", "measure_blob", "exposure_problem", "blob_region", "blob_box", "blob_outline", "axis_angle_deg", "darkness_weights",
           "unwrap_orientation_deg"]


@dataclass(frozen=True)
class VisionSettings:
    """Settings of :func:`measure_blob` (config section ``vision``).

    Attributes
    ----------
    threshold : ``"otsu"`` or a grey level 0–255; pixels darker than it are marker.
    min_area_px : a largest blob smaller than this is not the marker.
    min_axis_ratio : major/minor axis ratio below which the orientation is undefined
        (a square marker carries no orientation in its second moments).
    reject_border : a blob touching the frame's edge is partly outside: not usable.
    """

    threshold: str | int = "otsu"
    min_area_px: int = 200
    min_axis_ratio: float = 1.15
    reject_border: bool = True

    def __post_init__(self):
        t = self.threshold
        if not (t == "otsu" or (isinstance(t, (int, np.integer)) and not isinstance(t, bool) and 0 <= t <= 255)):
            raise ValueError(f"vision.threshold must be 'otsu' or an integer 0..255, got {t!r}")
        if self.min_area_px < 1:
            raise ValueError(f"vision.min_area_px must be >= 1, got {self.min_area_px!r}")
        if not self.min_axis_ratio >= 1.0:
            raise ValueError(f"vision.min_axis_ratio must be >= 1, got {self.min_axis_ratio!r}")


@dataclass(frozen=True)
class BlobMeasurement:
    """What one frame says about the marker.

    ``cx_px, cy_px``: centroid (column, row); ``theta_deg``: major axis, CCW on screen,
    in (−90, 90]; ``area_px``: pixel count of the blob; ``ok``: usable; ``reason``: why
    not (empty when ok). Unusable frames carry NaN where nothing was measured.
    """

    cx_px: float
    cy_px: float
    theta_deg: float
    area_px: int
    ok: bool
    reason: str = ""


_DEFAULT = VisionSettings()


def _bad(reason: str, area: int = 0, cx=math.nan, cy=math.nan, th=math.nan) -> BlobMeasurement:
    return BlobMeasurement(cx, cy, th, area, False, reason)


def measure_blob(gray, settings: VisionSettings | None = None) -> BlobMeasurement:
    """Centroid and orientation of the largest dark blob in a mono8 frame.

    Parameters
    ----------
    gray : numpy.ndarray, shape (rows, cols), dtype uint8.
    settings : :class:`VisionSettings`; defaults to Otsu's threshold.

    Returns
    -------
    BlobMeasurement; never raises for a bad frame (``ok=False`` and a reason instead).
    """
    return blob_region(gray, settings)[0]


def blob_region(gray, settings: VisionSettings | None = None, near: tuple[int, int, int, int] | None = None):
    """:func:`measure_blob` plus the blob's pixels: ``(measurement, mask, x0, y0)``.

    ``mask`` is a uint8 array (non-zero = blob) over the blob's bounding box, whose
    top-left pixel is (column x0, row y0); None when the frame has no usable blob.

    ``near``: where the blob likely is, (x0, y0, width, height) — the previous frame's
    :func:`blob_box`. The outlines are then traced in that box grown by
    :data:`NEAR_MARGIN_PX` when every dark pixel of the frame lies inside it (counted),
    else in the whole frame: the result is the same with any ``near`` or none.
    """
    import cv2

    s = settings or _DEFAULT
    if not isinstance(gray, np.ndarray):
        return _bad(f"not an image array: {type(gray).__name__}"), None, 0, 0
    if gray.dtype != np.uint8:
        return _bad(f"dtype {gray.dtype} is not uint8 (mono8)"), None, 0, 0
    if gray.ndim != 2:
        return _bad(f"shape {gray.shape} is not a 2-D mono frame"), None, 0, 0
    rows, cols = gray.shape
    if rows < 3 or cols < 3:
        return _bad(f"frame {rows}x{cols} is too small"), None, 0, 0
    if not gray.flags.c_contiguous:
        gray = np.ascontiguousarray(gray)

    if s.threshold == "otsu":
        _, binary = cv2.threshold(gray, 0, 255, cv2.THRESH_BINARY_INV | cv2.THRESH_OTSU)
    else:
        # dark = gray < threshold  ⇔  not (gray > threshold − 1)
        _, binary = cv2.threshold(gray, int(s.threshold) - 1, 255, cv2.THRESH_BINARY_INV)
    part, ox, oy = _dark_part(binary, near)
    contours, _ = cv2.findContours(part, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE, offset=(ox, oy))
    if not contours:
        return _bad("no dark pixels"), None, 0, 0
    # The largest component by its outer contour's enclosed area (ties: the first).
    areas = [cv2.contourArea(c) for c in contours]
    k = int(np.argmax(areas))
    x0, y0, w, h = cv2.boundingRect(contours[k])
    roi = binary[y0:y0 + h, x0:x0 + w]
    if len(contours) > 1:
        # Keep only this component's pixels: its filled outline, and-ed with the binary
        # (holes stay out, as do other blobs that reach into the box).
        mask = np.zeros((h, w), np.uint8)
        cv2.drawContours(mask, contours, k, 255, thickness=cv2.FILLED, offset=(-x0, -y0))
        roi = cv2.bitwise_and(roi, mask)
    # the binary image's moments from its grey ones (0 or 255: 255 times each, exactly for
    # the raw sums, which are whole numbers): OpenCV's binary path is ~4x slower
    m = cv2.moments(roi)
    m00 = m["m00"] / 255.0
    area = int(round(m00))
    if area == 0:
        return _bad("no dark pixels"), None, 0, 0
    cx = x0 + m["m10"] / m["m00"]
    cy = y0 + m["m01"] / m["m00"]
    if area < s.min_area_px:
        return _bad(f"largest dark blob has {area} px < min_area_px {s.min_area_px}", area, cx, cy), None, 0, 0
    if s.reject_border and (x0 == 0 or y0 == 0 or x0 + w == cols or y0 + h == rows):
        return _bad("blob touches the frame edge (partly outside or occluded)", area, cx, cy), None, 0, 0
    mu20, mu02, mu11 = m["mu20"] / m["m00"], m["mu02"] / m["m00"], m["mu11"] / m["m00"]
    # Principal axes of the second moments: λ1 ≥ λ2.
    half_diff = math.hypot(0.5 * (mu20 - mu02), mu11)
    mean = 0.5 * (mu20 + mu02)
    lam1, lam2 = mean + half_diff, mean - half_diff
    theta = axis_angle_deg(mu20, mu02, mu11, y_down=True)
    ratio = math.sqrt(lam1 / lam2) if lam2 > 0 else math.inf
    if ratio < s.min_axis_ratio:
        return _bad(f"blob is nearly isotropic (axis ratio {ratio:.3f} < {s.min_axis_ratio:g}): "
                    "orientation undefined", area, cx, cy), None, 0, 0
    return BlobMeasurement(cx, cy, theta, area, True, ""), roi, x0, y0


#: the margin around :func:`blob_region`'s ``near`` box in which the outlines are traced
#: (the blob's motion between two frames, with room to spare)
NEAR_MARGIN_PX = 24


def blob_box(mask: np.ndarray | None, x0: int, y0: int) -> tuple[int, int, int, int] | None:
    """(x0, y0, width, height) of a blob from :func:`blob_region` (None without one): the
    ``near`` of the next frame's."""
    if mask is None:
        return None
    h, w = mask.shape
    return x0, y0, w, h


def _dark_part(binary: np.ndarray, near) -> tuple[np.ndarray, int, int]:
    """The part of a binary frame in which to trace the outlines, and its top-left pixel:
    ``near`` grown by NEAR_MARGIN_PX when every non-zero pixel lies inside it, away from its
    edges that are not the frame's (there findContours would see an image edge where the
    frame goes on), else the whole frame."""
    import cv2

    if near is None:
        return binary, 0, 0
    rows, cols = binary.shape
    x, y, w, h = (int(v) for v in near)
    g = NEAR_MARGIN_PX
    c0, r0, c1, r1 = max(x - g, 0), max(y - g, 0), min(x + w + g, cols), min(y + h + g, rows)
    if c1 - c0 < 3 or r1 - r0 < 3:
        return binary, 0, 0
    inner = binary[r0 + (r0 > 0):r1 - (r1 < rows), c0 + (c0 > 0):c1 - (c1 < cols)]
    if cv2.countNonZero(inner) != cv2.countNonZero(binary):
        return binary, 0, 0
    return binary[r0:r1, c0:c1], c0, r0


def axis_angle_deg(mu20: float, mu02: float, mu11: float, y_down: bool = False) -> float:
    """The major axis of second central moments, θ = ½·atan2(2μ11, μ20 − μ02) (the paper's
    orientation), in degrees, counter-clockwise, in (−90, 90]. ``y_down``: the moments are
    in image coordinates (rows down), so the counter-clockwise angle is minus that."""
    theta = 0.5 * math.degrees(math.atan2(2.0 * mu11, mu20 - mu02))
    if y_down:
        theta = -theta
    if theta <= -90.0:
        theta += 180.0
    return theta


def blob_outline(mask: np.ndarray, x0: int, y0: int, max_points: int | None = None) -> np.ndarray:
    """The outer contour of a blob's mask (from :func:`blob_region`, top-left pixel (x0, y0))
    in frame pixels, (N, 2) column, row; every ``len // max_points``-th point when given."""
    import cv2

    contours, _ = cv2.findContours((mask != 0).astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    if not contours:
        return np.empty((0, 2), int)
    c = max(contours, key=len)[:, 0, :]
    if max_points:
        c = c[:: max(1, len(c) // max_points)]
    return c + [x0, y0]


def darkness_weights(gray: np.ndarray, mask: np.ndarray, x0: int, y0: int, band_px: int = 2):
    """Sub-pixel marker coverage around a binary blob: ``(weights, x0, y0)``.

    The luminance-weighted counterpart of the binary mask from :func:`blob_region`:
    over the blob grown by ``band_px``, each pixel's weight is how dark it is between
    the surrounding paper (median of a ring outside the band) and the marker (median of
    the blob's interior), 0 … 1, *not* clipped, so sensor noise averages out without
    bias. An edge that the threshold cuts at a whole pixel is thus placed to a fraction
    of a pixel, which binary moments cannot do (an edge aligned with the pixel grid
    shifts the binary centroid by up to half a pixel).
    """
    import cv2

    rows, cols = gray.shape
    h, w = mask.shape
    pad = band_px + 4
    r0, c0 = max(y0 - pad, 0), max(x0 - pad, 0)
    r1, c1 = min(y0 + h + pad, rows), min(x0 + w + pad, cols)
    grey = gray[r0:r1, c0:c1]
    m = np.zeros(grey.shape, np.uint8)
    m[y0 - r0:y0 - r0 + h, x0 - c0:x0 - c0 + w] = mask != 0
    near = cv2.dilate(m, _disk(band_px))
    if band_px == 2:
        # the same pixels as dilating by disk(3) and disk(5), from smaller kernels:
        # disk(3) = disk(2) ⊕ cross, disk(5) = disk(3) ⊕ disk(2) ∪ four points (tested)
        grown = cv2.dilate(near, _CROSS)
        outer = np.maximum(cv2.dilate(grown, _disk(2)), cv2.dilate(m, _DISK5_REST))
    else:
        grown, outer = cv2.dilate(m, _disk(band_px + 1)), cv2.dilate(m, _disk(pad - 1))
    ring = outer - grown                                         # a ring beyond the band
    inner = cv2.erode(m, _disk(band_px))
    if not ring.any() or not inner.any():
        return m.astype(np.float64), c0, r0
    # medians of (at most ~2000) samples: robust to a stray speck, cheap
    ring_v, inner_v = grey[ring != 0], grey[inner != 0]
    hi = _median(ring_v[:: max(1, ring_v.size // 2000)])
    lo = _median(inner_v[:: max(1, inner_v.size // 2000)])
    if hi - lo < 1.0:
        return m.astype(np.float64), c0, r0
    # (hi − grey) · near / (hi − lo), by a table of the 256 grey levels' (hi − g) / (hi − lo)
    # (the same doubles as computed pixel by pixel)
    sub = cv2.LUT(grey, (hi - np.arange(256, dtype=np.float64)) * (1.0 / (hi - lo)))
    sub *= near
    return sub, c0, r0


def _median(v: np.ndarray) -> float:
    """numpy.median of a non-empty 1-D array of grey levels (or floats without NaN), as a
    float: the middle element, or the mean of the two middle ones, from one partition."""
    n = v.size
    k = n // 2
    if n % 2:
        return float(np.partition(v, k)[k])
    p = np.partition(v, (k - 1, k))
    return (float(p[k - 1]) + float(p[k])) / 2.0


_DISKS: dict[int, np.ndarray] = {}
_CROSS = np.array([[0, 1, 0], [1, 1, 1], [0, 1, 0]], np.uint8)     # MORPH_CROSS 3x3: disk(3) = disk(2) ⊕ it
_DISK5_REST = np.zeros((11, 11), np.uint8)                          # disk(5) = disk(3) ⊕ disk(2) ∪ these
_DISK5_REST[[1, 1, 9, 9], [2, 8, 2, 8]] = 1


def _disk(radius: int) -> np.ndarray:
    if radius not in _DISKS:
        import cv2
        _DISKS[radius] = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius + 1, 2 * radius + 1))
    return _DISKS[radius]


def unwrap_orientation_deg(theta_deg) -> np.ndarray:
    """Make a sequence of axis orientations (period 180 deg) continuous.

    NaN entries (unusable frames) stay NaN and do not break the unwrapping.
    """
    t = np.asarray(theta_deg, dtype=float)
    out = np.full_like(t, np.nan)
    good = np.isfinite(t)
    if good.any():
        out[good] = np.degrees(np.unwrap(np.radians(t[good]) * 2.0) / 2.0)
    return out


#: the preflight's defaults of :func:`exposure_problem` (a frame of the lit scene passes)
DARK_BELOW, SATURATED_ABOVE, SATURATED_FRACTION = 40, 255, 0.05


def exposure_problem(img: np.ndarray, dark_below: float | None = DARK_BELOW,
                     saturated_above: float | None = SATURATED_ABOVE,
                     saturated_fraction: float = SATURATED_FRACTION) -> tuple[str | None, str]:
    """The one rule for a frame too dark or too bright to measure, used by ``lmee rig check``'s
    camera line and by the camera suspender: **dark** when its 99th-percentile grey level is
    below ``dark_below`` (nothing in view is lit), **saturated** when more than
    ``saturated_fraction`` of its pixels are at ``saturated_above`` or brighter (the marker's
    edges lost in white). None skips that test. Returns (None, "dark" or "saturated";
    a detail with the grey levels)."""
    p1, p50, p99 = (float(v) for v in np.percentile(img, [1, 50, 99]))
    level = 255 if saturated_above is None else saturated_above
    sat = float(np.mean(img >= level))
    detail = f"grey levels 1/50/99 % = {p1:.0f}/{p50:.0f}/{p99:.0f}, {100 * sat:.1f} % at {level:g} or above"
    if dark_below is not None and p99 < dark_below:
        return "dark", detail
    if saturated_above is not None and sat > saturated_fraction:
        return "saturated", detail
    return None, detail

