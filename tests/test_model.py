import math

import numpy as np
import pytest

from lmee.model import equations as model
from lmee.model.params import with_overrides


def test_force_and_energy_follow_eqs_1_and_2():
    E, d, t = 0.2, 3.0, math.radians(25)
    assert model.elastic_force(E, d, t) == pytest.approx(math.pi * E * d**2 / math.cos(t), rel=1e-15)
    assert model.elastic_energy(E, d, t) == pytest.approx(math.pi * E * d**3 / (3 * math.cos(t) ** 2), rel=1e-15)
    # Both have their minimum over the orientation at θ_p = 0 (§II).
    ts = np.radians(np.linspace(-30, 30, 61))
    assert ts[np.argmin([model.elastic_energy(E, d, x) for x in ts])] == 0.0


def test_fingertip_origins_eqs_3_4(params):
    h = params.hand
    (orx, ory), (olx, oly) = model.fingertip_origins(params, 0.0, 0.0)
    assert (orx, ory) == pytest.approx((h.W_fi_mm - h.d_fi_mm, h.L_mm))
    assert (olx, oly) == pytest.approx((-(h.W_fi_mm - h.d_fi_mm), h.L_mm))
    # Rotating a finger inward moves its fingertip towards the middle, along a circle
    # about its foot of radius √(L² + d_fi²).
    q = math.radians(10)
    (orx, ory), (olx, oly) = model.fingertip_origins(params, q, q)
    assert orx < h.W_fi_mm - h.d_fi_mm and olx == pytest.approx(-orx) and oly == pytest.approx(ory)
    assert math.hypot(orx - h.W_fi_mm, ory) == pytest.approx(math.hypot(h.L_mm, h.d_fi_mm))


def test_start_pose_satisfies_all_constraints_with_zero_squeeze(params):
    # Operation 1's initial condition: θ = d = 0, object centred at (0, L), s = 0.
    res = model.constraint_residuals(params, 0.0, 0.0, 0.0, params.hand.L_mm, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    assert max(map(abs, res)) < 1e-12


def test_constraint_jacobian_matches_finite_differences(params):
    p = with_overrides(params, {"object.w_mm": 1.5, "object.h_mm": -2.0})
    rng = np.random.default_rng(7)
    for _ in range(20):
        qr, ql = rng.uniform(-0.4, 0.5, 2)
        z = np.array([rng.uniform(-20, 20), rng.uniform(60, 90), rng.uniform(-0.3, 0.3),
                      rng.uniform(0, 10), rng.uniform(0, 10)])
        hist = (rng.uniform(-3, 3), rng.uniform(-3, 3), rng.uniform(-0.3, 0.3))

        def f(v):
            return np.array(model.constraint_residuals(p, qr, ql, *v, *hist))

        jac = np.array(model.constraint_jacobian(p, qr, ql, *z, *hist))
        h = 1e-6
        fd = np.column_stack([(f(z + h * e) - f(z - h * e)) / (2 * h) for e in np.eye(5)])
        assert np.allclose(jac, fd, atol=1e-7)


def test_total_energy_is_eq_12(params):
    E = params.hand.E_MPa
    qr, ql, th, dr, dl = 0.3, 0.1, 0.05, 2.0, 3.0
    expect = math.pi * E / 3 * (dr**3 / math.cos(qr - th) ** 2 + dl**3 / math.cos(ql + th) ** 2)
    assert model.total_energy(params, qr, ql, th, dr, dl) == pytest.approx(expect, rel=1e-14)


def test_simulate_builds_its_path_once_and_its_tables_are_the_composition():
    """lmee.simulate shares the protocol's path per (grasp angle, step), read-only; each call's
    table is its own (changing one leaves the next alone) and equals, bit for bit, the table of
    the path built afresh and solved (issue 23 goal 4: the speed comes from not rebuilding)."""
    from lmee.model.equations import elastic_energy, elastic_energy_and_force, elastic_force
    from lmee.model.params import load_params
    from lmee.model.simulation import protocol_path, simulate, simulate_path
    from lmee.protocol import joint_path, paper_protocol

    params = load_params()
    a = simulate(4.8, params, 0.5)
    path, qr, ql = protocol_path(4.8, 0.5)
    assert protocol_path(4.8, 0.5)[0] is path and not path.theta_r_deg.flags.writeable and not qr.flags.writeable
    fresh, _ = simulate_path(joint_path(paper_protocol(4.8), 0.5), params)
    assert a.equals(fresh)
    a.loc[0, "theta_r_deg"] = 99.0
    a["x_mm"] += 1.0
    assert simulate(4.8, params, 0.5).equals(fresh)                  # the shared path is untouched
    d, th = np.linspace(0, 3, 50), np.linspace(-0.4, 0.4, 50)
    e, f = elastic_energy_and_force(0.2, d, th)
    assert np.array_equal(e, elastic_energy(0.2, d, th)) and np.array_equal(f, elastic_force(0.2, d, th))
