import os
import subprocess
import tempfile
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]

# The suite leaves the machine and the checkout alone. Everything lmee would write to a
# machine-wide default goes to this session's own temporary folder instead: the rig locks (a
# lab's worker or a second test session on the same machine is not disturbed), calibration
# files, the queue; a lab's environment (a live view, a worker's status file) is not inherited.
SESSION_DIR = Path(tempfile.mkdtemp(prefix="lmee-test-session-"))
for _name, _sub in (("LMEE_RIG_LOCK_DIR", "locks"), ("LMEE_CALIBRATION_DIR", "calibration"),
                    ("XDG_STATE_HOME", "state")):
    os.environ[_name] = str(SESSION_DIR / _sub)
    (SESSION_DIR / _sub).mkdir()
os.environ["LMEE_QUEUE"] = str(SESSION_DIR / "queue.sqlite")
for _name in ("LMEE_LIVE", "LMEE_STATUS_FILE", "LMEE_QUEUE_ITEM", "LMEE_RIG_LOCK_OWNER"):
    os.environ.pop(_name, None)

# hypothesis keeps its example database and caches out of the checkout (it writes ./.hypothesis)
from hypothesis import settings as _hsettings  # noqa: E402
from hypothesis.configuration import set_hypothesis_home_dir  # noqa: E402

set_hypothesis_home_dir(SESSION_DIR / "hypothesis")
_hsettings.register_profile("lmee", database=None)
_hsettings.load_profile("lmee")

from lmee.model.params import load_params  # noqa: E402
from lmee.protocol import PAPER_GRASP_ANGLES_DEG, joint_path, paper_protocol  # noqa: E402
from lmee.model.solvers import solve_path  # noqa: E402

# Files the tests may leave in the checkout: Python's and pytest's own caches, and what
# `make setup` made before the tests. Anything else new or changed is the suite's doing.
_ALLOWED = ("__pycache__/", ".pytest_cache/", ".venv", "lmee.egg-info/")


def checkout_state() -> dict:
    """Every file git does not track cleanly (untracked, ignored, modified), with its size and
    mtime: what a finished campaign (results/, .snakemake/) and its inputs consist of."""
    out = subprocess.run(["git", "status", "--porcelain", "--ignored", "--untracked-files=all", "-z"], cwd=REPO,
                         capture_output=True, check=True).stdout.decode()
    state = {}
    for entry in filter(None, out.split("\0")):
        rel = entry[3:]
        if any(part in f"{rel}/" or rel.startswith(part) for part in _ALLOWED):
            continue
        p = REPO / rel
        try:
            st = p.stat()
            state[rel] = (entry[:2], st.st_size, st.st_mtime_ns)
        except OSError:
            state[rel] = (entry[:2], None, None)
    return state


def pytest_sessionstart(session):
    session.config._lmee_checkout_before = checkout_state()


def pytest_sessionfinish(session, exitstatus):
    import shutil
    shutil.rmtree(SESSION_DIR, ignore_errors=True)


def pytest_collection_modifyitems(session, config, items):
    # the checkout test runs last, after everything it watches
    last = [i for i in items if i.nodeid.endswith("test_the_suite_leaves_the_checkout_alone")]
    items[:] = [i for i in items if i not in last] + last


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
