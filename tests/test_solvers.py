"""The two solvers against the paper's unreduced equations, each other and invariants."""

import math

import numpy as np
import pytest
from scipy import optimize

from conftest import run_protocol
from lmee.model import _kernel, equations as model
from lmee.model.params import with_overrides
from lmee.protocol import PAPER_GRASP_ANGLES_DEG, Segment, joint_path, mirrored, paper_protocol
from lmee.model.solvers import _constrained_state, solve_path


def residuals_at(params, res, i):
    return model.constraint_residuals(
        params, res.theta_r[i], res.theta_l[i], res.x[i], res.y[i], res.theta_obj[i],
        res.d_r[i], res.d_l[i], res.s_r_prev[i], res.s_l_prev[i], res.theta_obj_prev[i])


@pytest.mark.parametrize("g", PAPER_GRASP_ANGLES_DEG)
def test_exact_satisfies_the_unreduced_constraints_at_every_step(params, paper_runs, g):
    _, res = paper_runs[g]
    assert res.contact.all()
    worst = max(max(map(abs, residuals_at(params, res, i))) for i in range(len(res.x)))
    assert worst < 1e-9


def test_history_carries_from_step_to_step(params, paper_runs):
    _, res = paper_runs[4.8]
    # While in contact the history a step is solved with is the one the last step left.
    assert np.array_equal(res.s_r_prev[1:], res.s_r[:-1])
    assert np.array_equal(res.s_l_prev[1:], res.s_l[:-1])
    assert np.array_equal(res.theta_obj_prev[1:], res.theta_obj[:-1])
    # and it is updated by the rolling distance on each fingertip (DESIGN §5).
    a = params.hand.a_mm
    dth = res.theta_obj - res.theta_obj_prev
    assert np.allclose(res.s_l - res.s_l_prev, (a - res.d_l) * dth, atol=1e-14)
    assert np.allclose(res.s_r - res.s_r_prev, -(a - res.d_r) * dth, atol=1e-14)


@pytest.mark.parametrize("g", [2.4, 7.2])
def test_solution_is_a_local_minimum_along_the_constraint_set(params, paper_runs, g):
    _, res = paper_runs[g]
    for i in range(0, len(res.x), 97):
        args = (params, res.theta_r[i], res.theta_l[i])
        hist = (res.s_r_prev[i], res.s_l_prev[i], res.theta_obj_prev[i])
        p0 = model.total_energy(*args, res.theta_obj[i], res.d_r[i], res.d_l[i])
        guess = (res.x[i], res.y[i], res.theta_obj[i], res.d_l[i])
        for eps in (-1e-3, -1e-5, 1e-5, 1e-3):
            d_r = res.d_r[i] + eps
            z = _constrained_state(*args, d_r, *hist, guess)   # back onto (6), (7), (10), (11)
            assert z is not None
            assert model.total_energy(*args, z[2], d_r, z[3]) > p0


@pytest.mark.filterwarnings("ignore:delta_grad == 0.0")
def test_generic_constrained_optimiser_lands_on_the_same_point(params, paper_runs):
    """trust-constr on the unreduced five-variable problem, started off the solution."""
    path, res = paper_runs[6.0]
    for i in (50, 300, 1200, 2500):
        args = (params, res.theta_r[i], res.theta_l[i])
        hist = (res.s_r_prev[i], res.s_l_prev[i], res.theta_obj_prev[i])
        sol = np.array([res.x[i], res.y[i], res.theta_obj[i], res.d_r[i], res.d_l[i]])
        cons = optimize.NonlinearConstraint(
            lambda v: np.array(model.constraint_residuals(*args, *v, *hist)), 0.0, 0.0,
            jac=lambda v: np.array(model.constraint_jacobian(*args, *v, *hist)))
        start = sol + np.array([0.3, -0.2, 0.01, 0.4, -0.3])
        out = optimize.minimize(lambda v: model.total_energy(params, args[1], args[2], v[2], v[3], v[4]),
                                start, method="trust-constr", constraints=[cons],
                                options={"xtol": 1e-12, "gtol": 1e-12, "maxiter": 2000})
        assert np.abs(out.x - sol).max() < 1e-5, (i, out.x - sol)


@pytest.mark.slow
def test_exact_and_nelder_mead_agree_over_a_full_protocol(params):
    """Every step of a protocol at 0.4 deg basic motions (724 of them; Nelder–Mead costs ~4 ms
    each); at the paper's 0.1 deg the agreement is printed by `make bench` (benchmarks/solver.py,
    --grasp-angle for each angle)."""
    path = joint_path(paper_protocol(4.8), 0.4)
    _agree(params, path)


@pytest.mark.slow
@pytest.mark.parametrize("g", [2.4, 3.6, 6.0, 7.2])
def test_exact_and_nelder_mead_agree_for_the_other_grasp_angles(params, g):
    """At 1 deg basic motions (Nelder–Mead costs ~4 ms a motion): every step of each protocol;
    the paper's 0.1 deg is `make bench`."""
    _agree(params, joint_path(paper_protocol(g), 1.0))


def _agree(params, path):
    qr, ql = np.radians(path.theta_r_deg), np.radians(path.theta_l_deg)
    ex = solve_path(params, qr, ql, "exact")
    nm = solve_path(params, qr, ql, "nelder-mead")
    assert np.array_equal(ex.status, nm.status)
    for f in ("x", "y", "d_r", "d_l", "s_r", "s_l"):
        assert np.abs(getattr(ex, f) - getattr(nm, f)).max() < 1e-6, f
    assert np.degrees(np.abs(ex.theta_obj - nm.theta_obj)).max() < 1e-6


def test_numba_kernel_equals_the_python_loop(params, paper_runs):
    # numba is a required dependency (pyproject.toml): its absence is a broken install, not a skip
    assert _kernel.compiled_exact_path() is not _kernel.exact_path, "numba is not importable: the solver " \
        "runs the Python loop (pip install numba, or make setup)"
    path, res = paper_runs[3.6]
    out, status = _kernel.empty_outputs(len(path))
    h, o = params.hand, params.object
    _kernel.exact_path(res.theta_r, res.theta_l, h.a_mm, h.L_mm, h.W_fi_mm, h.d_fi_mm,
                       o.W_mm, o.w_mm, o.h_mm, out, status)
    assert np.array_equal(status, res.status)
    assert np.abs(out[:, _kernel.X] - res.x).max() < 1e-12
    assert np.abs(out[:, _kernel.TH] - res.theta_obj).max() < 1e-14


def test_the_python_loop_and_numba_give_the_same_doubles_and_small_work_skips_numba(params, monkeypatch):
    """exact_path_for runs small work as the Python loop (no numba import for a protocol or
    two) and numba beyond PYTHON_UP_TO_STEPS or once it is loaded: the results may not depend
    on which ran, so they must be the same bit for bit — on rotated, deep and shallow grasps
    of a changed hand, NaN where out of contact included."""
    from lmee.model.solvers import _geometry

    compiled = _kernel.compiled_exact_path()
    for over in ({}, {"hand.L_mm": 83.5, "object.h_mm": 3.0}):
        p = with_overrides(params, over) if over else params
        for g, rot in ((1.2, 20.0), (4.8, 30.0), (9.6, 25.0)):
            path = joint_path(paper_protocol(g, rot), 0.5)
            qr, ql = np.radians(np.asarray(path.theta_r_deg, float)), np.radians(np.asarray(path.theta_l_deg, float))
            a, sa = _kernel.empty_outputs(len(qr))
            b, sb = _kernel.empty_outputs(len(qr))
            _kernel.exact_path(qr, ql, *_geometry(p), a, sa)
            compiled(qr, ql, *_geometry(p), b, sb)
            assert np.array_equal(sa, sb) and np.array_equal(a, b, equal_nan=True), (over, g, rot)
    monkeypatch.setattr(_kernel, "_compiled", None)
    monkeypatch.setattr(_kernel, "_python_steps", 0)
    monkeypatch.setattr(_kernel, "PYTHON_UP_TO_STEPS", 5000)
    assert _kernel.exact_path_for(3000) is _kernel.exact_path               # one protocol: Python
    assert _kernel.exact_path_for(3000) is not _kernel.exact_path           # the process's 6000th: numba
    assert _kernel.exact_path_for(10) is not _kernel.exact_path             # and numba from then on


@pytest.mark.parametrize("g", [2.4, 7.2])
def test_mirrored_protocol_gives_the_mirrored_path(params, g):
    p = with_overrides(params, {"object.h_mm": 3.0})   # symmetric about the y axis needs w = 0 only
    _, a = run_protocol(p, g)
    _, b = run_protocol(p, g, segments=mirrored(paper_protocol(g)))
    assert np.abs(a.x - a.start[0] + (b.x - b.start[0])).max() < 1e-9
    assert np.abs(a.y - b.y).max() < 1e-9
    assert np.abs(a.theta_obj + b.theta_obj).max() < 1e-12
    assert np.abs(a.d_r - b.d_l).max() < 1e-9 and np.abs(a.d_l - b.d_r).max() < 1e-9


def test_symmetric_grasp_keeps_the_object_upright_and_centred(params, paper_runs):
    path, res = paper_runs[7.2]
    op1 = path.op == 1
    assert np.abs(res.theta_obj[op1]).max() == 0.0
    assert np.abs(res.x[op1] - res.start[0]).max() < 1e-12
    assert np.allclose(res.d_r[op1], res.d_l[op1], atol=1e-12)
    # The object follows the fingertips down: y = L cos g − d_fi sin g (no slip, s = 0).
    g = math.radians(7.2)
    h = params.hand
    assert res.y[op1][-1] == pytest.approx(h.L_mm * math.cos(g) - h.d_fi_mm * math.sin(g), abs=1e-9)


def test_operation_7_returns_the_object_to_its_start(params):
    """The continuous model retraces its path; the discrete one returns to first order in the step."""
    def end_error(step):
        _, res = run_protocol(params, 7.2, step)
        return np.array([abs(res.x[-1] - res.start[0]), abs(res.y[-1] - res.start[1]),
                         abs(np.degrees(res.theta_obj[-1]))]), res

    coarse, res = end_error(0.1)
    fine, _ = end_error(0.05)
    assert coarse[0] < 1e-5 and coarse[1] < 0.02 and coarse[2] < 0.01
    ratio = coarse[1:] / fine[1:]
    assert np.all((ratio > 1.8) & (ratio < 2.2)), ratio
    # The squeeze vanishes as the fingers reach the initial state.
    assert res.d_r[-1] < 1e-6 and res.d_l[-1] < 1e-6


def test_opening_past_the_start_reports_loss_of_contact(params):
    segs = paper_protocol(4.8) + (Segment(7, 1, -1.0, -1.0), Segment(8, 1, 2.0, 2.0))
    path, res = run_protocol(params, 4.8, segments=segs)
    lost = ~res.contact
    assert lost.any() and np.isfinite(np.c_[res.x, res.y, res.theta_obj, res.d_r, res.d_l]).all()
    first = np.flatnonzero(lost)[0]
    assert path.theta_r_deg[first] <= 0.0
    # While lost, the object stays where it was and nothing is squeezed.
    assert np.all(res.x[lost] == res.x[first]) and np.all(res.d_r[lost] == 0.0)
    # Closing the fingers again regrasps it.
    assert res.contact[-1] and res.d_r[-1] > 0


def test_a_gap_at_the_start_is_no_contact_until_the_fingers_touch(params):
    p = with_overrides(params, {"hand.W_fi_mm": params.hand.W_fi_mm + 1.0})
    path, res = run_protocol(p, 4.8)
    lost = np.flatnonzero(~res.contact)
    first_touch = np.flatnonzero(res.contact)[0]
    # Lost at the start of Operation 1 until the 1 mm gap closes, and again at the end
    # of Operation 7 once it reopens; never in between.
    assert 0 < first_touch < 40 and np.all(path.op[lost] != 2) and set(path.op[lost]) == {1, 7}
    assert np.all(res.y[:first_touch] == res.start[1])
    worst = max(max(map(abs, residuals_at(p, res, i))) for i in range(len(res.x)) if res.contact[i])
    assert worst < 1e-9


def test_unknown_solver_is_refused(params):
    with pytest.raises(ValueError, match="unknown solver"):
        solve_path(params, [0.1], [0.1], solver="simplex")
