"""Benchmark: the lab service at a lab's scale (issue 40 goals, measured side by side in one run).

A queue with 1 000 ended items (history), 20 pending, three rigs with a worker each, and a
catalogue of 10 000 rows; `lmee serve`'s app on a real uvicorn on 127.0.0.1. Prints p50/p95 of
``GET /api/v1/status``, ``GET /api/v1/queue``, the dashboard's main page and a catalogue
query (goal: p95 <= 100 ms), and ``GET /api/v1/history`` (no goal: 1 000 attempts at once), and the event stream fanned out to 50 clients:
from a change in the queue to each client's receipt (goal: every client within 1 s).
"""

from __future__ import annotations

import os
import statistics
import sys
import tempfile
import threading
import time
from pathlib import Path

_here = os.path.dirname(os.path.abspath(__file__))
sys.path[:] = [p for p in sys.path if os.path.abspath(p or os.curdir) != _here]
REPO = Path(_here).parent
sys.path.insert(0, str(REPO / "tests"))


def fill(qpath: Path, catalog: str) -> str:
    import sqlalchemy as sa

    from lmee.catalog import Catalog
    from lmee.lab.queue import Queue

    campaign = {"campaign": "bench", "rig": "sim", "grasp_angles_deg": [2.4], "analysis": False}
    with Queue(qpath, repo=REPO) as q:
        token = q.add_token("bench", "read")
        for i in range(1000):
            iid = q.add(campaign, "bench", name=f"night-{i}")
            _, a = q.take(None, os.getpid())
            q.finish(iid, a, "completed" if i % 7 else "failed", 0, message="" if i % 7 else "rule acquire failed")
        for i in range(20):
            q.add({**campaign, "rig": ("sim", "sim-lab", "sim")[i % 3]}, "bench", name=f"pending-{i}")
        for rigs in (["sim"], ["sim-lab"], ["lab-2"]):
            q.register_worker(rigs, "bench")
    cat = Catalog(catalog)
    rows = [{"path": f"/archive/run{i:05d}.mcap", "size": 1000, "mtime_ns": i, "state": "complete",
             "run_id": f"run{i:05d}", "campaign": f"nightly-{i % 40}", "grasp_angle_deg": (2.4, 4.8, 7.2)[i % 3],
             "rig": "lab-2" if i % 3 else "sim", "start_ns": i, "start_utc": f"2026-{1 + i % 12:02d}-01T00:00:00.000Z",
             "frames": 100, "faults": 0, "suspensions": 0} for i in range(10_000)]
    with cat.engine.begin() as c:
        c.execute(sa.insert(cat.runs), rows)
    return token


def timed(client, path: str, n: int) -> tuple[float, float]:
    took = []
    for _ in range(n):
        t = time.perf_counter()
        r = client.get(path)
        took.append(time.perf_counter() - t)
        assert r.status_code == 200, (path, r.status_code)
    took.sort()
    return statistics.median(took) * 1e3, took[int(0.95 * (len(took) - 1))] * 1e3


def fan_out(url: str, token: str, qpath: Path, clients: int = 50) -> list[float]:
    """Seconds from a queue change to each client's receipt of its event."""
    import httpx

    from lmee.lab.queue import Queue

    ready, got, t0 = threading.Barrier(clients + 1), [None] * clients, [0.0]

    def client(i):
        with httpx.Client(base_url=url, timeout=30, headers={"Authorization": f"Bearer {token}"}) as c, \
                c.stream("GET", "/api/v1/events") as r:
            lines = r.iter_lines()
            for line in lines:                       # where things stand, then the change
                if line.startswith("event: history"):
                    next(lines)
                    break
            ready.wait(30)
            for line in lines:
                if line == "event: queue":
                    got[i] = time.perf_counter() - t0[0]
                    return

    threads = [threading.Thread(target=client, args=(i,), daemon=True) for i in range(clients)]
    for t in threads:
        t.start()
    ready.wait(60)
    time.sleep(0.5)
    t0[0] = time.perf_counter()
    with Queue(qpath, repo=REPO) as q:
        q.add({"campaign": "change", "rig": "sim", "grasp_angles_deg": [2.4], "analysis": False}, "bench")
    for t in threads:
        t.join(30)
    return [g for g in got if g is not None]


def main() -> None:
    import httpx
    from serving import ServerThread

    from lmee.lab.server import ServeSettings, create_app

    with tempfile.TemporaryDirectory() as d:
        qpath, catalog = Path(d) / "q.sqlite", f"sqlite:///{Path(d) / 'catalog.sqlite'}"
        t = time.perf_counter()
        token = fill(qpath, catalog)
        print(f"serve: a queue of 1 000 ended + 20 pending items, 3 rigs, 10 000 catalogue rows "
              f"({time.perf_counter() - t:.1f} s to make)")
        app = create_app(ServeSettings(queue=str(qpath), catalog=catalog, results=[Path(d)], repo=REPO))
        with ServerThread(app) as srv, httpx.Client(base_url=srv.url, timeout=30,
                                                    headers={"Authorization": f"Bearer {token}"}) as c:
            for path, n, goal in (("/api/v1/status", 200, True), ("/api/v1/queue", 200, True), ("/", 100, True),
                                  ("/api/v1/runs?q=campaign=nightly-3&q=grasp_angle_deg>=4", 100, True),
                                  ("/api/v1/history", 40, False)):
                p50, p95 = timed(c, path, n)
                print(f"serve: GET {path:<55} p50 {p50:6.1f} ms  p95 {p95:6.1f} ms  "
                      + (("(goal p95 <= 100 ms)" + ("" if p95 <= 100 else "  OVER")) if goal else
                         "(no goal: all 1 000 attempts in one document)"))
            delays = fan_out(srv.url, token, qpath)
            print(f"serve: a queue change to {len(delays)}/50 event-stream clients: median {statistics.median(delays):.2f} s, "
                  f"slowest {max(delays):.2f} s (goal: all within 1 s)" + ("" if max(delays) <= 1 and len(delays) == 50
                                                                          else "  OVER"))


if __name__ == "__main__":
    main()
