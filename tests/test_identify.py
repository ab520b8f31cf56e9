"""Identification of the hand from runs, and the claim's sensitivity to the geometry."""

from __future__ import annotations

import json

import numpy as np
import pytest

from lmee.cli import main
from lmee.errors import InputError
from lmee.vision.extract import write_poses
from lmee.analysis.identify import (end_point_metrics, identify, random_effects, run_data_from_poses, sensitivity,
                           sensitivity_slopes)
from lmee.model.params import load_params, with_overrides
from lmee.model.simulation import simulate

ANGLES = (2.4, 4.8, 7.2)


def _synthetic_poses(params, g, rng, noise=(0.005, 0.005, 0.01)):
    """LMEE poses at every other basic motion and every operation's end, with noise."""
    t = simulate(g, params, 0.1)
    last = t.groupby(["op", "cycle"]).tail(1).index
    t = t[(np.arange(len(t)) % 2 == 0) | t.index.isin(last)].copy()
    for c, s in zip(("x_mm", "y_mm", "theta_obj_deg"), noise):
        t[c] = t[c] + rng.normal(0, s, len(t))
    t["ok"] = True
    return t


@pytest.fixture(scope="module")
def truth_runs():
    base = load_params()
    true = with_overrides(base, {"hand.L_mm": 84.0, "hand.d_fi_mm": 11.0})
    rng = np.random.default_rng(0)
    return base, [run_data_from_poses(_synthetic_poses(true, g, rng), f"g{g}") for g in ANGLES]


def test_fit_recovers_known_geometry_with_intervals_that_cover_it(truth_runs):
    base, runs = truth_runs
    fit = identify(runs, ["hand.L_mm", "hand.d_fi_mm"], base, bootstrap=8)
    assert fit.estimate["hand.L_mm"] == pytest.approx(84.0, abs=0.01)
    assert fit.estimate["hand.d_fi_mm"] == pytest.approx(11.0, abs=0.01)
    assert fit.not_separable == [] and fit.not_determined == {} and fit.ci_bootstrap is not None
    assert all(r["x_mm"] < 0.01 for r in fit.residual_rms.values())
    # the runs fitted alone agree with each other: no model error to add (I² small)
    for k in ("hand.L_mm", "hand.d_fi_mm"):
        assert all(abs(v[k] - fit.estimate[k]) < 0.02 for v in fit.per_run.values())
        assert fit.ci[k][1] - fit.ci[k][0] < 0.1


@pytest.mark.slow          # ~4 s; beside the 20-seed coverage below, in make test
def test_interval_coverage_over_seeded_repetitions():
    """95 % Jacobian intervals on LMEE-generated runs: they contain the truth in >= 9 of 10
    seeded repetitions (self-consistent data: the model is the one that made them), and so
    does the reported interval, which is never narrower."""
    base = load_params()
    true = with_overrides(base, {"hand.L_mm": 84.0, "hand.d_fi_mm": 11.0})
    covered = {"hand.L_mm": 0, "hand.d_fi_mm": 0}
    for seed in range(10):
        rng = np.random.default_rng(100 + seed)
        runs = [run_data_from_poses(_synthetic_poses(true, g, rng), f"g{g}") for g in ANGLES]
        fit = identify(runs, list(covered), base, bootstrap=0)
        for k, v in (("hand.L_mm", 84.0), ("hand.d_fi_mm", 11.0)):
            lo, hi = fit.ci_jacobian[k]
            covered[k] += lo <= v <= hi
            assert hi - lo < 0.05
            assert fit.ci[k][0] <= lo and hi <= fit.ci[k][1]
    assert covered["hand.L_mm"] >= 9 and covered["hand.d_fi_mm"] >= 9, covered


def test_inseparable_parameters_are_flagged(truth_runs):
    base, runs = truth_runs
    fit = identify(runs, ["hand.L_mm", "hand.d_fi_mm", "hand.W_fi_mm", "hand.a_mm"], base, bootstrap=0)
    # W_fi and a enter the kinematics (nearly) only as W_fi - a: a combination is determined
    assert any("hand.W_fi_mm and hand.a_mm" in f for f in fit.not_separable)
    assert fit.estimate["hand.L_mm"] == pytest.approx(84.0, abs=0.01)     # the separable ones still are


def test_E_is_refused_not_fitted(truth_runs):
    base, runs = truth_runs
    with pytest.raises(InputError, match="not identifiable from kinematics"):
        identify(runs, ["hand.L_mm", "hand.E_MPa"], base)
    # and rightly: the path does not depend on E
    a = simulate(4.8, base, 0.5)
    b = simulate(4.8, with_overrides(base, {"hand.E_MPa": 0.5}), 0.5)
    np.testing.assert_allclose(a["x_mm"], b["x_mm"], atol=1e-12)


def test_a_mostly_bad_run_is_excluded_with_a_reason(tmp_path):
    base = load_params()
    rng = np.random.default_rng(1)
    good = _synthetic_poses(with_overrides(base, {"hand.L_mm": 84.0}), 4.8, rng)   # not the start: the fit must move
    bad = good.copy()
    bad.loc[bad.index[: int(len(bad) * 0.7)], "ok"] = False
    with pytest.raises(InputError, match="frames usable"):
        run_data_from_poses(bad, "bad")
    files = []
    for name, t in (("good", good), ("bad", bad)):
        files.append(tmp_path / f"{name}.csv")
        write_poses(t, files[-1], run={"protocol_step_deg": 0.1, "run_id": name})
    out = tmp_path / "fit.json"
    assert main(["identify", *map(str, files), "--params", "hand.L_mm", "--bootstrap", "0", "-o", str(out)]) == 0
    doc = json.loads(out.read_text())["fit"]
    assert list(doc["excluded"]) == [str(files[1])] and "excluded, not fitted" in doc["excluded"][str(files[1])]
    assert doc["estimate"]["hand.L_mm"] == pytest.approx(84.0, abs=0.02)
    assert main(["identify", str(files[0]), "--params", "hand.E_MPa", "-o", str(tmp_path / "e.json")]) == 2


def test_the_cli_says_a_fit_that_does_not_explain_its_runs_once(tmp_path, caplog):
    """Stated noise far below the runs' own: the fit does not explain them, and `lmee identify`
    says so in one line, once (it is also the first of the fit's flags)."""
    base = load_params()
    t = _synthetic_poses(with_overrides(base, {"hand.L_mm": 84.0}), 4.8, np.random.default_rng(2))
    f = tmp_path / "run.csv"
    write_poses(t, f, run={"protocol_step_deg": 0.1, "run_id": "run"})
    with caplog.at_level("INFO", logger="lmee"):
        assert main(["identify", str(f), "--params", "hand.L_mm", "--bootstrap", "0", "--no-profile",
                     "--noise", "0.0001,0.0001", "-o", str(tmp_path / "fit.json")]) == 0
    said = [r.getMessage() for r in caplog.records if "does NOT explain the runs" in r.getMessage()]
    assert len(said) == 1, said
    assert json.loads((tmp_path / "fit.json").read_text())["fit"]["not_separable"][0] == said[0]


def test_a_run_at_another_step_is_refused_naming_the_step(tmp_path):
    base = load_params()
    t = simulate(4.8, base, 0.5)
    t["ok"] = True
    run_data_from_poses(t, "r", step_deg=0.5)                      # its own step: fine
    with pytest.raises(InputError, match=r"r: operation 1 .* at 0.1 deg steps; was it recorded at another step"):
        run_data_from_poses(t, "r", step_deg=0.1)


def test_the_step_comes_from_the_datapackage_or_from_step(tmp_path, capsys):
    base = load_params()
    t = simulate(4.8, with_overrides(base, {"hand.L_mm": 83.0}), 0.5)
    t["ok"] = True
    with_header, bare = tmp_path / "h.csv", tmp_path / "b.csv"
    write_poses(t, with_header, {"lmee_version": "test"}, {"protocol_step_deg": 0.5})
    t.to_csv(bare, index=False)
    fit = ["--params", "hand.L_mm", "--bootstrap", "0", "-o", str(tmp_path / "f.json")]
    assert main(["identify", str(with_header), *fit]) == 0                       # 0.5 from the header
    got = json.loads((tmp_path / "f.json").read_text())["fit"]
    assert got["residual_rms"][str(with_header)]["x_mm"] < 1e-5 and got["estimate"]["hand.L_mm"] == pytest.approx(83.0, abs=1e-3)
    assert main(["identify", str(bare), "--step", "0.5", *fit]) == 0
    assert main(["identify", str(bare), *fit]) == 2
    assert "b.csv: nothing says its run's basic motion" in capsys.readouterr().err
    assert main(["identify", str(with_header), "--step", "0.1", *fit]) == 2
    assert "--step 0.1 but the run was recorded at 0.5 deg steps" in capsys.readouterr().err


def test_sensitivity_of_the_end_point():
    base = load_params()
    t = sensitivity(base, ["hand.L_mm", "hand.d_fi_mm"], rel_range=0.05, points=5, angles=ANGLES, step_deg=0.2,
                    workers=1)
    s = sensitivity_slopes(t, base).set_index("key")
    # the end point moves with the finger length (it was calibrated with it), about 1:3 (0.35) here
    assert 0.25 < s.loc["hand.L_mm", "d_mean_abs_x_per_unit"] < 0.45
    m0, _ = end_point_metrics(base, ANGLES, 0.2)
    m1, _ = end_point_metrics(with_overrides(base, {"hand.L_mm": base.hand.L_mm + 1}), ANGLES, 0.2)
    assert m1 - m0 == pytest.approx(s.loc["hand.L_mm", "d_mean_abs_x_per_unit"], rel=0.1)
    assert len(t) == 10 and t["spread_mm"].notna().all()


def test_an_undetermined_parameter_widens_the_others(truth_runs):
    """When d_fi is reported not determined (here by demanding a precision of 5e-5 of the value), L is refitted
    with d_fi at either end of d_fi's interval and L's interval covers those fits."""
    base, runs = truth_runs
    fit = identify(runs, ["hand.L_mm", "hand.d_fi_mm"], base, bootstrap=0, determined_within=5e-5)
    assert list(fit.not_determined) == ["hand.d_fi_mm"]
    prof = fit.profiled["hand.d_fi_mm"]
    lo_d, hi_d = prof["fixed_at"]
    assert lo_d < 11.0 < hi_d
    Ls = [e["hand.L_mm"] for e in prof["estimates"]]
    assert Ls[0] != pytest.approx(Ls[1], abs=1e-4)                  # L compensates d_fi
    lo, hi = fit.ci["hand.L_mm"]
    assert lo < min(Ls) and max(Ls) < hi
    assert lo <= fit.ci_jacobian["hand.L_mm"][0] and fit.ci_jacobian["hand.L_mm"][1] <= hi


def test_random_effects_pooling():
    """Agreeing runs pool to the fixed-effect mean; disagreeing runs widen the interval to
    their spread (DerSimonian–Laird with Hartung–Knapp; Q, I²)."""
    from scipy import stats

    est, sd = np.array([1.0, 1.0, 1.0, 1.0]), np.full(4, 0.1)
    r = random_effects(est, sd)
    assert r["tau"] == 0 and r["I2"] == 0 and r["mean"] == pytest.approx(1.0)
    assert r["se"] == pytest.approx(0.05)                       # sqrt(1 / sum(w)): never narrower
    est = np.array([0.0, 1.0, 2.0, 3.0])
    r = random_effects(est, sd)
    assert r["Q"] == pytest.approx(np.sum((est - 1.5) ** 2) / 0.01)
    assert r["I2"] > 0.99 and r["p_value"] < 1e-6
    # with τ² dominating, the interval is the t interval of the runs' own spread
    assert r["se"] == pytest.approx(np.std(est, ddof=1) / 2, rel=1e-3)
    assert r["t"] == pytest.approx(stats.t.ppf(0.975, 3))


def _rig_poses(out_dir: str, name: str, g: float, step: float, sets: tuple) -> str:
    """One simulated-rig run and its poses through the user's commands (lmee rig run, lmee
    extract), in this process; the run file is removed once extracted. Top level, so that a
    process pool can call it."""
    from pathlib import Path

    run, poses = Path(out_dir) / f"{name}.mcap", Path(out_dir) / f"{name}.csv"
    rig = ["rig", "run", "--grasp-angle", str(g), "--step", str(step), "-o", str(run)]
    for s in sets:
        rig += ["--set", s]
    assert main(["-q", *rig]) == 0
    assert main(["-q", "extract", str(run), "-o", str(poses)]) == 0
    run.chmod(0o644)
    run.unlink()
    return str(poses)


# (L_mm, d_fi_mm) of three twins, each at least 1.5 mm of L from hand.yaml's 81.99: a fit that
# stayed at the start fails
TWINS = ((79.8, 9.2), (84.6, 11.4), (83.5, 10.6))
RIG_ANGLES = (2.4, 4.8, 7.2)


@pytest.mark.slow
@pytest.mark.xdist_group("heavy-rigs")        # (two processes of rig runs) one at a time (tests/conftest.py)
def test_fit_on_the_simulated_rig_covers_known_twin_geometries(tmp_path):
    """Three twins, each with its own geometry away from the defaults (L 81.99, d_fi 10 mm),
    each recorded at three grasp angles (1 deg steps) on the simulated rig and
    identified from the extracted poses with `lmee identify`, as a user would.

    The twin is not LMEE: its object sinks further in Op 1 and turns differently, as the
    paper's real one did, and that model error — not the camera — dominates the residual.
    What must hold for every twin: L is recovered within 0.5 mm, inside its interval, and never
    reported not determined; d_fi is never reported with false precision — it is inside its
    interval or flagged not determined. (Coverage over many repetitions is shown on LMEE's own
    data in test_interval_coverage_over_seeded_repetitions; here each twin must be covered.)
    """
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    truths = TWINS
    jobs = {}
    # two worker processes (one per core), each running many rig runs in itself
    with ProcessPoolExecutor(max_workers=2, mp_context=multiprocessing.get_context("spawn")) as ex:
        for rep, (L, d) in enumerate(truths):
            for g in RIG_ANGLES:
                sets = ("sim.speed=500", f"sim.seed={rep * 10 + int(g * 10)}", "camera.frame_every_steps=1",
                        f"can.channel=ident-{rep}-{g}", f"sim.twin_hand={{L_mm: {L:.3f}, d_fi_mm: {d:.3f}}}")
                jobs[(rep, g)] = ex.submit(_rig_poses, str(tmp_path), f"r{rep}-{g}", g, 1.0, sets)
        poses = {key: f.result() for key, f in jobs.items()}
    lines = []
    for rep, (L, d) in enumerate(truths):
        out = tmp_path / f"fit{rep}.json"
        files = [poses[(rep, g)] for g in RIG_ANGLES]
        assert main(["-q", "identify", *files, "--bootstrap", "0", "-o", str(out)]) == 0    # step from the tables
        fit = json.loads(out.read_text())["fit"]
        eL, (lo, hi) = fit["estimate"]["hand.L_mm"], fit["ci"]["hand.L_mm"]
        lines.append(f"L {L:.2f} -> {eL:.3f} [{lo:.2f}, {hi:.2f}]; d_fi {d:.2f} -> "
                     f"{fit['estimate']['hand.d_fi_mm']:.2f} {fit['ci']['hand.d_fi_mm']} "
                     f"{'not determined' if 'hand.d_fi_mm' in fit['not_determined'] else ''}")
    print("\n".join(lines))
    for rep, (L, d) in enumerate(truths):
        fit = json.loads((tmp_path / f"fit{rep}.json").read_text())["fit"]
        eL, (lo, hi) = fit["estimate"]["hand.L_mm"], fit["ci"]["hand.L_mm"]
        assert abs(eL - L) < 0.5 and lo <= L <= hi, lines[rep]
        assert abs(eL - 81.99) > 1.0, lines[rep]                               # it moved from the start
        assert "hand.L_mm" not in fit["not_determined"], lines[rep]
        dlo, dhi = fit["ci"]["hand.d_fi_mm"]
        assert dlo <= d <= dhi or "hand.d_fi_mm" in fit["not_determined"], lines[rep]
        # the twin is not LMEE: with the stated noise the fit says it does not explain the runs
        assert not fit["goodness"]["fits"] and fit["not_separable"][0] == fit["goodness"]["line"], lines[rep]


@pytest.mark.parametrize("true_values", [{"hand.L_mm": 84.0, "hand.d_fi_mm": 16.0},     # d_fi +60 %
                                         pytest.param({"hand.L_mm": 110.0, "hand.d_fi_mm": 6.0},    # L +34 %, d_fi -40 %
                                                      marks=pytest.mark.slow)])
def test_a_hand_far_outside_the_old_box_is_found(true_values):
    """The old search was ±30 % of the start: these hands lie outside it. On noise-only LMEE
    data the fit widens the box until the estimate is interior and recovers the truth."""
    base = load_params()
    true = with_overrides(base, true_values)
    rng = np.random.default_rng(5)
    runs = [run_data_from_poses(_synthetic_poses(true, g, rng), f"g{g}") for g in ANGLES]
    fit = identify(runs, list(true_values), base, bootstrap=0)
    assert fit.extra["bound_expansions"] >= 1
    for k, v in true_values.items():
        assert fit.estimate[k] == pytest.approx(v, rel=2e-3), (k, fit.estimate, fit.bounds)
        lo, hi = fit.ci[k]
        assert lo <= v <= hi
        b_lo, b_hi = fit.bounds[k]
        assert b_lo < fit.estimate[k] < b_hi                 # interior, not the box's edge
    assert not any("search bound" in f for f in fit.not_separable)


def test_user_bounds_hold_and_a_fit_at_them_is_flagged():
    base = load_params()
    true = with_overrides(base, {"hand.d_fi_mm": 16.0})
    rng = np.random.default_rng(6)
    runs = [run_data_from_poses(_synthetic_poses(true, g, rng), f"g{g}") for g in ANGLES]
    fit = identify(runs, ["hand.d_fi_mm"], base, bootstrap=0, bounds={"hand.d_fi_mm": (5.0, 15.0)})
    assert fit.bounds["hand.d_fi_mm"] == (5.0, 15.0)
    assert fit.estimate["hand.d_fi_mm"] == pytest.approx(15.0, abs=1e-2)
    assert any("--bounds" in f for f in fit.not_separable)
    assert "search bound" in fit.not_determined["hand.d_fi_mm"]     # its interval is not a determination
    with pytest.raises(InputError, match="must contain the start value"):
        identify(runs, ["hand.d_fi_mm"], base, bootstrap=0, bounds={"hand.d_fi_mm": (12.0, 15.0)})


def test_physical_edge_of_the_search():
    from lmee.analysis.identify import hand_problem, search_bounds

    base = load_params()
    assert hand_problem(base, ANGLES) is None
    assert "rim" in hand_problem(with_overrides(base, {"hand.L_mm": 400.0}), ANGLES)
    assert "reach" in hand_problem(with_overrides(base, {"hand.W_fi_mm": 80.0}), ANGLES)
    start = np.array([base.hand.d_fi_mm, base.hand.L_mm])
    lo, hi, edge, fixed = search_bounds(base, ["hand.d_fi_mm", "hand.L_mm"], start, ANGLES, rel=5.0)
    assert lo[0] > 0 and edge[0, 0]                        # d_fi > 0 is the physical edge
    assert hand_problem(with_overrides(base, {"hand.L_mm": hi[1]}), ANGLES) is None
    assert hand_problem(with_overrides(base, {"hand.L_mm": hi[1] * 1.01}), ANGLES) is not None


def _noise_runs(true, sigma=0.05, step=0.2, angles=ANGLES, seed=1):
    """Noise-only LMEE runs at every basic motion (σ mm in x, y and σ deg in θ)."""
    rng = np.random.default_rng(seed)
    runs = []
    for g in angles:
        t = simulate(g, true, step)
        for c in ("x_mm", "y_mm", "theta_obj_deg"):
            t[c] = t[c] + rng.normal(0, sigma, len(t))
        t["ok"] = True
        runs.append(run_data_from_poses(t, f"g{g}", step))
    return runs


@pytest.mark.slow          # make test; test-fast keeps its module's other tests (its 90 s)
def test_a_hand_on_the_band_of_hands_is_found_with_no_flag_and_the_fit_explains_the_runs():
    """Issue 22's case: a hand far from the configured one with W_fi - d_fi as configured's
    +0.2 mm (L 70.5, d_fi 14.2, W_fi 58.7). The physical edge of W_fi depends on the others
    (the set of hands is a band, not a box): it is found again from the estimate, so the fit no
    longer stops on an edge computed at the start. The truth is inside every interval, nothing
    is flagged, and chi2/nu with the stated noise is ~1."""
    base = load_params()
    truth = {"hand.L_mm": 70.5, "hand.d_fi_mm": 14.2, "hand.W_fi_mm": 58.7}
    fit = identify(_noise_runs(with_overrides(base, truth)), list(truth), base, s_xy_mm=0.05, s_theta_deg=0.05,
                   bootstrap=0)
    for k, v in truth.items():
        lo, hi = fit.ci[k]
        assert lo <= v <= hi, (k, fit.estimate[k], fit.ci[k], fit.bounds[k])
        assert fit.bounds[k][0] < fit.estimate[k] < fit.bounds[k][1]
    assert fit.not_separable == [] and fit.not_determined == {}
    g = fit.goodness
    assert g["fits"] and abs(g["reduced"] - 1) < 0.05 and g["line"].startswith("the fit explains the runs")


def test_a_fit_the_model_cannot_make_says_so_in_one_line_in_the_fit_and_the_summary():
    """LMEE runs whose a_mm (not fitted) is 15 % off: L and d_fi compensate, the residuals stay
    small to the eye, but chi2/nu with the stated noise is far above 1: the fit says it does not
    explain the runs, first among its flags, and summary.md carries it beside the verdict."""
    from lmee.analysis.identify import ClaimSurvival
    from lmee.analysis.report import endpoints_document, summary_markdown
    from lmee.analysis.endpoints import claim_verdict

    base = load_params()
    runs = _noise_runs(with_overrides(base, {"hand.L_mm": 80.0, "hand.a_mm": base.hand.a_mm * 1.15}))
    fit = identify(runs, ["hand.L_mm", "hand.d_fi_mm"], base, s_xy_mm=0.05, s_theta_deg=0.05, bootstrap=0)
    g = fit.goodness
    assert not g["fits"] and g["reduced"] > 1.15 and g["dof"] > 10_000
    assert fit.not_separable[0] == g["line"] and "does NOT explain the runs" in g["line"]
    for k in fit.keys:                         # none at an edge reads as determined
        lo, hi = fit.bounds[k]
        if min(fit.estimate[k] - lo, hi - fit.estimate[k]) <= 1e-3 * (hi - lo):
            assert k in fit.not_determined, (k, fit.estimate, fit.bounds)
    doc = {"configured": {k: base.get(k) for k in fit.keys}, "provenance_of_configured": {k: "x" for k in fit.keys},
           "fit": json.loads(json.dumps(fit.as_dict()))}
    import pandas as pd
    ends = pd.DataFrame([{"run": "g2.4", "grasp_angle_deg": 2.4, "op": op, "cycle": cyc,
                          "exp_x_mm": 28.0 if op == 3 else -28.0, "sim_x_mm": 28.0 if op == 3 else -28.0,
                          "exp_y_mm": 0.0, "sim_y_mm": 0.0, "exp_theta_obj_deg": 0.0, "sim_theta_obj_deg": 0.0}
                         for op, cyc in ((2, 1), (3, 1), (4, 1), (3, 2), (4, 2), (3, 3), (4, 3))])
    prov = {"rig": "sim", "simulated": True, "config_hash": "abc", "lmee_version": "0"}
    cfg = {"campaign": "c", "grasp_angles_deg": [2.4], "repetitions": 1, "protocol_step_deg": 0.2,
           "frame_every_steps": 1}
    md = summary_markdown(endpoints_document(ends, claim_verdict(ends), prov), doc,
                          ClaimSurvival(28.0, 0.1, 28.0, 1.0, True, {}, {}), cfg, prov, {})
    verdict = next(i for i, line in enumerate(md.splitlines()) if line.startswith("- verdict on"))
    assert "does NOT explain the runs" in md.splitlines()[verdict + 1]


def test_a_parameter_within_the_optimisers_resolution_of_an_edge_is_at_the_bound():
    from lmee.analysis.identify import _near_bound

    lo, hi = 10.0, 20.0
    assert _near_bound(20.0 - 1e-5 * (hi - lo), hi, lo, hi)         # least_squares stops ~1e-5 inside
    assert _near_bound(10.0 + 5e-5 * (hi - lo), lo, lo, hi)
    assert not _near_bound(19.9, hi, lo, hi)


def test_a_bad_noise_is_one_line_naming_it(tmp_path, capsys):
    assert main(["identify", str(tmp_path / "none.csv"), "--noise", "0.05", "-o", str(tmp_path / "f.json")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--noise '0.05'" in err[0] and "MM,DEG" in err[0]
    assert not (tmp_path / "f.json").exists()
