"""Experiment against simulation: operation end points, the ±28 mm claim, path differences.

Pure functions on tables: pose tables from :func:`lmee.vision.extract.extract_poses` (one row per
camera frame) and simulation tables from :func:`lmee.model.simulation.simulate` (one row per
basic motion), both in Σ_R relative to the start (mm, deg).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pandas as pd

from lmee.protocol import PAPER_END_POINT_MM, nearest_motion

__all__ = ["MANIPULATION_ENDS", "end_indices", "op_ends", "end_point_numbers", "simulated_end_points",
           "endpoint_table", "repeatability", "claim_verdict", "path_differences", "path_difference_table", "contact_frames", "accuracy_against_truth", "ClaimVerdict"]

#: (op, cycle) of the manipulation end points: the end of Operation 2 and of every Operation 3
#: and 4 — the seven points of Fig. 9 (the object at the left or right of the start). The
#: paper's ±28 mm is their mean |x|; its "whatever the grasp force" is the spread of each of
#: them across the grasp angles. This one definition serves the claim's verdict, the
#: calibration of L, identification's end point and the sensitivity sweep.
MANIPULATION_ENDS = ((2, 1), (3, 1), (4, 1), (3, 2), (4, 2), (3, 3), (4, 3))


def end_indices(op, cycle) -> dict[tuple[int, int], int]:
    """For arrays of operation and cycle labels (one per row, in protocol order), the index
    of the last row of every (op, cycle) with op > 0: where that operation ended."""
    op, cycle = np.asarray(op), np.asarray(cycle)
    out: dict[tuple[int, int], int] = {}
    for i in range(len(op)):
        if op[i] > 0:
            out[(int(op[i]), int(cycle[i]))] = i
    return out


def op_ends(table: pd.DataFrame, ok_column: str | None = "ok") -> pd.DataFrame:
    """The last (usable) row of every (op, cycle) (:func:`end_indices`): columns op, cycle,
    x_mm, y_mm, theta_obj_deg, theta_r_deg, theta_l_deg. Rows before Op 1 (op 0) are not an
    operation."""
    t = table
    if ok_column is not None and ok_column in t:
        t = t[t[ok_column].astype(bool)]
    cols = ["op", "cycle", "x_mm", "y_mm", "theta_obj_deg", "theta_r_deg", "theta_l_deg"]
    idx = sorted(end_indices(t["op"].to_numpy(), t["cycle"].to_numpy()).values())
    return t.iloc[idx][cols].reset_index(drop=True)


def end_point_numbers(ends: pd.DataFrame, x_column: str = "x_mm") -> tuple[float, float]:
    """The claim's two numbers from end points (columns op, cycle, grasp_angle_deg, x):
    the mean |x| over the manipulation ends, and the largest spread (max − min) of one end
    across the grasp angles (each angle's runs averaged first; NaN with one angle)."""
    m = ends[[(int(o), int(c)) in MANIPULATION_ENDS for o, c in zip(ends["op"], ends["cycle"])]]
    m = m[np.isfinite(m[x_column])]
    if m.empty:
        return math.nan, math.nan
    mean_abs = float(m[x_column].abs().mean())
    if m["grasp_angle_deg"].nunique() < 2:
        return mean_abs, math.nan
    per_angle = m.groupby(["op", "cycle", "grasp_angle_deg"])[x_column].mean().reset_index()
    spreads = per_angle.groupby(["op", "cycle"])[x_column].agg(lambda v: float(v.max() - v.min()))
    return mean_abs, float(spreads.max())


def simulated_end_points(params, angles, step_deg: float = 0.1) -> pd.DataFrame:
    """The LMEE simulation's manipulation end points for each grasp angle: columns
    grasp_angle_deg, op, cycle, x_mm (relative to the start). Array-level, for sweeps."""
    from lmee.model.solvers import solve_path
    from lmee.protocol import joint_path, paper_protocol

    rows = []
    for g in angles:
        path = joint_path(paper_protocol(g), step_deg)
        res = solve_path(params, np.radians(path.theta_r_deg), np.radians(path.theta_l_deg), "exact")
        ends = end_indices(path.op, path.cycle)
        for key in MANIPULATION_ENDS:
            rows.append((float(g), key[0], key[1], float(res.x[ends[key]] - res.start[0])))
    return pd.DataFrame(rows, columns=["grasp_angle_deg", "op", "cycle", "x_mm"])


def endpoint_table(poses: dict[str, pd.DataFrame], sims: dict[float, pd.DataFrame],
                   angles: dict[str, float]) -> pd.DataFrame:
    """One row per run and operation end: experiment and simulation side by side.

    ``poses``: run id → pose table; ``sims``: grasp angle → simulation table;
    ``angles``: run id → grasp angle.
    """
    rows = []
    for run, pose in poses.items():
        g = angles[run]
        e = op_ends(pose).set_index(["op", "cycle"])
        s = op_ends(sims[g], ok_column=None).set_index(["op", "cycle"])
        for key in s.index:
            row = {"run": run, "grasp_angle_deg": g, "op": key[0], "cycle": key[1]}
            for src, tab in (("exp", e), ("sim", s)):
                for c in ("x_mm", "y_mm", "theta_obj_deg"):
                    row[f"{src}_{c}"] = float(tab.loc[key, c]) if key in tab.index else math.nan
            rows.append(row)
    return pd.DataFrame(rows)


@dataclass(frozen=True)
class ClaimVerdict:
    end_point_mm: float          # the paper's value, 28
    mean_abs_x_mm: float         # mean |x| over the manipulation end points (experiment)
    spread_mm: float             # largest spread of one end point across grasp angles
    repeatability_mm: float      # pooled SD of the same end point over the cycles of a run
    tolerance_mm: float
    holds: bool
    n_runs: int
    n_angles: int
    reason: str

    def as_dict(self) -> dict:
        return {k: (bool(v) if isinstance(v, (bool, np.bool_)) else v) for k, v in self.__dict__.items()}


def repeatability(ends: pd.DataFrame, column: str = "exp_x_mm") -> float:
    """The pooled SD of one side's manipulation end points within a run (Op 2 and Op 4 ends
    on the left, Op 3 ends on the right, over the cycles): how well the rig repeats itself,
    in ``column`` of :func:`endpoint_table`. NaN without repeats."""
    m = ends[[(int(o), int(c)) in MANIPULATION_ENDS for o, c in zip(ends["op"], ends["cycle"])]]
    m = m[np.isfinite(m[column]) & np.isfinite(m["exp_x_mm"])]
    var, dof = 0.0, 0
    for _, v in m.assign(side=np.sign(m["exp_x_mm"])).groupby(["run", "side"])[column]:
        if len(v) > 1:
            var += float(((v - v.mean()) ** 2).sum())
            dof += len(v) - 1
    return math.sqrt(var / dof) if dof else math.nan


def claim_verdict(ends: pd.DataFrame, end_point_mm: float = PAPER_END_POINT_MM, floor_mm: float = 1.0,
                  k_sigma: float = 4.0) -> ClaimVerdict:
    """The paper's claim (Fig. 9): the manipulation end points agree at about ±end_point_mm
    whatever the grasp angle (the grasp force).

    Computed from the experimental end points of Op 2 and of every Op 3 / Op 4 cycle:

    * ``mean_abs_x_mm`` — the mean |x|;
    * ``spread_mm`` — for each end point (op, cycle), max − min over the grasp angles
      (each angle's runs averaged), and the largest of those;
    * ``repeatability_mm`` — the pooled standard deviation of the x of one side's end
      points within a run (Op 2 and Op 4 ends on the left, Op 3 ends on the right, over the
      three cycles): how well the rig repeats itself;
    * ``tolerance_mm`` = max(floor_mm, k_sigma · repeatability): the claim says "about";
      the floor is that "about" (1 mm, 3.6 % of 28 mm), k_sigma times the repeatability
      is what the data can resolve.

    It holds when |mean |x| − end_point| ≤ tolerance and spread ≤ tolerance.
    """
    m = ends[[(int(o), int(c)) in MANIPULATION_ENDS for o, c in zip(ends["op"], ends["cycle"])]]
    m = m[np.isfinite(m["exp_x_mm"])]
    if m.empty:
        return ClaimVerdict(end_point_mm, math.nan, math.nan, math.nan, math.nan, False, 0, 0,
                            "no usable manipulation end points")
    mean_abs, spread = end_point_numbers(m, "exp_x_mm")
    n_angles = int(m["grasp_angle_deg"].nunique())
    rep = repeatability(m, "exp_x_mm")
    tol = max(floor_mm, k_sigma * rep) if math.isfinite(rep) else floor_mm
    off = abs(mean_abs - end_point_mm)
    ok_value = off <= tol
    ok_spread = (spread <= tol) if math.isfinite(spread) else False
    holds = bool(ok_value and ok_spread)
    if n_angles < 2:
        reason = "only one grasp angle: independence of the grasp angle cannot be tested"
    elif holds:
        reason = (f"mean |x| {mean_abs:.2f} mm is within {tol:.2f} mm of {end_point_mm:g} mm and the end points "
                  f"of {n_angles} grasp angles spread by at most {spread:.2f} mm")
    else:
        parts = []
        if not ok_value:
            parts.append(f"mean |x| {mean_abs:.2f} mm is {off:.2f} mm from {end_point_mm:g} mm (tolerance {tol:.2f})")
        if not ok_spread:
            parts.append(f"the end points spread by {spread:.2f} mm across grasp angles (tolerance {tol:.2f})")
        reason = "; ".join(parts)
    return ClaimVerdict(end_point_mm, mean_abs, spread, rep, tol, holds, int(m["run"].nunique()), n_angles, reason)


def path_differences(pose: pd.DataFrame, sim: pd.DataFrame) -> pd.DataFrame:
    """RMS and max |simulation − experiment| per operation, matching each usable frame to
    the simulated basic motion with the same joint angles (nearest in θ_r, θ_l within its
    operation and cycle); with the grasp force of eq. (1) over each operation."""
    rows = []
    p = pose[pose["ok"].astype(bool) & (pose["op"] > 0)]
    for (op, cyc), s in sim.groupby(["op", "cycle"], sort=False):
        e = p[(p["op"] == op) & (p["cycle"] == cyc)]
        row = {"op": int(op), "cycle": int(cyc), "frames": int(len(e))}
        if len(e):
            sj = s[["theta_r_deg", "theta_l_deg"]].to_numpy()
            ej = e[["theta_r_deg", "theta_l_deg"]].to_numpy()
            idx = nearest_motion(ej, sj)[0]
            for c in ("x_mm", "y_mm", "theta_obj_deg"):
                d = s[c].to_numpy()[idx] - e[c].to_numpy()
                row[f"rms_{c}"] = float(np.sqrt(np.mean(d * d)))
                row[f"max_{c}"] = float(np.abs(d).max())
        else:
            for c in ("x_mm", "y_mm", "theta_obj_deg"):
                row[f"rms_{c}"] = row[f"max_{c}"] = math.nan
        f = np.maximum(s["force_r_N"].to_numpy(), s["force_l_N"].to_numpy())
        row["force_mean_N"] = float(np.mean(f))
        row["force_max_N"] = float(np.max(f))
        rows.append(row)
    return pd.DataFrame(rows)


def path_difference_table(poses: dict[str, pd.DataFrame], sims: dict[float, pd.DataFrame],
                          angles: dict[str, float]) -> pd.DataFrame:
    """:func:`path_differences` of every run against its grasp angle's simulation, with
    columns run and grasp_angle_deg first (``comparison.csv``)."""
    parts = []
    for r, pose in poses.items():
        d = path_differences(pose, sims[angles[r]])
        d.insert(0, "grasp_angle_deg", angles[r])
        d.insert(0, "run", r)
        parts.append(d)
    return pd.concat(parts, ignore_index=True)


def contact_frames(pose: pd.DataFrame, sim: pd.DataFrame) -> list[dict]:
    """The frames a contact sheet shows: the start (first usable frame), each operation's
    end (its last usable frame) and the frame with the largest experiment − simulation
    difference (x, y in mm and θ in deg, the largest of the three); each with its basic
    motion (matched by the joint angles, as :func:`path_differences`), the measured and
    the predicted pose. ``frame`` is the pose table's frame index."""
    p = pose[pose["ok"].astype(bool)]
    if p.empty:
        return []
    sop, scyc = sim["op"].to_numpy(), sim["cycle"].to_numpy()
    sj = sim[["theta_r_deg", "theta_l_deg"]].to_numpy()

    def motion(op, cyc, r, l) -> int:
        """The simulated basic motion with these joints within the same operation and cycle."""
        cand = np.flatnonzero((sop == op) & (scyc == cyc))
        if op <= 0 or not cand.size:
            return -1
        return int(cand[nearest_motion(np.array([[r, l]]), sj[cand])[0][0]])

    out = []

    def entry(row, why):
        i = motion(row.op, row.cycle, row.theta_r_deg, row.theta_l_deg)
        pred = (0.0, 0.0, 0.0) if i < 0 else tuple(float(sim[c].iloc[i]) for c in ("x_mm", "y_mm", "theta_obj_deg"))
        return {"frame": int(row.frame), "why": why, "step": i + 1, "op": int(row.op), "cycle": int(row.cycle),
                "measured": (float(row.x_mm), float(row.y_mm), float(row.theta_obj_deg)), "predicted": pred}

    first = p.iloc[0]
    out.append(entry(first, "start"))
    ends = end_indices(p["op"].to_numpy(), p["cycle"].to_numpy())
    for (op, cyc), i in ends.items():
        out.append(entry(p.iloc[i], f"end of Op {op}" + (f" (cycle {cyc})" if op in (3, 4) else "")))
    moving = p[p["op"] > 0]
    idx = np.array([motion(r.op, r.cycle, r.theta_r_deg, r.theta_l_deg) for r in moving.itertuples()], int)
    moving = moving[idx >= 0]
    idx = idx[idx >= 0]
    if len(moving):
        d = np.abs(np.c_[moving["x_mm"].to_numpy() - sim["x_mm"].to_numpy()[idx],
                         moving["y_mm"].to_numpy() - sim["y_mm"].to_numpy()[idx],
                         moving["theta_obj_deg"].to_numpy() - sim["theta_obj_deg"].to_numpy()[idx]]).max(axis=1)
        k = int(np.argmax(d))
        out.append(entry(moving.iloc[k], f"largest difference ({d[k]:.2f})"))
    return out


def accuracy_against_truth(pose: pd.DataFrame, frame_times_ns: np.ndarray, truth_times_ns: np.ndarray,
                           truth: np.ndarray) -> dict:
    """Extraction error against the simulated rig's ``/sim/truth`` (frames matched by log time)."""
    ok = pose["ok"].to_numpy().astype(bool)
    out = {"frames": int(len(pose)), "usable": int(ok.sum()), "bad": int((~ok).sum())}
    if len(truth_times_ns) == 0 or not ok.any():
        return {**out, **{f"{s}_{c}": math.nan for s in ("rms", "max") for c in ("x_mm", "y_mm", "theta_obj_deg")}}
    idx = np.clip(np.searchsorted(truth_times_ns, frame_times_ns), 0, len(truth_times_ns) - 1)
    prev = np.clip(idx - 1, 0, len(truth_times_ns) - 1)
    closer = np.abs(truth_times_ns[prev] - frame_times_ns) < np.abs(truth_times_ns[idx] - frame_times_ns)
    idx = np.where(closer, prev, idx)
    meas = pose[["x_mm", "y_mm", "theta_obj_deg"]].to_numpy()[ok]
    err = meas - truth[idx][ok]
    for k, c in enumerate(("x_mm", "y_mm", "theta_obj_deg")):
        out[f"rms_{c}"] = float(np.sqrt(np.mean(err[:, k] ** 2)))
        out[f"max_{c}"] = float(np.abs(err[:, k]).max())
    return out
