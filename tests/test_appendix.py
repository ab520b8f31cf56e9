"""The Appendix: eq. (2) against the virtual-spring integral (13)–(14), and Fig. 11's claim."""

import math

import numpy as np
import pytest

from lmee.model import appendix
from lmee.model.equations import elastic_energy

E, A = 0.2, 20.0


@pytest.mark.parametrize("d, rel", [(0.1, 1e-11), (1.0, 1e-11), (5.0, 1e-11), (12.0, 1e-11), (17.0, 1e-11),
                                    (19.0, 1e-7)])   # near d = a the cap reaches the steep equator
def test_quadrature_matches_the_closed_form_at_theta_0(d, rel):
    assert appendix.spring_energy(E, A, d, 0.0) == pytest.approx(appendix.energy_theta0_exact(E, A, d), rel=rel)


def test_quadrature_has_converged():
    fine = appendix.spring_energy(E, A, 8.0, math.radians(30), n_rho=128, n_phi=256)
    assert appendix.spring_energy(E, A, 8.0, math.radians(30)) == pytest.approx(fine, rel=1e-10)


def test_eq2_is_the_small_displacement_limit():
    ds = np.array([0.01, 0.1, 0.5, 1.0, 2.0, 5.0, 10.0])
    ratio = np.array([appendix.spring_energy(E, A, d, 0.0) / elastic_energy(E, d, 0.0) for d in ds])
    assert abs(ratio[0] - 1) < 1e-3 and abs(ratio[2] - 1) < 0.01
    # The deviation grows linearly with d: measured here as (13) = (2) · (1 − d / 4a).
    assert np.allclose(ratio, 1 - ds / (4 * A), atol=1e-9)
    assert 1 - ratio[-1] == pytest.approx(0.125, abs=1e-9)     # 12.5 % low at d = a/2


def test_fig11_claim_under_our_reading():
    """∬kQT² over S does not depend on the orientation, says Fig. 11.

    With vertical springs over the base it holds to first order only: the integral
    scales exactly as cos θ_p (1.5 % at 10 deg, 13 % at 30 deg), so the spring energy goes
    as 1/cos θ_p where eq. (2) has 1/cos² θ_p.
    """
    for d in (0.5, 3.0, 8.0):
        q0 = appendix.qt2_integral(E, A, d, 0.0)
        t = np.radians([5, 10, 20, 30])
        q = np.array([appendix.qt2_integral(E, A, d, x) for x in t])
        assert np.allclose(q / q0, np.cos(t), rtol=1e-9)
        assert np.all(np.abs(q / q0 - 1)[:2] < 0.016)
        p = np.array([appendix.spring_energy(E, A, d, x) for x in t])
        assert np.allclose(p * np.cos(t), appendix.spring_energy(E, A, d, 0.0), rtol=1e-9)


def test_out_of_model_inputs_are_refused():
    with pytest.raises(ValueError, match="outside"):
        appendix.spring_energy(E, A, 20.0, 0.0)
    limit = appendix.max_tilt_rad(A, 10.0)
    with pytest.raises(ValueError, match="base"):
        appendix.spring_energy(E, A, 10.0, limit + 1e-3)
    assert appendix.spring_energy(E, A, 10.0, limit - 1e-3) > 0
    assert appendix.spring_energy(E, A, 0.0, 0.3) == 0.0


def test_table_and_plot(tmp_path):
    from lmee.plots import plot_appendix

    table = appendix.appendix_table(E, A, [0.5, 5.0, 10.0], [0, 15, 30, 45])
    assert {"ratio_springs_to_eq2", "qt2_ratio_to_theta0"} <= set(table.columns)
    assert len(table) == 12 - 1    # 45 deg at d = 10 mm reaches below the base and is left out
    out = plot_appendix(table, tmp_path / "appendix.png")
    from runs import assert_is_figure
    assert_is_figure(out)
