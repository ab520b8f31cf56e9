"""The LMEE model of Inoue & Hirai as pure functions.

Equation numbers are the paper's ("Study on Hemispherical Soft-Fingered Handling for
Fine Manipulation by Minimum D.O.F. Robotic Hand"). Conventions follow DESIGN.md §4:
lengths in mm, angles in radians, Young's modulus in MPa (N/mm²), forces in N and
energies in N·mm (= mJ). Frame Σ_R: origin R between the finger feet, x to the right,
y up, angles counter-clockwise positive; θ_r > 0 and θ_l > 0 turn the fingers inward.

Everything here is scalar ``math`` code so that it is readable next to the paper and
usable from the solvers, the tests and the numba kernel alike.
"""

from __future__ import annotations

import math

import numpy as np

from lmee.model.params import Params

__all__ = [
    "elastic_force",
    "elastic_energy",
    "fingertip_origins",
    "normal_residuals",
    "rolling_residuals",
    "constraint_residuals",
    "constraint_jacobian",
    "total_energy",
]


def elastic_force(E_MPa: float, d_mm: float, theta_p: float) -> float:
    """Total elastic force of one hemispherical fingertip, eq. (1).

    ‖F‖ = π E d² / cos θ_p

    Parameters
    ----------
    E_MPa : Young's modulus of the fingertip [N/mm²].
    d_mm : maximum displacement of the fingertip [mm], d ≥ 0.
    theta_p : orientation of the contacting object relative to the fingertip [rad].

    Returns
    -------
    float : force magnitude [N] (an array for array arguments).
    """
    return math.pi * E_MPa * d_mm * d_mm / np.cos(theta_p)


def elastic_energy(E_MPa: float, d_mm: float, theta_p: float) -> float:
    """Elastic potential energy of one hemispherical fingertip, eq. (2).

    P = π E d³ / (3 cos² θ_p)

    Parameters as in :func:`elastic_force` (scalars or arrays). Returns the energy [N·mm = mJ].
    """
    c = np.cos(theta_p)
    return math.pi * E_MPa * d_mm**3 / (3.0 * c * c)


def elastic_energy_and_force(E_MPa: float, d_mm, theta_p):
    """Eqs. (2) and (1) together, with one cos θ_p: (energy [mJ], force [N]), bit for bit
    what :func:`elastic_energy` and :func:`elastic_force` give (arrays: a table's columns)."""
    c = np.cos(theta_p)
    return math.pi * E_MPa * d_mm**3 / (3.0 * c * c), math.pi * E_MPa * d_mm * d_mm / c


def fingertip_origins(params: Params, theta_r: float, theta_l: float):
    """Fingertip origins O_r and O_l in Σ_R, eqs. (3) and (4).

    O_r = (W_fi − L sin θ_r − d_fi cos θ_r,  L cos θ_r − d_fi sin θ_r)
    O_l = (−W_fi + L sin θ_l + d_fi cos θ_l, L cos θ_l − d_fi sin θ_l)

    Returns
    -------
    tuple : ((O_rx, O_ry), (O_lx, O_ly)) [mm].
    """
    h = params.hand
    sr, cr = math.sin(theta_r), math.cos(theta_r)
    sl, cl = math.sin(theta_l), math.cos(theta_l)
    o_r = (h.W_fi_mm - h.L_mm * sr - h.d_fi_mm * cr, h.L_mm * cr - h.d_fi_mm * sr)
    o_l = (-h.W_fi_mm + h.L_mm * sl + h.d_fi_mm * cl, h.L_mm * cl - h.d_fi_mm * sl)
    return o_r, o_l


def normal_residuals(params: Params, theta_r: float, theta_l: float,
                     x: float, y: float, theta_obj: float,
                     d_r: float, d_l: float):
    """Residuals of the normal constraints, eqs. (6) (left) and (7) (right) [mm].

    left:  (x − O_lx) cos θ + (y − O_ly) sin θ − [(a − d_l) + W_obj/2 + w]
    right: −(x − O_rx) cos θ − (y − O_ry) sin θ − [(a − d_r) + W_obj/2 − w]

    Returns
    -------
    tuple : (left, right), zero when the constraints hold.
    """
    a, W, w = params.hand.a_mm, params.object.W_mm, params.object.w_mm
    (orx, ory), (olx, oly) = fingertip_origins(params, theta_r, theta_l)
    c, s = math.cos(theta_obj), math.sin(theta_obj)
    left = (x - olx) * c + (y - oly) * s - ((a - d_l) + W / 2.0 + w)
    right = -(x - orx) * c - (y - ory) * s - ((a - d_r) + W / 2.0 - w)
    return left, right


def rolling_residuals(params: Params, theta_r: float, theta_l: float,
                      x: float, y: float, theta_obj: float,
                      d_r: float, d_l: float,
                      s_r: float, s_l: float, theta_obj_prev: float):
    """Residuals of the rolling constraints, eqs. (10) (left) and (11) (right) [mm].

    left:  −(x − O_lx) sin θ + (y − O_ly) cos θ − [h − s_l − (a − d_l)(θ − θ^{n−1})]
    right: −(x − O_rx) sin θ + (y − O_ry) cos θ − [h − s_r + (a − d_r)(θ − θ^{n−1})]

    ``s_r``, ``s_l`` and ``theta_obj_prev`` are the rolling history carried into this
    basic motion (before its update).

    Returns
    -------
    tuple : (left, right), zero when the constraints hold.
    """
    a, hh = params.hand.a_mm, params.object.h_mm
    (orx, ory), (olx, oly) = fingertip_origins(params, theta_r, theta_l)
    c, s = math.cos(theta_obj), math.sin(theta_obj)
    dth = theta_obj - theta_obj_prev
    left = -(x - olx) * s + (y - oly) * c - (hh - s_l - (a - d_l) * dth)
    right = -(x - orx) * s + (y - ory) * c - (hh - s_r + (a - d_r) * dth)
    return left, right


def constraint_residuals(params: Params, theta_r: float, theta_l: float,
                         x: float, y: float, theta_obj: float,
                         d_r: float, d_l: float,
                         s_r: float, s_l: float, theta_obj_prev: float):
    """All four constraint residuals (6), (7), (10), (11) as a tuple [mm]."""
    n_l, n_r = normal_residuals(params, theta_r, theta_l, x, y, theta_obj, d_r, d_l)
    r_l, r_r = rolling_residuals(params, theta_r, theta_l, x, y, theta_obj,
                                 d_r, d_l, s_r, s_l, theta_obj_prev)
    return n_l, n_r, r_l, r_r


def constraint_jacobian(params: Params, theta_r: float, theta_l: float,
                        x: float, y: float, theta_obj: float,
                        d_r: float, d_l: float,
                        s_r: float, s_l: float, theta_obj_prev: float):
    """Jacobian of :func:`constraint_residuals` with respect to (x, y, θ_obj, d_r, d_l).

    Differentiated directly from (6), (7), (10), (11); rows in the order
    (left normal, right normal, left rolling, right rolling).

    Returns
    -------
    tuple of 4 tuples of 5 floats [mm/mm and mm/rad].
    """
    a = params.hand.a_mm
    (orx, ory), (olx, oly) = fingertip_origins(params, theta_r, theta_l)
    c, s = math.cos(theta_obj), math.sin(theta_obj)
    dth = theta_obj - theta_obj_prev
    return (
        (c, s, -(x - olx) * s + (y - oly) * c, 0.0, 1.0),
        (-c, -s, (x - orx) * s - (y - ory) * c, 1.0, 0.0),
        (-s, c, -(x - olx) * c - (y - oly) * s + (a - d_l), 0.0, -dth),
        (-s, c, -(x - orx) * c - (y - ory) * s - (a - d_r), dth, 0.0),
    )


def total_energy(params: Params, theta_r: float, theta_l: float,
                 theta_obj: float, d_r: float, d_l: float) -> float:
    """Total elastic potential energy of both fingertips, eq. (12) [N·mm = mJ].

    P = (π E / 3) { d_r³ / cos²(θ_r − θ_obj) + d_l³ / cos²(θ_l + θ_obj) }
    """
    E = params.hand.E_MPa
    return (elastic_energy(E, d_r, theta_r - theta_obj)
            + elastic_energy(E, d_l, theta_l + theta_obj))
