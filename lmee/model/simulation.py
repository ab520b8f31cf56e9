"""Simulate the paper's protocol with the LMEE model: one table row per basic motion."""

from __future__ import annotations

import math
import numbers
from typing import Callable

import numpy as np
import pandas as pd

from lmee.errors import InputError
import functools

from lmee.model.equations import elastic_energy_and_force
from lmee.model.reach import grasp_angle_problem, max_grasp_angle_deg
from lmee.model.params import Params, load_params
from lmee.protocol import PAPER_ROTATION_DEG, JointPath, joint_path, paper_protocol
from lmee.model.solvers import SOLVERS, STATUS_NAMES, PathResult, solve_path

__all__ = [
    "COLUMNS",
    "MAX_STEP_DEG",
    "max_grasp_angle_deg",
    "grasp_angle_problem",
    "simulate",
    "simulate_path",
    "table_from_result",
]

#: Columns of a simulation table, in order.
COLUMNS = (
    "op", "cycle", "theta_r_deg", "theta_l_deg", "x_mm", "y_mm", "theta_obj_deg",
    "d_r_mm", "d_l_mm", "s_r_mm", "s_l_mm", "energy_mJ", "force_r_N", "force_l_N",
    "contact", "status",
)

#: Largest joint increment of one basic motion; the model is quasi-static.
MAX_STEP_DEG = 2.0


def _check_inputs(grasp_angle_deg: float, step_deg: float, solver: str, params: Params) -> None:
    if solver not in SOLVERS:
        raise InputError(f"solver {solver!r} is unknown; choose one of {', '.join(SOLVERS)}")
    if not (isinstance(step_deg, numbers.Real) and math.isfinite(step_deg) and 0 < step_deg <= MAX_STEP_DEG):
        raise InputError(f"step {step_deg!r} deg is out of range (0, {MAX_STEP_DEG:g}] deg")
    problem = grasp_angle_problem(params, grasp_angle_deg)
    if problem:
        raise InputError(problem)


# the status names as the table's own string array: a row's name is one take by its code
_STATUS_NAMES = pd.array([STATUS_NAMES[k] for k in sorted(STATUS_NAMES)], dtype="str")


@functools.lru_cache(maxsize=64)
def protocol_path(grasp_angle_deg: float, step_deg: float,
                  rotation_deg: float = PAPER_ROTATION_DEG) -> tuple[JointPath, np.ndarray, np.ndarray]:
    """The paper's protocol at ``grasp_angle_deg`` (Operation 2 rotating by ``rotation_deg``,
    the paper's 20) cut into ``step_deg`` basic motions, and its joint angles in radians —
    built once per (grasp angle, step, rotation) and shared, so read-only."""
    path = joint_path(paper_protocol(grasp_angle_deg, rotation_deg), step_deg)
    qr, ql = np.radians(path.theta_r_deg), np.radians(path.theta_l_deg)
    for a in (path.op, path.cycle, path.theta_r_deg, path.theta_l_deg, qr, ql):
        a.setflags(write=False)
    return path, qr, ql


def table_from_result(path: JointPath, result: PathResult, params: Params) -> pd.DataFrame:
    """The simulation table of a solved joint path (positions relative to the start)."""
    E = params.hand.E_MPa
    x0, y0, _ = result.start
    p_r = result.theta_r - result.theta_obj         # each fingertip's θ_p
    p_l = result.theta_l + result.theta_obj
    d_r, d_l = result.d_r, result.d_l
    contact = result.contact
    # Eqs. (1), (2) and (12) (lmee.model.equations); zero where the object is not held.
    with np.errstate(divide="ignore", invalid="ignore"):
        (e_r, f_r), (e_l, f_l) = elastic_energy_and_force(E, d_r, p_r), elastic_energy_and_force(E, d_l, p_l)
        energy = np.where(contact, e_r + e_l, 0.0)
        force_r = np.where(contact, f_r, 0.0)
        force_l = np.where(contact, f_l, 0.0)
    return pd.DataFrame({                  # every column a new array: copy=False shares nothing
        "op": path.op.astype(np.int64),
        "cycle": path.cycle.astype(np.int64),
        "theta_r_deg": np.array(path.theta_r_deg, dtype=float),
        "theta_l_deg": np.array(path.theta_l_deg, dtype=float),
        "x_mm": result.x - x0,
        "y_mm": result.y - y0,
        "theta_obj_deg": np.degrees(result.theta_obj),
        "d_r_mm": d_r,
        "d_l_mm": d_l,
        "s_r_mm": result.s_r,
        "s_l_mm": result.s_l,
        "energy_mJ": energy,
        "force_r_N": force_r,
        "force_l_N": force_l,
        "contact": contact,
        "status": _STATUS_NAMES.take(result.status.astype(np.int64)),
    }, index=pd.RangeIndex(len(contact)), copy=False)        # the dict is in COLUMNS' order


def simulate_path(path: JointPath, params: Params, solver: str = "exact",
                  progress: Callable[[int, int], None] | None = None) -> tuple[pd.DataFrame, PathResult]:
    """Solve an arbitrary joint path; returns the table and the raw :class:`PathResult`."""
    result = solve_path(params, np.radians(path.theta_r_deg), np.radians(path.theta_l_deg),
                        solver=solver, progress=progress)
    return table_from_result(path, result, params), result


def simulate(grasp_angle_deg: float, params: Params | None = None, step_deg: float = 0.1,
             solver: str = "exact", progress: Callable[[int, int], None] | None = None) -> pd.DataFrame:
    """Simulate the paper's 7-operation protocol (§V) for one grasp angle.

    Parameters
    ----------
    grasp_angle_deg : joint angle of Operation 1 [deg]; the paper uses 2.4 to 7.2.
    params : hand and object parameters; ``None`` means the configured defaults
        (``config/hand.yaml``).
    step_deg : joint increment of one basic motion [deg].
    solver : ``"exact"`` (fast, reduced form) or ``"nelder-mead"`` (the paper's method).
    progress : optional callback ``progress(done, total)``.

    Returns
    -------
    pandas.DataFrame with the columns of :data:`COLUMNS`, one row per basic motion;
    ``x_mm``, ``y_mm`` relative to the object's centre of gravity at the start.

    Raises
    ------
    InputError : grasp angle, step or solver out of range (the message says which).
    """
    if params is None:
        params = load_params()
    _check_inputs(grasp_angle_deg, step_deg, solver, params)
    path, qr, ql = protocol_path(float(grasp_angle_deg), float(step_deg))    # once per (angle, step)
    table = table_from_result(path, solve_path(params, qr, ql, solver=solver, progress=progress), params)
    return table
