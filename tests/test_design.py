"""Designing the next runs (lmee.analysis.design, ``lmee design``): the D- and A-optimal choice
against a brute-force search, the information of a candidate run, the model-error verdict."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
import yaml

from lmee.analysis import design as D
from lmee.cli import main


def _psd(rng, k=2, scale=1.0):
    a = rng.normal(size=(k, k + 2)) * scale
    return a @ a.T


def _scores(M0, cands, combos, kind):
    """An independent exhaustive search: every combination's information at once (numpy's
    batched det and inverse, not the design's criterion): det M (D) or 1/tr M⁻¹ (A), larger better."""
    Ms = M0 + np.asarray(cands)[np.asarray(combos)].sum(axis=1)
    return np.linalg.det(Ms) if kind == "D" else 1.0 / np.trace(np.linalg.inv(Ms), axis1=1, axis2=2)


@pytest.mark.parametrize("kind", ["D", "A"])
def test_the_choice_is_the_optimum_of_an_independent_exhaustive_search(kind):
    """Within the exhaustive limit the choice is the optimum (to rounding), listed most
    informative first; beyond it (greedy), at least 0.9 of the optimum of all 91 390
    combinations (det M for D, 1/tr M⁻¹ for A; measured over 30 draws: median 1.0, worst 0.915
    D, 0.959 A), where the median random pick is below 0.7 (measured at most 0.38 D, 0.62 A)."""
    rng = np.random.default_rng(4)
    for _ in range(10):
        M0 = _psd(rng, 3, 0.3) + 1e-3 * np.eye(3)
        cands = [_psd(rng, 3) for _ in range(7)]
        pick, how = D.choose_runs(M0, cands, 3, kind)
        assert how == "exhaustive" and len(set(pick)) == 3
        best = _scores(M0, cands, list(itertools.combinations(range(7), 3)), kind).max()
        assert _scores(M0, cands, [pick], kind)[0] == pytest.approx(best, rel=1e-9)
        singles = _scores(M0, cands, [[i] for i in pick], kind)
        assert singles[0] == pytest.approx(singles.max())
    combos = list(itertools.combinations(range(40), 4))
    assert len(combos) > D.EXHAUSTIVE_LIMIT
    for _ in range(3):
        cands = [_psd(rng, 2) for _ in range(40)]
        M0 = np.eye(2) * 1e-2
        pick, how = D.choose_runs(M0, cands, 4, kind)
        assert how == "greedy" and len(set(pick)) == 4
        best = _scores(M0, cands, combos, kind).max()
        assert _scores(M0, cands, [pick], kind)[0] >= 0.9 * best
        randomly = _scores(M0, cands, [rng.choice(40, 4, replace=False) for _ in range(20)], kind)
        assert np.median(randomly) < 0.7 * best                       # the bound tells a picker from chance


def test_a_candidate_run_s_information_is_the_jacobian_of_lmee_simulate(params):
    """M = JᵀJ with J checked against central differences of the public lmee.simulate (another
    step, another path through the code), at three grasp angles: equal to 1e-6. A frame whose
    contact changes within the step (the fingertips just touching as Operation 7 ends) has no
    derivative and is left out by both (it made the design's d_fi information 1000x too large)."""
    import lmee
    from lmee.model.params import with_overrides

    keys = ["hand.L_mm", "hand.d_fi_mm"]
    base = {"hand.L_mm": params.hand.L_mm, "hand.d_fi_mm": params.hand.d_fi_mm}
    every, s_xy, s_th = 2, 0.1, 0.2
    for g in (2.4, 4.8, 7.2):
        M = D.candidate_information(params, keys, g, 1.0, every, s_xy, s_th)

        def seen(p):
            t = lmee.simulate(g, p, 1.0).iloc[every - 1::every]
            return t[["x_mm", "y_mm", "theta_obj_deg"]].to_numpy() / [s_xy, s_xy, s_th], t["contact"].to_numpy()

        _, held = seen(params)
        cols = []
        for k in keys:
            h = 1e-3 * abs(base[k])
            (up, held_up), (down, held_down) = (seen(with_overrides(params, {**base, k: base[k] + d}))
                                                for d in (h, -h))
            same = (held_up == held) & (held_down == held)
            cols.append(np.where(same[:, None], (up - down) / (2 * h), 0.0).ravel())
        J = np.column_stack(cols)
        np.testing.assert_allclose(J.T @ J, M, rtol=0, atol=1e-6 * np.abs(M).max())
        assert np.all(np.linalg.eigvalsh(M) > 0)                           # both parameters seen
    assert not D.feasible(params, 40.0, 1.0) and D.feasible(params, 4.8, 1.0)    # beyond the hand's reach


def _fit_doc(tau=None):
    fit = {"keys": ["hand.L_mm", "hand.d_fi_mm"], "estimate": {"hand.L_mm": 82.0, "hand.d_fi_mm": 10.0},
           "ci_jacobian": {"hand.L_mm": [81.8, 82.2], "hand.d_fi_mm": [9.4, 10.6]},
           "correlation": [[1.0, -0.2], [-0.2, 1.0]], "goodness": {"reduced": 1.0, "noise_mm": 0.1, "noise_deg": 0.2}}
    if tau is not None:
        fit.update(not_determined={"hand.d_fi_mm": "the model error decides it"},
                   between_runs={"hand.d_fi_mm": {"tau": tau, "k": 5}},
                   ci={"hand.L_mm": [81.8, 82.2], "hand.d_fi_mm": [10.0 - 1.96 * tau, 10.0 + 1.96 * tau]})
    return {"fit": fit}


def test_the_design_shrinks_what_the_camera_decides_and_says_what_it_cannot(params):
    d = D.design_runs(_fit_doc(), params, [2.4, 4.8, 7.2], n=2, step_deg=1.0, frame_every=1)
    assert len(d.proposed) == 2 and not d.model_error
    widths = [d.half_width_now] + [p["half_width_after"] for p in d.proposed]
    for k in d.keys:
        assert all(b < a for a, b in zip([w[k] for w in widths], [w[k] for w in widths][1:]))
    assert d.half_width_now["hand.L_mm"] == pytest.approx(0.2, rel=1e-6)           # the fit's own interval
    # a parameter the model error decides: no camera information helps it, and it is said so
    d = D.design_runs(_fit_doc(tau=4.0), params, [2.4, 4.8, 7.2], n=2, step_deg=1.0, frame_every=1)
    why = d.model_error["hand.d_fi_mm"]
    assert "model error" in why and "t/√runs" in why and "no run of this kind will determine it" in why
    # the one prediction of how more runs shrink a random-effects interval (identify's t·se)
    from lmee.analysis import adaptive as A
    from lmee.analysis.identify import re_shrink
    now = 1.96 * 4.0
    assert d.model_error_after["hand.d_fi_mm"] == pytest.approx(now * re_shrink(5, 2), rel=1e-12)
    pred = A.predicted_half_widths({"hand.L_mm": 0.2, "hand.d_fi_mm": now}, d.as_dict(), _fit_doc(tau=4.0)["fit"])
    assert pred["hand.d_fi_mm"] == pytest.approx(now * re_shrink(5, 2), rel=1e-12)
    d = D.design_runs(_fit_doc(tau=0.3), params, [2.4, 4.8, 7.2], n=2, step_deg=1.0, frame_every=1)
    assert "no run of this kind" not in d.model_error["hand.d_fi_mm"]


def test_the_cli_writes_a_campaign_the_queue_takes(tmp_path, params, capsys):
    import json
    from pathlib import Path

    from lmee.campaign import validate_campaign

    repo = Path(__file__).resolve().parents[1]
    fit = tmp_path / "fit.json"
    fit.write_text(json.dumps(_fit_doc()))
    out = tmp_path / "next.yaml"
    args = ["design", str(fit), "--candidates", "grasp_angle_deg=2.4:7.2:2.4", "--runs", "2", "--step", "1",
            "--frame-every", "1", "--campaign", str(repo / "config" / "config.yaml"), "-o", str(out)]
    assert main(args) == 0
    printed = capsys.readouterr().out
    assert "run 1: grasp angle" in printed and "run 2: grasp angle" in printed
    nxt = yaml.safe_load(out.read_text())
    base = yaml.safe_load((repo / "config" / "config.yaml").read_text())
    # the same campaign, its runs kept, the proposed ones added: identify refits on them all
    assert nxt["campaign"] == "paper" and nxt["grasp_angles_deg"] == base["grasp_angles_deg"]
    assert len(nxt["added_runs"]) == 2 and set(nxt["added_runs"]) <= {2.4, 4.8, 7.2}
    from lmee.campaign import plan_runs
    planned = plan_runs(validate_campaign(nxt, repo / "workflow" / "schemas" / "config.schema.yaml"))
    assert len(planned) == 7 and [r.repetition for r in planned[5:]] == [2, 2]
    assert main(args) == 2 and "never written over" in capsys.readouterr().err
    # without a campaign: a new one of only these runs; --json is the design as one document
    alone = tmp_path / "alone.yaml"
    assert main(args[:-4] + ["--json", "-o", str(alone)]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert [p["grasp_angle_deg"] for p in doc["proposed"]] == nxt["added_runs"]
    assert set(doc["half_width_now"]) == {"hand.L_mm", "hand.d_fi_mm"}
    alone_cfg = validate_campaign(yaml.safe_load(alone.read_text()), repo / "workflow" / "schemas" / "config.schema.yaml")
    assert [r.grasp_angle_deg for r in plan_runs(alone_cfg)] == nxt["added_runs"]
    assert main(["design", str(fit), "--candidates", "angle=1:2"]) == 2
    assert "expected grasp_angle_deg=LOW:HIGH:STEP" in capsys.readouterr().err
    (tmp_path / "bad.json").write_text("{}")
    assert main(["design", str(tmp_path / "bad.json")]) == 2
    assert "not a fit document" in capsys.readouterr().err


def test_operation_2_s_rotation_informs_where_the_grasp_angle_barely_does(params):
    """On the paper's protocol every grasp angle tells about as much of L (within 10 %); a
    wider rotation sweeps more of the fingertips and tells much more (measured: 3.3x the
    information at 30 deg, 1.8x at 25). The design takes it where the joint limits allow, and the run it
    proposes is one the campaign plans (its id names the rotation)."""
    from lmee.campaign import plan_runs, validate_campaign
    from pathlib import Path

    keys = ["hand.L_mm", "hand.d_fi_mm"]
    info = {g: D.candidate_information(params, keys, g, 1.0, 1, 0.1, 0.2)[0, 0] for g in (2.4, 7.2)}
    assert abs(info[7.2] / info[2.4] - 1) < 0.1
    wide = D.candidate_information(params, keys, 4.8, 1.0, 1, 0.1, 0.2, rotation_deg=30.0)[0, 0]
    assert wide > 2.5 * D.candidate_information(params, keys, 4.8, 1.0, 1, 0.1, 0.2)[0, 0]
    cands = D.parse_candidates("grasp_angle_deg=2.4:7.2:2.4 rotation_deg=20:30:5")
    assert cands[:3] == [(2.4, 20.0), (2.4, 25.0), (2.4, 30.0)] and len(cands) == 9
    # the joints span g - rotation .. g + rotation: within -25..35 deg, 30 deg fits no candidate
    d = D.design_runs(_fit_doc(), params, cands, n=1, step_deg=1.0, frame_every=1, joint_limits_deg=(-25.0, 35.0))
    assert d.proposed[0]["rotation_deg"] == 25.0
    assert [4.8, 25.0] in d.candidates and not any(r == 30.0 for _, r in d.candidates)
    entry = D.as_added_run(d.proposed[0])
    repo = Path(__file__).resolve().parents[1]
    cfg = validate_campaign({"campaign": "x", "grasp_angles_deg": [4.8], "added_runs": [entry, 4.8]},
                            repo / "workflow" / "schemas" / "config.schema.yaml")
    ids = [r.run_id for r in plan_runs(cfg)]
    assert ids == ["g4.8deg_r1", f"g{entry['grasp_angle_deg']:g}deg_rot25_r1", "g4.8deg_r2"]
    assert [r.paper_protocol for r in plan_runs(cfg)] == [True, False, True]
    with pytest.raises(ValueError, match="rotation_deg=LOW:HIGH:STEP"):
        D.parse_candidates("grasp_angle_deg=2.4:7.2:2.4 rotation=20:30:10")


def test_the_shrink_of_a_random_effects_interval_is_what_a_simulation_of_the_model_gives():
    """Per-run estimates drawn from the random-effects model (offsets u ~ N(0, τ²), camera
    errors e ~ N(0, s²)), pooled by identify's random_effects from k runs and from k + n: the
    mean reported half-width (t·se) shrinks as re_shrink(k, n) predicts, within 8 % over 800
    seeds; the prediction without the t quantile (√(k/(k+n)) alone, the design's before) is
    off by more than 20 % at k = 3."""
    import math

    from lmee.analysis.identify import random_effects, re_shrink

    rng = np.random.default_rng(11)
    for tau, s, k, n in ((1.0, 0.2, 3, 1), (1.0, 1.0, 3, 3), (0.3, 1.0, 4, 2)):
        now, after = [], []
        for _ in range(800):
            sd = s * rng.uniform(0.8, 1.2, k + n)
            est = rng.normal(0.0, tau, k + n) + rng.normal(0.0, sd)
            a, b = random_effects(est[:k], sd[:k]), random_effects(est, sd)
            now.append(a["t"] * a["se"])
            after.append(b["t"] * b["se"])
        achieved = np.mean(after) / np.mean(now)
        assert abs(re_shrink(k, n) / achieved - 1) < 0.08, (tau, s, k, n, achieved, re_shrink(k, n))
        if k == 3:
            assert math.sqrt(k / (k + n)) / achieved - 1 > 0.2
