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
# every document the runner emits and the view takes (the review's replayed ones too) is held to
# lmee.documents.KINDS in the suite, in its subprocesses too (off in production)
os.environ.setdefault("LMEE_CHECK_DOCUMENTS", "1")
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


def checkout_diff(before: dict, after: dict) -> list[str]:
    """What is new, gone or changed between two :func:`checkout_state` readings."""
    out = [f"new: {k}" for k in sorted(set(after) - set(before))]
    out += [f"gone: {k}" for k in sorted(set(before) - set(after))]
    out += [f"changed: {k} {before[k]} -> {after[k]}" for k in sorted(set(before) & set(after))
            if before[k] != after[k]]
    return out


def _is_worker(config) -> bool:
    return hasattr(config, "workerinput")           # a pytest-xdist worker (make test runs two)


def pytest_sessionstart(session):
    if not _is_worker(session.config):
        session.config._lmee_checkout_before = checkout_state()
    session.config._lmee_modules = set()


def _project_modules() -> set[str]:
    out = set()
    for pkg in ("lmee", "hardware"):
        for f in (REPO / pkg).rglob("*.py"):
            parts = f.relative_to(REPO).with_suffix("").parts
            out.add(".".join(parts[:-1] if parts[-1] == "__init__" else parts))
    return out


def _imported_project_modules() -> set[str]:
    import sys
    return {m for m in _project_modules() if m in sys.modules}


@pytest.hookimpl(optionalhook=True)
def pytest_testnodedown(node, error):
    """(controller) a worker's imported modules, for the module check below."""
    node.config._lmee_modules |= set(getattr(node, "workeroutput", {}).get("lmee_modules", ()))


def _whole_suite(config) -> bool:
    """The run is (the parallel part of) `make test` or `make test-fast`: every test file, no -k,
    markers used only to exclude (``not slow``)."""
    import re
    args = [a.rstrip("/") for a in config.args]
    chosen = re.sub(r"\bnot\s+\w+|\band\b|\bor\b", "", config.option.markexpr or "")
    return not config.option.keyword and args in ([], ["tests"], [str(REPO / "tests")]) and not chosen.strip()


def pytest_sessionfinish(session, exitstatus):
    import shutil

    config = session.config
    shutil.rmtree(SESSION_DIR, ignore_errors=True)
    if _is_worker(config):
        config.workeroutput["lmee_modules"] = sorted(_imported_project_modules())
        return
    problems = []
    # 1. The suite leaves the checkout alone: nothing new, changed or gone since the session
    #    started (results/ and .snakemake/ included, so a finished campaign stays up to date).
    changes = checkout_diff(config._lmee_checkout_before, checkout_state())
    if changes:
        problems.append("the tests wrote into the checkout (or it was edited during the run):\n  "
                        + "\n  ".join(changes[:40]))
    # 2. The whole suite, and the fast one (a newcomer's check before a commit), import every
    #    module of lmee/ and hardware/.
    if _whole_suite(config) and exitstatus in (0, 1):
        seen = config._lmee_modules | _imported_project_modules()
        missing = sorted(_project_modules() - seen)
        if missing:
            problems.append("no test imports these modules: " + ", ".join(missing))
    if problems:
        tr = config.pluginmanager.get_plugin("terminalreporter")
        if tr is not None:
            tr.write_line("")
        for text in problems:
            if tr is not None:
                tr.write_line(f"lmee suite check FAILED: {text}", red=True, bold=True)
            else:
                print(f"lmee suite check FAILED: {text}")
        session.exitstatus = 1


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


# Both cores busy to the end (make test: pytest-xdist --dist loadgroup): a test that uses a
# module-scoped fixture stays with the rest of its module on one worker (the fixture computed
# once), the tests marked xdist_group("heavy-rigs") — each several rig processes at once — one
# after another on one worker (together they starved emulated drives' heartbeats), every other
# test is a unit of its own; the units go out longest first by their times
# in tests/durations.json (refreshed by tests/durations.py from a --durations=0 log), a worker
# taking the next when it has two left.
_DURATIONS = Path(__file__).with_name("durations.json")


def pytest_collection_modifyitems(config, items):
    import json

    took = json.loads(_DURATIONS.read_text()) if _DURATIONS.is_file() else {}
    unit_of, total = {}, {}
    for item in items:
        defs = getattr(getattr(item, "_fixtureinfo", None), "name2fixturedefs", {}) or {}
        shared = any(d.scope == "module" for fds in defs.values() for d in fds)
        named = item.get_closest_marker("xdist_group")
        unit = named.args[0] if named else item.nodeid.split("::")[0] if shared else item.nodeid
        if shared and not named:
            item.add_marker(pytest.mark.xdist_group(unit))
        unit_of[item.nodeid] = unit
        total[unit] = total.get(unit, 0.0) + took.get(item.nodeid, took.get(item.nodeid.split("[")[0], 1.0))
    order = {u: i for i, u in enumerate(dict.fromkeys(unit_of.values()))}
    items.sort(key=lambda it: (-total[unit_of[it.nodeid]], order[unit_of[it.nodeid]]))
