"""Two solvers for the LMEE basic motion, run over a whole joint path.

``exact``
    The reduced form (a scalar Newton root for θ_obj, closed forms for the rest; see
    :mod:`lmee.model._kernel`), compiled with numba. Fast.
``nelder-mead``
    The paper's method: search the local minimum of energy (12) on the set where the
    four constraints (6), (7), (10), (11) hold, with scipy's Nelder–Mead, warm-started
    from the previous basic motion. The constraints are imposed by elimination: for a
    trial d_r, Newton's method on the *unreduced* residual functions of :mod:`lmee.model.equations`
    (with their analytic Jacobian) solves for (x, y, θ_obj, d_l), and Nelder–Mead
    searches d_r. It uses nothing of the reduction, so it is the reference that shows
    the exact solver finds the same local minimum. (A naive Nelder–Mead over all five
    variables with a penalty on the constraints stalls far from the constraint set;
    and minimising energy by its values alone resolves d only to about √ε·d ≈ 1e-7 mm.)

Both share the contact rules: the object stays put while it is not held, and its rolling
history is re-anchored where the fingers touch it again.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import numpy as np

from lmee.model import _kernel as K
from lmee.model import equations as model
from lmee.model.params import Params

__all__ = [
    "SOLVERS",
    "STATUS_NAMES",
    "PathResult",
    "solve_path",
]

SOLVERS = ("exact", "nelder-mead")

#: Status code → name, for tables.
STATUS_NAMES = {
    K.OK: "ok",
    K.NO_CONTACT: "no_contact",
    K.FLIPPED: "flipped",
    K.OVERCOMPRESSED: "overcompressed",
    K.NO_CONVERGENCE: "no_convergence",
}


@dataclass(frozen=True)
class PathResult:
    """The solution of every basic motion of a joint path.

    All arrays have shape (n,). Lengths in mm, angles in rad. ``x``, ``y`` are the
    centre of gravity G in Σ_R (not shifted). ``s_r_prev``, ``s_l_prev`` and
    ``theta_obj_prev`` are the rolling history the step was solved with (after any
    re-anchoring); ``s_r``, ``s_l`` the history after its update.
    """

    theta_r: np.ndarray
    theta_l: np.ndarray
    x: np.ndarray
    y: np.ndarray
    theta_obj: np.ndarray
    d_r: np.ndarray
    d_l: np.ndarray
    s_r_prev: np.ndarray
    s_l_prev: np.ndarray
    theta_obj_prev: np.ndarray
    s_r: np.ndarray
    s_l: np.ndarray
    status: np.ndarray
    start: tuple[float, float, float]  # (x, y, θ_obj) of G before the first step

    @property
    def contact(self) -> np.ndarray:
        """True where the object is held (status ok or overcompressed)."""
        return (self.status == K.OK) | (self.status == K.OVERCOMPRESSED)


def start_pose(params: Params) -> tuple[float, float, float]:
    """G before the first basic motion: θ_obj = 0, C midway between the fingertip origins
    at θ_r = θ_l = 0, i.e. C = (0, L)."""
    return params.object.w_mm, params.hand.L_mm + params.object.h_mm, 0.0


def _geometry(params: Params):
    h, o = params.hand, params.object
    return h.a_mm, h.L_mm, h.W_fi_mm, h.d_fi_mm, o.W_mm, o.w_mm, o.h_mm


def _result(theta_r, theta_l, out, status, start) -> PathResult:
    return PathResult(
        theta_r=theta_r, theta_l=theta_l,
        x=out[:, K.X], y=out[:, K.Y], theta_obj=out[:, K.TH],
        d_r=out[:, K.DR], d_l=out[:, K.DL],
        s_r_prev=out[:, K.SR_PREV], s_l_prev=out[:, K.SL_PREV], theta_obj_prev=out[:, K.TH_PREV],
        s_r=out[:, K.SR], s_l=out[:, K.SL], status=status, start=start,
    )


def solve_path(params: Params, theta_r, theta_l, solver: str = "exact",
               progress: Callable[[int, int], None] | None = None) -> PathResult:
    """Solve every basic motion of a joint path.

    Parameters
    ----------
    params : hand and object parameters.
    theta_r, theta_l : array_like, shape (n,), joint angles of each basic motion [rad],
        starting from θ_r = θ_l = 0 (the start is not part of the path).
    solver : ``"exact"`` or ``"nelder-mead"``.
    progress : optional callback ``progress(done, total)`` (nelder-mead only).

    Returns
    -------
    PathResult
    """
    qr = np.ascontiguousarray(theta_r, dtype=np.float64)
    ql = np.ascontiguousarray(theta_l, dtype=np.float64)
    if qr.shape != ql.shape or qr.ndim != 1:
        raise ValueError(f"theta_r and theta_l must be 1-D of equal length, got {qr.shape} and {ql.shape}")
    out, status = K.empty_outputs(qr.shape[0])
    if solver == "exact":
        K.exact_path_for(qr.shape[0])(qr, ql, *_geometry(params), out, status)
    elif solver == "nelder-mead":
        _nelder_mead_path(params, qr, ql, out, status, progress)
    else:
        raise ValueError(f"unknown solver {solver!r}; choose one of {', '.join(SOLVERS)}")
    return _result(qr, ql, out, status, start_pose(params))


# --------------------------------------------------------------------------- Nelder–Mead


def _anchor(params: Params, qr: float, ql: float, x: float, y: float, th: float):
    """Rolling history that makes the current pose satisfy (10) and (11) with Δθ = 0."""
    (orx, ory), (olx, oly) = model.fingertip_origins(params, qr, ql)
    c, s = math.cos(th), math.sin(th)
    hh = params.object.h_mm
    s_l = hh - (-(x - olx) * s + (y - oly) * c)
    s_r = hh - (-(x - orx) * s + (y - ory) * c)
    return s_r, s_l


def _constrained_state(params, qr, ql, d_r, s_r, s_l, th_prev, guess):
    """(x, y, θ_obj, d_l) satisfying (6), (7), (10), (11) for a given d_r, or None.

    Newton's method on the unreduced residuals of :mod:`lmee.model.equations` with their
    analytic Jacobian (:func:`lmee.model.equations.constraint_jacobian`), from ``guess``.
    """
    z = np.array(guess, dtype=float)
    for _ in range(30):
        x, y, th, d_l = z
        res = model.constraint_residuals(params, qr, ql, x, y, th, d_r, d_l, s_r, s_l, th_prev)
        if max(abs(v) for v in res) <= 1e-11:
            return z
        jac = np.array(model.constraint_jacobian(params, qr, ql, x, y, th, d_r, d_l, s_r, s_l, th_prev))
        try:
            z = z - np.linalg.solve(jac[:, [0, 1, 2, 4]], res)      # d_r is held fixed
        except np.linalg.LinAlgError:
            return None
    return None


def _nelder_mead_step(params, qr, ql, s_r, s_l, th_prev, guess, d_r0):
    """One basic motion by Nelder–Mead over d_r; returns (status, (x, y, θ, d_r, d_l) or None).

    ``guess`` is (x, y, θ_obj, d_l) of the previous basic motion and ``d_r0`` its d_r.
    """
    memo: dict[float, np.ndarray | None] = {}
    last = [np.asarray(guess, dtype=float), float(d_r0)]

    def state(d_r):
        if d_r not in memo:
            z_prev, d_r_prev = last
            start = z_prev.copy()
            start[3] += d_r_prev - d_r          # keep the total squeeze of the last state
            z = _constrained_state(params, qr, ql, d_r, s_r, s_l, th_prev, start)
            memo[d_r] = z
            if z is not None:
                last[0], last[1] = z, d_r
        return memo[d_r]

    d_start = max(float(d_r0), 0.0)
    z0 = state(d_start)
    if z0 is None:
        return K.NO_CONVERGENCE, None
    squeeze = d_start + z0[3]                   # d_r + d_l on the constraint set
    if squeeze <= 0.0:
        return K.NO_CONTACT, None
    if z0[3] < 0.0:                            # start inside the feasible range [0, squeeze]
        d_start = 0.5 * squeeze
        if state(d_start) is None:
            return K.NO_CONVERGENCE, None

    def energy(v):
        d_r = float(v[0])
        if d_r < 0.0:
            return math.inf
        z = state(d_r)
        if z is None or z[3] < 0.0:
            return math.inf
        return model.total_energy(params, qr, ql, z[2], d_r, z[3])

    from scipy import optimize      # (here: the exact solver's processes never import SciPy)

    delta = 0.01 * squeeze
    second = d_start + delta if d_start + delta <= squeeze else d_start - delta
    res = optimize.minimize(energy, [d_start], method="Nelder-Mead",
                            options={"initial_simplex": np.array([[d_start], [second]]),
                                     "xatol": 1e-11, "fatol": 1e-13, "maxiter": 400, "maxfev": 800})
    d_r = float(res.x[0])
    z = state(d_r)
    if z is None or not math.isfinite(res.fun):
        return K.NO_CONVERGENCE, None
    x, y, th, d_l = (float(v) for v in z)
    if math.cos(qr - th) <= 0.0 or math.cos(ql + th) <= 0.0:
        return K.FLIPPED, None
    code = K.OVERCOMPRESSED if max(d_r, d_l) >= params.hand.a_mm else K.OK
    return code, (x, y, th, d_r, d_l)


def _nelder_mead_path(params: Params, qr, ql, out, status, progress) -> None:
    a = params.hand.a_mm
    x, y, th = start_pose(params)
    th_prev, s_r, s_l = 0.0, 0.0, 0.0
    d_r_guess, d_l_guess = 0.0, 0.0
    anchored = True
    n = qr.shape[0]
    for i in range(n):
        if not anchored:
            s_r, s_l = _anchor(params, qr[i], ql[i], x, y, th)
            th_prev = th
        out[i, K.SR_PREV], out[i, K.SL_PREV], out[i, K.TH_PREV] = s_r, s_l, th_prev
        guess = np.array([x, y, th, d_l_guess])
        code, sol = _nelder_mead_step(params, float(qr[i]), float(ql[i]), s_r, s_l, th_prev, guess, d_r_guess)
        status[i] = code
        if sol is None:
            anchored = False
            out[i, K.X], out[i, K.Y], out[i, K.TH] = x, y, th
            out[i, K.DR] = out[i, K.DL] = 0.0
            out[i, K.SR], out[i, K.SL] = s_r, s_l
        else:
            anchored = True
            x, y, th, d_r, d_l = sol
            dth = th - th_prev
            s_l += (a - d_l) * dth
            s_r -= (a - d_r) * dth
            th_prev = th
            d_r_guess, d_l_guess = d_r, d_l
            out[i, K.X], out[i, K.Y], out[i, K.TH], out[i, K.DR], out[i, K.DL] = x, y, th, d_r, d_l
            out[i, K.SR], out[i, K.SL] = s_r, s_l
        if progress is not None:
            progress(i + 1, n)
