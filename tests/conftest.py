import os
import tempfile

import numpy as np
import pytest

# The tests drive simulated rigs: they hold a rig lock of their own, never the machine's
# (a lab's worker or a second test session on the same machine is not disturbed).
os.environ.setdefault("LMEE_RIG_LOCK_DIR", tempfile.mkdtemp(prefix="lmee-test-locks-"))

from lmee.model.params import load_params
from lmee.protocol import PAPER_GRASP_ANGLES_DEG, joint_path, paper_protocol
from lmee.model.solvers import solve_path


@pytest.fixture(scope="session")
def params():
    return load_params()


def run_protocol(params, grasp_angle_deg, step_deg=0.1, solver="exact", segments=None):
    """Joint path and PathResult of a protocol (the paper's by default)."""
    segs = segments if segments is not None else paper_protocol(grasp_angle_deg)
    path = joint_path(segs, step_deg)
    res = solve_path(params, np.radians(path.theta_r_deg), np.radians(path.theta_l_deg), solver=solver)
    return path, res


@pytest.fixture(scope="session")
def paper_runs(params):
    """The exact solver over the paper's protocol for all five grasp angles at 0.1 deg."""
    return {g: run_protocol(params, g) for g in PAPER_GRASP_ANGLES_DEG}
