"""The paper's claims judged (lmee.analysis.claims) on constructed data where each verdict is
known: runs made from LMEE's own motion with a sink of known depth, a manipulation path
bent by a known amount, θ(x) replaced by a pure cubic or a straight line."""

import json
import math
import re

import numpy as np
import pandas as pd
import pytest

from lmee.analysis import claims as C
from lmee.analysis.endpoints import claim_verdict, endpoint_table
from lmee.analysis.report import claim_statement
from lmee.model.appendix import max_tilt_rad
from lmee.model.simulation import simulate

ANGLES = (2.4, 7.2)
STEP = 1.0


@pytest.fixture(scope="module")
def sims(params):
    return {g: simulate(g, params, step_deg=STEP) for g in ANGLES}


def as_run(sim: pd.DataFrame, seed: int = 0, noise_mm: float = 0.0, noise_deg: float = 0.0) -> pd.DataFrame:
    """A pose table with a frame at every basic motion of ``sim`` (and the start), optionally noisy."""
    start = pd.DataFrame([dict(op=0, cycle=0, theta_r_deg=0.0, theta_l_deg=0.0, x_mm=0.0, y_mm=0.0, theta_obj_deg=0.0)])
    p = pd.concat([start, sim[["op", "cycle", "theta_r_deg", "theta_l_deg", "x_mm", "y_mm", "theta_obj_deg"]]],
                  ignore_index=True)
    rng = np.random.default_rng(seed)
    n = len(p)
    p["x_mm"] += rng.normal(0, noise_mm, n) if noise_mm else 0.0
    p["y_mm"] += rng.normal(0, noise_mm, n) if noise_mm else 0.0
    p["theta_obj_deg"] += rng.normal(0, noise_deg, n) if noise_deg else 0.0
    p.insert(0, "frame", np.arange(n))
    p.insert(0, "t_s", np.arange(n) * 0.1)
    p["ok"] = True
    return p


def judge(sims, poses, angles, params):
    ends = endpoint_table(poses, sims, angles)
    return {j.key: j for j in C.judge_claims(poses, sims, angles, ends, claim_verdict(ends), claim_statement(28.0),
                                             params.hand.E_MPa, params.hand.a_mm)}


def runs_of(sims, make):
    poses = {f"g{g:g}": make(s, g) for g, s in sims.items()}
    return poses, {f"g{g:g}": g for g in sims}


def test_a_sink_of_known_depth(sims, params):
    depth = 0.5

    def sink(s, g):
        p = as_run(s)
        op1 = (p["op"] == 1).to_numpy()
        p.loc[op1, "y_mm"] -= depth * np.linspace(0, 1, op1.sum() + 1)[1:]   # down to `depth` by Op 1's end ...
        p.loc[p["op"] > 1, "y_mm"] -= depth                                 # ... and carried on
        return p

    poses, angles = runs_of(sims, sink)
    got = judge(sims, poses, angles, params)
    j = got["sink"]
    assert j.verdict == C.HOLDS and j.tolerance == pytest.approx(0.1)
    for g in ANGLES:
        assert j.experiment["excess_over_lmee_mm"][f"{g:g}"] == pytest.approx(depth, abs=1e-12)
        assert j.experiment["sink_mm"][f"{g:g}"] == pytest.approx(j.simulation["sink_mm"][f"{g:g}"] + depth, abs=1e-12)
    # the sink is claim 1's: the manipulation paths, each from its own grasp, agree exactly
    assert got["manipulation_paths"].verdict == C.HOLDS
    assert got["manipulation_paths"].experiment["max_abs_difference_mm"] < 1e-9
    # LMEE's own motion does not sink more than LMEE: the claim does not hold, naming both angles
    poses, angles = runs_of(sims, lambda s, g: as_run(s))
    j = judge(sims, poses, angles, params)["sink"]
    assert j.verdict == C.FAILS and "2.4, 7.2 deg" in j.reason


def test_manipulation_paths_bent_by_a_known_amount(sims, params):
    def bent(s, g):
        p = as_run(s, seed=int(g * 10), noise_mm=0.005)
        sweep = ((p["op"] == 3) & (p["cycle"] == 2)).to_numpy()
        p.loc[sweep, "x_mm"] += 2.0 * np.sin(np.linspace(0, np.pi, sweep.sum()))
        return p

    poses, angles = runs_of(sims, lambda s, g: as_run(s, seed=int(g * 10), noise_mm=0.005))
    j = judge(sims, poses, angles, params)["manipulation_paths"]
    assert j.verdict == C.HOLDS and j.tolerance == 1.0 and j.experiment["max_abs_difference_mm"] < 0.05
    poses, angles = runs_of(sims, bent)
    j = judge(sims, poses, angles, params)["manipulation_paths"]
    assert j.verdict == C.FAILS and j.experiment["max_abs_difference_mm"] == pytest.approx(2.0, abs=0.05)
    assert "2 of 2 runs" in j.reason


def with_theta(s, g, c_deg):
    """The run's θ over every sweep of Operations 3 and 4 replaced by a pure cubic in x through
    LMEE's θ at the sweep's ends, θ = θ_m + A·v + c·(v − v³) (v = (x − the middle) / the
    half-range, A half the θ change): the ends stay where they were (the end points repeat),
    the middle is c_deg steeper than the line between them (an S for c > 0, the other way
    for c < 0, a straight line for 0); with 0.01 deg of camera noise."""
    p = as_run(s)
    rng = np.random.default_rng(int(g * 10))
    for _, idx in p[p["op"].isin((3, 4))].groupby(["op", "cycle"]).groups.items():
        x, th = p.loc[idx, "x_mm"].to_numpy(), p.loc[idx, "theta_obj_deg"].to_numpy()
        i0, i1 = int(np.argmin(x)), int(np.argmax(x))
        v = (x - 0.5 * (x[i0] + x[i1])) / (0.5 * (x[i1] - x[i0]))
        mid, half = 0.5 * (th[i0] + th[i1]), 0.5 * (th[i1] - th[i0])
        p.loc[idx, "theta_obj_deg"] = mid + half * v + c_deg * np.sign(half) * (v - v ** 3) + rng.normal(0, 0.01, len(x))
    return p


def test_the_s_shape_of_a_pure_cubic_and_of_a_straight_line(sims, params):
    c = 1.5                                          # an S: the ends 1.5 deg flatter than the line's

    poses, angles = runs_of(sims, lambda s, g: with_theta(s, g, c))
    j = judge(sims, poses, angles, params)["s_shape"]
    assert j.verdict == C.HOLDS, j.reason
    for run, shape in j.experiment["per_run"].items():
        assert shape["shape"] == "S" and shape["sweeps"] == 6
        assert shape["s_deg"] == pytest.approx(c, abs=0.01)              # the constructed S, recovered
        assert shape["s_half95_deg"] < 0.02
    # a straight line: no S in any run
    poses, angles = runs_of(sims, lambda s, g: with_theta(s, g, 0.0))
    j = judge(sims, poses, angles, params)["s_shape"]
    assert j.verdict == C.FAILS and "explicit in 0 of 2 runs, straight in 2" in j.reason, j.reason
    assert all(abs(s["s_deg"]) < 0.01 for s in j.experiment["per_run"].values())
    # a cubic the other way (steeper at the ends) is named as such
    poses, angles = runs_of(sims, lambda s, g: with_theta(s, g, -c))
    j = judge(sims, poses, angles, params)["s_shape"]
    assert j.verdict == C.FAILS and "curving the other way" in j.reason, j.reason
    # LMEE's own rolling radii grow from the middle of a sweep to its ends (what the paper's
    # explanation needs), and are reported with LMEE's S
    growth = j.simulation["rolling_radius_growth"]
    assert set(growth) == {"2.4", "7.2"} and all(v > 0 for v in growth.values())
    assert "rolling radii growing" in j.reason


def test_sweep_shape_recovers_its_coefficients():
    x = np.linspace(-28, 28, 57) + 3.0
    u = x - 3.0
    got = C.sweep_shape(x, 1.0 + 0.4 * u + 2e-4 * u ** 2 - 3e-5 * u ** 3)
    assert got["b1_deg_per_mm"] == pytest.approx(0.4, abs=1e-12)
    assert got["b3_deg_per_mm3"] == pytest.approx(-3e-5, abs=1e-15)
    assert got["s_deg"] == pytest.approx(3e-5 * 28 ** 3, abs=1e-9) and got["h_mm"] == pytest.approx(28)


def test_one_grasp_angle_and_missing_frames(sims, params):
    s = sims[2.4]
    p = as_run(s)
    p.loc[p["op"] == 1, "ok"] = False                # no usable frame in Operation 1
    got = judge({2.4: s}, {"g2.4": p}, {"g2.4": 2.4}, params)
    assert got["sink"].verdict == C.UNJUDGED and "Operation 1" in got["sink"].reason
    assert got["manipulation_paths"].verdict == C.UNJUDGED
    assert got["end_points"].verdict == C.UNJUDGED and "one grasp angle" in got["end_points"].reason
    # the sweeps are still there: judged, on one run that is LMEE's own straight sweep
    assert got["s_shape"].verdict == C.FAILS and "explicit in 0 of 1 runs, straight in 1" in got["s_shape"].reason


def test_the_appendix_claim_and_the_document(sims, params):
    poses, angles = runs_of(sims, lambda s, g: as_run(s))
    got = judge(sims, poses, angles, params)
    j = got["appendix"]
    assert j.verdict == C.HOLDS and abs(j.simulation["relative_slope_per_rad"]) < 1e-6
    # beyond first order it falls as cos θ_p (our reading of the spring model), at the
    # largest relative orientation the simulations reach
    s = pd.concat(sims.values())
    tp = np.r_[np.abs(s["theta_r_deg"] - s["theta_obj_deg"]), np.abs(s["theta_l_deg"] + s["theta_obj_deg"])].max()
    assert j.simulation["theta_p_reached_deg"] == pytest.approx(tp, abs=1e-9)
    at = j.simulation["theta_p_evaluated_deg"]       # within the spring model's range at that depth
    assert at == pytest.approx(min(tp, math.degrees(max_tilt_rad(params.hand.a_mm, j.simulation["d_at_theta_p_max_mm"]))))
    assert j.simulation["fall_at_theta_p_evaluated"] == pytest.approx(1 - math.cos(math.radians(at)), rel=1e-6)
    doc = C.claims_document(list(got.values()), {"rig": "sim", "simulated": True})
    text = json.dumps(doc, allow_nan=False)          # strict JSON: a number not known (one run per angle) is null
    back = json.loads(text)["claims"]
    assert [c["number"] for c in back] == [1, 2, 3, 4, 5]
    # the runs are LMEE's own poses: no sink (the paper's object sinks, LMEE's does not), LMEE's
    # sweeps straighter than the S threshold, its paths and end points its own
    assert {c["key"]: c["verdict"] for c in back} == {"sink": C.FAILS, "manipulation_paths": C.HOLDS,
                                                      "s_shape": C.FAILS, "end_points": C.HOLDS,
                                                      "appendix": C.HOLDS}
    md = C.claims_table_markdown(back)
    assert md.count("\n") == 2 + 5 and "Fig. 9" in md
    cells = [re.split(r"(?<!\\)\|", line) for line in md.splitlines()[2:]]
    assert all(len(c) == 5 + 2 for c in cells) and "mean \\|x\\|" in md    # "mean |x|" escaped: five cells
