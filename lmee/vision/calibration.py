"""Camera calibration: image pixels → millimetres in the hand's frame Σ_R (y up, CCW +).

The camera looks down on the object plane. A plane-to-plane mapping is a homography, so
a calibration is: optionally a lens model (camera matrix and radial distortion, removed
first), then a 3×3 homography from undistorted pixels to Σ_R millimetres. The origin is
left arbitrary here; extraction puts it at the marker's centre in the run's first frame.

Two ways to get one:

* :func:`calibrate_checkerboard` — OpenCV chessboard corners of a board of known square
  size laid flat on the object plane with its rows along Σ_R's x axis: scale, rotation,
  perspective (tilt), and the lens distortion when asked (``distortion=True``; a
  single-view ``cv2.calibrateCamera`` with principal point and aspect ratio fixed,
  k1 and k2 free).
* :func:`calibrate_from_marker` — the fallback without a board: the scale from the
  marker's known area (w·h mm² over its pixel area); no rotation, tilt or distortion.

The camera is assumed to be mounted with image right ≈ Σ_R x and image up ≈ Σ_R y (within
±45°); the remaining rotation is measured.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from lmee.errors import InputError
from lmee.vision.blob import axis_angle_deg

__all__ = ["CalibrationSettings", "MarkerSettings", "Calibration", "CalibrationError",
           "calibrate_checkerboard", "calibrate_from_marker"]


class CalibrationError(InputError):
    """No calibration could be made from what was given."""


@dataclass(frozen=True)
class MarkerSettings:
    """The black paper on the object (config section ``marker``)."""

    width_mm: float = 40.0
    height_mm: float = 20.0

    def __post_init__(self):
        for k in ("width_mm", "height_mm"):
            v = getattr(self, k)
            if not (isinstance(v, (int, float)) and not isinstance(v, bool) and v > 0 and math.isfinite(v)):
                raise ValueError(f"marker.{k} must be a positive number of mm, got {v!r}")
        if abs(self.width_mm - self.height_mm) < 0.1 * max(self.width_mm, self.height_mm):
            raise ValueError(f"marker {self.width_mm:g} x {self.height_mm:g} mm is (nearly) square: its second "
                             "moments carry no orientation; use a rectangle such as 40 x 20 mm")


@dataclass(frozen=True)
class CalibrationSettings:
    """Config section ``calibration``.

    source : ``auto`` (the run's calibration record, else its checkerboard frame, else
        the marker size), ``record``, ``checkerboard`` or ``marker``.
    board_cols, board_rows : inner corners of the checkerboard (per row, per column).
    square_mm : side of one square.
    distortion : also estimate radial lens distortion from the board.
    """

    source: str = "auto"
    board_cols: int = 9
    board_rows: int = 7
    square_mm: float = 8.0
    distortion: bool = True

    def __post_init__(self):
        if self.source not in ("auto", "record", "checkerboard", "marker"):
            raise ValueError(f"calibration.source must be auto, record, checkerboard or marker, got {self.source!r}")
        for k in ("board_cols", "board_rows"):
            v = getattr(self, k)
            if not (isinstance(v, (int, np.integer)) and not isinstance(v, bool) and v >= 3):
                raise ValueError(f"calibration.{k} must be an integer >= 3, got {v!r}")
        if self.board_cols == self.board_rows:
            raise ValueError("calibration.board_cols and board_rows must differ (a square board's "
                             "corner order is ambiguous)")
        if not (isinstance(self.square_mm, (int, float)) and self.square_mm > 0):
            raise ValueError(f"calibration.square_mm must be a positive number, got {self.square_mm!r}")
        if not isinstance(self.distortion, bool):
            raise ValueError(f"calibration.distortion must be true or false, got {self.distortion!r}")


@dataclass(frozen=True)
class Calibration:
    """Pixel → Σ_R millimetre mapping (origin arbitrary).

    Attributes
    ----------
    method : ``checkerboard`` or ``marker``.
    homography : 3×3, undistorted pixel (u, v, 1) → Σ_R (x, y, 1) in mm, up to scale.
    camera_matrix, dist_coeffs : lens model removed before the homography, or None.
    mm_per_px : mean scale at the image centre; rotation_deg : Σ_R x axis against image x.
    rms_px : reprojection RMS of the board corners (0 for the marker method).
    """

    method: str
    homography: tuple
    camera_matrix: tuple | None = None
    dist_coeffs: tuple | None = None
    mm_per_px: float = math.nan
    rotation_deg: float = 0.0
    rms_px: float = 0.0
    image_size: tuple = (0, 0)
    details: dict = field(default_factory=dict, compare=False)
    _maps: dict = field(default_factory=dict, compare=False, repr=False)

    # -- mapping
    def undistort(self, pts_px) -> np.ndarray:
        pts = np.asarray(pts_px, float).reshape(-1, 2)
        if self.camera_matrix is None or self.dist_coeffs is None:
            return pts
        import cv2
        K = np.asarray(self.camera_matrix, float)
        und = cv2.undistortPoints(pts.reshape(-1, 1, 2), K, np.asarray(self.dist_coeffs, float), P=K,
                                  criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-10))
        return und.reshape(-1, 2)

    def to_mm(self, pts_px) -> np.ndarray:
        """(N, 2) pixels (column, row) → (N, 2) Σ_R mm."""
        p = self.undistort(pts_px)
        H = np.asarray(self.homography, float)
        q = np.c_[p, np.ones(len(p))] @ H.T
        return q[:, :2] / q[:, 2:3]

    def plane_maps(self, rows: int, cols: int, region: tuple[int, int, int, int] | None = None) -> tuple[np.ndarray, ...]:
        """Per pixel of a rows×cols frame: its area on the object plane (mm²) times
        1, X, Y, X², Y², X·Y (Σ_R mm, relative to the frame centre's point), and that point.

        Kept per frame size, so the plane moments of a blob are six dot products; filled in
        tiles of :data:`PLANE_TILE_PX` pixels as they are needed: all of them, or those that
        ``region`` = (row0, row1, col0, col1) covers (the pixels elsewhere are undefined).
        A tile's values are those of the whole map (its pixels' central differences with the
        neighbours outside it), so the moments do not depend on which blobs came first.
        """
        return self._plane(rows, cols).filled(*(region or (0, rows, 0, cols)))

    def _plane(self, rows: int, cols: int) -> "_PlaneMaps":
        key = (int(rows), int(cols))
        maps = self._maps.get(key)
        if maps is None:
            maps = self._maps[key] = _PlaneMaps(self, *key)
        return maps

    def plane_moments(self, weights: np.ndarray, x0: int, y0: int, shape: tuple) -> tuple[float, float, float, float]:
        """Centroid (mm), major-axis angle (deg, CCW in Σ_R, in (−90, 90]) and area (mm²) of
        a blob, from its moments taken on the object plane rather than in the image.

        Each blob pixel counts with its own position and area on the plane, so perspective
        (a tilted camera) and lens distortion do not bias the centroid or the angle the way
        they bias image moments mapped afterwards. ``weights`` is a binary mask or the
        sub-pixel coverage of :func:`lmee.vision.blob.darkness_weights` over a box whose top-left
        pixel is (x0, y0) in a frame of ``shape``.
        """
        h, w = weights.shape
        maps = self._plane(*shape)
        maps.filled(y0, y0 + h, x0, x0 + w)
        wgt = weights if weights.dtype.kind == "f" else (weights != 0).astype(np.float64)
        sums = np.einsum("ij,kij->k", wgt, maps.stack[:, y0:y0 + h, x0:x0 + w])   # the six in one pass
        m00, m10, m01, m20, m02, m11 = (float(v) for v in sums)
        ref = maps.ref
        if m00 <= 0:
            return math.nan, math.nan, math.nan, 0.0
        xc, yc = m10 / m00, m01 / m00
        mu20 = m20 / m00 - xc * xc
        mu02 = m02 / m00 - yc * yc
        mu11 = m11 / m00 - xc * yc
        return xc + ref[0], yc + ref[1], axis_angle_deg(mu20, mu02, mu11), m00

    # -- the run file's calibration record
    def to_record(self) -> dict:
        rec = {"method": self.method, "homography": [list(map(float, r)) for r in self.homography],
               "mm_per_px": float(self.mm_per_px), "rotation_deg": float(self.rotation_deg),
               "rms_px": float(self.rms_px), "image_size": list(self.image_size)}
        if self.camera_matrix is not None:
            rec["camera_matrix"] = [list(map(float, r)) for r in self.camera_matrix]
            rec["dist_coeffs"] = list(map(float, self.dist_coeffs))
        rec.update({k: v for k, v in self.details.items() if k not in rec})
        return rec

    @classmethod
    def from_record(cls, rec: dict) -> "Calibration":
        try:
            H = np.asarray(rec["homography"], float)
            if H.shape != (3, 3) or not np.isfinite(H).all():
                raise ValueError(f"homography has shape {H.shape}")
            K = rec.get("camera_matrix")
            dist = rec.get("dist_coeffs")
            if K is not None:
                K = np.asarray(K, float)
                if K.shape != (3, 3):
                    raise ValueError(f"camera_matrix has shape {K.shape}")
                K = _tup(K)
                dist = tuple(float(v) for v in dist)
            return cls(method=str(rec.get("method", "record")), homography=_tup(H), camera_matrix=K,
                       dist_coeffs=dist, mm_per_px=float(rec.get("mm_per_px", math.nan)),
                       rotation_deg=float(rec.get("rotation_deg", 0.0)), rms_px=float(rec.get("rms_px", 0.0)),
                       image_size=tuple(rec.get("image_size", (0, 0))))
        except (KeyError, TypeError, ValueError) as exc:
            raise CalibrationError(f"calibration record is unusable: {exc}") from None


def _tup(a) -> tuple:
    return tuple(tuple(float(v) for v in row) for row in np.asarray(a, float))


_BASE = np.diag([1.0, -1.0])   # image (right, down) → Σ_R (right, up) for an aligned camera


def _align_to_frame(A: np.ndarray) -> np.ndarray:
    """The signed permutation Q (a symmetry of the square grid) with Q·A ≈ s·R(small)·diag(1, −1).

    ``A`` maps image directions to board directions; the board's corner order is known
    only up to the grid's symmetries, and the camera is mounted within ±45 deg.
    """
    best, best_score = None, -math.inf
    for perm in ((0, 1), (1, 0)):
        for sx in (1.0, -1.0):
            for sy in (1.0, -1.0):
                Q = np.zeros((2, 2))
                Q[0, perm[0]] = sx
                Q[1, perm[1]] = sy
                M = Q @ A @ _BASE        # ≈ s·R(φ) when right; score = s·cos φ
                if np.linalg.det(M) <= 0:
                    continue            # a mirror image: not this board seen from above
                score = (M[0, 0] + M[1, 1])
                if score > best_score:
                    best, best_score = Q, score
    return best


def calibrate_checkerboard(gray, settings: CalibrationSettings | None = None) -> Calibration:
    """Calibrate from one frame of the checkerboard lying on the object plane."""
    import cv2

    s = settings or CalibrationSettings()
    gray = np.asarray(gray)
    if gray.dtype != np.uint8 or gray.ndim != 2:
        raise CalibrationError(f"checkerboard frame must be mono8 2-D, got {gray.dtype} {gray.shape}")
    pattern = (int(s.board_cols), int(s.board_rows))
    found, corners = cv2.findChessboardCorners(
        gray, pattern, flags=cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE)
    if not found:
        raise CalibrationError(f"no {pattern[0]}x{pattern[1]} chessboard found in the calibration frame "
                               "(check calibration.board_cols/board_rows)")
    corners = cv2.cornerSubPix(gray, corners, (7, 7), (-1, -1),
                               (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 100, 1e-4)).reshape(-1, 2)
    cols, rows = pattern
    jj, ii = np.mgrid[0:rows, 0:cols]
    board = np.c_[ii.ravel(), jj.ravel()].astype(float) * float(s.square_mm)   # detection order
    h_img, w_img = gray.shape
    K = dist = None
    pts = corners.astype(float)
    if s.distortion:
        f0 = float(max(w_img, h_img))
        K0 = np.array([[f0, 0, (w_img - 1) / 2], [0, f0, (h_img - 1) / 2], [0, 0, 1]])
        flags = (cv2.CALIB_USE_INTRINSIC_GUESS | cv2.CALIB_FIX_PRINCIPAL_POINT | cv2.CALIB_FIX_ASPECT_RATIO
                 | cv2.CALIB_ZERO_TANGENT_DIST | cv2.CALIB_FIX_K3)
        obj = np.c_[board, np.zeros(len(board))].astype(np.float32)
        rms, Kf, df, _, _ = cv2.calibrateCamera([obj], [pts.astype(np.float32).reshape(-1, 1, 2)],
                                                 (w_img, h_img), K0, np.zeros(5), flags=flags)
        K, dist = Kf, df.ravel()
        pts = cv2.undistortPoints(pts.reshape(-1, 1, 2), K, dist, P=K,
                                  criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-10)).reshape(-1, 2)
    H, _ = cv2.findHomography(pts, board, 0)
    if H is None:
        raise CalibrationError("chessboard corners are degenerate: no homography")
    centre = np.array([(w_img - 1) / 2, (h_img - 1) / 2])
    A = _jacobian(H, centre)                                  # image → board directions
    Q = _align_to_frame(A)
    if Q is None:
        raise CalibrationError("chessboard orientation could not be matched to the hand's frame")
    Hs = np.eye(3)
    Hs[:2, :2] = Q
    H = Hs @ H
    H = H / H[2, 2]
    # residual of the fit, in pixels: the board's corners mapped back into the image
    board_rs = (Hs[:2, :2] @ board.T).T
    back = _apply(np.linalg.inv(H), board_rs)
    rms_px = float(np.sqrt(np.mean(np.sum((back - pts) ** 2, axis=1))))
    J = _jacobian(H, centre)
    scale = math.sqrt(abs(np.linalg.det(J)))
    M = J @ _BASE
    rotation = math.degrees(math.atan2(M[1, 0] - M[0, 1], M[0, 0] + M[1, 1]))
    return Calibration("checkerboard", _tup(H), None if K is None else _tup(K),
                       None if dist is None else tuple(float(v) for v in dist), scale, rotation, rms_px,
                       (int(w_img), int(h_img)),
                       details={"board": [cols, rows], "square_mm": float(s.square_mm), "corners": int(len(pts))})


def calibrate_from_marker(area_px: float, marker: MarkerSettings | None = None,
                          image_size=(0, 0)) -> Calibration:
    """Scale from the marker's known area; no rotation, tilt or distortion (fallback)."""
    m = marker or MarkerSettings()
    if not (area_px and area_px > 0):
        raise CalibrationError("no usable marker blob to calibrate from")
    scale = math.sqrt(m.width_mm * m.height_mm / float(area_px))
    H = np.diag([scale, -scale, 1.0])
    return Calibration("marker", _tup(H), None, None, scale, 0.0, 0.0, tuple(image_size),
                       details={"marker_mm": [m.width_mm, m.height_mm], "area_px": float(area_px)})


def _apply(H: np.ndarray, pts: np.ndarray) -> np.ndarray:
    q = np.c_[pts, np.ones(len(pts))] @ np.asarray(H).T
    return q[:, :2] / q[:, 2:3]


def _jacobian(H: np.ndarray, p: np.ndarray, h: float = 1.0) -> np.ndarray:
    """2×2 derivative of the homography at pixel p (central differences)."""
    J = np.empty((2, 2))
    for k in range(2):
        d = np.zeros(2)
        d[k] = h
        J[:, k] = (_apply(H, (p + d)[None])[0] - _apply(H, (p - d)[None])[0]) / (2 * h)
    return J


#: the side of the tiles in which :meth:`Calibration.plane_maps` are filled: a blob's box
#: needs a few of them, so a run's extraction maps the part of the frame its object crosses
#: (a paper-step run: ~1/4) instead of all of it (75 ms a frame size, once per process)
PLANE_TILE_PX = 64


class _PlaneMaps:
    """The six maps of :meth:`Calibration.plane_maps` for one frame size, filled tile by tile."""

    def __init__(self, cal: Calibration, rows: int, cols: int):
        self.cal, self.rows, self.cols = cal, rows, cols
        self.stack = np.empty((6, rows, cols))                # A, A·X, A·Y, A·X², A·Y², A·X·Y
        self.maps = tuple(self.stack)
        t = PLANE_TILE_PX
        self.done = np.zeros((-(-rows // t), -(-cols // t)), bool)
        X, Y = self._points(rows // 2, rows // 2 + 1, cols // 2, cols // 2 + 1)
        self.ref = (float(X[0, 0]), float(Y[0, 0]))

    def _points(self, r0: int, r1: int, c0: int, c1: int) -> tuple[np.ndarray, np.ndarray]:
        """Σ_R mm of the pixels of rows r0..r1-1, columns c0..c1-1."""
        v, u = np.mgrid[r0:r1, c0:c1].astype(np.float64)
        p = self.cal.undistort(np.c_[u.ravel(), v.ravel()])
        H = np.asarray(self.cal.homography, float)
        # the homography element by element (the same value for a pixel in any batch)
        pu, pv = p[:, 0], p[:, 1]
        w = H[2, 0] * pu + H[2, 1] * pv + H[2, 2]
        X = (H[0, 0] * pu + H[0, 1] * pv + H[0, 2]) / w
        Y = (H[1, 0] * pu + H[1, 1] * pv + H[1, 2]) / w
        return X.reshape(r1 - r0, c1 - c0), Y.reshape(r1 - r0, c1 - c0)

    def filled(self, r0: int, r1: int, c0: int, c1: int) -> tuple:
        t = PLANE_TILE_PX
        r0, c0 = max(r0, 0), max(c0, 0)
        r1, c1 = min(r1, self.rows), min(c1, self.cols)
        rows, cols = slice(r0 // t, -(-r1 // t)), slice(c0 // t, -(-c1 // t))
        if r1 > r0 and c1 > c0 and not self.done[rows, cols].all():
            for i in range(rows.start, rows.stop):
                for j in range(cols.start, cols.stop):
                    if not self.done[i, j]:
                        self._fill(i, j)
        return (*self.maps, self.ref)

    def _fill(self, i: int, j: int) -> None:
        t, rows, cols = PLANE_TILE_PX, self.rows, self.cols
        r0, r1, c0, c1 = i * t, min((i + 1) * t, rows), j * t, min((j + 1) * t, cols)
        # one pixel more on each side inside the frame: numpy.gradient's central differences
        # at the tile's edge, as over the whole frame (one-sided only at the frame's edge)
        hr0, hr1, hc0, hc1 = max(r0 - 1, 0), min(r1 + 1, rows), max(c0 - 1, 0), min(c1 + 1, cols)
        X, Y = self._points(hr0, hr1, hc0, hc1)
        Xv, Xu = np.gradient(X)                 # (a frame is at least 3x3: two pixels or more)
        Yv, Yu = np.gradient(Y)
        sl = (slice(r0 - hr0, r1 - hr0), slice(c0 - hc0, c1 - hc0))
        A = np.abs(Xu * Yv - Xv * Yu)[sl]
        X, Y = X[sl] - self.ref[0], Y[sl] - self.ref[1]
        for m, v in zip(self.maps, (A, A * X, A * Y, A * X * X, A * Y * Y, A * X * Y)):
            m[r0:r1, c0:c1] = v
        self.done[i, j] = True

