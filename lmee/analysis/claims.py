"""Every claim of the paper judged from the data (§VI-C, Fig. 9, the Appendix).

One measure per claim, computed for the experiment (the runs' pose tables) and for the
simulation (LMEE at the same grasp angles), a tolerance or test stated with it, and one of
three verdicts: :data:`HOLDS`, :data:`FAILS` or :data:`UNJUDGED` (with the reason). Pure
functions on the same tables as :mod:`lmee.analysis.endpoints`: pose tables (one row per
camera frame, ``ok`` marks the usable ones) and simulation tables (one row per basic
motion), both relative to the start (mm, deg). Every frame is compared with the simulated
basic motion that has the same joint angles within its operation and cycle.

The tolerances come from two numbers. ``repeatability`` is what the rig repeats: the
pooled SD of one side's manipulation end points within a run over the three cycles
(:func:`repeatability`, the ±28 mm verdict's own). ``floor_mm`` is the paper's "about"
(1 mm of its 28 mm, 3.6 %) for claims of agreement; ``resolution_mm`` the smallest
difference a claim of "more than" is judged on (half a pixel of a camera like the paper's).
A tolerance is the larger of its floor and ``k_sigma`` repeatabilities.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

import numpy as np
import pandas as pd

from lmee.analysis.endpoints import ClaimVerdict, repeatability
from lmee.protocol import nearest_motion

__all__ = ["HOLDS", "FAILS", "UNJUDGED", "Judgement", "matched_motions", "sink_claim",
           "path_claim", "sweep_shape", "s_shape_claim", "end_point_claim", "appendix_claim", "judge_claims",
           "claims_document", "claims_table_markdown"]

HOLDS, FAILS, UNJUDGED = "holds", "does not hold", "cannot be judged"
#: the manipulation operations (Op 5 is the repetition of 3–4)
MANIPULATION_OPS = (2, 3, 4, 6)
#: fewest usable frames a sweep needs for its cubic fit (four coefficients and their errors)
MIN_SWEEP_FRAMES = 8


@dataclass(frozen=True)
class Judgement:
    """One claim judged. ``experiment`` and ``simulation`` hold the measure's numbers
    (summaries first, then per grasp angle or run); ``tolerance`` is in ``unit``."""

    number: int
    key: str
    claim: str
    source: str
    measure: str
    test: str
    tolerance: float
    unit: str
    verdict: str
    reason: str
    experiment: dict = field(default_factory=dict)
    simulation: dict = field(default_factory=dict)
    data: dict = field(default_factory=dict)

    def as_dict(self) -> dict:
        return _plain(asdict(self))


def _plain(v):
    """JSON-ready: numpy scalars as Python numbers, NaN as None (strict JSON), keys as strings."""
    if isinstance(v, dict):
        return {str(k): _plain(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_plain(x) for x in v]
    if isinstance(v, np.bool_):
        return bool(v)
    if isinstance(v, np.generic):
        v = v.item()
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v


def _tolerance(floor: float, k_sigma: float, sigma: float) -> float:
    return max(floor, k_sigma * sigma) if math.isfinite(sigma) else floor


def matched_motions(pose: pd.DataFrame, sim: pd.DataFrame, ops) -> tuple[pd.DataFrame, np.ndarray]:
    """The usable frames of ``pose`` in operations ``ops`` and, for each, the index (row of
    ``sim``) of the simulated basic motion with the nearest joint angles in the same
    operation and cycle. Frames of an (op, cycle) the simulation lacks are left out."""
    p = pose[pose["ok"].astype(bool) & pose["op"].isin(ops)]
    sop, scyc = sim["op"].to_numpy(), sim["cycle"].to_numpy()
    sj = sim[["theta_r_deg", "theta_l_deg"]].to_numpy()
    keep, idx = [], []
    for (op, cyc), e in p.groupby(["op", "cycle"], sort=False):
        cand = np.flatnonzero((sop == op) & (scyc == cyc))
        if cand.size:
            keep.append(e)
            idx.append(cand[nearest_motion(e[["theta_r_deg", "theta_l_deg"]].to_numpy(), sj[cand])[0]])
    if not keep:
        return p.iloc[:0], np.zeros(0, int)
    return pd.concat(keep), np.concatenate(idx)


def _grasp_end(pose: pd.DataFrame, sim: pd.DataFrame):
    """The last usable frame of Operation 1 and its simulated motion's index (None without one)."""
    p, idx = matched_motions(pose, sim, (1,))
    if p.empty:
        return None, None
    return p.iloc[-1], int(idx[-1])


def _range(values, fmt: str = ".2f") -> str:
    """'lo–hi' of the finite values in ``fmt`` ('lo to hi' when lo < 0; one number when they round alike)."""
    v = [x for x in values if math.isfinite(x)]
    if not v:
        return "—"
    lo, hi = format(min(v), fmt), format(max(v), fmt)
    if lo == hi:
        return lo
    return f"{lo} to {hi}" if min(v) < 0 else f"{lo}–{hi}"


# ---- 1. the sink during grasping -----------------------------------------------------------

def sink_claim(poses: dict, sims: dict, angles: dict, sigma_mm: float, k_sigma: float = 4.0,
               resolution_mm: float = 0.1) -> Judgement:
    """Claim 1: during grasping the object "goes downward largely" in the experiment, more
    than in the simulation (the contact areas' friction). Measure: the sink, −y at the last
    frame of Operation 1, per run and LMEE's at the same joint angles; per grasp angle the
    runs' mean and SD. Holds when at every grasp angle the experiment sinks, and sinks more
    than LMEE, by more than the tolerance max(resolution, k·σ) — σ the larger of the rig's
    repeatability in y and the runs' SD at that angle."""
    exp, sim, excess, per_run = {}, {}, {}, {}
    for run, pose in poses.items():
        g = angles[run]
        row, i = _grasp_end(pose, sims[g])
        if row is not None:
            per_run[run] = float(-row["y_mm"])
            sim[g] = float(-sims[g]["y_mm"].iloc[i])
    by_angle: dict[float, list[float]] = {}
    for run, s in per_run.items():
        by_angle.setdefault(angles[run], []).append(s)
    sig = sigma_mm if math.isfinite(sigma_mm) else 0.0
    tol_by_angle = {}
    for g, v in sorted(by_angle.items()):
        sd = float(np.std(v, ddof=1)) if len(v) > 1 else math.nan
        exp[g] = {"sink_mm": float(np.mean(v)), "sd_mm": sd, "runs": len(v)}
        excess[g] = exp[g]["sink_mm"] - sim[g]
        tol_by_angle[g] = _tolerance(resolution_mm, k_sigma, max(sig, sd if math.isfinite(sd) else 0.0))
    tol = max(tol_by_angle.values()) if tol_by_angle else _tolerance(resolution_mm, k_sigma, sigma_mm)
    base = dict(number=1, key="sink", claim="during grasping the object goes downward largely in the experiment, "
                "more than in the simulation, because the contact areas' friction makes it follow the fingertips' "
                "large deformation", source="§VI-C, Fig. 8 (left)",
                measure="the sink −y at the end of Operation 1 (experiment: each run's last usable frame; LMEE at the "
                        "same joint angles); its excess over LMEE's",
                test="the experiment sinks, and by more than LMEE, by more than max(resolution, k·σ) at every grasp angle",
                tolerance=tol, unit="mm", data={"runs": sorted(per_run), "grasp_angles_deg": sorted(by_angle)})
    if not exp:
        return Judgement(**base, verdict=UNJUDGED, reason="no run has a usable frame in Operation 1")
    short = [g for g in exp if not (exp[g]["sink_mm"] > tol_by_angle[g] and excess[g] > tol_by_angle[g])]
    exp_doc = {"sink_mm": _by_angle({g: e["sink_mm"] for g, e in exp.items()}),
               "sd_across_runs_mm": _by_angle({g: e["sd_mm"] for g, e in exp.items()}),
               "excess_over_lmee_mm": _by_angle(excess), "repeatability_y_mm": sigma_mm}
    sim_doc = {"sink_mm": _by_angle(sim)}
    ratio = [exp[g]["sink_mm"] / sim[g] for g in exp if sim[g] > 0]
    nums = (f"the experiment sinks {_range([e['sink_mm'] for e in exp.values()])} mm, LMEE "
            f"{_range(list(sim.values()))} mm (excess {_range(list(excess.values()))} mm"
            + (f", {_range(ratio)}× LMEE's" if ratio else "") + ")")
    if not short:
        return Judgement(**base, verdict=HOLDS, experiment=exp_doc, simulation=sim_doc,
                         reason=f"{nums}: more than LMEE by more than {tol:.2f} mm at each of the {len(exp)} grasp angles")
    return Judgement(**base, verdict=FAILS, experiment=exp_doc, simulation=sim_doc,
                     reason=f"{nums}: not more than LMEE by {tol:.2f} mm at " + ", ".join(f"{g:g}" for g in short)
                            + " deg")


def _by_angle(d: dict) -> dict:
    return {f"{float(g):g}": float(v) for g, v in sorted(d.items())}


# ---- 2. the manipulation paths agree ---------------------------------------------------------

def path_claim(poses: dict, sims: dict, angles: dict, sigma_mm: float, k_sigma: float = 4.0,
               floor_mm: float = 1.0) -> Judgement:
    """Claim 2: in the manipulating motion simulation and experiment "are identical". Measure:
    over Operations 2, 3, 4 and 6, x and y of every usable frame against LMEE's at the same
    joint angles, both taken from their own pose at the end of Operation 1 (the sink is
    claim 1's); RMS and max |difference| per run. Holds when the largest |difference| of
    every run is within max(floor, k·σ): the paper's "about" at its figure's resolution, or
    what the rig repeats if that is coarser."""
    per_run = {}
    for run, pose in poses.items():
        sim = sims[angles[run]]
        row, i0 = _grasp_end(pose, sim)
        p, idx = matched_motions(pose, sim, MANIPULATION_OPS)
        if row is None or p.empty:
            continue
        d = {}
        for c in ("x_mm", "y_mm"):
            e = p[c].to_numpy() - float(row[c])
            s = sim[c].to_numpy()[idx] - float(sim[c].iloc[i0])
            diff = s - e
            d[f"rms_{c}"] = float(np.sqrt(np.mean(diff * diff)))
            d[f"max_{c}"] = float(np.abs(diff).max())
        d["frames"] = int(len(p))
        per_run[run] = d
    tol = _tolerance(floor_mm, k_sigma, sigma_mm)
    base = dict(number=2, key="manipulation_paths", claim="in the manipulating motion simulation and experiment are "
                "identical to each other", source="§VI-C, Fig. 8 (left)",
                measure="x, y over Operations 2, 3, 4 and 6 against LMEE at the same joint angles, both from their pose "
                        "at the end of Operation 1: RMS and max |LMEE − experiment| per run",
                test="every run's max |difference| in x and y within max(floor, k·σ)", tolerance=tol, unit="mm",
                data={"runs": sorted(per_run), "grasp_angles_deg": sorted({angles[r] for r in per_run})})
    if not per_run:
        return Judgement(**base, verdict=UNJUDGED, reason="no run has usable frames in the manipulation operations "
                                                          "and at the end of Operation 1")
    worst = max(max(d["max_x_mm"], d["max_y_mm"]) for d in per_run.values())
    rms = [max(d["rms_x_mm"], d["rms_y_mm"]) for d in per_run.values()]
    exp_doc = {"max_abs_difference_mm": worst, "rms_difference_mm": _range(rms), "per_run": per_run,
               "repeatability_mm": sigma_mm}
    nums = f"RMS {_range(rms)} mm, at most {worst:.2f} mm over {len(per_run)} runs"
    off = [r for r, d in per_run.items() if max(d["max_x_mm"], d["max_y_mm"]) > tol]
    if not off:
        return Judgement(**base, verdict=HOLDS, experiment=exp_doc, reason=f"{nums}, within {tol:.2f} mm")
    return Judgement(**base, verdict=FAILS, experiment=exp_doc,
                     reason=f"{nums}: beyond {tol:.2f} mm in {len(off)} of {len(per_run)} runs ({', '.join(sorted(off))})")


# ---- 3. the S-shaped orientation --------------------------------------------------------------

def sweep_shape(x, theta) -> dict:
    """θ against x over one manipulation sweep, fitted by θ = θ₀ + b₁u + b₂u² + b₃u³ with
    u = x − x_c (x_c the middle of the sweep's x range, so the inflection of an S is at u = 0;
    the even term takes up an asymmetry, which is not the S).

    Returns b1, b3 and b3's standard error (ordinary least squares), h (half the x range),
    ``s_deg`` = −sign(b₁)·b₃·h³ — how far the ends fall back from the straight line through
    the middle (positive: flatter towards the ends, an S; negative: steeper, curving the
    other way) — with its standard error, and ``half_range_deg`` = |b₁h + b₃h³|."""
    x, theta = np.asarray(x, float), np.asarray(theta, float)
    xc = 0.5 * (x.max() + x.min())
    h = 0.5 * (x.max() - x.min())
    u = (x - xc) / h                                   # scaled for conditioning; b's in deg per mm^k
    a = np.c_[np.ones_like(u), u, u * u, u ** 3]       # the even term takes an asymmetry, not the S
    coef, *_ = np.linalg.lstsq(a, theta, rcond=None)
    resid = theta - a @ coef
    dof = len(x) - a.shape[1]
    s2 = float(resid @ resid) / dof if dof > 0 else math.nan
    cov = s2 * np.linalg.inv(a.T @ a)
    b1s, b3s, b3s_se = coef[1], coef[3], math.sqrt(max(cov[3, 3], 0.0))
    sign = 1.0 if b1s >= 0 else -1.0
    return {"b1_deg_per_mm": float(b1s / h), "b3_deg_per_mm3": float(b3s / h ** 3), "b3_se": float(b3s_se / h ** 3),
            "h_mm": float(h), "s_deg": float(-sign * b3s), "s_se_deg": float(b3s_se),
            "half_range_deg": float(abs(b1s + b3s)), "frames": int(len(x))}


def _sweeps(table: pd.DataFrame):
    """(op, cycle) → rows of one manipulation sweep (Operations 3 and 4: from end to end)."""
    return {(int(o), int(c)): g for (o, c), g in table[table["op"].isin((3, 4))].groupby(["op", "cycle"])}


def _shape_of(table: pd.DataFrame) -> dict | None:
    """The S of one run (or one simulation): each sweep's :func:`sweep_shape`, their mean
    ``s_deg``, its 95 % half-width (the larger of the sweeps' spread and their fits' errors)
    and the mean half-range. None when no sweep has enough frames."""
    fits = [sweep_shape(g["x_mm"], g["theta_obj_deg"]) for g in _sweeps(table).values() if len(g) >= MIN_SWEEP_FRAMES]
    if not fits:
        return None
    s = np.array([f["s_deg"] for f in fits])
    se = np.array([f["s_se_deg"] for f in fits])
    n = len(s)
    spread = float(np.std(s, ddof=1)) / math.sqrt(n) if n > 1 else 0.0
    fit_err = float(np.sqrt(np.mean(se * se))) / math.sqrt(n)
    from scipy.special import stdtrit          # Student's t quantile (scipy.stats costs 1 s to import)
    half95 = float(stdtrit(max(n - 1, 1), 0.975)) * max(spread, fit_err)
    return {"s_deg": float(s.mean()), "s_half95_deg": half95, "half_range_deg": float(np.mean([f["half_range_deg"] for f in fits])),
            "b3_deg_per_mm3": float(np.mean([f["b3_deg_per_mm3"] for f in fits])),
            "b1_deg_per_mm": float(np.mean([f["b1_deg_per_mm"] for f in fits])), "sweeps": n}


def _shape_word(shape: dict, threshold: float) -> str:
    if shape["s_deg"] - shape["s_half95_deg"] > threshold:
        return "S"
    if shape["s_deg"] + shape["s_half95_deg"] < -threshold:
        return "reversed"
    return "straight"


def _rolling_radius_growth(sim: pd.DataFrame, a_mm: float) -> float | None:
    """LMEE's mean rolling radius a − (d_r + d_l)/2 at the ends of its sweeps against the
    middle, as a fraction (positive: the radii grow as the rolling moves out from the middle)."""
    out = []
    for g in _sweeps(sim).values():
        rho = a_mm - 0.5 * (g["d_r_mm"].to_numpy() + g["d_l_mm"].to_numpy())
        x = g["x_mm"].to_numpy()
        mid = rho[int(np.argmin(np.abs(x - 0.5 * (x.max() + x.min()))))]
        out.append(0.5 * (rho[0] + rho[-1]) / mid - 1.0)
    return float(np.mean(out)) if out else None


def s_shape_claim(poses: dict, sims: dict, angles: dict, sigma_deg: float, a_mm: float, k_sigma: float = 4.0,
                  min_rel: float = 0.036) -> Judgement:
    """Claim 3: θ_obj against x_obj is "a S-shaped curve … explicitly in every graph in
    experiments", because the rolling radii (a − d_r, a − d_l) grow as the rolling
    progresses. Growing radii make θ change less per mm of x towards the sweep's ends, so the
    S is a flattening: :func:`sweep_shape`'s ``s_deg`` > 0. A run shows it explicitly when
    the lower end of its 95 % interval exceeds max(min_rel × the sweep's θ half-range, k·σ_θ)
    — min_rel the paper's "about" (1 of its 28 mm), σ_θ the rig's repeatability in θ. Holds
    when every run does. LMEE at the same grasp angles is measured alike, with its rolling
    radii's growth from the middle of a sweep to its ends."""
    exp, sim, radii = {}, {}, {}
    for run, pose in poses.items():
        shape = _shape_of(pose[pose["ok"].astype(bool)])
        if shape is not None:
            exp[run] = shape
    for g in sorted({angles[r] for r in poses}):
        shape = _shape_of(sims[g])
        if shape is not None:
            sim[g] = shape
            radii[g] = _rolling_radius_growth(sims[g], a_mm)
    sig = sigma_deg if math.isfinite(sigma_deg) else 0.0
    tol = max([max(min_rel * s["half_range_deg"], k_sigma * sig) for s in exp.values()], default=k_sigma * sig)
    for s in list(exp.values()) + list(sim.values()):
        s["threshold_deg"] = max(min_rel * s["half_range_deg"], k_sigma * sig)
        s["shape"] = _shape_word(s, s["threshold_deg"])
    base = dict(number=3, key="s_shape", claim="θ_obj against x_obj is an S-shaped curve, explicitly in every graph "
                "of the experiments, because the rolling radii (a − d_r, a − d_l) grow as the rolling progresses",
                source="§VI-C, Fig. 8 (right)",
                measure="each sweep of Operations 3 and 4 fitted by θ = θ₀ + b₁u + b₂u² + b₃u³ (u = x − the sweep's "
                        "middle); S = −sign(b₁)·b₃·h³, how much flatter the ends are than the straight line (h the "
                        "half-range of x), averaged over a run's sweeps with its 95 % interval; LMEE's rolling radii "
                        "a − (d_r + d_l)/2 at the sweeps' ends against the middle",
                test="every run's S, less its 95 % half-width, above max(min_rel × θ's half-range, k·σ_θ)",
                tolerance=tol, unit="deg",
                data={"runs": sorted(exp), "grasp_angles_deg": sorted(sim)})
    exp_doc = {"per_run": exp, "repeatability_theta_deg": sigma_deg}
    sim_doc = {"per_angle": {f"{g:g}": s for g, s in sim.items()},
               "rolling_radius_growth": {f"{g:g}": v for g, v in radii.items()}}
    lmee_words = ""
    if sim:
        n_s = sum(s["shape"] == "S" for s in sim.values())
        grow = [v for v in radii.values() if v is not None]
        lmee_words = (f"; LMEE: S {_range([s['s_deg'] for s in sim.values()])} deg, an explicit S at {n_s} of "
                      f"{len(sim)} grasp angles, its rolling radii "
                      + (f"{'growing' if min(grow) > 0 else 'not all growing'} {_range([100 * v for v in grow], '.0f')} % "
                         "from a sweep's middle to its ends" if grow else "not known"))
    if not exp:
        return Judgement(**base, verdict=UNJUDGED, experiment=exp_doc, simulation=sim_doc,
                         reason=f"no run has a sweep with {MIN_SWEEP_FRAMES} usable frames" + lmee_words)
    counts = {w: sum(s["shape"] == w for s in exp.values()) for w in ("S", "straight", "reversed")}
    nums = (f"experiment: S {_range([s['s_deg'] for s in exp.values()])} deg (threshold "
            f"{_range([s['threshold_deg'] for s in exp.values()])} deg): explicit in {counts['S']} of {len(exp)} runs"
            + (f", straight in {counts['straight']}" if counts["straight"] else "")
            + (f", curving the other way (steeper towards the ends) in {counts['reversed']}" if counts["reversed"] else ""))
    verdict = HOLDS if counts["S"] == len(exp) else FAILS
    return Judgement(**base, verdict=verdict, experiment=exp_doc, simulation=sim_doc, reason=nums + lmee_words)


# ---- 4. the end points (Fig. 9) ----------------------------------------------------------------

def end_point_claim(verdict: ClaimVerdict, statement: str) -> Judgement:
    """Claim 4, the ±28 mm verdict of :func:`lmee.analysis.endpoints.claim_verdict` as a row;
    with one grasp angle its "whatever the grasp force" cannot be judged."""
    v = verdict
    if v.n_runs == 0:
        word = UNJUDGED
    elif v.n_angles < 2:
        word = UNJUDGED
    else:
        word = HOLDS if v.holds else FAILS
    return Judgement(number=4, key="end_points", claim=statement, source="§VI-C, Fig. 9",
                     measure="mean |x| of the manipulation end points (Op 2 and every Op 3, Op 4) and the largest "
                             "spread of one end point across the grasp angles",
                     test="|mean |x| − end point| and the spread within max(floor, k·σ)", tolerance=v.tolerance_mm,
                     unit="mm", verdict=word, reason=v.reason,
                     experiment={"mean_abs_x_mm": v.mean_abs_x_mm, "spread_mm": v.spread_mm,
                                 "repeatability_mm": v.repeatability_mm},
                     data={"runs": v.n_runs, "grasp_angles": v.n_angles, "end_point_mm": v.end_point_mm})


# ---- 5. the Appendix -------------------------------------------------------------------------

def appendix_claim(E_MPa: float, a_mm: float, sims: dict, first_order_tol: float = 1e-6) -> Judgement:
    """Claim 5: ∬kQT² over the contact region does not depend on the object's orientation θ_p
    (Fig. 11), read as: to first order. Measure (:func:`lmee.model.appendix.qt2_integral`):
    its relative slope at θ_p = 0 by a central difference, at the deepest d the simulations
    reach; and beyond first order, how far below its θ_p = 0 value it is at the largest
    |θ_p| the simulations reach (right finger θ_r − θ_obj, left θ_l + θ_obj). Holds when the
    slope is within ``first_order_tol`` per rad. A model claim: the experiment has no part."""
    from lmee.model.appendix import max_tilt_rad, qt2_integral

    worst = None                                   # (|θ_p| rad, d at it)
    d_max = 0.0
    for s in sims.values():
        for side, tp in (("r", np.radians(s["theta_r_deg"] - s["theta_obj_deg"])),
                         ("l", np.radians(s["theta_l_deg"] + s["theta_obj_deg"]))):
            d = s[f"d_{side}_mm"].to_numpy()
            tp = np.abs(tp.to_numpy())
            live = d > 0
            if live.any():
                k = int(np.argmax(np.where(live, tp, -1.0)))
                d_max = max(d_max, float(d[live].max()))
                if worst is None or tp[k] > worst[0]:
                    worst = (float(tp[k]), float(d[k]))
    base = dict(number=5, key="appendix", claim="∬kQT² is constant with respect to the object's orientation, so the "
                "integration area can be taken as a circle (eq. 15 → eq. 2)", source="Appendix, Fig. 11",
                measure="∬kQT² (virtual springs over the hemisphere, lmee.model.appendix): its relative slope in θ_p "
                        "at 0, and its fall at the largest θ_p the simulated runs reach",
                test="|d ln ∬kQT² / dθ_p| at θ_p = 0 within the tolerance (first order)", tolerance=first_order_tol,
                unit="1/rad", data={"grasp_angles_deg": sorted(sims)})
    if worst is None:
        return Judgement(**base, verdict=UNJUDGED, reason="no simulated motion has the fingertips in contact")
    d = min(d_max, 0.999 * a_mm)
    h = 1e-4
    q0 = qt2_integral(E_MPa, a_mm, d, 0.0)
    slope = (qt2_integral(E_MPa, a_mm, d, h) - qt2_integral(E_MPa, a_mm, d, -h)) / (2 * h * q0)
    reached, d_at = worst
    tp = min(reached, max_tilt_rad(a_mm, d_at))    # the spring model ends where the cap reaches the base
    fall = 1.0 - qt2_integral(E_MPa, a_mm, d_at, tp) / qt2_integral(E_MPa, a_mm, d_at, 0.0)
    sim_doc = {"relative_slope_per_rad": float(slope), "d_mm": d, "theta_p_reached_deg": math.degrees(reached),
               "theta_p_evaluated_deg": math.degrees(tp), "d_at_theta_p_max_mm": d_at,
               "fall_at_theta_p_evaluated": float(fall)}
    beyond = (f"beyond first order it falls {100 * fall:.1f} % below its θ_p = 0 value at θ_p = "
              f"{math.degrees(tp):.1f} deg (d = {d_at:.2f} mm)")
    if tp < reached:
        beyond += (f", the spring model's limit there; the simulated runs reach {math.degrees(reached):.1f} deg, "
                   "where the contact cap would reach below the fingertip's base")
    else:
        beyond += ", the largest the simulated runs reach"
    if abs(slope) <= first_order_tol:
        return Judgement(**base, verdict=HOLDS, simulation=sim_doc,
                         reason=f"to first order: relative slope {slope:.1e} per rad at θ_p = 0 (d = {d:.2f} mm); {beyond}")
    return Judgement(**base, verdict=FAILS, simulation=sim_doc,
                     reason=f"relative slope {slope:.3g} per rad at θ_p = 0 (d = {d:.2f} mm); {beyond}")


# ---- all of them -----------------------------------------------------------------------------

def judge_claims(poses: dict, sims: dict, angles: dict, ends: pd.DataFrame, verdict: ClaimVerdict,
                 statement: str, E_MPa: float, a_mm: float, floor_mm: float = 1.0, k_sigma: float = 4.0,
                 resolution_mm: float = 0.1, s_shape_min_rel: float = 0.036) -> list[Judgement]:
    """The five claims, in the paper's order. ``poses``: run → pose table; ``sims``: grasp
    angle → LMEE table; ``angles``: run → grasp angle; ``ends`` the
    :func:`~lmee.analysis.endpoints.endpoint_table` and ``verdict`` its ±28 mm verdict."""
    sx = repeatability(ends, "exp_x_mm")
    sy = repeatability(ends, "exp_y_mm")
    st = repeatability(ends, "exp_theta_obj_deg")
    sxy = max((v for v in (sx, sy) if math.isfinite(v)), default=math.nan)
    return [sink_claim(poses, sims, angles, sy, k_sigma, resolution_mm),
            path_claim(poses, sims, angles, sxy, k_sigma, floor_mm),
            s_shape_claim(poses, sims, angles, st, a_mm, k_sigma, s_shape_min_rel),
            end_point_claim(verdict, statement),
            appendix_claim(E_MPa, a_mm, sims)]


def claims_document(judgements: list[Judgement], provenance: dict) -> dict:
    """``claims.json``: the provenance and every claim with its measure, tolerance and verdict."""
    from lmee.provenance import provenance_line

    return {"provenance": dict(provenance), "data": provenance_line(provenance),
            "claims": [j.as_dict() for j in judgements]}


def claims_table_markdown(claims: list[dict]) -> str:
    """The claims as a Markdown table (``summary.md``): number, claim, where, verdict, why."""
    def cell(text) -> str:
        return str(text).replace("|", "\\|").replace("\n", " ")

    lines = ["| # | the paper's claim | where | verdict | from these data |", "|---|---|---|---|---|"]
    for c in claims:
        verdict = c["verdict"] if c["verdict"] == UNJUDGED else f"**{c['verdict']}**"
        lines.append(f"| {c['number']} | {cell(c['claim'])} | {cell(c['source'])} | {verdict} | {cell(c['reason'])} |")
    return "\n".join(lines) + "\n"
