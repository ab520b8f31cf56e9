"""The grasp angles a hand can grasp at, from its geometry alone (no solver, no tables):
light enough for every refusal before anything moves (``lmee queue add``, ``lmee rig check``,
a run's, a design's)."""

from __future__ import annotations

import functools
import math
import numbers

from lmee.model.params import Params

__all__ = ["max_grasp_angle_deg", "grasp_angle_problem"]


def max_grasp_angle_deg(params: Params) -> float:
    """Largest grasp angle whose symmetric grasp keeps the squeeze below the radius a.

    At a symmetric grasp g (θ_obj = 0) each fingertip is squeezed by
    d = L sin g − d_fi (1 − cos g) + (2a + W_obj − 2(W_fi − d_fi))/2; the bound is d = a.
    """
    h, o = params.hand, params.object
    return _max_grasp_angle_deg(h.a_mm, h.L_mm, h.W_fi_mm, h.d_fi_mm, o.W_mm)


@functools.lru_cache(maxsize=256)
def _max_grasp_angle_deg(a_mm: float, L_mm: float, W_fi_mm: float, d_fi_mm: float, W_mm: float) -> float:
    """:func:`max_grasp_angle_deg` of these lengths, in closed form: d = a is
    L sin g + d_fi cos g = c with c = a − gap + d_fi, i.e. R sin(g + φ) = c with R = √(L² + d_fi²),
    φ = atan2(d_fi, L); its first root in (0, 89) deg is asin(c/R) − φ."""
    gap = (2 * a_mm + W_mm - 2 * (W_fi_mm - d_fi_mm)) / 2

    def excess(g):
        return L_mm * math.sin(g) - d_fi_mm * (1 - math.cos(g)) + gap - a_mm

    hi = math.radians(89.0)
    if excess(0.0) >= 0:
        return 0.0
    if excess(hi) < 0:
        return 89.0
    c, r = a_mm - gap + d_fi_mm, math.hypot(L_mm, d_fi_mm)
    return math.degrees(math.asin(min(1.0, c / r)) - math.atan2(d_fi_mm, L_mm))


def grasp_angle_problem(params: Params, grasp_angle_deg) -> str | None:
    """Why the hand of ``params`` cannot grasp at ``grasp_angle_deg`` (None: it can): the one
    range, from the hand's geometry — ``lmee simulate``'s, and the run's, the queue's and the
    design's refusal before anything moves."""
    g_max = max_grasp_angle_deg(params)
    if (isinstance(grasp_angle_deg, numbers.Real) and not isinstance(grasp_angle_deg, bool)
            and math.isfinite(grasp_angle_deg) and 0 < grasp_angle_deg < g_max):
        return None
    shown = f"{grasp_angle_deg:g}" if isinstance(grasp_angle_deg, numbers.Real) else repr(grasp_angle_deg)
    return (f"grasp angle {shown} deg is out of range (0, {g_max:.2f}) deg for this hand (L = {params.hand.L_mm:g}, "
            f"W_fi = {params.hand.W_fi_mm:g}, d_fi = {params.hand.d_fi_mm:g} mm): at 0 or less the fingertips do not "
            f"squeeze the object, beyond the end they are squeezed past their radius a = {params.hand.a_mm:g} mm")
