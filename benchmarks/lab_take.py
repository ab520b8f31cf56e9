"""Benchmark: taking the next item of the lab's queue (issue 39).

1. 1 000 pending items over 10 rigs and 10 taker processes (one per rig), each taking and
   finishing its rig's items as fast as it can: the time of one ``Queue.take`` (p50, p95) on
   SQLite and on a PostgreSQL started here on 127.0.0.1 (where its server is installed).
   Goal: p95 <= 50 ms.
2. A worker's bookkeeping: the lease renewal (one transaction every RENEW_S) and the control
   polling while an item runs (two reads every poll, 0.2 s), measured as their cost per
   second of a run, against the run's own second: goal < 1 %.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

_here = os.path.dirname(os.path.abspath(__file__))
sys.path[:] = [p for p in sys.path if os.path.abspath(p or os.curdir) != _here]
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

REPO = Path(__file__).resolve().parents[1]
RIGS = [f"rig-{k}" for k in range(10)]


def _fill(url: str, n: int = 1000) -> None:
    from lmee.lab.queue import Queue

    rig_dir = Path(tempfile.mkdtemp(prefix="lmee-bench-rigs-"))
    files = {}
    for r in RIGS:                            # each rig its own rig config file, named by its stem
        files[r] = rig_dir / f"{r}.yaml"
        files[r].write_text((REPO / "config" / "rigs" / "sim.yaml").read_text())
    with Queue(url, repo=REPO) as q:
        for k in range(n):
            r = RIGS[k % len(RIGS)]
            q.add({"campaign": f"c{k}", "rig": "lab", "rig_config": str(files[r]), "grasp_angles_deg": [2.4],
                   "repetitions": 1, "analysis": False}, f"/bench/c{k}.yaml")


def _taker(url: str, rig: str, out) -> None:
    from lmee.lab.queue import Queue

    times = []
    with Queue(url, repo=REPO) as q:
        while True:
            t0 = time.perf_counter()
            taken = q.take([rig], os.getpid())
            times.append(time.perf_counter() - t0)
            if taken is None:
                break
            q.finish(taken[0].id, taken[1], "completed", 0)
    out.put(times[:-1])


def take_latency(url: str, label: str) -> None:
    _fill(url)
    ctx = mp.get_context("spawn")
    out = ctx.Queue()
    procs = [ctx.Process(target=_taker, args=(url, r, out)) for r in RIGS]
    t0 = time.perf_counter()
    for p in procs:
        p.start()
    times = [t for _ in procs for t in out.get(timeout=600)]
    for p in procs:
        p.join(60)
    wall = time.perf_counter() - t0
    times.sort()
    p50, p95 = statistics.median(times), times[int(0.95 * (len(times) - 1))]
    print(f"take, {label}: {len(times)} items over {len(RIGS)} rigs and {len(RIGS)} takers in {wall:.1f} s; "
          f"p50 {p50 * 1e3:.1f} ms, p95 {p95 * 1e3:.1f} ms (goal p95 <= 50 ms: {'met' if p95 <= 0.05 else 'NOT met'})")


def bookkeeping(url: str, label: str) -> None:
    from lmee.lab.queue import RENEW_S, Queue

    with Queue(url, repo=REPO) as q:
        wid = q.register_worker(["rig-0"], "bench")
        n = 200
        t0 = time.perf_counter()
        for _ in range(n):
            q.renew(wid, None)
        renew = (time.perf_counter() - t0) / n
        t0 = time.perf_counter()
        for _ in range(n):
            q.flag_asked("abort:1")
            q.flag_asked("abort")
        poll = (time.perf_counter() - t0) / n
    per_s = renew / RENEW_S + poll / 0.2
    print(f"bookkeeping, {label}: a renewal {renew * 1e3:.2f} ms every {RENEW_S:g} s, the control poll "
          f"{poll * 1e3:.2f} ms every 0.2 s: {per_s * 100:.2f} % of a run's time (goal < 1 %: "
          f"{'met' if per_s < 0.01 else 'NOT met'})")


def main() -> None:
    with tempfile.TemporaryDirectory() as tmp:
        url = str(Path(tmp) / "q.sqlite")
        take_latency(url, "SQLite")
        bookkeeping(url, "SQLite")
    from runs import PostgresServer, postgres_bin

    if postgres_bin() is None:
        print("PostgreSQL: no server installed here (ci/pg-install.sh); skipped")
        return
    server = PostgresServer()
    try:
        take_latency(server.url, "PostgreSQL")
        bookkeeping(server.url, "PostgreSQL")
    finally:
        server.stop()


if __name__ == "__main__":
    main()
