"""Calibrating parameters that the paper does not give against what it reports."""

from __future__ import annotations

import numpy as np
from scipy import optimize

from lmee.params import Params, with_overrides
from lmee.protocol import PAPER_GRASP_ANGLES_DEG, joint_path, paper_protocol
from lmee.solvers import solve_path

__all__ = ["op_end_x_mm", "mean_abs_op2_end_mm", "calibrate_finger_length"]


def op_end_x_mm(params: Params, grasp_angle_deg: float, op: int, step_deg: float = 0.1) -> np.ndarray:
    """x of G at the end of every execution of operation ``op`` (relative to the start) [mm].

    One value per cycle of the operation, in protocol order.
    """
    path = joint_path(paper_protocol(grasp_angle_deg), step_deg)
    res = solve_path(params, np.radians(path.theta_r_deg), np.radians(path.theta_l_deg))
    key = path.op.astype(np.int64) * 100 + path.cycle
    ends = np.flatnonzero((path.op == op) & np.append(key[1:] != key[:-1], True))
    return res.x[ends] - res.start[0]


def mean_abs_op2_end_mm(params: Params, grasp_angles_deg=PAPER_GRASP_ANGLES_DEG, step_deg: float = 0.1) -> float:
    """Mean |x| of the end point of Operation 2 over the grasp angles [mm] (§VI-C, Fig. 9)."""
    return float(np.mean([abs(op_end_x_mm(params, g, 2, step_deg)[0]) for g in grasp_angles_deg]))


def calibrate_finger_length(params: Params, target_mm: float = 28.0,
                            grasp_angles_deg=PAPER_GRASP_ANGLES_DEG, step_deg: float = 0.1,
                            bounds_mm: tuple[float, float] = (40.0, 200.0)) -> float:
    """The finger length L for which :func:`mean_abs_op2_end_mm` equals ``target_mm``.

    W_fi follows L's neighbours unchanged; only ``hand.L_mm`` is varied.
    """
    def miss(L):
        return mean_abs_op2_end_mm(with_overrides(params, {"hand.L_mm": L}), grasp_angles_deg, step_deg) - target_mm

    return float(optimize.brentq(miss, *bounds_mm, xtol=1e-6))
