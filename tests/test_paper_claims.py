"""The paper's claim (§VI-C, Fig. 9) with the default parameters."""

import numpy as np
import pytest

from lmee.calibrate import mean_abs_op2_end_mm, op_end_x_mm
from lmee.protocol import PAPER_GRASP_ANGLES_DEG


def test_end_points_agree_across_grasp_angles_near_28_mm(params):
    op2 = np.array([op_end_x_mm(params, g, 2)[0] for g in PAPER_GRASP_ANGLES_DEG])
    op3 = np.array([op_end_x_mm(params, g, 3) for g in PAPER_GRASP_ANGLES_DEG])  # (5 angles, 3 cycles)
    # CCW moves the object left, CW right.
    assert np.all(op2 < 0) and np.all(op3 > 0)
    # Independent of the grasp force: the spread across the five angles is well under 1 mm ...
    assert np.ptp(op2) < 0.5
    for c in range(3):
        assert np.ptp(op3[:, c]) < 0.5
    # ... and the end points are at about ±28 mm.
    assert np.all(np.abs(np.abs(op2) - 28.0) < 0.5)
    assert np.all(np.abs(op3 - 28.0) < 0.5)
    # Every Operation 3 ends where the first one did (the back-and-forth is repeatable).
    assert np.abs(op3 - op3[:, :1]).max() < 0.01


def test_calibrated_finger_length_reproduces_28_mm(params):
    assert params.provenance["hand.L_mm"] == "calibrated"
    assert mean_abs_op2_end_mm(params) == pytest.approx(28.0, abs=0.01)
