"""Twin physics of the simulated rig: the object's pose from the drives' actual positions.

This is deliberately *not* the LMEE model the workflow compares against. What it shares
is the geometry (finger feet, fingertip origins, eqs. 3–4) and the hand's parameters. What
differs:

1. **Fingertip energy** from the Appendix's virtual springs, integrated numerically over
   the hemisphere (:func:`lmee.model.appendix.spring_energy`, tabulated once over depth d and
   tilt θ_p and interpolated with a bicubic spline), instead of eq. (2).
2. **The contact sticks.** LMEE's rolling constraints (10)–(11) move the contact along the
   object by (a − d)·Δθ_obj only: a finger turning while the object does not slides on
   it. Here each contact patch is a tangential spring (stiffness ``k_t``) anchored where
   the fingertip rolls without slipping — the anchor follows (a − d)·(Δθ_finger − Δθ_obj)
   — with Coulomb friction: where the spring force would exceed μ·N the patch slips and
   the anchor is dragged. So the object follows the fingertips' deformation down while
   the hand closes (§VI-C: "the position goes downward largely ... because of the
   frictional restriction of the contact area"), and slips in manipulation.
3. **Gear backlash**: each finger's output lags its motor by up to ±b/2 on reversal.
4. The pose is the minimum of the total energy over (x, y, θ_obj) — three free
   coordinates, no constraint elimination — found by a damped Newton iteration with a
   finite-difference Hessian, from the previous pose.

Inputs are the drives' actual, microstep-quantised positions converted to joint degrees.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from lmee.model.equations import fingertip_origins
from lmee.model.params import Params

__all__ = ["TwinSettings", "TwinState", "TwinPhysics"]


@dataclass(frozen=True)
class TwinSettings:
    """Parameters of the twin that LMEE does not have (config section ``sim.twin``).

    tangential_stiffness_N_per_mm : shear stiffness of one contact patch.
    friction : Coulomb coefficient between fingertip and object.
    backlash_deg : total play of each finger's gear train.
    """

    tangential_stiffness_N_per_mm: float = 0.5
    friction: float = 0.3
    backlash_deg: float = 0.1

    def __post_init__(self):
        for k in ("tangential_stiffness_N_per_mm", "friction"):
            if not getattr(self, k) > 0:
                raise ValueError(f"sim.twin.{k} must be positive, got {getattr(self, k)!r}")
        if not self.backlash_deg >= 0:
            raise ValueError(f"sim.twin.backlash_deg must be >= 0, got {self.backlash_deg!r}")


@dataclass(frozen=True)
class TwinState:
    x_mm: float
    y_mm: float
    theta_obj_deg: float
    d_r_mm: float
    d_l_mm: float
    force_r_N: float
    force_l_N: float
    slip_r: bool
    slip_l: bool


def _not_a_knot_pieces(h: float, y: np.ndarray) -> np.ndarray:
    """The cubic interpolating spline with not-a-knot ends through ``y`` (along axis 0) on a
    uniform grid of spacing ``h``, as power-basis pieces: ``out[i, p]`` is the coefficient
    of (x − x_i)^p on interval i (axis 0 of ``y`` replaced by the n − 1 intervals and the 4
    powers; the other axes are carried along: the map is linear in ``y``)."""
    n = y.shape[0]
    if n < 4:
        raise ValueError("a not-a-knot cubic spline needs at least 4 points")
    A = np.zeros((n, n))
    rhs = np.zeros(y.shape)
    A[0, :3] = (1.0, -2.0, 1.0)               # the third derivative continuous at x_1 ...
    A[-1, -3:] = (1.0, -2.0, 1.0)             # ... and at x_(n-2): no knots there
    for i in range(1, n - 1):
        A[i, i - 1:i + 2] = (1.0, 4.0, 1.0)
        rhs[i] = 6.0 * (y[i - 1] - 2.0 * y[i] + y[i + 1]) / (h * h)
    M = np.linalg.solve(A, rhs.reshape(n, -1)).reshape(y.shape)      # second derivatives
    return np.stack([y[:-1], (y[1:] - y[:-1]) / h - h * (2.0 * M[:-1] + M[1:]) / 6.0, 0.5 * M[:-1],
                     (M[1:] - M[:-1]) / (6.0 * h)], axis=1)


class _Bicubic:
    """The interpolating bicubic spline of ``vals`` on a uniform grid ``x`` × ``y``, with
    not-a-knot ends: the spline SciPy's ``RectBivariateSpline(x, y, vals, kx=3, ky=3)`` (FITPACK,
    s = 0: interior knots at x[2:-2], y[2:-2]) is — the unique one of that space through the
    values; the same to rounding (tested) — without importing ``scipy.interpolate`` (0.5 s of
    CPU, and SciPy's optimize, sparse and spatial with it, in every process of the simulated
    rig). Outside the grid an argument is clamped to it, as FITPACK's ``bispev`` does."""

    def __init__(self, x: np.ndarray, y: np.ndarray, vals: np.ndarray):
        self.x0, self.hx, self.nx = float(x[0]), float(x[1] - x[0]), len(x)
        self.y0, self.hy, self.ny = float(y[0]), float(y[1] - y[0]), len(y)
        for g, h in ((x, self.hx), (y, self.hy)):
            if not np.allclose(np.diff(g), h, rtol=1e-12, atol=0.0):
                raise ValueError("the grid must be uniform")
        px = _not_a_knot_pieces(self.hx, np.asarray(vals, float))                 # (nx-1, 4, ny)
        pxy = _not_a_knot_pieces(self.hy, np.moveaxis(px, 2, 0))                   # (ny-1, 4, nx-1, 4)
        c = np.moveaxis(pxy, (0, 1), (2, 3))                                        # [i, p, j, q]
        # one tuple of 16 Python floats a cell, c[4p + q] of (x − x_i)^p (y − y_j)^q: a scalar
        # evaluation is ~20 float operations in Python
        self._cells = [[tuple(float(v) for v in c[i, :, j, :].ravel()) for j in range(self.ny - 1)]
                       for i in range(self.nx - 1)]
        self.xmax = self.x0 + self.hx * (self.nx - 1)
        self.ymax = self.y0 + self.hy * (self.ny - 1)

    def ev(self, x: float, y: float, dx: int = 0) -> float:
        """The spline (``dx`` = 1, 2: its first or second derivative in x) at (x, y)."""
        x = min(max(x, self.x0), self.xmax)
        y = min(max(y, self.y0), self.ymax)
        i = min(int((x - self.x0) / self.hx), self.nx - 2)
        j = min(int((y - self.y0) / self.hy), self.ny - 2)
        u = x - (self.x0 + i * self.hx)
        w = y - (self.y0 + j * self.hy)
        c = self._cells[i][j]
        r0 = c[0] + w * (c[1] + w * (c[2] + w * c[3]))
        r1 = c[4] + w * (c[5] + w * (c[6] + w * c[7]))
        r2 = c[8] + w * (c[9] + w * (c[10] + w * c[11]))
        r3 = c[12] + w * (c[13] + w * (c[14] + w * c[15]))
        if dx == 0:
            return r0 + u * (r1 + u * (r2 + u * r3))
        if dx == 1:
            return r1 + u * (2.0 * r2 + u * 3.0 * r3)
        if dx == 2:
            return 2.0 * r2 + 6.0 * u * r3
        raise ValueError(f"dx must be 0, 1 or 2, got {dx!r}")


class _SpringTable:
    """P(d, θ_p) of the virtual springs, tabulated and spline-interpolated (even in θ_p).

    Where the spring model does not hold (the tilted cap reaches below the fingertip's
    base: large d and θ_p together, :func:`lmee.model.appendix.max_tilt_rad`) the table is
    continued with the 1/cos θ_p law the integral follows inside (the Appendix check),
    matched at the boundary of validity.
    """

    def __init__(self, E_MPa: float, a_mm: float, d_max: float, tilt_max_rad: float):
        from lmee.model.appendix import max_tilt_rad, spring_energy

        d = np.linspace(0.0, d_max, 33)
        t = np.linspace(0.0, tilt_max_rad, 21)
        # P is ~ d³ near 0: tabulate P / d² (smooth) and its d → 0 limit by extrapolation
        vals = np.empty((d.size, t.size))
        for i, di in enumerate(d[1:], start=1):
            t_ok = 0.98 * max_tilt_rad(a_mm, float(di))
            for j, tj in enumerate(t):
                if tj <= t_ok:
                    vals[i, j] = spring_energy(1.0, a_mm, float(di), float(tj)) / di ** 2
                else:
                    edge = spring_energy(1.0, a_mm, float(di), t_ok) / di ** 2
                    vals[i, j] = edge * math.cos(t_ok) / math.cos(tj)
        vals[0, :] = 2 * vals[1, :] - vals[2, :]
        self._s = _Bicubic(d, t, vals)
        self.E = E_MPa
        self.d_max, self.t_max = d_max, tilt_max_rad

    def energy(self, d: float, tilt: float) -> float:
        """P(d, θ_p). Beyond ``d_max`` (a state the minimiser tries on its way, never an
        equilibrium: :meth:`TwinPhysics.step` refuses one) its second-order Taylor continuation
        from ``d_max``, so a large basic motion's first guess does not stop the search."""
        if d <= 0.0:
            return 0.0
        tilt = abs(tilt)
        if tilt > self.t_max:
            raise ValueError(f"twin: fingertip state outside the tabulated range (d = {d:.2f} mm, "
                             f"θ_p = {math.degrees(tilt):.1f} deg)")
        if d > self.d_max:
            m, s = self.d_max, self._s
            g, g1, g2 = (float(s.ev(m, tilt, dx=k)) for k in (0, 1, 2))
            p0, p1, p2 = m * m * g, 2 * m * g + m * m * g1, 2 * g + 4 * m * g1 + m * m * g2
            u = d - m
            return self.E * (p0 + p1 * u + 0.5 * max(p2, 0.0) * u * u)
        return self.E * d * d * float(self._s.ev(d, tilt))

    def force(self, d: float, tilt: float) -> float:
        """Normal force ∂P/∂d [N]."""
        if d <= 0.0:
            return 0.0
        tilt = abs(tilt)
        g = float(self._s.ev(d, tilt))
        dg = float(self._s.ev(d, tilt, dx=1))
        return self.E * (2 * d * g + d * d * dg)


class TwinPhysics:
    """The object on two soft fingertips, stepped with the joints' actual angles."""

    def __init__(self, params: Params, settings: TwinSettings | None = None):
        self.params = params
        self.settings = settings or TwinSettings()
        a = params.hand.a_mm
        self.springs = _SpringTable(params.hand.E_MPa, a, d_max=0.75 * a, tilt_max_rad=math.radians(60.0))
        self.reset()

    def reset(self) -> None:
        p = self.params
        self.q = np.array([p.object.w_mm, p.hand.L_mm + p.object.h_mm, 0.0])
        self.out_r = 0.0          # finger output angles (after backlash), rad
        self.out_l = 0.0
        self.anchor = None        # contact anchors along the object's sides, mm
        self._prev_fingers = (0.0, 0.0)
        self._prev_theta = 0.0

    # -- geometry
    def _contacts(self, q, th_r, th_l):
        a, W = self.params.hand.a_mm, self.params.object.W_mm
        x, y, th = q
        (orx, ory), (olx, oly) = fingertip_origins(self.params, th_r, th_l)
        c, s = math.cos(th), math.sin(th)
        d_r = a + W / 2 + (x - orx) * c + (y - ory) * s
        d_l = a + W / 2 - (x - olx) * c - (y - oly) * s
        t_r = -(orx - x) * s + (ory - y) * c            # (O − C)·τ, τ = (−sin θ, cos θ)
        t_l = -(olx - x) * s + (oly - y) * c
        return d_r, d_l, t_r, t_l

    def _anchors(self, q, d_r, d_l, th_r, th_l):
        """Where rolling without slip would put each contact (mm along the side)."""
        a = self.params.hand.a_mm
        dth = q[2] - self._prev_theta
        dfr = th_r - self._prev_fingers[0]               # right finger turns CCW by +θ_r
        dfl = -(th_l - self._prev_fingers[1])            # left finger turns CW by +θ_l
        ar = self.anchor[0] + (a - max(d_r, 0.0)) * (dfr - dth)
        al = self.anchor[1] - (a - max(d_l, 0.0)) * (dfl - dth)
        return ar, al

    def energy(self, q, th_r, th_l) -> float:
        d_r, d_l, t_r, t_l = self._contacts(q, th_r, th_l)
        ar, al = self._anchors(q, d_r, d_l, th_r, th_l)
        k = self.settings.tangential_stiffness_N_per_mm
        e = self.springs.energy(d_r, th_r - q[2]) + self.springs.energy(d_l, th_l + q[2])
        if d_r > 0:
            e += 0.5 * k * (t_r - ar) ** 2
        if d_l > 0:
            e += 0.5 * k * (t_l - al) ** 2
        return e

    # -- stepping
    def _backlash(self, out: float, motor: float) -> float:
        half = math.radians(self.settings.backlash_deg) / 2
        return min(max(out, motor - half), motor + half)

    def step(self, theta_r_deg: float, theta_l_deg: float) -> TwinState:
        th_r = self._backlash(self.out_r, math.radians(theta_r_deg))
        th_l = self._backlash(self.out_l, math.radians(theta_l_deg))
        self.out_r, self.out_l = th_r, th_l
        if self.anchor is None:
            _, _, t_r, t_l = self._contacts(self.q, th_r, th_l)
            self.anchor = [t_r, t_l]
        k, mu = self.settings.tangential_stiffness_N_per_mm, self.settings.friction
        slip = [False, False]
        for _ in range(8):                      # re-solve after each slip correction
            q = self._minimise(self.q.copy(), th_r, th_l)
            d_r, d_l, t_r, t_l = self._contacts(q, th_r, th_l)
            ar, al = self._anchors(q, d_r, d_l, th_r, th_l)
            n_r = self.springs.force(d_r, th_r - q[2])
            n_l = self.springs.force(d_l, th_l + q[2])
            moved = False
            for i, (t, anc, n) in enumerate(((t_r, ar, n_r), (t_l, al, n_l))):
                limit = mu * n / k
                if abs(t - anc) > limit * (1 + 1e-6) + 1e-9:
                    # the patch slips: drag the anchor to the friction limit
                    self.anchor[i] += (t - anc) - math.copysign(limit, t - anc)
                    slip[i] = moved = True
            if not moved:
                break
        if max(d_r, d_l) > self.springs.d_max:
            raise ValueError(f"twin: the fingertips are squeezed past the spring model's range at equilibrium "
                             f"(d = {max(d_r, d_l):.2f} mm > {self.springs.d_max:.2f} mm)")
        self.q = q
        self.anchor = [ar, al]
        self._prev_fingers = (th_r, th_l)
        self._prev_theta = q[2]
        return TwinState(float(q[0]), float(q[1]), math.degrees(q[2]), d_r, d_l, n_r, n_l, slip[0], slip[1])

    def _minimise(self, q, th_r, th_l, tol=1e-10):
        """Damped Newton on the energy, finite-difference gradient and Hessian."""
        h = np.array([1e-4, 1e-4, 1e-4 / 25.0])
        f = lambda z: self.energy(z, th_r, th_l)   # noqa: E731
        f0 = f(q)
        for _ in range(30):
            g = np.empty(3)
            H = np.empty((3, 3))
            fp = [f(q + h[i] * e) for i, e in enumerate(np.eye(3))]
            fm = [f(q - h[i] * e) for i, e in enumerate(np.eye(3))]
            for i in range(3):
                g[i] = (fp[i] - fm[i]) / (2 * h[i])
                H[i, i] = (fp[i] - 2 * f0 + fm[i]) / (h[i] * h[i])
            for i in range(3):
                for j in range(i + 1, 3):
                    ei, ej = np.eye(3)[i] * h[i], np.eye(3)[j] * h[j]
                    H[i, j] = H[j, i] = (f(q + ei + ej) - f(q + ei - ej) - f(q - ei + ej) + f(q - ei - ej)) / (4 * h[i] * h[j])
            try:
                w, V = np.linalg.eigh(H)
            except np.linalg.LinAlgError:
                break
            w = np.maximum(w, 1e-6 * max(abs(w).max(), 1e-12))     # stay a descent direction
            step = -(V @ ((V.T @ g) / w))
            t = 1.0
            while t > 1e-6:
                qn = q + t * step
                fn = f(qn)
                if fn <= f0:
                    break
                t *= 0.5
            else:
                break
            q, f_old, f0 = qn, f0, fn
            if np.max(np.abs(t * step) / np.array([1.0, 1.0, 1 / 25.0])) < 1e-7 or f_old - f0 < tol * 1e-3:
                break
        return q
