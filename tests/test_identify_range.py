"""Identification over the range a fit promises (issues 22 and 37): 12 hands drawn across it
(L 60–110 mm, d_fi 5–18 mm, W_fi − d_fi within ±2 mm of a + W_obj/2), each found from the
configured start by tests/test_identify_edges.py's property; and the coverage of the intervals
over noise seeds for the second hand at the reach edge. Its own file, so that it runs beside
test_identify_edges.py on the other core (pytest-xdist runs a file on one worker)."""

from __future__ import annotations

import numpy as np
import pytest

from lmee.analysis.identify import hand_problem
from lmee.model.params import load_params, with_overrides
from test_identify_edges import ANGLES, COVERAGE_HANDS, check_coverage, check_found


def _drawn_hands(n=12, seed=2026):
    """Hands spread over the physical range, drawn with a seed, each a hand at the three
    grasp angles."""
    base = load_params()
    gap = base.hand.W_fi_mm - base.hand.d_fi_mm
    draw = np.random.default_rng(seed)
    out = []
    while len(out) < n:
        L, d, c = draw.uniform(60, 110), draw.uniform(5, 18), gap + draw.uniform(-2, 2)
        truth = with_overrides(base, {"hand.L_mm": L, "hand.d_fi_mm": d, "hand.W_fi_mm": c + d})
        if hand_problem(truth, ANGLES) is None:
            out.append(truth)
    return out


@pytest.mark.slow
def test_any_hand_of_the_range_is_found_from_the_configured_start():
    for j, true in enumerate(_drawn_hands()):
        check_found(true, seed=100 + j)


@pytest.mark.slow
def test_the_intervals_of_another_edge_hand_cover_the_truth_over_noise_seeds():
    check_coverage(COVERAGE_HANDS[1])
