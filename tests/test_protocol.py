import numpy as np
import pytest

from lmee.protocol import PAPER_GRASP_ANGLES_DEG, joint_path, mirrored, paper_protocol


def test_paper_grasp_angles():
    assert np.allclose(np.diff(PAPER_GRASP_ANGLES_DEG), 1.2) and PAPER_GRASP_ANGLES_DEG[0] == 2.4


@pytest.mark.parametrize("g", PAPER_GRASP_ANGLES_DEG)
def test_operations_end_on_their_targets(g):
    path = joint_path(paper_protocol(g), 0.1)
    op, cyc, r, l = path.op, path.cycle, path.theta_r_deg, path.theta_l_deg
    last = lambda o, c=1: np.flatnonzero((op == o) & (cyc == c))[-1]
    assert (r[last(1)], l[last(1)]) == pytest.approx((g, g))            # Op 1: grasp inward
    assert (r[last(2)], l[last(2)]) == pytest.approx((g + 20, g - 20))  # Op 2: CCW 20
    for c in (1, 2, 3):
        assert (r[last(3, c)], l[last(3, c)]) == pytest.approx((g - 20, g + 20))  # Op 3: CW 40
        assert (r[last(4, c)], l[last(4, c)]) == pytest.approx((g + 20, g - 20))  # Op 4: CCW 40
    assert (r[last(6)], l[last(6)]) == pytest.approx((g, g))            # Op 6: back to Op 1
    assert r[-1] == 0.0 and l[-1] == 0.0                                # Op 7: exactly home
    assert list(dict.fromkeys(zip(op.tolist(), cyc.tolist()))) == [
        (1, 1), (2, 1), (3, 1), (4, 1), (3, 2), (4, 2), (3, 3), (4, 3), (6, 1), (7, 1)]


@pytest.mark.parametrize("step", [0.01, 0.1, 0.7])
def test_increments_never_exceed_the_step(step):
    path = joint_path(paper_protocol(4.8), step)
    dr = np.abs(np.diff(np.r_[0.0, path.theta_r_deg]))
    dl = np.abs(np.diff(np.r_[0.0, path.theta_l_deg]))
    assert max(dr.max(), dl.max()) <= step * (1 + 1e-9)
    # Every operation is cut in equal increments as coarse as the step allows.
    assert len(path) == sum(int(np.ceil(abs(s.dtheta_r_deg) / step - 1e-9)) for s in paper_protocol(4.8))


def test_mirror_swaps_the_fingers():
    segs = paper_protocol(3.6)
    m = joint_path(mirrored(segs), 0.1)
    p = joint_path(segs, 0.1)
    assert np.array_equal(m.theta_r_deg, p.theta_l_deg) and np.array_equal(m.theta_l_deg, p.theta_r_deg)


def test_bad_step_is_refused():
    with pytest.raises(ValueError, match="step_deg"):
        joint_path(paper_protocol(2.4), 0.0)
