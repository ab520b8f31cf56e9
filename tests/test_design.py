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


@pytest.mark.parametrize("kind", ["D", "A"])
def test_the_choice_is_the_brute_force_optimum(kind):
    rng = np.random.default_rng(4)
    for _ in range(20):
        M0 = _psd(rng, 3, 0.3) + 1e-3 * np.eye(3)
        cands = [_psd(rng, 3) for _ in range(7)]
        pick, how = D.choose_runs(M0, cands, 3, kind)
        assert how == "exhaustive" and len(set(pick)) == 3

        def score(combo):
            M = M0 + sum(cands[i] for i in combo)
            return np.linalg.slogdet(M)[1] if kind == "D" else -np.trace(np.linalg.inv(M))

        best = max(itertools.combinations(range(7), 3), key=score)
        assert score(pick) == pytest.approx(score(best), rel=1e-12, abs=1e-12)
        first = pick[0]                                      # listed most informative first
        assert score([first]) == pytest.approx(max(score([i]) for i in pick))
    # beyond the exhaustive limit: greedy, still n distinct runs
    cands = [_psd(rng, 2) for _ in range(60)]
    pick, how = D.choose_runs(np.eye(2) * 1e-2, cands, 5, "D")
    assert how == "greedy" and len(set(pick)) == 5


def test_a_candidate_run_s_information(params):
    keys = ["hand.L_mm", "hand.d_fi_mm"]
    M = D.candidate_information(params, keys, 4.8, 1.0, 1, 0.1, 0.2)
    assert M.shape == (2, 2) and np.all(np.linalg.eigvalsh(M) > 0)              # both parameters seen
    M4 = D.candidate_information(params, keys, 4.8, 1.0, 1, 0.2, 0.4)             # twice the noise
    np.testing.assert_allclose(M4, M / 4, rtol=1e-9)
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
