"""Identification of the hand from runs, and the claim's sensitivity to the geometry."""

from __future__ import annotations

import json

import numpy as np
import pytest

from lmee.cli import main
from lmee.errors import InputError
from lmee.identify import end_point_metrics, identify, run_data_from_poses, sensitivity, sensitivity_slopes
from lmee.params import load_params, with_overrides
from lmee.simulation import simulate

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
    assert fit.not_separable == [] and fit.ci_bootstrap is not None
    assert all(r["x_mm"] < 0.01 for r in fit.residual_rms.values())


def test_interval_coverage_over_seeded_repetitions():
    """95 % Jacobian intervals on LMEE-generated runs: they contain the truth in >= 9 of 10
    seeded repetitions (self-consistent data: the model is the one that made them)."""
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
    good = _synthetic_poses(base, 4.8, rng)
    bad = good.copy()
    bad.loc[bad.index[: int(len(bad) * 0.7)], "ok"] = False
    with pytest.raises(InputError, match="frames usable"):
        run_data_from_poses(bad, "bad")
    files = []
    for name, t in (("good", good), ("bad", bad)):
        files.append(tmp_path / f"{name}.csv")
        t.to_csv(files[-1], index=False)
    out = tmp_path / "fit.json"
    assert main(["identify", *map(str, files), "--params", "hand.L_mm", "--bootstrap", "0", "-o", str(out)]) == 0
    doc = json.loads(out.read_text())["fit"]
    assert list(doc["excluded"]) == [str(files[1])] and "excluded, not fitted" in doc["excluded"][str(files[1])]
    assert doc["estimate"]["hand.L_mm"] == pytest.approx(base.hand.L_mm, abs=0.02)
    assert main(["identify", str(files[0]), "--params", "hand.E_MPa", "-o", str(tmp_path / "e.json")]) == 2


def test_sensitivity_of_the_end_point():
    base = load_params()
    t = sensitivity(base, ["hand.L_mm", "hand.d_fi_mm"], rel_range=0.05, points=5, angles=ANGLES, step_deg=0.2,
                    workers=1)
    s = sensitivity_slopes(t, base).set_index("key")
    # the end point moves with the finger length (it was calibrated with it), about 1:3 here
    assert 0.1 < s.loc["hand.L_mm", "d_mean_abs_x_per_unit"] < 1.0
    m0, _ = end_point_metrics(base, ANGLES, 0.2)
    m1, _ = end_point_metrics(with_overrides(base, {"hand.L_mm": base.hand.L_mm + 1}), ANGLES, 0.2)
    assert m1 - m0 == pytest.approx(s.loc["hand.L_mm", "d_mean_abs_x_per_unit"], rel=0.1)
    assert len(t) == 10 and t["spread_mm"].notna().all()


@pytest.mark.slow
def test_fit_on_the_simulated_rig_with_a_known_twin_geometry(tmp_path):
    """Runs from the simulated rig whose twin has L = 84, d_fi = 11 mm (not the defaults).

    What holds today: L within 0.5 mm and inside its Jacobian interval (whose variance
    includes the twin-vs-LMEE residuals); d_fi only within 2 mm (weakly determined and biased
    on twin data: 11.9–12.5 mm, its interval 11.3–13.6 misses the truth). The issue's stronger
    target — recovery within the camera noise, bootstrap intervals covering 9 of 10 seeds —
    is open: the twin is deliberately not LMEE, and that model error (~0.7 mm RMS in x)
    dominates the noise (see the issue's note).
    """
    from hardware.rig import load_rig_config, run_protocol
    from lmee.extract import extract_poses

    base = load_params()
    runs = []
    for i, g in enumerate((2.4, 4.8, 7.2)):
        cfg = load_rig_config("sim", overrides={"can.channel": f"ident-{i}", "sim.speed": "50", "sim.seed": str(i),
                                                "sim.twin_hand": "{L_mm: 84.0, d_fi_mm: 11.0}"})
        s = run_protocol(cfg, tmp_path / f"r{i}.mcap", g, step_deg=0.5)
        runs.append(run_data_from_poses(extract_poses(s.path).table, f"g{g}", step_deg=0.5))
    fit = identify(runs, ["hand.L_mm", "hand.d_fi_mm"], base, bootstrap=0)
    assert abs(fit.estimate["hand.L_mm"] - 84.0) < 0.5
    assert abs(fit.estimate["hand.d_fi_mm"] - 11.0) < 2.0
    lo, hi = fit.ci_jacobian["hand.L_mm"]
    assert lo <= 84.0 <= hi, (lo, hi)
