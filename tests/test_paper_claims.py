"""The paper's claim (§VI-C, Fig. 9) with the default parameters."""

import numpy as np
import pytest

from lmee.analysis.endpoints import MANIPULATION_ENDS, simulated_end_points
from lmee.analysis.identify import calibrate_finger_length, end_point_metrics
from lmee.protocol import PAPER_GRASP_ANGLES_DEG


def _ends(params):
    e = simulated_end_points(params, PAPER_GRASP_ANGLES_DEG)
    return {key: g["x_mm"].to_numpy() for key, g in e.groupby(["op", "cycle"])}   # (op, cycle) -> x per angle


def test_end_points_do_not_depend_on_the_grasp_angle(params):
    """The paper's real claim: whatever the grasp force, each manipulation end point is the same."""
    ends = _ends(params)
    assert set(ends) == set(MANIPULATION_ENDS)
    # CCW (Op 2, Op 4) moves the object left, CW (Op 3) right
    for (op, _), x in ends.items():
        assert np.all(x < 0) if op in (2, 4) else np.all(x > 0)
    # the spread of one end point across the five grasp angles is well under the 1 mm "about"
    for x in ends.values():
        assert np.ptp(x) < 0.5
    # every Operation 3 ends where the first one did (the back-and-forth is repeatable)
    for op in (3, 4):
        assert np.abs(ends[(op, 2)] - ends[(op, 1)]).max() < 0.01
        assert np.abs(ends[(op, 3)] - ends[(op, 1)]).max() < 0.01


def test_regression_calibrated_L_puts_the_end_points_at_28_mm(params):
    """A regression check, not a test of the paper: L (hand.yaml) was calibrated so that the
    manipulation end points average |x| = 28 mm; the code must still give that."""
    assert params.provenance["hand.L_mm"] == "calibrated"
    mean_abs, _ = end_point_metrics(params, PAPER_GRASP_ANGLES_DEG)
    assert mean_abs == pytest.approx(28.0, abs=0.01)
    assert calibrate_finger_length(params) == pytest.approx(params.hand.L_mm, abs=0.01)
