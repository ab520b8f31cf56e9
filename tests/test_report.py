"""The claim's survival of the parameters' uncertainty, and the end-point documents."""

from __future__ import annotations

import math

import pandas as pd
import pytest

from lmee.analysis.endpoints import claim_verdict
from lmee.analysis.identify import claim_survival
from lmee.analysis.report import endpoints_document, endpoints_markdown


def _fit(ci, corr, bounds=None, not_determined=()):
    keys = list(ci)
    return {"keys": keys, "ci": ci, "correlation": corr, "bounds": bounds or {k: (0.0, 100.0) for k in keys},
            "not_determined": {k: "why" for k in not_determined}}


def test_survival_by_hand():
    # slopes 2 and 3 mm per unit, 95 % half-widths 0.5 and 0.2, correlation +0.5:
    # δ² = (2·0.5)² + (3·0.2)² + 2·0.5·(2·0.5)(3·0.2) = 1 + 0.36 + 0.6 = 1.96, δ = 1.4
    fit = _fit({"a": (9.5, 10.5), "b": (4.8, 5.2)}, [[1.0, 0.5], [0.5, 1.0]])
    s = claim_survival(fit, {"a": 2.0, "b": 3.0}, end_point_mm=28.3, target_mm=28.0, tolerance_mm=1.0)
    assert s.delta_mm == pytest.approx(1.4, abs=1e-12) and s.survives is False       # 0.3 + 1.4 > 1
    # anti-correlated: δ² = 1 + 0.36 − 0.6 = 0.76; 0.3 + 0.872 > 1 still fails, at tolerance 1.2 it holds
    fit["correlation"] = [[1.0, -0.5], [-0.5, 1.0]]
    s = claim_survival(fit, {"a": 2.0, "b": 3.0}, 28.3, 28.0, 1.2)
    assert s.delta_mm == pytest.approx(math.sqrt(0.76), abs=1e-12) and s.survives is True
    # ignoring the correlation (the old summary) would give sqrt(1.36): the correlation matters
    assert abs(s.delta_mm - math.sqrt(1.36)) > 0.2


def test_a_parameter_not_determined_counts_with_its_whole_range_uncorrelated():
    fit = _fit({"a": (9.9, 10.1), "b": (4.99, 5.01)}, [[1.0, 0.9], [0.9, 1.0]],
               bounds={"a": (7.0, 13.0), "b": (3.0, 7.0)}, not_determined=["a"])
    s = claim_survival(fit, {"a": 0.1, "b": 1.0}, 28.0, 28.0, 1.0)
    assert s.half_widths == {"a": 3.0, "b": pytest.approx(0.01)}
    assert s.delta_mm == pytest.approx(math.sqrt(0.3 ** 2 + 0.01 ** 2), abs=1e-12)
    assert claim_survival(fit, {"b": 1.0}, 28.0, 28.0, 1.0).slopes == {"a": 0.0, "b": 1.0}   # no slope: no effect


def _ends(x_left, x_right, angles=(2.4, 7.2)):
    rows = []
    for g in angles:
        for op, cyc in ((2, 1), (3, 1), (4, 1), (3, 2), (4, 2), (3, 3), (4, 3)):
            x = x_right if op == 3 else x_left
            rows.append({"run": f"g{g}", "grasp_angle_deg": g, "op": op, "cycle": cyc, "exp_x_mm": x,
                         "sim_x_mm": x, "exp_y_mm": 0.0, "sim_y_mm": 0.0, "exp_theta_obj_deg": 0.0,
                         "sim_theta_obj_deg": 0.0})
    return pd.DataFrame(rows)


def test_the_claimed_value_comes_from_the_config_not_a_literal():
    ends = _ends(-30.0, 30.0)
    v = claim_verdict(ends, end_point_mm=30.0)
    prov = {"rig": "sim", "simulated": True, "config_hash": "abc", "lmee_version": "0"}
    doc = endpoints_document(ends, v, prov)
    assert "±30 mm" in doc["claim"]["statement"] and "28" not in doc["claim"]["statement"]
    assert doc["claim"]["holds"] is True and doc["claim"]["end_point_mm"] == 30.0
    md = endpoints_markdown(ends, v, prov, 1.0, 4.0)
    assert md.startswith("# End points and the ±30 mm claim") and "SIMULATED" in md and "config abc" in md
    assert "does not hold" in endpoints_markdown(ends, claim_verdict(ends, end_point_mm=28.0), prov, 1.0, 4.0)


def test_the_summary_lists_every_suspension():
    from lmee.analysis.identify import ClaimSurvival
    from lmee.analysis.report import summary_markdown

    ends = _ends(-28.0, 28.0)
    v = claim_verdict(ends)
    prov = {"rig": "sim", "simulated": True, "config_hash": "abc", "lmee_version": "0"}
    fit = {"configured": {"hand.L_mm": 81.99}, "provenance_of_configured": {"hand.L_mm": "calibrated"},
           "fit": {"estimate": {"hand.L_mm": 82.0}, "ci": {"hand.L_mm": [81.5, 82.5]},
                   "ci_jacobian": {"hand.L_mm": [81.9, 82.1]}, "ci_bootstrap": None, "not_determined": {},
                   "residual_rms": {}, "per_run": {}, "not_separable": [], "excluded": {}}}
    cfg = {"campaign": "c", "grasp_angles_deg": [2.4, 7.2], "repetitions": 1, "protocol_step_deg": 0.1,
           "frame_every_steps": 2}
    surv = ClaimSurvival(28.0, 0.1, 28.0, 1.0, True, {}, {})
    held = {"g2.4": [{"t_s": 12.5, "step": 40, "seconds": 3.25, "reason": "interlock: /tmp/door exists"},
                     {"t_s": 30.0, "step": 90, "seconds": None, "reason": "camera dark: mean grey 11 < 60"}],
            "g7.2": []}
    md = summary_markdown(endpoints_document(ends, v, prov), fit, surv, cfg, prov, held)
    assert "| g2.4 | 12.5 | 40 | 3.2 | interlock: /tmp/door exists |" in md
    assert "| g2.4 | 30.0 | 90 | not resumed | camera dark: mean grey 11 < 60 |" in md and "g7.2 |" not in md
    assert "No run was suspended" in summary_markdown(endpoints_document(ends, v, prov), fit, surv, cfg, prov, {})


def test_a_long_footer_fits_inside_the_figure():
    from lmee.plots import _footer, _pyplot

    plt = _pyplot()
    for width in (4.0, 8.0, 12.0):
        fig, ax = plt.subplots(figsize=(width, 3), constrained_layout=True)
        text = _footer(fig, "data: SIMULATED rig (emulated CiA 402 drives, twin physics, rendered camera; not a "
                            "physical hand) | config 77488b401072 | lmee 0.1.0 (code b502a9f92bc1)")
        fig.canvas.draw()
        box = text.get_window_extent(fig.canvas.get_renderer())
        assert box.x0 >= 0 and box.x1 <= fig.bbox.x1 and box.y0 >= 0, (width, box, fig.bbox)
        plt.close(fig)


def test_contact_frames_start_every_operation_end_and_the_largest_difference():
    from lmee.analysis.endpoints import contact_frames
    from lmee.model.params import load_params
    from lmee.model.simulation import simulate

    sim = simulate(4.8, load_params(), 0.5)
    pose = sim[["op", "cycle", "theta_r_deg", "theta_l_deg", "x_mm", "y_mm", "theta_obj_deg"]].copy()
    pose["frame"] = range(len(pose))
    pose["ok"] = True
    pose.loc[len(pose) // 2, "x_mm"] += 3.0                   # one frame far from the model
    frames = contact_frames(pose, sim)
    whys = [f["why"] for f in frames]
    assert whys[0] == "start" and len([w for w in whys if w.startswith("end of Op")]) == 10
    last = frames[-1]
    assert last["why"].startswith("largest difference (3.00") and last["frame"] == len(pose) // 2
    assert last["predicted"][0] == pytest.approx(sim["x_mm"].iloc[len(pose) // 2])
    op2 = next(f for f in frames if f["why"] == "end of Op 2")
    assert op2["measured"] == pytest.approx(op2["predicted"])     # matched within its own operation
