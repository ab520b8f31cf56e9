"""Which hand explains the recorded runs: parameter identification, and how sensitive the
paper's end-point claim is to the hand's geometry.

Identification fits chosen geometry parameters so that the LMEE simulation of each run's
protocol matches its measured path — x, y, θ_obj of every usable frame against the basic
motion with the same joint angles — by robust least squares
(:func:`scipy.optimize.least_squares`, soft-L1 loss). It reports the estimate, a 95 %
interval from the Jacobian and one from a bootstrap over runs, the residual per run, and
which parameters the data cannot separate (singular values and correlations of the
Jacobian).

The Jacobian interval assumes the model is right and only the camera is noisy. It is not:
LMEE leaves out what the paper itself reports (§VI-C: the real object sinks further in
Operation 1, held by friction; its orientation traces an S that the model does not), and
that model error, not the camera, dominates the residual. It is correlated along a path
and changes with the grasp angle, so each run is also fitted alone and the runs are
compared: if they agree, the pooled estimate stands; if they disagree more than their own
Jacobian errors allow, the difference is model discrepancy and the reported interval
(``ci``) is widened to the between-run spread (random effects, DerSimonian–Laird τ² with
the Hartung–Knapp t interval on k − 1 degrees of freedom; Cochran's Q and I² reported).
A parameter whose runs disagree by more than ``determined_within`` of its value, or whose
fit on one run stops at the search bound, is reported *not determined*: the model cannot
pin it down from these runs, whatever the camera noise. The other parameters are then
refitted with it fixed at either end of its interval, and their intervals widened to cover
those fits: a free parameter that another compensates makes that one uncertain too.
A bias common to all runs (the model wrong the same way at every grasp angle) is not
measured by any of this; see docs/explanation/identification.md for what it is on the simulated rig.

``hand.E_MPa`` is not identifiable from kinematics: it scales both fingertips' energy (eq. 12)
by the same factor, so the energy minimum — the path — does not depend on it. It is refused
rather than fitted.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

import numpy as np
import pandas as pd

from lmee.errors import InputError
from lmee.model.params import Params, with_overrides
from lmee.protocol import (PAPER_END_POINT_MM, PAPER_GRASP_ANGLES_DEG, PAPER_ROTATION_DEG, joint_path, nearest_motion,
                           paper_protocol)

__all__ = ["NOT_IDENTIFIABLE", "RunData", "run_data_from_poses", "load_runs", "pose_table_step", "FitResult", "identify", "random_effects",
           "sensitivity", "sensitivity_slopes", "end_point_metrics", "calibrate_finger_length", "ClaimSurvival",
           "claim_survival", "Z95", "re_shrink", "runs_for"]

NOT_IDENTIFIABLE = {
    "hand.E_MPa": "E scales both fingertips' energy alike; the energy minimum, hence the path, does not depend on it",
}


#: the normal quantile of the 95 % Jacobian intervals (lmee.analysis.design inverts them with it)
Z95 = 1.96


@dataclass(frozen=True)
class RunData:
    name: str
    grasp_angle_deg: float
    step_deg: float
    index: np.ndarray            # for each usable frame, its basic motion in the protocol
    measured: np.ndarray         # (n, 3): x_mm, y_mm, theta_obj_deg
    theta_r_rad: np.ndarray      # the protocol's joint path
    theta_l_rad: np.ndarray


def run_data_from_poses(table: pd.DataFrame, name: str, step_deg: float = 0.1,
                        min_usable: float = 0.5) -> RunData:
    """Prepare one pose table for fitting. Raises InputError (with the reason) for a run
    that must be excluded: too few usable frames, no Operation 1."""
    n = len(table)
    ok = table["ok"].astype(bool).to_numpy() & (table["op"].to_numpy() > 0)
    if n == 0 or ok.mean() < min_usable:
        raise InputError(f"{name}: only {int(ok.sum())} of {n} frames usable "
                         f"(< {min_usable:.0%}); excluded, not fitted")
    op1 = table[(table["op"] == 1) & table["ok"].astype(bool)]
    if op1.empty:
        raise InputError(f"{name}: no usable frame in Operation 1; cannot tell the grasp angle")
    g = float(np.round(op1["theta_r_deg"].iloc[-1], 2))
    # Operation 2's rotation: the right joint's highest angle in Operations 2-4 is g + rotation
    # (the end of Operation 2 and of every Operation 4); the paper's 20 deg unless designed
    sweep = table[table["op"].isin((2, 3, 4)) & table["ok"].astype(bool)]
    rotation = float(np.round(sweep["theta_r_deg"].max() - g, 2)) if len(sweep) else PAPER_ROTATION_DEG
    path = joint_path(paper_protocol(g, rotation), step_deg)
    t = table[ok]
    idx = np.empty(len(t), dtype=np.int64)
    op, cyc = path.op, path.cycle
    for (o, c), grp in t.groupby(["op", "cycle"], sort=False):
        cand = np.where((op == o) & (cyc == c))[0]
        if cand.size == 0:
            raise InputError(f"{name}: operation {o} cycle {c} is not in the protocol of {g:g} deg")
        pj = np.c_[path.theta_r_deg[cand], path.theta_l_deg[cand]]
        fj = grp[["theta_r_deg", "theta_l_deg"]].to_numpy()
        near, dist = nearest_motion(fj, pj)
        off = float(dist.max())
        if off > max(0.25 * step_deg, 0.01):
            raise InputError(f"{name}: operation {o} cycle {c} has frames {off:.3g} deg away from every basic motion "
                             f"of the {g:g} deg protocol at {step_deg:g} deg steps; was it recorded at another step "
                             "(--step)?")
        idx[np.flatnonzero(t.index.isin(grp.index))] = cand[near]
    meas = t[["x_mm", "y_mm", "theta_obj_deg"]].to_numpy(dtype=float)
    return RunData(name, g, step_deg, idx, meas, np.radians(path.theta_r_deg), np.radians(path.theta_l_deg))


POSE_TABLE_COLUMNS = {"op", "cycle", "theta_r_deg", "theta_l_deg", "x_mm", "y_mm", "theta_obj_deg", "ok"}


def pose_table_step(path, given: float | None = None) -> float:
    """The basic motion of a pose table's run: what its folder's ``datapackage.json`` says
    (written by ``lmee extract`` and the workflow), or ``given``; both must agree."""
    from lmee.vision.extract import read_pose_header

    recorded = read_pose_header(path).get("protocol_step_deg")
    if recorded is None and given is None:
        raise InputError(f"{path}: nothing says its run's basic motion (no entry in the datapackage.json beside it, "
                         "as lmee extract writes); give --step")
    if recorded is not None and given is not None and abs(float(recorded) - given) > 1e-9:
        raise InputError(f"{path}: --step {given:g} but the run was recorded at {float(recorded):g} deg steps")
    return float(recorded if recorded is not None else given)


def load_runs(named_paths, step_deg: float | None = None) -> tuple[list[RunData], dict]:
    """Pose tables ``(name, path)`` → (runs to fit, {name: why excluded}). A file that is not
    a pose table, or whose step is unknown or disagrees, raises InputError naming it."""
    from lmee.tables import read_table

    runs, excluded = [], {}
    for name, path in named_paths:
        table = read_table(path)
        missing = POSE_TABLE_COLUMNS - set(table)
        if missing:
            raise InputError(f"{path}: not a pose table from lmee extract (missing {', '.join(sorted(missing))})")
        step = pose_table_step(path, step_deg)
        try:
            runs.append(run_data_from_poses(table, str(name), step))
        except InputError as exc:
            excluded[str(name)] = str(exc)
    return runs, excluded


def _simulate(params: Params, run: RunData) -> np.ndarray:
    from lmee.model.solvers import solve_path
    res = solve_path(params, run.theta_r_rad, run.theta_l_rad, "exact")
    x0, y0, _ = res.start
    sim = np.c_[res.x - x0, res.y - y0, np.degrees(res.theta_obj)]
    return sim[run.index]


@dataclass
class FitResult:
    keys: list
    start: dict
    estimate: dict
    ci: dict                     # key -> (low, high), 95 %: the interval to report (see the module docstring)
    ci_jacobian: dict            # key -> (low, high), 95 %, camera noise only
    ci_bootstrap: dict           # key -> (low, high), 95 %, or None when too few runs
    correlation: list            # matrix, parameter order as keys
    singular_values: list
    not_separable: list          # human-readable flags (not_determined's reasons included)
    not_determined: dict         # key -> reason
    per_run: dict                # run -> {key: estimate when fitted alone}
    between_runs: dict           # key -> {"tau", "Q", "I2", "p_value", "k"}, or {} with fewer than 3 runs
    profiled: dict               # not-determined key -> {"fixed_at": [lo, hi], "estimates": [{key: value}, ...]}
    bounds: dict                 # key -> (low, high), the search range
    residual_rms: dict           # run -> {"x_mm", "y_mm", "theta_obj_deg"}
    excluded: dict               # run -> reason
    not_identifiable: dict
    cost: float
    evaluations: int
    seconds: float
    extra: dict = field(default_factory=dict)
    goodness: dict = field(default_factory=dict)   # {chi2, dof, reduced, p_value, noise_mm, noise_deg, fits, line}
    runs: dict = field(default_factory=dict)       # run -> {grasp_angle_deg, protocol_step_deg, frame_every_steps, frames}

    def as_dict(self) -> dict:
        return {k: v for k, v in self.__dict__.items()}


#: the scaled residual of every frame at a point that is not a hand for the runs: the search
#: treats the edge of the set of hands as a wall (its trust region steps back from it)
OFF_HAND_RESIDUAL = 1e3


def _residual_fn(keys, base: Params, runs, s_xy, s_th):
    """The scaled residuals of ``runs`` as a function of ``keys``' values; a point that is not a
    hand for the runs' grasp angles (:func:`hand_problem`: the solver would still return a motion
    there, from fingertips squeezed past their rim) is :data:`OFF_HAND_RESIDUAL` everywhere."""
    from lmee.model import _kernel as K
    from lmee.model.solvers import _geometry, start_pose

    trig_of, path_of, residuals_of = K.compiled_kernels()
    angles = sorted({r.grasp_angle_deg for r in runs})
    m = sum(len(r.index) for r in runs) * 3
    # what does not change with the hand, once: each run's joint trigonometry, its buffers
    prepared = []
    for r in runs:
        qr, ql = np.ascontiguousarray(r.theta_r_rad, float), np.ascontiguousarray(r.theta_l_rad, float)
        if r.index.size and not (0 <= r.index.min() and r.index.max() < qr.shape[0]):   # (numba checks no bounds)
            raise ValueError(f"{r.name}: a frame's basic motion is outside its protocol's {qr.shape[0]}")
        trig = np.empty((4, qr.shape[0]))
        trig_of(qr, ql, trig)
        prepared.append((trig, *K.empty_outputs(qr.shape[0]), np.ascontiguousarray(r.index, np.int64),
                         np.ascontiguousarray(r.measured, float)))

    def fun(v):
        try:
            p = with_overrides(base, dict(zip(keys, map(float, v))))
        except ValueError:          # not a hand (a ConfigError of with_overrides): far off, not a crash
            return np.full(m, OFF_HAND_RESIDUAL)
        if hand_problem(p, angles) is not None:
            return np.full(m, OFF_HAND_RESIDUAL)
        geometry, (x0, y0, _) = _geometry(p), start_pose(p)
        resid, at = np.empty(m), 0
        for trig, out, status, index, measured in prepared:
            path_of(trig, *geometry, out, status)
            residuals_of(out, index, measured, x0, y0, s_xy, s_th, OFF_HAND_RESIDUAL, resid, at)
            at += 3 * index.shape[0]
        return resid

    return fun


def reach_margin_mm(params: Params, grasp_angle_deg: float) -> float:
    """How far the fingertips squeeze the object at a symmetric grasp of ``grasp_angle_deg``
    (negative: they do not reach it)."""
    h, o = params.hand, params.object
    g = math.radians(grasp_angle_deg)
    return h.L_mm * math.sin(g) - h.d_fi_mm * (1 - math.cos(g)) + (2 * h.a_mm + o.W_mm - 2 * (h.W_fi_mm - h.d_fi_mm)) / 2


def hand_problem(params: Params, grasp_angles_deg) -> str | None:
    """Why ``params`` is not a hand that can do these runs (None when it is): every length
    positive and d_fi > 0, and at every grasp angle a symmetric grasp that touches the object
    (the fingers reach it: squeeze > 0) before the hemisphere's rim (squeeze < a)."""
    from lmee.model.reach import max_grasp_angle_deg

    h, o = params.hand, params.object
    if min(h.a_mm, h.L_mm, h.W_fi_mm, h.E_MPa, o.W_mm) <= 0 or h.d_fi_mm <= 0:
        return "a length is not positive"
    if reach_margin_mm(params, min(grasp_angles_deg)) <= 0:
        return f"the fingertips do not reach the object at {min(grasp_angles_deg):g} deg"
    if max_grasp_angle_deg(params) <= max(grasp_angles_deg):
        return f"the fingertips are squeezed past their rim at {max(grasp_angles_deg):g} deg"
    return None


def _physical(base: Params, keys, values, angles) -> bool:
    try:
        p = with_overrides(base, dict(zip(keys, map(float, values))))
    except InputError:
        return False
    return hand_problem(p, angles) is None


def _physical_edge(base, keys, x, i, target, angles, rel_tol=1e-4) -> tuple[float, bool]:
    """Move parameter i from x[i] (physical) towards ``target``; returns the farthest value
    that is still a hand (bisection) and whether the physical edge was reached."""
    trial = x.copy()
    trial[i] = target
    if _physical(base, keys, trial, angles):
        return float(target), False
    inside, outside = float(x[i]), float(target)
    while abs(outside - inside) > rel_tol * max(abs(x[i]), 1e-3):
        mid = 0.5 * (inside + outside)
        trial[i] = mid
        if _physical(base, keys, trial, angles):
            inside = mid
        else:
            outside = mid
    return inside, True


def _resolution(lo: float, hi: float) -> float:
    """How close to a side of its search range [lo, hi] the optimiser leaves a parameter it
    pushes against that side (least_squares' trust region stops ~1e-5 of the range inside a
    bound; measured up to 2e-5): closer than this counts as at the bound."""
    return 1e-4 * (hi - lo)


def _near_bound(x: float, bound: float, lo: float, hi: float) -> bool:
    return abs(x - bound) <= _resolution(lo, hi)


def search_bounds(base: Params, keys, start, angles, user: dict | None = None, rel: float = 0.3):
    """The first search box: ±``rel`` of each start value, cut at the physical edge
    (:func:`hand_problem`); ``user`` (key → (lo, hi), from ``--bounds``) replaces it."""
    why = hand_problem(with_overrides(base, dict(zip(keys, map(float, start)))), angles)
    if why:
        raise InputError(f"the starting parameters are not a hand for these runs: {why}")
    lo, hi = start * (1 - rel), start * (1 + rel)
    edge = np.zeros((len(keys), 2), bool)
    fixed = np.zeros(len(keys), bool)
    for i, k in enumerate(keys):
        if user and k in user:
            lo[i], hi[i] = map(float, user[k])
            if not lo[i] < start[i] < hi[i]:
                raise InputError(f"--bounds {k}={lo[i]:g}:{hi[i]:g} must contain the start value {start[i]:g}")
            fixed[i] = True
            continue
        lo[i], edge[i, 0] = _physical_edge(base, keys, start, i, lo[i], angles)
        hi[i], edge[i, 1] = _physical_edge(base, keys, start, i, hi[i], angles)
    return lo, hi, edge, fixed


#: finite-difference steps (relative): the search's is coarse enough to see across the whole
#: basic motions at which contact begins (the objective is flat between them at 1e-6, so a
#: fine step sees no slope and the fit stops short); the final polish's is fine, for the
#: Jacobian the intervals come from
SEARCH_DIFF_STEP, POLISH_DIFF_STEP = 1e-3, 1e-6


def _fit(keys, base, runs, s_xy, s_th, start, lo, hi, x0=None, diff_step=SEARCH_DIFF_STEP, max_nfev=None):
    from scipy.optimize import least_squares

    return least_squares(_residual_fn(keys, base, runs, s_xy, s_th), start if x0 is None else x0, bounds=(lo, hi),
                         loss="soft_l1", f_scale=1.0, x_scale=start * 0.01, diff_step=diff_step, max_nfev=max_nfev)


#: restarts around an estimate, (parameter, shift in mm): along the lengths the contact onset
#: and the band of hands depend on (the gap W_fi − d_fi, through W_fi; the finger length L)
RESTART_SHIFTS = tuple(((k, s),) for k, s in (("hand.W_fi_mm", -2.0), ("hand.W_fi_mm", -1.0), ("hand.W_fi_mm", 1.0),
                                               ("hand.W_fi_mm", 2.0), ("hand.L_mm", -3.0), ("hand.L_mm", -1.0),
                                               ("hand.L_mm", 1.0), ("hand.L_mm", 3.0))) + (
    (("hand.L_mm", 2.0), ("hand.W_fi_mm", 0.5)), (("hand.L_mm", -2.0), ("hand.W_fi_mm", -0.5)),   # along the band
    (("hand.d_fi_mm", 1.0), ("hand.W_fi_mm", 1.0)), (("hand.d_fi_mm", -1.0), ("hand.W_fi_mm", -1.0)))  # (the gap kept)


#: a restart's first look: a short descent (this many evaluations) from each shifted point;
#: the :data:`RESTART_KEPT` lowest are descended to the end (a full descent from every shift was
#: most of a fit's time at the reach edge: the edge test's 11 hands took 64 s, now 37 s, with the
#: same χ² at every estimate of the edge and range tests' 23 hands; 6 evaluations missed one)
RESTART_SCREEN_EVALS, RESTART_KEPT = 12, 2


def _restart(keys, base, runs, s_xy, s_th, start, lo, hi, res, angles):
    """The best of the fits restarted from ``res.x`` shifted by each of :data:`RESTART_SHIFTS`
    (those inside the search range that are hands), or ``res`` when none is better: the
    objective has flat steps and ridges where contact begins, so one descent can stop short
    of the best fit. Each restart is looked at by a short descent first and only the
    :data:`RESTART_KEPT` lowest go on to the end. Returns (best, evaluations)."""
    looked, evals = [], 0
    for shifts in RESTART_SHIFTS:
        if any(k not in keys for k, _ in shifts):
            continue
        x0 = res.x.copy()
        for k, s in shifts:
            x0[keys.index(k)] += s
        if not _physical(base, keys, x0, angles):
            continue
        # a hand beyond a physical edge found elsewhere: the edge moved with the others (the band)
        lo1, hi1 = np.minimum(lo, x0), np.maximum(hi, x0)
        r = _fit(keys, base, runs, s_xy, s_th, start, lo1, hi1, x0=np.clip(x0, lo1 + 1e-12, hi1 - 1e-12),
                 max_nfev=RESTART_SCREEN_EVALS)
        evals += int(r.nfev)
        looked.append((float(r.cost), len(looked), r, lo1, hi1))
    best, best_box = res, None
    for _, _, r, lo1, hi1 in sorted(looked, key=lambda c: c[:2])[:RESTART_KEPT]:
        if r.status == 0:                           # stopped by the evaluations, not converged: on to the end
            r = _fit(keys, base, runs, s_xy, s_th, start, lo1, hi1, x0=np.clip(r.x, lo1, hi1))
            evals += int(r.nfev)
        if r.cost < best.cost * (1 - 1e-9):
            best, best_box = r, (lo1, hi1)
    if best_box is not None:
        lo[:], hi[:] = best_box                     # the box it was found in (the old one, widened)
    return best, evals


def _search(keys, base, runs, start, x0, lo, hi, edge, fixed, angles, s_xy, s_th, max_expansions, restart=True):
    """The fit from ``x0`` in the box [lo, hi] (changed in place, with ``edge``: which sides are
    the physical edge): a parameter that stops at a side that is not the physical edge is
    refitted with that side moved twice as far from the start, up to ``max_expansions`` times;
    then (``restart``) restarts along the band. Returns (result, evaluations, expansions,
    restarts that improved it)."""
    n = len(keys)
    res = _fit(keys, base, runs, s_xy, s_th, start, lo, hi, x0=np.clip(x0, lo, hi))
    evals, expansions, restarts = int(res.nfev), 0, 0
    while expansions < max_expansions:
        moved = False
        for i in range(n):
            if fixed[i]:
                continue
            for side, bound in ((0, lo), (1, hi)):
                if not _near_bound(res.x[i], bound[i], lo[i], hi[i]):
                    continue
                # a side twice as far from the start; a physical edge is found again from the
                # estimate (it depends on the others: the set of hands is a band, not a box)
                new, at_edge = _physical_edge(base, keys, res.x, i, start[i] + 2 * (bound[i] - start[i]), angles)
                if edge[i, side] and abs(new - bound[i]) <= _resolution(lo[i], hi[i]):
                    continue                                # the edge has not moved
                if (side == 0 and new >= bound[i]) or (side == 1 and new <= bound[i]):
                    continue                                # (only ever outwards)
                bound[i], edge[i, side] = new, at_edge
                moved = True
        if not moved:
            if not restart:
                break
            better, e = _restart(keys, base, runs, s_xy, s_th, start, lo, hi, res, angles)
            evals += e
            if better is res or restarts >= 4:
                break
            res, restarts = better, restarts + 1       # a better fit elsewhere: its bounds looked at again
            continue
        expansions += 1
        res = _fit(keys, base, runs, s_xy, s_th, start, lo, hi, x0=np.clip(res.x, lo, hi))
        evals += int(res.nfev)
    return res, evals, expansions, restarts


def _fit_alone(keys, base, run, est, fixed, lo, hi, s_xy, s_th, max_expansions, user_bounds):
    """One run fitted alone from the pooled estimate ``est``, in that run's own physical region
    (:func:`search_bounds` for its grasp angle around ``est``; ``--bounds`` kept). Returns
    (result, evaluations, stopped by the search's box, stopped by the physical edge): per
    parameter, whether the estimate ends at a side that is not a hand's edge (the data pull it
    further: a run that does not determine it) or at the physical edge (said, not a failure)."""
    angles = [run.grasp_angle_deg]
    est_base = with_overrides(base, dict(zip(keys, map(float, est))))
    user = {k: (lo[i], hi[i]) for i, k in enumerate(keys) if fixed[i]} or user_bounds
    lo1, hi1, edge1, fixed1 = search_bounds(est_base, keys, np.asarray(est, float), angles, user)
    # the box's centre is the pooled estimate: its sides move twice as far from there
    res, evals, _, _ = _search(keys, base, [run], np.asarray(est, float), est, lo1, hi1, edge1, fixed1, angles, s_xy,
                               s_th, max_expansions, restart=False)
    stopped, physical = [], []
    for i in range(len(keys)):
        sides = [(side, b) for side, b in ((0, lo1[i]), (1, hi1[i])) if _near_bound(res.x[i], b, lo1[i], hi1[i])]
        physical.append(any(edge1[i, side] for side, _ in sides))
        stopped.append(any(not edge1[i, side] for side, _ in sides))
    return res, evals, stopped, physical


#: a start whose fingertips reach the object at the smallest grasp angle by less than this is
#: near the edge of the band of hands: the fit is started again from points spread over it
REACH_MARGIN_MM = 3.0
#: the band a hand is searched in from several starts (the range a fit promises): L, d_fi, and the
#: gap W_fi − d_fi within ±2 mm of a + W_obj/2 (the fingertips touching the object at θ = 0)
BAND = {"hand.L_mm": (60.0, 110.0), "hand.d_fi_mm": (5.0, 18.0)}
BAND_GAP_MM = 2.0
BAND_STARTS, BAND_KEPT = 16, 1


def band_starts(base: Params, keys, angles, n: int = BAND_STARTS, seed: int = 0) -> list[np.ndarray]:
    """Up to ``n`` starts spread over the band of hands (a scrambled Sobol design over L, d_fi
    and W_fi − d_fi, :data:`BAND`; ±30 % of the configured value for another key), those that
    are hands for the runs' grasp angles."""
    from scipy.stats import qmc

    h, o = base.hand, base.object
    centre_gap = h.a_mm + o.W_mm / 2
    u = qmc.Sobol(d=len(keys), scramble=True, seed=seed).random(n)
    out = []
    for row in u:
        q = dict(zip(keys, row))
        vals = {k: BAND[k][0] + q[k] * (BAND[k][1] - BAND[k][0]) if k in BAND else float(base.get(k)) * (0.7 + 0.6 * q[k])
                for k in keys if k != "hand.W_fi_mm"}
        if "hand.W_fi_mm" in q:                         # from the gap W_fi − d_fi, once d_fi is known
            vals["hand.W_fi_mm"] = (vals.get("hand.d_fi_mm", h.d_fi_mm) + centre_gap
                                    + BAND_GAP_MM * (2 * q["hand.W_fi_mm"] - 1))
        x = np.array([vals[k] for k in keys], float)
        if _physical(base, keys, x, angles):
            out.append(x)
    return out


def _coarse(run: RunData, every: int = 4) -> RunData:
    """A run with every ``every``-th of its frames: a start's search at a fraction of the work."""
    return dataclasses.replace(run, index=run.index[::every], measured=run.measured[::every])


#: the starts' first look: a short descent (this many evaluations) on every 8th frame; the
#: objective has ridges where contact begins, so a start's own cost ranks it poorly, the cost
#: a few steps down from it well
BAND_COARSE_EVERY, BAND_COARSE_EVALS = 8, 30


def _from_band(keys, base, runs, angles, res, s_xy, s_th, max_expansions):
    """The fit from the best :data:`BAND_KEPT` (one) of :func:`band_starts`, ranked by a short
    descent from each on a coarse copy of the runs, then searched on every frame in its own
    box; the best of them when it beats ``res``, else None. Returns (None or (result, lo, hi,
    edge), evaluations, starts tried)."""
    from scipy.optimize import least_squares

    fun = _residual_fn(keys, base, [_coarse(r, BAND_COARSE_EVERY) for r in runs], s_xy, s_th)
    looked, evals = [], 0
    for x in band_starts(base, keys, angles):
        r = least_squares(fun, x, bounds=(0.5 * x, 1.5 * x), loss="soft_l1", f_scale=1.0, x_scale=x * 0.01,
                          diff_step=SEARCH_DIFF_STEP, max_nfev=BAND_COARSE_EVALS)
        looked.append((float(r.cost), r.x))
        evals += int(r.nfev)
    best, tried = None, len(looked)
    for _, x in sorted(looked, key=lambda c: c[0])[:BAND_KEPT]:
        p = with_overrides(base, dict(zip(keys, map(float, x))))
        lo, hi, edge, fixed = search_bounds(p, keys, x, angles)
        r, e, _, _ = _search(keys, base, runs, x, x, lo, hi, edge, fixed, angles, s_xy, s_th, max_expansions)
        r = _fit(keys, base, runs, s_xy, s_th, x, lo, hi, x0=r.x, diff_step=POLISH_DIFF_STEP)
        evals += e + int(r.nfev)
        if r.cost < (best[0].cost if best else res.cost) * (1 - 1e-6):
            best = (r, lo, hi, edge)
    return best, evals, tried


def _jacobian_sd(res, n_params: int) -> tuple[np.ndarray, np.ndarray]:
    """Standard deviations and covariance from the (loss-weighted) Jacobian, s² from the residuals."""
    J, r = res.jac, res.fun
    s2 = float(np.sum(r * r) / max(len(r) - n_params, 1))
    try:
        cov = np.linalg.inv(J.T @ J) * s2
    except np.linalg.LinAlgError:
        return np.full(n_params, np.inf), np.full((n_params, n_params), np.nan)
    return np.sqrt(np.clip(np.diag(cov), 0, None)), cov


def fit_goodness(scaled: np.ndarray, n_params: int, s_xy_mm: float, s_theta_deg: float, n_runs: int = 3) -> dict:
    """Whether the model explains the runs: χ² of the residuals ``scaled`` by the stated noise
    (σ_xy, σ_θ: the camera's repeatability) on ν = residuals − parameters degrees of freedom.
    Noise alone gives χ²/ν ≈ 1 ± √(2/ν); the fit is said not to explain the runs when χ²/ν
    exceeds 1 by more than five of those standard deviations and by more than 0.15 (noise
    understated by ~7 %): the model, or a parameter left out of the fit, not the camera.
    ``line`` says so in one sentence, and what the intervals then are: from three runs
    (``n_runs``) they carry the model error (the between-runs spread), with fewer they are the
    Jacobian's and do not."""
    from scipy import stats

    chi2 = float(np.sum(np.square(scaled)))
    dof = max(int(scaled.size) - int(n_params), 1)
    red = chi2 / dof
    fits = red <= 1 + max(0.15, 5 * math.sqrt(2 / dof))
    noise = f"the stated noise {s_xy_mm:g} mm, {s_theta_deg:g} deg"
    line = (f"the fit explains the runs: chi2/nu = {red:.3g} with {noise}" if fits else
            f"the fit does NOT explain the runs: chi2/nu = {red:.3g} with {noise} (nu = {dof}): the model or the "
            "parameter set does not explain them (or the noise is understated); " +
            ("the intervals then carry the model error (the between-runs spread), not the camera's" if n_runs >= 3
             else f"with only {n_runs} run(s) the intervals are the Jacobian's (camera noise only) and do not carry "
                  "that model error: fit three or more runs"))
    return {"chi2": chi2, "dof": dof, "reduced": red, "p_value": float(stats.chi2.sf(chi2, dof)),
            "noise_mm": float(s_xy_mm), "noise_deg": float(s_theta_deg), "fits": bool(fits), "line": line}


def random_effects(est: np.ndarray, sd: np.ndarray) -> dict:
    """Between-run pooling of per-run estimates ``est`` with standard errors ``sd``.

    DerSimonian–Laird τ², the Hartung–Knapp variance of the mean and its t quantile on
    k − 1 degrees of freedom (for few runs), Cochran's Q with its χ² p-value and I².
    Returns {"mean", "se", "t", "tau", "Q", "I2", "p_value", "k"}.
    """
    from scipy import stats

    k = len(est)
    v = np.maximum(sd, 1e-12) ** 2
    w = 1 / v
    fe = float(np.sum(w * est) / np.sum(w))
    q = float(np.sum(w * (est - fe) ** 2))
    c = float(np.sum(w) - np.sum(w * w) / np.sum(w))
    tau2 = max(0.0, (q - (k - 1)) / c) if c > 0 else 0.0
    ws = 1 / (v + tau2)
    mu = float(np.sum(ws * est) / np.sum(ws))
    hk = float(np.sum(ws * (est - mu) ** 2) / (k - 1) / np.sum(ws))
    se = math.sqrt(max(hk, 1 / float(np.sum(ws))))        # never narrower than the fixed-effect error
    return {"mean": mu, "se": se, "t": float(stats.t.ppf(0.975, k - 1)), "tau": math.sqrt(tau2), "Q": q,
            "I2": max(0.0, (q - (k - 1)) / q) if q > 0 else 0.0, "p_value": float(stats.chi2.sf(q, k - 1)),
            "k": k}


def re_shrink(k: int, n: int) -> float:
    """How :func:`random_effects`' reported 95 % half-width t₀.₉₇₅(k−1)·se from ``k`` runs
    shrinks with ``n`` more runs like them: t₀.₉₇₅(k+n−1)/t₀.₉₇₅(k−1)·√(k/(k+n)) (se² is the
    runs' spread over their number; the t quantile's degrees of freedom grow with them). The
    one prediction of it — the adaptive loop's gain and reach, the design's model error. Checked
    against a simulation of the random-effects model (tests/test_nothing_lost.py)."""
    from scipy import stats

    if k < 2 or n < 0:
        raise ValueError(f"re_shrink: k = {k} runs (at least 2), n = {n} more (at least 0)")
    return float(stats.t.ppf(0.975, k + n - 1) / stats.t.ppf(0.975, k - 1) * math.sqrt(k / (k + n)))


def runs_for(half_now: float, k: int, target: float, most: int = 10_000) -> float:
    """The number of runs (k included) whose random-effects half-width :func:`re_shrink`
    predicts within ``target``; inf if more than ``most``."""
    if half_now <= target:
        return k
    if target <= 0:
        return math.inf
    lo, hi = k, k + 1
    while half_now * re_shrink(k, hi - k) > target:     # doubling, then bisection (re_shrink decreases in n)
        lo, hi = hi, 2 * hi
        if hi > most:
            return math.inf
    while hi - lo > 1:
        mid = (lo + hi) // 2
        lo, hi = (mid, hi) if half_now * re_shrink(k, mid - k) > target else (lo, mid)
    return hi


def identify(runs: list[RunData], keys: list[str], base: Params, s_xy_mm: float = 0.1, s_theta_deg: float = 0.2,
             bootstrap: int = 30, seed: int = 0, excluded: dict | None = None,
             determined_within: float = 0.1, profile: bool = True, bounds: dict | None = None,
             max_expansions: int = 12, band: bool = True) -> FitResult:
    """Fit ``keys`` (dotted parameter names) to the runs; see the module docstring.

    ``determined_within``: a parameter whose between-run 95 % half-width exceeds this
    fraction of its value is reported not determined.

    The search starts in ±30 % of the configured values, cut where the geometry stops being
    a hand (:func:`hand_problem`). A parameter that stops at a side of the box that is not
    that physical edge is refitted with that side moved twice as far from the start, up to
    ``max_expansions`` times, so a hand far from the configured one is found, not the box's
    edge. ``bounds`` (key → (lo, hi), the CLI's ``--bounds``) fixes a parameter's box.
    ``band``: where the start is near the reach edge of the smallest grasp angle
    (:data:`REACH_MARGIN_MM`) or the fit stops with χ² far above ν, start again from points
    spread over the band of hands (:func:`band_starts`) and keep the best; ``extra["starts"]``
    says how many were searched. Each run fitted alone searches its own physical region.

    The stages: the pooled fit (:func:`_pooled_fit`), what its Jacobian says
    (:func:`_diagnostics`), the runs fitted alone and compared (:func:`_between_runs`), the
    profiles of what is not determined (:func:`_profiles`), the bootstrap over runs
    (:func:`_bootstrap`) and the residual per run.
    """
    import time

    for k in keys:
        if k in NOT_IDENTIFIABLE:
            raise InputError(f"{k} is not identifiable from kinematics: {NOT_IDENTIFIABLE[k]}")
    if not runs:
        raise InputError("no run left to fit")
    t0 = time.perf_counter()
    fit = _pooled_fit(runs, keys, base, s_xy_mm, s_theta_deg, bounds, max_expansions, band)
    est = fit.res.x
    sd, corr, sv, flags = _diagnostics(fit.res, keys, fit.goodness)
    at_edge = _at_edge(keys, est, fit.lo, fit.hi, fit.fixed)
    ci_j = {k: (float(est[i] - Z95 * sd[i]), float(est[i] + Z95 * sd[i])) for i, k in enumerate(keys)}
    runs_alone = _between_runs(runs, keys, base, est, sd, fit, s_xy_mm, s_theta_deg, max_expansions, bounds,
                               determined_within)
    ci, not_determined = runs_alone.ci, runs_alone.not_determined
    if len(runs) < 3:
        flags.append(f"only {len(runs)} run(s): the interval is the Jacobian's (camera noise only) and does not "
                     "include the model error; fit three or more runs to measure it")
    not_determined.update(at_edge)
    flags.extend(not_determined.values())
    evals = fit.evaluations + runs_alone.evaluations

    # a parameter left free by the data makes the others uncertain too: refit them with it
    # fixed at each end of its interval (within the search range) and widen their intervals
    profiled = {}
    free = [k for k in keys if k not in not_determined]
    if profile and free and not_determined:
        profiled, e = _profiles(runs, keys, free, list(not_determined), base, est, ci, fit.lo, fit.hi, fit.angles,
                                s_xy_mm, s_theta_deg, determined_within)
        evals += e
    ci_b, e = _bootstrap(runs, keys, base, s_xy_mm, s_theta_deg, fit, bootstrap, seed)
    evals += e
    return FitResult(
        keys=list(keys), start={k: float(v) for k, v in zip(keys, fit.start)},
        estimate={k: float(v) for k, v in zip(keys, est)}, ci=ci, ci_jacobian=ci_j, ci_bootstrap=ci_b,
        correlation=corr.tolist(), singular_values=sv.tolist(), not_separable=flags, not_determined=not_determined,
        per_run=runs_alone.per_run, between_runs=runs_alone.between, profiled=profiled,
        bounds={k: (float(a), float(b)) for k, a, b in zip(keys, fit.lo, fit.hi)},
        residual_rms=_residual_rms(runs, keys, base, est),
        excluded=dict(excluded or {}), not_identifiable=dict(NOT_IDENTIFIABLE), cost=float(fit.res.cost),
        evaluations=evals, seconds=time.perf_counter() - t0,
        extra={"bound_expansions": fit.expansions, "restarts_improved": fit.restarts, "starts": fit.starts,
               # a run fitted alone that ends at the edge of what is a hand for it: said, not a failure
               "alone_at_physical_edge": runs_alone.at_physical_edge},
        goodness=fit.goodness, runs={r.name: run_protocol_record(r) for r in runs})


@dataclass
class _Pooled:
    """The pooled fit and the box it was found in."""
    res: object                  # scipy's OptimizeResult at the estimate (polished)
    start: np.ndarray
    lo: np.ndarray
    hi: np.ndarray
    edge: np.ndarray             # (n, 2): which sides of the box are the physical edge
    fixed: np.ndarray            # which parameters have a user's --bounds
    angles: list
    goodness: dict
    evaluations: int
    expansions: int
    restarts: int
    starts: int


def _pooled_fit(runs, keys, base, s_xy_mm, s_theta_deg, bounds, max_expansions, band) -> _Pooled:
    """The fit of every run together from the configured start, polished; started again from
    the band of hands when the start is near the reach edge or the fit does not explain the runs."""
    start = np.array([base.get(k) for k in keys], float)
    angles = sorted({r.grasp_angle_deg for r in runs})
    lo, hi, edge, fixed = search_bounds(base, keys, start, angles, bounds)
    n = len(keys)
    res, evals, expansions, restarts = _search(keys, base, runs, start, start, lo, hi, edge, fixed, angles, s_xy_mm,
                                               s_theta_deg, max_expansions)
    res = _fit(keys, base, runs, s_xy_mm, s_theta_deg, start, lo, hi, x0=res.x, diff_step=POLISH_DIFF_STEP)
    evals += int(res.nfev)
    starts = 1
    goodness = fit_goodness(res.fun, n, s_xy_mm, s_theta_deg, n_runs=len(runs))    # res.fun: the residuals at est, before the loss
    near_edge = reach_margin_mm(base, angles[0]) < REACH_MARGIN_MM
    if band and not fixed.any() and (near_edge or not goodness["fits"]):
        better, e, tried = _from_band(keys, base, runs, angles, res, s_xy_mm, s_theta_deg, max_expansions)
        evals += e
        starts += tried
        if better is not None:
            res, lo, hi, edge = better
            goodness = fit_goodness(res.fun, n, s_xy_mm, s_theta_deg, n_runs=len(runs))
    return _Pooled(res, start, lo, hi, edge, fixed, angles, goodness, evals, expansions, restarts, starts)


def _diagnostics(res, keys, goodness) -> tuple[np.ndarray, np.ndarray, np.ndarray, list]:
    """What the Jacobian at the estimate says: standard deviations, correlations, singular values
    of the relative sensitivities, and the flags (the fit not explaining the runs first, a rank
    deficiency, pairs correlated beyond 0.95)."""
    n = len(keys)
    est = res.x
    sd, cov = _jacobian_sd(res, n)
    with np.errstate(invalid="ignore", divide="ignore"):     # a perfect fit: sd = 0, correlation undefined
        corr = cov / np.outer(sd, sd) if np.isfinite(sd).all() else cov
    # scale columns by the parameter values: singular values of relative sensitivities
    sv = np.linalg.svd(res.jac * est[None, :], compute_uv=False)
    flags = [goodness["line"]] if not goodness["fits"] else []
    if sv[-1] < 1e-6 * sv[0]:
        flags.append(f"the Jacobian is rank deficient (singular values {', '.join(f'{v:.3g}' for v in sv)}): "
                     "the protocol does not separate the parameters")
    for i in range(n):
        for j in range(i + 1, n):
            if np.isfinite(corr[i, j]) and abs(corr[i, j]) > 0.95:
                flags.append(f"{keys[i]} and {keys[j]} are correlated {corr[i, j]:+.3f}: only a combination "
                             "of them is determined; their intervals are not to be read separately")
    return sd, corr, sv, flags


def _at_edge(keys, est, lo, hi, fixed) -> dict:
    """Each parameter within the optimiser's resolution of a side of its box it did not choose:
    not a determination (key → reason)."""
    out = {}
    for i, k in enumerate(keys):
        if _near_bound(est[i], lo[i], lo[i], hi[i]) or _near_bound(est[i], hi[i], lo[i], hi[i]):
            why = ("the --bounds given" if fixed[i] else "the edge of what makes a hand (a length reaching zero, "
                   "the fingertips missing the object or squeezed past their rim)")
            out[k] = (f"{k} stopped at the search bound ({est[i]:.4g}; range {lo[i]:.4g} .. {hi[i]:.4g}, "
                      f"{why}): the data pull it further, or compensate another parameter; not a determination")
    return out


@dataclass
class _RunsAlone:
    per_run: dict                # run -> {key: estimate when fitted alone}
    ci: dict                     # the interval to report: the Jacobian's, widened by the runs' spread
    between: dict                # key -> random-effects summary
    not_determined: dict         # key -> reason
    at_physical_edge: dict       # run -> {key: value} where its fit ends at the edge of a hand for it
    evaluations: int


def _between_runs(runs, keys, base, est, sd, fit: _Pooled, s_xy_mm, s_theta_deg, max_expansions, bounds,
                  determined_within) -> _RunsAlone:
    """Each run fitted alone, in its own physical region (the band where its geometry is a hand,
    found again from the pooled estimate, not the pooled fit's box, whose edge would stop it
    where its data do not), and the runs compared by random effects: the interval widened to
    their spread, a parameter not determined where they disagree beyond ``determined_within``
    or a run's fit is stopped by the data (with three runs or more)."""
    n = len(keys)
    per_run, per_sd, data_edge, physical_edge, evals = {}, [], {}, {}, 0
    for run in runs:
        r1, e, stopped, physical = _fit_alone(keys, base, run, est, fit.fixed, fit.lo, fit.hi, s_xy_mm, s_theta_deg,
                                              max_expansions, bounds)
        evals += e
        per_run[run.name] = {k: float(v) for k, v in zip(keys, r1.x)}
        per_sd.append(_jacobian_sd(r1, n)[0])
        data_edge[run.name], physical_edge[run.name] = stopped, physical
    ci = {k: (float(est[i] - Z95 * sd[i]), float(est[i] + Z95 * sd[i])) for i, k in enumerate(keys)}
    between, not_determined = {}, {}
    if len(runs) >= 3:
        P, S = np.array([[v[k] for k in keys] for v in per_run.values()]), np.array(per_sd)
        for i, k in enumerate(keys):
            re_ = random_effects(P[:, i], S[:, i])
            between[k] = {x: re_[x] for x in ("tau", "Q", "I2", "p_value", "k")}
            half = max(re_["t"] * re_["se"], Z95 * sd[i])
            ci[k] = (float(est[i] - half), float(est[i] + half))
            bound_runs = [name for name in per_run if data_edge[name][i]]
            why = None
            if bound_runs:
                why = (f"fitted alone, {', '.join(bound_runs)} stop{'s' if len(bound_runs) == 1 else ''} at the "
                       f"search bound (the data pull it further than the search went)")
            elif half > determined_within * abs(est[i]):
                why = f"the 95 % interval (±{half:.3g}) is wider than {determined_within:.0%} of the value"
            if why:
                not_determined[k] = (f"{k} is not determined by these runs: {why}; the runs alone give "
                                     f"{P[:, i].min():.4g} .. {P[:, i].max():.4g} (I² = {re_['I2']:.0%}), so the "
                                     "model error, not the camera, decides it")
    at_physical = {name: {k: per_run[name][k] for k, at in zip(keys, flags_) if at}
                   for name, flags_ in physical_edge.items() if any(flags_)}
    return _RunsAlone(per_run, ci, between, not_determined, at_physical, evals)


def _bootstrap(runs, keys, base, s_xy_mm, s_theta_deg, fit: _Pooled, draws: int, seed: int):
    """The 95 % percentile interval of the fits to ``draws`` resamplings of the runs (None with
    fewer than three runs or none asked). Returns (key → (lo, hi) or None, evaluations)."""
    if not draws or len(runs) < 3:
        return None, 0
    rng = np.random.default_rng(seed)
    out, evals = [], 0
    for _ in range(draws):
        pick = [runs[i] for i in rng.integers(0, len(runs), len(runs))]
        rb = _fit(keys, base, pick, s_xy_mm, s_theta_deg, fit.start, fit.lo, fit.hi, x0=fit.res.x)
        out.append(rb.x)
        evals += int(rb.nfev)
    d = np.array(out)
    return {k: (float(np.percentile(d[:, i], 2.5)), float(np.percentile(d[:, i], 97.5)))
            for i, k in enumerate(keys)}, evals


def _residual_rms(runs, keys, base, est) -> dict:
    """The RMS of each run's residual at the estimate (mm, mm, deg)."""
    p_est = with_overrides(base, dict(zip(keys, map(float, est))))
    rms = {}
    for run in runs:
        e = _simulate(p_est, run) - run.measured
        rms[run.name] = {c: float(np.sqrt(np.mean(e[:, j] ** 2)))
                         for j, c in enumerate(("x_mm", "y_mm", "theta_obj_deg"))}
    return rms


def _profiles(runs, keys, free, loose, base, est, ci, lo, hi, angles, s_xy_mm, s_theta_deg, determined_within):
    """Refit the ``free`` parameters with each not-determined one fixed at each end of its
    interval (within the search range), widening ``ci`` of the free ones in place. A profile
    starts from the estimate (the free parameters at theirs) and ends at the physical edge: an
    end that is not a hand for the runs (with the others at the estimate) is moved back to the
    farthest value that is, and ``edge`` says so. Returns (profiled, evaluations)."""
    at = {k: float(est[keys.index(k)]) for k in keys}
    est_base = with_overrides(base, at)
    profiled, evals = {}, 0
    for j in loose:
        i = keys.index(j)
        ends, edges, estimates = [], [], []
        for v in (float(max(ci[j][0], lo[i])), float(min(ci[j][1], hi[i]))):
            v_hand, stopped = _physical_edge(base, keys, np.array([at[k] for k in keys]), i, v, angles)
            ends.append(v_hand)
            edges.append(bool(stopped))
            sub = identify(runs, free, with_overrides(est_base, {j: v_hand}), s_xy_mm, s_theta_deg, bootstrap=0,
                           determined_within=determined_within, profile=False, band=False)
            evals += sub.evaluations
            estimates.append(sub.estimate)
            for k in free:
                ci[k] = (min(ci[k][0], sub.ci[k][0]), max(ci[k][1], sub.ci[k][1]))
        profiled[j] = {"fixed_at": ends, "estimates": estimates, "edge": edges}
        if any(edges):
            profiled[j]["note"] = (f"the profile of {j} stops at the edge of what is a hand for these runs "
                                   f"({', '.join(f'{v:.4g}' for v, e in zip(ends, edges) if e)}), inside its interval")
    return profiled, evals


def run_protocol_record(run: RunData) -> dict:
    """What a fitted run was: its grasp angle, basic motion and frame spacing (the median gap
    between its usable frames, in basic motions) and frame count — what ``lmee design`` designs
    more runs like."""
    gaps = np.diff(np.asarray(run.index))
    gaps = gaps[gaps > 0]
    return {"grasp_angle_deg": float(run.grasp_angle_deg), "protocol_step_deg": float(run.step_deg),
            "frame_every_steps": int(np.median(gaps)) if gaps.size else None, "frames": int(len(run.index))}


# ----------------------------------------------------------------------------- sensitivity


def end_point_metrics(params: Params, angles, step_deg: float = 0.1) -> tuple[float, float]:
    """(mean |x| of the manipulation end points, largest spread of one end across angles) in mm,
    from the LMEE simulation — the two numbers of the paper's claim
    (:func:`lmee.analysis.endpoints.end_point_numbers`)."""
    from lmee.analysis.endpoints import end_point_numbers, simulated_end_points

    return end_point_numbers(simulated_end_points(params, angles, step_deg))


def calibrate_finger_length(params: Params, target_mm: float = PAPER_END_POINT_MM,
                            grasp_angles_deg=PAPER_GRASP_ANGLES_DEG,
                            step_deg: float = 0.1, bounds_mm: tuple[float, float] = (40.0, 200.0)) -> float:
    """The finger length L for which the simulated manipulation end points average
    ``target_mm`` in |x| (:func:`end_point_metrics`, the paper's §VI-C / Fig. 9 number);
    only ``hand.L_mm`` is varied."""
    from scipy import optimize

    def miss(L):
        return end_point_metrics(with_overrides(params, {"hand.L_mm": L}), grasp_angles_deg, step_deg)[0] - target_mm

    return float(optimize.brentq(miss, *bounds_mm, xtol=1e-6))


def _sweep_one(args):
    base, key, values, angles, step = args
    out = []
    for v in values:
        p = with_overrides(base, {key: float(v)})
        out.append((key, float(v), *end_point_metrics(p, angles, step)))
    return out


def sensitivity(base: Params, keys: list[str], rel_range: float = 0.1, points: int = 250,
                angles=PAPER_GRASP_ANGLES_DEG, step_deg: float = 0.1, workers: int = 2) -> pd.DataFrame:
    """Sweep each parameter over ±rel_range of its value: the claim's two numbers at each point.

    Columns: key, value, mean_abs_x_mm, spread_mm. Parameters are swept in parallel processes.
    """
    jobs = []
    for k in keys:
        v0 = base.get(k)
        jobs.append((base, k, np.linspace(v0 * (1 - rel_range), v0 * (1 + rel_range), points), tuple(angles),
                     step_deg))
    rows = []
    if workers > 1 and len(jobs) > 1:
        from concurrent.futures import ProcessPoolExecutor
        with ProcessPoolExecutor(max_workers=workers) as ex:
            for part in ex.map(_sweep_one, jobs):
                rows.extend(part)
    else:
        for j in jobs:
            rows.extend(_sweep_one(j))
    return pd.DataFrame(rows, columns=["key", "value", "mean_abs_x_mm", "spread_mm"])


def sensitivity_slopes(table: pd.DataFrame, base: Params) -> pd.DataFrame:
    """Per parameter: d(mean |x|)/dp and d(spread)/dp (linear fit over the sweep), and the
    changes at the two ends of the range (for the tornado plot)."""
    rows = []
    for k, g in table.groupby("key", sort=False):
        v = g["value"].to_numpy()
        a = np.polyfit(v, g["mean_abs_x_mm"].to_numpy(), 1)[0]
        s = g["spread_mm"].to_numpy()
        b = np.polyfit(v, s, 1)[0] if np.isfinite(s).all() else math.nan
        mid = float(end_point_metrics_at(g, base.get(k)))
        rows.append({"key": k, "value": base.get(k), "d_mean_abs_x_per_unit": float(a), "d_spread_per_unit": float(b),
                     "low": float(g["mean_abs_x_mm"].iloc[0] - mid), "high": float(g["mean_abs_x_mm"].iloc[-1] - mid)})
    return pd.DataFrame(rows)


def end_point_metrics_at(g: pd.DataFrame, v0: float) -> float:
    return float(np.interp(v0, g["value"].to_numpy(), g["mean_abs_x_mm"].to_numpy()))


# ----------------------------------------------------------------------------- the claim's survival


@dataclass(frozen=True)
class ClaimSurvival:
    end_point_mm: float          # the LMEE mean |x| of the manipulation ends with the fitted hand
    delta_mm: float              # its 95 % half-width from the parameters' uncertainty
    target_mm: float             # the paper's value
    tolerance_mm: float
    survives: bool
    half_widths: dict            # key -> the parameter's 95 % half-width used
    slopes: dict                 # key -> d(mean |x|)/d(parameter)


def claim_survival(fit: dict, slopes: dict, end_point_mm: float, target_mm: float,
                   tolerance_mm: float) -> ClaimSurvival:
    """Does the claim hold whatever the hand's geometry within the fit's uncertainty?

    Linear propagation: δ² = Σᵢⱼ gᵢ hᵢ Rᵢⱼ gⱼ hⱼ with gᵢ the slope of the end point's mean
    |x| with parameter i (the sensitivity sweep), hᵢ the parameter's 95 % half-width and R
    the fit's correlation matrix (``fit["correlation"]``, in ``fit["keys"]`` order). A
    parameter the runs do not determine counts with half its whole search range and no
    correlation (its interval is not the Jacobian's). It survives when
    |end point − target| + δ ≤ tolerance.

    ``fit`` is :meth:`FitResult.as_dict`; ``slopes`` maps key → slope (missing: 0).
    """
    keys = list(fit["keys"])
    undetermined = fit.get("not_determined", {})
    h = np.array([0.5 * ((fit["bounds"] if k in undetermined else fit["ci"])[k][1]
                         - (fit["bounds"] if k in undetermined else fit["ci"])[k][0]) for k in keys])
    g = np.array([float(slopes.get(k, 0.0)) for k in keys])
    R = np.array(fit.get("correlation") or np.eye(len(keys)), dtype=float).reshape(len(keys), len(keys))
    R = np.where(np.isfinite(R), R, 0.0)
    for i, k in enumerate(keys):
        if k in undetermined:
            R[i, :] = R[:, i] = 0.0
        R[i, i] = 1.0
    gh = g * h
    delta = float(math.sqrt(max(float(gh @ R @ gh), 0.0)))
    survives = bool(abs(end_point_mm - target_mm) + delta <= tolerance_mm)
    return ClaimSurvival(float(end_point_mm), delta, float(target_mm), float(tolerance_mm), survives,
                         dict(zip(keys, h.tolist())), dict(zip(keys, g.tolist())))
