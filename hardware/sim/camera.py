"""The simulated rig's camera: a pinhole camera above the hand, rendering the scene.

Scene, on the object plane (Σ_R coordinates, mm): a light background, the white 49 mm
object, and on it the black rectangular marker; or the calibration checkerboard. The
camera has intrinsics, radial lens distortion, a small tilt and yaw; frames get optical
blur and sensor noise, all from a seeded generator.

Rendering is exact geometry, not a sprite: every pixel's line of sight is intersected
with the object plane once (through the lens model), and each frame's shapes are drawn
by their signed distance at that point with a one-pixel anti-aliasing ramp.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property

import numpy as np

__all__ = ["PinholeCamera", "Scene", "render_marker", "render_checkerboard"]


@dataclass(frozen=True)
class PinholeCamera:
    """A camera looking down at the object plane.

    Attributes (mm, px, deg)
    ------------------------
    width_px, height_px, f_px : image size and focal length.
    cx_px, cy_px : principal point (None: the image centre).
    k1, k2 : radial distortion (OpenCV model).
    distance_mm : height of the optical centre above the object plane.
    look_at_mm : the Σ_R point on the optical axis before tilting.
    tilt_x_deg, tilt_y_deg, yaw_deg : small rotations of the camera about its x, y and z axes.
    """

    width_px: int = 640
    height_px: int = 480
    f_px: float = 1800.0
    cx_px: float | None = None
    cy_px: float | None = None
    k1: float = -0.08
    k2: float = 0.02
    distance_mm: float = 400.0
    look_at_mm: tuple = (0.0, 82.0)
    tilt_x_deg: float = 1.2
    tilt_y_deg: float = -0.8
    yaw_deg: float = 1.5

    @property
    def camera_matrix(self) -> np.ndarray:
        cx = (self.width_px - 1) / 2 if self.cx_px is None else self.cx_px
        cy = (self.height_px - 1) / 2 if self.cy_px is None else self.cy_px
        return np.array([[self.f_px, 0, cx], [0, self.f_px, cy], [0, 0, 1.0]])

    @property
    def dist_coeffs(self) -> np.ndarray:
        return np.array([self.k1, self.k2, 0.0, 0.0, 0.0])

    @property
    def rotation(self) -> np.ndarray:
        """World (Σ_R x, y, z up) → camera (x right, y down, z forward) rotation."""
        base = np.array([[1.0, 0, 0], [0, -1.0, 0], [0, 0, -1.0]])
        ax, ay, az = (math.radians(v) for v in (self.tilt_x_deg, self.tilt_y_deg, self.yaw_deg))
        Rx = np.array([[1, 0, 0], [0, math.cos(ax), -math.sin(ax)], [0, math.sin(ax), math.cos(ax)]])
        Ry = np.array([[math.cos(ay), 0, math.sin(ay)], [0, 1, 0], [-math.sin(ay), 0, math.cos(ay)]])
        Rz = np.array([[math.cos(az), -math.sin(az), 0], [math.sin(az), math.cos(az), 0], [0, 0, 1]])
        return Rz @ Ry @ Rx @ base

    @property
    def centre_world(self) -> np.ndarray:
        return np.array([self.look_at_mm[0], self.look_at_mm[1], self.distance_mm])

    def project(self, pts_mm) -> np.ndarray:
        """(N, 2) points on the object plane → (N, 2) pixels, lens distortion included."""
        import cv2
        p = np.asarray(pts_mm, float).reshape(-1, 2)
        world = np.c_[p, np.zeros(len(p))]
        R = self.rotation
        rvec, _ = cv2.Rodrigues(R)
        tvec = -R @ self.centre_world
        img, _ = cv2.projectPoints(world, rvec, tvec, self.camera_matrix, self.dist_coeffs)
        return img.reshape(-1, 2)

    @cached_property
    def plane_points(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Σ_R (X, Y) in mm seen by every pixel centre, and the pixel footprint in mm."""
        import cv2
        v, u = np.mgrid[0:self.height_px, 0:self.width_px].astype(np.float64)
        pix = np.c_[u.ravel(), v.ravel()].reshape(-1, 1, 2)
        norm = cv2.undistortPoints(pix, self.camera_matrix, self.dist_coeffs,
                                   criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 40, 1e-12)).reshape(-1, 2)
        rays_cam = np.c_[norm, np.ones(len(norm))]
        rays = rays_cam @ self.rotation          # camera → world: R^T · d, row-wise
        c = self.centre_world
        s = -c[2] / rays[:, 2]
        X = (c[0] + s * rays[:, 0]).reshape(self.height_px, self.width_px)
        Y = (c[1] + s * rays[:, 1]).reshape(self.height_px, self.width_px)
        footprint = float(np.median(np.hypot(np.diff(X, axis=1), np.diff(Y, axis=1))))
        return X, Y, np.float64(footprint)


@dataclass(frozen=True)
class Scene:
    """Grey levels and sizes of what the camera sees."""

    object_mm: float = 49.0
    background: float = 185.0
    object_level: float = 235.0
    marker_level: float = 25.0
    blur_sigma_px: float = 0.7
    noise_sigma: float = 2.0


def _coverage(signed_mm: np.ndarray, footprint_mm: float) -> np.ndarray:
    """Fraction of a pixel inside a shape from the signed distance of its centre."""
    return np.clip(0.5 + signed_mm / footprint_mm, 0.0, 1.0)


def shapes_numpy(X, Y, ox, oy, mx, my, c, s, fp, object_mm, mark_w, mark_h, background, object_rise, marker_level):
    """The object's neighbourhood before blur: the object (a square of ``object_mm`` centred at
    (ox, oy)) and on it the marker (``mark_w`` × ``mark_h`` at (mx, my)), both turned by the
    angle whose cosine and sine are c, s, drawn by :func:`_coverage` of their signed distance
    (the reference the compiled :func:`_shapes` equals bit for bit)."""
    def box(x, y, w, h):
        dx, dy = X - x, Y - y
        u = c * dx + s * dy
        v = -s * dx + c * dy
        return np.minimum(0.5 * w - np.abs(u), 0.5 * h - np.abs(v))

    obj = _coverage(box(ox, oy, object_mm, object_mm), fp)
    mark = _coverage(box(mx, my, mark_w, mark_h), fp)
    sub = background + object_rise * obj
    return sub + (marker_level - sub) * mark


def _shapes_loop(X, Y, ox, oy, mx, my, c, s, fp, object_mm, mark_w, mark_h, background, object_rise, marker_level):
    """:func:`shapes_numpy` as one pass over the pixels (compiled by numba: the same IEEE
    operations in the same order, no fast-math, so the same bits at a quarter of the time)."""
    out = np.empty(X.shape, np.float64)
    ns = -s
    for i in range(X.shape[0]):
        for j in range(X.shape[1]):
            dx = X[i, j] - ox
            dy = Y[i, j] - oy
            u = c * dx + s * dy
            v = ns * dx + c * dy
            d = min(0.5 * object_mm - abs(u), 0.5 * object_mm - abs(v))
            obj = min(max(0.5 + d / fp, 0.0), 1.0)
            dx = X[i, j] - mx
            dy = Y[i, j] - my
            u = c * dx + s * dy
            v = ns * dx + c * dy
            d = min(0.5 * mark_w - abs(u), 0.5 * mark_h - abs(v))
            mark = min(max(0.5 + d / fp, 0.0), 1.0)
            sub = background + object_rise * obj
            out[i, j] = sub + (marker_level - sub) * mark
    return out


_SHAPES = None

#: a run that draws fewer frames than this draws them with NumPy: numba's import and cache load
#: (~0.7 s of CPU a process) cost more than the ~3 ms a frame its compiled pass saves (a
#: short run: a queue item's smoke test, a preflight, most of the suite's runs)
COMPILE_FROM_FRAMES = 200


def compile_renderer(frames: int | None = None) -> None:
    """Choose the renderer for what comes, and make it ready now: numba's compiled pass (its
    import and compilation or cache load hold the GIL for ~0.6–1.2 s, which must not fall
    inside a run whose drives' heartbeats are watched: :func:`hardware.rig.open_rig` calls this
    before the drives start), unless ``frames`` — how many frames the run draws, when known
    (not for a stream) — is below :data:`COMPILE_FROM_FRAMES`: then NumPy's expression, the
    same bits (tested). Once compiled in a process, the compiled pass stays."""
    global _SHAPES
    if frames is not None and frames < COMPILE_FROM_FRAMES:
        if _SHAPES is None:
            _SHAPES = shapes_numpy
        return
    if _SHAPES is None or _SHAPES is shapes_numpy:
        _SHAPES = _compiled()
    a = np.zeros((1, 1))
    _SHAPES(a, a, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 1.0, 1.0, 1.0, 1.0, 0.0, 0.0, 0.0)


def _compiled():
    """:func:`_shapes_loop` compiled by numba (cached on disk), :func:`shapes_numpy` without it."""
    try:
        import numba
    except ImportError:  # pragma: no cover - numba is a declared dependency
        return shapes_numpy
    return numba.njit(cache=True, nogil=True)(_shapes_loop)


def _shapes():
    """The renderer chosen (:func:`compile_renderer`); the compiled one when none was."""
    global _SHAPES
    if _SHAPES is None:
        _SHAPES = _compiled()
    return _SHAPES


def _add_noise_to_uint8(img: np.ndarray, sigma: float, rng: np.random.Generator | None) -> np.ndarray:
    """Add Gaussian sensor noise (OpenCV's generator, seeded from ``rng``) and saturate to uint8."""
    import cv2
    if rng is not None and sigma > 0:
        cv2.setRNGSeed(int(rng.integers(2**31 - 1)))
        noise = np.empty(img.shape, np.float32)
        cv2.randn(noise, 0.0, float(sigma))
        cv2.add(img, noise, dst=img)
    return cv2.convertScaleAbs(img)          # rounds and saturates to 0..255 (values are >= 0)


def render_marker(camera: PinholeCamera, x_mm: float, y_mm: float, theta_deg: float,
                  scene: Scene | None = None, rng: np.random.Generator | None = None,
                  object_offset_mm: tuple = (0.0, 0.0), marker=None) -> np.ndarray:
    """A mono8 frame of the object whose marker centre is at (x, y) in Σ_R, turned by θ;
    ``marker`` is the rig's :class:`lmee.vision.calibration.MarkerSettings` (default 40 × 20 mm).

    Only the object's neighbourhood is rendered and blurred (its projected bounding box
    plus a margin); the rest of the frame is the plain background plus sensor noise.
    """
    import cv2

    from lmee.vision.calibration import MarkerSettings

    sc = scene or Scene()
    mk = marker or MarkerSettings()
    X, Y, fp = camera.plane_points
    th = math.radians(theta_deg)
    c, s = math.cos(th), math.sin(th)
    ox = x_mm + c * object_offset_mm[0] - s * object_offset_mm[1]
    oy = y_mm + s * object_offset_mm[0] + c * object_offset_mm[1]
    half = 0.5 * sc.object_mm * math.sqrt(2.0) + 2.0
    corners = camera.project([[ox - half, oy - half], [ox + half, oy - half], [ox - half, oy + half],
                              [ox + half, oy + half]])
    pad = int(math.ceil(4 * sc.blur_sigma_px)) + 3
    rows, cols = camera.height_px, camera.width_px
    c0 = max(int(math.floor(corners[:, 0].min())) - pad, 0)
    c1 = min(int(math.ceil(corners[:, 0].max())) + pad + 1, cols)
    r0 = max(int(math.floor(corners[:, 1].min())) - pad, 0)
    r1 = min(int(math.ceil(corners[:, 1].max())) + pad + 1, rows)
    img = np.full((rows, cols), sc.background, np.float32)
    if c1 > c0 and r1 > r0:
        sub = _shapes()(X[r0:r1, c0:c1], Y[r0:r1, c0:c1], *map(float, (
            ox, oy, x_mm, y_mm, c, s, fp, sc.object_mm, mk.width_mm, mk.height_mm, sc.background,
            sc.object_level - sc.background, sc.marker_level)))
        if sc.blur_sigma_px > 0:
            sub = cv2.GaussianBlur(sub.astype(np.float32), (0, 0), sc.blur_sigma_px,
                                   borderType=cv2.BORDER_REPLICATE)
        img[r0:r1, c0:c1] = sub
    return _add_noise_to_uint8(img, sc.noise_sigma, rng)


def render_checkerboard(camera: PinholeCamera, cols: int, rows: int, square_mm: float,
                        centre_mm: tuple | None = None, rotation_deg: float = 0.0,
                        scene: Scene | None = None, rng: np.random.Generator | None = None) -> np.ndarray:
    """A frame of a checkerboard with ``cols × rows`` inner corners lying on the object plane."""
    sc = scene or Scene()
    X, Y, fp = camera.plane_points
    cx, cy = camera.look_at_mm if centre_mm is None else centre_mm
    th = math.radians(rotation_deg)
    c, s = math.cos(th), math.sin(th)
    u = c * (X - cx) + s * (Y - cy)
    v = -s * (X - cx) + c * (Y - cy)
    # distance to the nearest grid line, signed by square parity (a triangle wave);
    # grid lines fall on the board's edges whatever the parity of its square counts
    gu = u + (0.5 * square_mm if cols % 2 == 0 else 0.0)
    gv = v + (0.5 * square_mm if rows % 2 == 0 else 0.0)
    tri_u = (square_mm / math.pi) * np.arcsin(np.sin(math.pi * gu / square_mm))
    tri_v = (square_mm / math.pi) * np.arcsin(np.sin(math.pi * gv / square_mm))
    shade = 0.5 + 0.5 * np.clip(tri_u / fp, -1, 1) * np.clip(tri_v / fp, -1, 1)
    half_w, half_h = (cols + 1) * square_mm / 2, (rows + 1) * square_mm / 2
    margin = square_mm * 0.75
    inside_board = _coverage(np.minimum(half_w - np.abs(u), half_h - np.abs(v)), fp)
    inside_paper = _coverage(np.minimum(half_w + margin - np.abs(u), half_h + margin - np.abs(v)), fp)
    white, black = sc.object_level, sc.marker_level
    board = black + (white - black) * shade
    img = sc.background + (white - sc.background) * inside_paper
    img = img + (board - img) * inside_board
    import cv2
    img = img.astype(np.float32)
    if sc.blur_sigma_px > 0:
        img = cv2.GaussianBlur(img, (0, 0), sc.blur_sigma_px)
    return _add_noise_to_uint8(img, sc.noise_sigma, rng)
