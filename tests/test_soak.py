"""The chaos soak's short form (issue 48): tests/soak.py with a fixed seed, every fault once —
kill -9 of a worker, of a rig PC and of lmee serve, PostgreSQL restarted fast and immediate, a
worker stopped past its lease, an abort through the API, a rig paused and resumed, one rig's
disk full — and every promise checked at the end (its table printed). ``make soak`` runs the
long form (``SOAK_S``, ``SEED``)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


@pytest.mark.slow
@pytest.mark.xdist_group("heavy-rigs")        # one at a time (tests/conftest.py)
def test_the_short_soak_injects_every_fault_once_and_the_lab_keeps_its_promises(tmp_path):
    p = subprocess.run([sys.executable, str(REPO / "tests" / "soak.py"), "--seconds", "40", "--seed", "11",
                        "--folder", str(tmp_path / "lab")], capture_output=True, text=True, timeout=420,
                       stdin=subprocess.DEVNULL, cwd=REPO)
    print(p.stdout[-6000:])
    if p.returncode == 77:
        if os.environ.get("CI"):
            pytest.fail(f"the soak cannot run on CI: {p.stderr.strip()}")
        pytest.skip(p.stderr.strip())
    assert p.returncode == 0, p.stdout[-8000:] + p.stderr[-4000:]
    table = p.stdout[p.stdout.index("soak: ", p.stdout.index("queue drains")):]
    for kind in ("kill-worker", "kill-pc", "kill-serve", "pg-restart-fast", "pg-restart-immediate", "stall-worker",
                 "abort-api", "pause-resume", "disk-full"):
        assert f"{kind} 1" in table, table                     # (each fault once)
    assert " FAIL " not in table and table.count(" ok ") == 9, table
