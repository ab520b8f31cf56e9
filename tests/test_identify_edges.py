"""Identification at the edge of reach (issue 37): noise-only LMEE runs of hands whose
fingertips barely reach the object at the smallest grasp angle, and of corners of the range a
fit promises (L 60–110 mm, d_fi 5–18 mm, W_fi − d_fi within ±2 mm of a + W_obj/2)."""

from __future__ import annotations

import numpy as np
import pytest

import lmee.analysis.identify as I
from lmee.model.params import load_params, with_overrides
from lmee.model.simulation import simulate

KEYS = ["hand.L_mm", "hand.d_fi_mm", "hand.W_fi_mm"]
ANGLES = (2.4, 4.8, 7.2)
NOISE = 0.05                       # mm and deg


def _hand(L, d_fi, delta):
    """L, d_fi and W_fi − d_fi = a + W_obj/2 + delta."""
    base = load_params()
    return with_overrides(base, {"hand.L_mm": L, "hand.d_fi_mm": d_fi,
                                 "hand.W_fi_mm": d_fi + base.hand.a_mm + base.object.W_mm / 2 + delta})


def _runs(p, step, seed=0):
    rng = np.random.default_rng(seed)
    out = []
    for g in ANGLES:
        t = simulate(g, p, step).copy()
        for c in ("x_mm", "y_mm", "theta_obj_deg"):
            t[c] += rng.normal(0, NOISE, len(t))
        t["ok"] = True
        out.append(I.run_data_from_poses(t, f"g{g}", step_deg=step))
    return out


@pytest.mark.slow
def test_a_profile_ends_at_the_physical_edge_and_never_ends_the_fit():
    """A profile end beyond what is a hand for the runs (W_fi so wide that the fingertips no
    longer reach the object at 2.4 deg) is moved back to the edge and said so; the free
    parameters are refitted from the estimate (before, from the configured start, which with
    that W_fi is not a hand: the whole fit ended with 'the starting parameters are not a hand')."""
    true = _hand(60.0, 10.0, 0.8)
    runs = _runs(true, 1.0)
    est = np.array([true.get(k) for k in KEYS])
    ci = {"hand.L_mm": (59.0, 61.0), "hand.d_fi_mm": (9.5, 10.5), "hand.W_fi_mm": (est[2] - 5.0, est[2] + 5.0)}
    lo, hi = est * 0.5, est * 1.5
    prof, _ = I._profiles(runs, KEYS, KEYS[:2], [KEYS[2]], load_params(), est, dict(ci), lo, hi, list(ANGLES),
                          NOISE, NOISE, 0.1)
    w = prof["hand.W_fi_mm"]
    assert w["edge"] == [False, True] and w["fixed_at"][0] == pytest.approx(est[2] - 5.0)
    edge = w["fixed_at"][1]
    assert est[2] < edge < est[2] + 5.0 and "stops at the edge of what is a hand" in w["note"]
    at = with_overrides(true, {"hand.W_fi_mm": edge})
    beyond = with_overrides(true, {"hand.W_fi_mm": edge + 0.01})
    assert I.hand_problem(at, ANGLES) is None and "do not reach the object at 2.4" in I.hand_problem(beyond, ANGLES)
    assert len(w["estimates"]) == 2 and all(set(e) == set(KEYS[:2]) for e in w["estimates"])


def _found(true, fit, runs):
    """Each found: χ² at the estimate within 1 of χ² at the truth, no flag, the truth inside 3
    half-widths of the reported interval."""
    fun = I._residual_fn(KEYS, load_params(), runs, NOISE, NOISE)
    chi2 = lambda x: float(np.sum(np.square(fun(np.asarray(x, float)))))       # noqa: E731
    truth = [true.get(k) for k in KEYS]
    assert chi2([fit.estimate[k] for k in KEYS]) <= chi2(truth) + 1.0, (fit.estimate, truth)
    assert fit.goodness["fits"] and not fit.not_determined and not fit.not_separable, fit.not_separable
    for k, t in zip(KEYS, truth):
        lo, hi = fit.ci[k]
        half = 0.5 * (hi - lo)
        assert abs(fit.estimate[k] - t) <= 3 * half, (k, fit.estimate[k], t, half)


#: tips reaching the object by ~1.7 and ~1.1 mm at 2.4 deg; the hand by ~2.0 mm that the fit
#: from the configured start stopped short of (d_fi 0.97 mm and W_fi 1.09 mm off, chi2/nu 26)
#: is tests/test_identify_band.py's (its own file: it runs beside these on the other core)
EDGE_HANDS = [(60.0, 10.0, 0.8), (62.0, 6.0, 1.5)]


@pytest.mark.slow
@pytest.mark.parametrize("hand", EDGE_HANDS, ids=[f"L{h[0]:g}-dfi{h[1]:g}-gap{h[2]:+g}" for h in EDGE_HANDS])
def test_a_hand_at_the_edge_of_reach_is_found_from_the_configured_start(hand):
    check_found_from_the_configured_start(hand)


def check_found_from_the_configured_start(hand):
    true = _hand(*hand)
    assert 0.5 < I.reach_margin_mm(true, 2.4) < 3.0
    runs = _runs(true, 0.2)
    fit = I.identify(runs, KEYS, load_params(), s_xy_mm=NOISE, s_theta_deg=NOISE, bootstrap=0)
    _found(true, fit, runs)
