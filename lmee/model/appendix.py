"""The paper's Appendix: the fingertip energy (13)–(15) integrated over virtual springs.

The reading of the spring model used here (the paper's Fig. 1, 10 and 11 are not in our
copy, so this is a choice, stated once):

* The fingertip is a hemisphere of radius a on its base plane (the fingertip's own
  xy-plane, z along the finger's axis through the origin O). It is a bed of virtual
  linear springs parallel to z, one over every point (x, y) of the base, each reaching
  from the base to the undeformed surface point P at z_s = √(a² − x² − y²).
* The object is a plane at distance a − d from O (d is the maximum displacement, the
  depth of the deepest point of the sphere behind the plane), tilted by θ_p: its unit
  normal is n = (sin θ_p, 0, cos θ_p). Under the plane each spring is compressed along z
  to the plane's point Q: PQ = z_s − z_p, z_p = (a − d − x sin θ_p) / cos θ_p.
* The region S is where the sphere is behind the plane: the vertical projection of the
  spherical cap, an ellipse with semi-axes r_c cos θ_p and r_c, r_c² = a² − (a − d)²,
  centred at ((a − d) sin θ_p, 0).
* QT is the component of PQ along the plane's normal and PT the one along the plane
  (Fig. 10), so QT = PQ cos θ_p and (13) → (14) is an identity.
* The spring constant per unit base area is uniform, k = E / a. That is the value for
  which eq. (2) is the small-d limit of (13) at θ_p = 0:
  ½k∬(d − r²/2a)² dA = πk a d³ / 3.

The integrals are evaluated with Gauss–Legendre in the radius and the periodic
trapezoidal rule in the angle of the mapped ellipse (the integrand vanishes smoothly on
its boundary, so both converge fast). The model only holds while the whole cap lies
above the base (z ≥ 0); outside that a ValueError says so.
"""

from __future__ import annotations

import math
from functools import lru_cache

import numpy as np

__all__ = [
    "appendix_grid",
    "spring_constant",
    "spring_energy",
    "qt2_integral",
    "energy_theta0_exact",
    "max_tilt_rad",
    "appendix_table",
]


def spring_constant(E_MPa: float, a_mm: float) -> float:
    """Virtual spring constant per unit base area, k = E / a [N/mm³]."""
    return E_MPa / a_mm


@lru_cache(maxsize=8)
def _nodes(n_rho: int, n_phi: int):
    x, w = np.polynomial.legendre.leggauss(n_rho)
    rho = 0.5 * (x + 1.0)
    w_rho = 0.5 * w
    phi = 2.0 * math.pi * np.arange(n_phi) / n_phi
    return rho, w_rho, phi


def max_tilt_rad(a_mm: float, d_mm: float) -> float:
    """Largest θ_p for which the cap of depth d stays above the base plane.

    The cap's lowest point, (a − d) cos θ_p − r_c sin θ_p, must not be below z = 0.
    """
    b = a_mm - d_mm
    r_c = math.sqrt(max(a_mm * a_mm - b * b, 0.0))
    return math.atan2(b, r_c)


def _check(a_mm: float, d_mm: float, theta_p: float) -> None:
    if not (0.0 <= d_mm < a_mm):
        raise ValueError(f"d = {d_mm!r} mm is outside [0, a) = [0, {a_mm:g}) mm")
    if abs(theta_p) > max_tilt_rad(a_mm, d_mm):
        raise ValueError(
            f"θ_p = {math.degrees(theta_p):.3g} deg at d = {d_mm:g} mm reaches below the fingertip's "
            f"base (limit {math.degrees(max_tilt_rad(a_mm, d_mm)):.3g} deg)")


def _pq_on_nodes(a_mm: float, d_mm: float, theta_p: float, n_rho: int, n_phi: int):
    """PQ at the quadrature nodes and the area weights [mm, mm²]."""
    rho, w_rho, phi = _nodes(n_rho, n_phi)
    b = a_mm - d_mm
    r_c = math.sqrt(a_mm * a_mm - b * b)
    sp, cp = math.sin(theta_p), math.cos(theta_p)
    x = b * sp + r_c * cp * rho[:, None] * np.cos(phi)[None, :]
    y = r_c * rho[:, None] * np.sin(phi)[None, :]
    z_s = np.sqrt(np.maximum(a_mm * a_mm - x * x - y * y, 0.0))
    z_p = (b - x * sp) / cp
    pq = np.maximum(z_s - z_p, 0.0)
    weights = (r_c * r_c * cp * (2.0 * math.pi / n_phi)) * (w_rho * rho)[:, None]
    return pq, weights


def spring_energy(E_MPa: float, a_mm: float, d_mm: float, theta_p: float,
                  n_rho: int = 48, n_phi: int = 64) -> float:
    """Fingertip energy from the virtual springs, eq. (13): P = ½ ∬_S k PQ² dA [N·mm].

    Parameters
    ----------
    E_MPa : Young's modulus [N/mm²].
    a_mm : fingertip radius [mm].
    d_mm : maximum displacement, 0 ≤ d < a [mm].
    theta_p : orientation of the object relative to the fingertip [rad].
    n_rho, n_phi : quadrature nodes in the radius and the angle.
    """
    _check(a_mm, d_mm, theta_p)
    if d_mm == 0.0:
        return 0.0
    pq, wts = _pq_on_nodes(a_mm, d_mm, theta_p, n_rho, n_phi)
    return 0.5 * spring_constant(E_MPa, a_mm) * float(np.sum(pq * pq * wts))


def qt2_integral(E_MPa: float, a_mm: float, d_mm: float, theta_p: float,
                 n_rho: int = 48, n_phi: int = 64) -> float:
    """∬_S k QT² dA of eq. (14), with QT = PQ cos θ_p [N·mm]; Fig. 11 plots it against θ_p."""
    _check(a_mm, d_mm, theta_p)
    if d_mm == 0.0:
        return 0.0
    pq, wts = _pq_on_nodes(a_mm, d_mm, theta_p, n_rho, n_phi)
    qt = pq * math.cos(theta_p)
    return spring_constant(E_MPa, a_mm) * float(np.sum(qt * qt * wts))


def energy_theta0_exact(E_MPa: float, a_mm: float, d_mm: float) -> float:
    """Closed form of (13) at θ_p = 0 (no small-d approximation), to check the quadrature.

    ½ k ∫₀^{r_c} (√(a² − r²) − b)² 2πr dr with b = a − d, k = E / a
    = ½ k π [ (a⁴ − b⁴)/2 − (4b/3)(a³ − b³) + b²(a² − b²) ].
    """
    a, b = a_mm, a_mm - d_mm
    k = spring_constant(E_MPa, a_mm)
    return 0.5 * k * math.pi * ((a**4 - b**4) / 2 - 4 * b / 3 * (a**3 - b**3) + b * b * (a * a - b * b))


def appendix_table(E_MPa: float, a_mm: float, d_values_mm, theta_p_values_deg):
    """The Appendix check as a table: one row per (d, θ_p).

    Columns: ``d_mm, theta_p_deg, energy_springs_mJ`` (13), ``energy_eq2_mJ`` (2),
    ``ratio_springs_to_eq2``, ``qt2_integral_mJ`` (14)'s ∬kQT², ``qt2_ratio_to_theta0``
    (Fig. 11's claim is that it is 1).
    """
    import pandas as pd

    from lmee.model.equations import elastic_energy

    rows = []
    for d in d_values_mm:
        q0 = qt2_integral(E_MPa, a_mm, d, 0.0)
        for tdeg in theta_p_values_deg:
            t = math.radians(tdeg)
            if abs(t) > max_tilt_rad(a_mm, d):
                continue
            p_spr = spring_energy(E_MPa, a_mm, d, t)
            p_eq2 = elastic_energy(E_MPa, d, t)
            q = qt2_integral(E_MPa, a_mm, d, t)
            rows.append({
                "d_mm": d, "theta_p_deg": tdeg,
                "energy_springs_mJ": p_spr, "energy_eq2_mJ": p_eq2,
                "ratio_springs_to_eq2": p_spr / p_eq2 if p_eq2 else float("nan"),
                "qt2_integral_mJ": q, "qt2_ratio_to_theta0": q / q0 if q0 else float("nan"),
            })
    return pd.DataFrame(rows)


#: the Appendix check's grid: d from 5 % to 60 % of the radius (12 values), θ_p in degrees
APPENDIX_D_FRACTIONS = (0.05, 0.6, 12)
APPENDIX_THETA_P_DEG = (0, 10, 20, 30, 40)


def appendix_grid(params):
    """:func:`appendix_table` over the standard grid for the given parameters (CLI and workflow)."""
    a = params.hand.a_mm
    lo, hi, n = APPENDIX_D_FRACTIONS
    return appendix_table(params.hand.E_MPa, a, np.round(np.linspace(lo, hi, n) * a, 3), list(APPENDIX_THETA_P_DEG))
