"""The `exact` LMEE solver as plain-Python loops — the joints' trigonometry (:func:`joint_trig`,
once per path), then the path (:func:`exact_path_trig`) — compiled with numba when present (and
run as Python for small work: :func:`exact_path_for`); :func:`frame_residuals` compares a solved
path with a run's frames for identification.

This is the reduced form of DESIGN.md §5, re-derived here:

For fixed joint angles and object angle θ, write V = O_r − O_l and e_x = (cos θ, sin θ),
e_y = (−sin θ, cos θ) for the object's axes. Adding the normal constraints (6) and (7)
eliminates x, y and w:

    D(θ) = d_r + d_l = 2a + W_obj − V·e_x                               (total squeeze)

Subtracting the rolling constraints (10) and (11) eliminates x, y and h; writing
d_l = D − d_r, the terms in d_r cancel too, leaving one scalar equation for θ:

    f(θ) = s_l − s_r + (2a − D(θ)) (θ − θ^{n−1}) + V·e_y = 0
    f'(θ) = (V·e_y) (θ − θ^{n−1}) − W_obj       (≈ −W_obj: Newton converges in 2–3 steps)

On the remaining one-dimensional constraint set (d_r free, d_l = D − d_r) energy (12)
is minimal where ∂P/∂d_r = πE (d_r²/c_r² − d_l²/c_l²) = 0, i.e.

    d_r = D c_r / (c_r + c_l),  d_l = D c_l / (c_r + c_l),
    c_r = cos(θ_r − θ),  c_l = cos(θ_l + θ),

and ∂²P/∂d_r² = 2πE (d_r/c_r² + d_l/c_l²) > 0 makes it a minimum. Then (6) and (10)
give G along the object axes. The history update after the step is
s_l += (a − d_l)(θ − θ^{n−1}), s_r −= (a − d_r)(θ − θ^{n−1}), θ^{n−1} = θ.

When contact is lost (D ≤ 0, or a fingertip sees the object at 90° or more) the object
stays where it was; when the fingers touch it again the rolling history is re-anchored
at the current fingertip positions (no slip from there on).
"""

from __future__ import annotations

import math

import numpy as np

# Status codes of one basic motion (also in lmee.model.solvers.STATUS_NAMES).
OK = 0
NO_CONTACT = 1        # total squeeze D ≤ 0: the fingers no longer touch the object
FLIPPED = 2           # cos(θ_p) ≤ 0 on a fingertip: contact angle at or past 90°
OVERCOMPRESSED = 3    # d ≥ a on a fingertip: outside the hemisphere model, still solved
NO_CONVERGENCE = 4    # the root find for θ_obj did not converge

# Columns of the float output array.
X, Y, TH, DR, DL, SR_PREV, SL_PREV, TH_PREV, SR, SL = range(10)
N_COLS = 10


def joint_trig(theta_r, theta_l, trig):
    """Fill ``trig`` (float64, shape (4, n)) with sin θ_r, cos θ_r, sin θ_l, cos θ_l of a joint
    path: what :func:`exact_path_trig` needs of it, the same for every hand (a fit computes it
    once per run)."""
    for i in range(theta_r.shape[0]):
        trig[0, i] = math.sin(theta_r[i])
        trig[1, i] = math.cos(theta_r[i])
        trig[2, i] = math.sin(theta_l[i])
        trig[3, i] = math.cos(theta_l[i])


def exact_path(theta_r, theta_l, a, L, W_fi, d_fi, W, w, h, out, status):
    """Run the exact solver over a joint path.

    Parameters
    ----------
    theta_r, theta_l : float64 arrays, shape (n,), joint angles of each basic motion [rad].
    a, L, W_fi, d_fi, W, w, h : hand and object geometry [mm].
    out : float64 array, shape (n, N_COLS), filled with x, y, θ_obj, d_r, d_l, the
        history carried into the step (s_r, s_l, θ^{n−1}) and the history after it.
        x, y are G in Σ_R [mm]; θ_obj [rad].
    status : int8 array, shape (n,), filled with the status codes above.

    This is the Python loop; :func:`compiled_exact_path` is the same two steps compiled.
    """
    trig = np.empty((4, theta_r.shape[0]))
    joint_trig(theta_r, theta_l, trig)
    exact_path_trig(trig, a, L, W_fi, d_fi, W, w, h, out, status)


def exact_path_trig(trig, a, L, W_fi, d_fi, W, w, h, out, status):
    """:func:`exact_path` from the joint path's :func:`joint_trig`."""
    n = trig.shape[1]
    two_a = 2.0 * a
    # Start: θ_obj = 0, C midway between the fingertip origins at θ_r = θ_l = 0.
    x_g = w
    y_g = L + h
    th = 0.0
    th_prev = 0.0
    s_l = 0.0
    s_r = 0.0
    anchored = True   # the start pose is anchored at the start joints: s = 0
    last_turn = 0.0   # θ − θ^{n−1} of the previous basic motion
    for i in range(n):
        sqr = float(trig[0, i])          # (float: the Python loop then works in Python's floats,
        cqr = float(trig[1, i])          # not NumPy scalars, 3x faster; numba's is the same)
        sql = float(trig[2, i])
        cql = float(trig[3, i])
        orx = W_fi - L * sqr - d_fi * cqr
        ory = L * cqr - d_fi * sqr
        olx = -W_fi + L * sql + d_fi * cql
        oly = L * cql - d_fi * sql
        vx = orx - olx
        vy = ory - oly
        if not anchored:
            # Touching again after a loss of contact: rolling starts afresh from here.
            c0 = math.cos(th)
            s0 = math.sin(th)
            s_l = h - (-(x_g - olx) * s0 + (y_g - oly) * c0)
            s_r = h - (-(x_g - orx) * s0 + (y_g - ory) * c0)
            th_prev = th
        out[i, SR_PREV] = s_r
        out[i, SL_PREV] = s_l
        out[i, TH_PREV] = th_prev

        # Newton on f(θ), started where the previous motion's turn would take the object
        # (one iteration fewer than from θ^{n−1} itself: ~2 a motion).
        t = th_prev + last_turn
        converged = False
        for _ in range(50):
            ct = math.cos(t)
            st = math.sin(t)
            v_ex = vx * ct + vy * st
            v_ey = -vx * st + vy * ct
            D = two_a + W - v_ex
            dth = t - th_prev
            f = s_l - s_r + (two_a - D) * dth + v_ey
            fp = v_ey * dth - W
            step = f / fp
            t -= step
            if abs(step) <= 1e-12:
                # Quadratic convergence: the error left after this step is ~step², and so is
                # that of cos and sin at the new θ to first order (no trigonometry again)
                converged = True
                ct, st = ct + st * step, st - ct * step
                break
        D = two_a + W - (vx * ct + vy * st)
        c_r = cqr * ct + sqr * st           # cos(θ_r − θ)
        c_l = cql * ct - sql * st           # cos(θ_l + θ)

        code = OK
        if not converged:
            code = NO_CONVERGENCE
        elif D <= 0.0:
            code = NO_CONTACT
        elif c_r <= 0.0 or c_l <= 0.0:
            code = FLIPPED
        if code != OK:
            # The object is not held: it stays where it was, nothing is squeezed.
            anchored = False
            last_turn = 0.0
            out[i, X] = x_g
            out[i, Y] = y_g
            out[i, TH] = th
            out[i, DR] = 0.0
            out[i, DL] = 0.0
            out[i, SR] = s_r
            out[i, SL] = s_l
            status[i] = code
            continue

        d_r = D * c_r / (c_r + c_l)
        d_l = D * c_l / (c_r + c_l)
        dth = t - th_prev
        # G along the object axes from (6) and (10).
        g_ex = olx * ct + oly * st + (a - d_l) + 0.5 * W + w
        g_ey = -olx * st + oly * ct + h - s_l - (a - d_l) * dth
        x_g = g_ex * ct - g_ey * st
        y_g = g_ex * st + g_ey * ct
        th = t
        anchored = True
        last_turn = dth
        s_l = s_l + (a - d_l) * dth
        s_r = s_r - (a - d_r) * dth
        th_prev = t
        out[i, X] = x_g
        out[i, Y] = y_g
        out[i, TH] = t
        out[i, DR] = d_r
        out[i, DL] = d_l
        out[i, SR] = s_r
        out[i, SL] = s_l
        status[i] = OVERCOMPRESSED if (d_r >= a or d_l >= a) else OK


_compiled = None
#: up to this many basic motions in a process, :func:`exact_path_for` runs the Python loop:
#: ~7 µs a motion, the same doubles as numba's (tested), so a process that simulates a
#: protocol or two (``lmee review``, a workflow's simulate job: 2896 motions in ~20 ms) does
#: not import numba and load its cache (~0.33 s); beyond it, numba (~0.15 µs a motion)
PYTHON_UP_TO_STEPS = 100_000
_python_steps = 0


def exact_path_for(n: int):
    """The exact path's implementation for a call of ``n`` basic motions: numba's once it is
    loaded in this process or once this process's calls add up past :data:`PYTHON_UP_TO_STEPS`,
    else the Python loop (the same results either way, bit for bit)."""
    global _python_steps
    if _compiled is None and _python_steps + n <= PYTHON_UP_TO_STEPS:
        _python_steps += n
        return exact_path
    return compiled_exact_path()


def frame_residuals(out, index, measured, x0, y0, s_xy, s_th, off, resid, at):
    """The scaled residuals of a run's frames against a solved path ``out`` (from
    :func:`exact_path_trig`), written to ``resid[at:at + 3 * len(index)]``: for frame k,
    ((x − x0, y − y0, θ_obj in degrees) of basic motion ``index[k]`` − ``measured[k]``) / (s_xy,
    s_xy, s_th); ``off`` where that is not finite."""
    for k in range(index.shape[0]):
        i = index[k]
        r0 = (out[i, X] - x0 - measured[k, 0]) / s_xy
        r1 = (out[i, Y] - y0 - measured[k, 1]) / s_xy
        r2 = (out[i, TH] * (180.0 / math.pi) - measured[k, 2]) / s_th
        j = at + 3 * k
        resid[j] = r0 if math.isfinite(r0) else off
        resid[j + 1] = r1 if math.isfinite(r1) else off
        resid[j + 2] = r2 if math.isfinite(r2) else off


_kernels = None


def compiled_kernels():
    """(:func:`joint_trig`, :func:`exact_path_trig`, :func:`frame_residuals`) compiled by numba
    (cached on disk), or the Python ones without numba."""
    global _kernels
    if _kernels is None:
        fns = (joint_trig, exact_path_trig, frame_residuals)
        try:
            import numba
        except ImportError:  # pragma: no cover - numba is a declared dependency
            import logging

            logging.getLogger(__name__).warning("numba not importable; the exact solver runs in pure Python")
            _kernels = fns
        else:
            jit = numba.njit(cache=True, nogil=True)
            _kernels = tuple(jit(f) for f in fns)
    return _kernels


def compiled_exact_path():
    """:func:`exact_path` with its two steps compiled by numba, or the Python one without numba."""
    global _compiled
    if _compiled is None:
        trig_of, path_of, _ = compiled_kernels()
        if path_of is exact_path_trig:  # pragma: no cover - no numba
            _compiled = exact_path
        else:
            def exact_path_compiled(theta_r, theta_l, a, L, W_fi, d_fi, W, w, h, out, status):
                trig = np.empty((4, theta_r.shape[0]))
                trig_of(theta_r, theta_l, trig)
                path_of(trig, a, L, W_fi, d_fi, W, w, h, out, status)

            _compiled = exact_path_compiled
    return _compiled


def empty_outputs(n: int):
    """Preallocated ``out`` and ``status`` arrays for :func:`exact_path`."""
    return np.empty((n, N_COLS), dtype=np.float64), np.empty(n, dtype=np.int8)
