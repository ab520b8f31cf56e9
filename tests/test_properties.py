"""Property tests over parameters and angles: no NaN, no exception, contact reported."""

import math

import numpy as np
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from lmee.model.params import with_overrides
from lmee.protocol import Segment, joint_path, paper_protocol
from lmee.model.simulation import max_grasp_angle_deg, simulate, simulate_path
from lmee.model.solvers import STATUS_NAMES

geometry = st.fixed_dictionaries({
    "hand.a_mm": st.floats(8, 35),
    "hand.L_mm": st.floats(40, 150),
    "hand.d_fi_mm": st.floats(0, 20),
    "object.W_mm": st.floats(15, 90),
    "object.w_mm": st.floats(-3, 3),
    "object.h_mm": st.floats(-10, 10),
    "gap_mm": st.floats(-2, 2),           # W_fi off the touching value: a gap or a preload
})


def make_params(base, g, min_grasp_deg):
    """Parameters from drawn geometry, and their largest grasp angle; draws whose
    largest grasp angle is below ``min_grasp_deg`` are rejected, not passed."""
    g = dict(g)
    gap = g.pop("gap_mm")
    g["hand.W_fi_mm"] = g["hand.a_mm"] + g["object.W_mm"] / 2 + g["hand.d_fi_mm"] + gap
    p = with_overrides(base, g)
    g_max = max_grasp_angle_deg(p)
    assume(g_max > min_grasp_deg)
    return p, g_max


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(geom=geometry, frac=st.floats(0.05, 0.9), step=st.floats(0.05, 2.0))
def test_protocol_never_gives_nan_or_raises(params, geom, frac, step):
    p, g_max = make_params(params, geom, 0.1)
    table = simulate(frac * g_max, params=p, step_deg=step)
    numeric = table.drop(columns=["contact", "status"]).to_numpy(dtype=float)
    assert np.isfinite(numeric).all()
    assert set(table["status"]) <= set(STATUS_NAMES.values())
    held = table["contact"].to_numpy()
    assert (table.loc[held, ["d_r_mm", "d_l_mm"]] >= 0).all().all()
    assert (table.loc[~held, ["d_r_mm", "d_l_mm", "energy_mJ", "force_r_N"]] == 0).all().all()
    assert (table["energy_mJ"] >= 0).all()


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(geom=geometry, open_deg=st.floats(0.5, 15), close_deg=st.floats(0.0, 30))
def test_opening_wide_always_reports_loss_of_contact(params, geom, open_deg, close_deg):
    p, g_max = make_params(params, geom, 0.5)
    g = 0.5 * g_max
    segs = paper_protocol(g) + (Segment(8, 1, -open_deg - 2.5, -open_deg - 2.5),
                                Segment(9, 1, min(close_deg, open_deg + 2.5), min(close_deg, open_deg + 2.5)))
    table, res = simulate_path(joint_path(segs, 0.25), p)
    assert np.isfinite(table.drop(columns=["contact", "status"]).to_numpy(dtype=float)).all()
    opened = (table["op"] == 8).to_numpy()
    assert not table["contact"].to_numpy()[opened][-1]
    assert math.isfinite(res.x[-1])
