"""Benchmark: the run catalogue at a lab's scale (issue 24 goals, side by side in one run).

10 000 small run files (metadata records as a rig writes them, joint states, events with a
hold in some, no frames) in a folder tree; then ``lmee runs index`` over it (goal <= 60 s on
2 cores), a filtered list (goal <= 100 ms), and re-indexing with nothing changed (goal <= 5 s).
``--n N`` for another count; ``--catalog URL`` for a PostgreSQL catalogue.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

_here = os.path.dirname(os.path.abspath(__file__))
sys.path[:] = [p for p in sys.path if os.path.abspath(p or os.curdir) != _here]


def write_runs(root: Path, n: int) -> None:
    from lmee.runfile import RunWriter

    t0 = 1_780_000_000_000_000_000
    for i in range(n):
        d = root / f"2026-{1 + i % 12:02d}" / ("lab" if i % 3 else "sim")
        d.mkdir(parents=True, exist_ok=True)
        g = (2.4, 3.6, 4.8, 6.0, 7.2)[i % 5]
        meta = {"run": {"run_id": f"run{i:05d}", "grasp_angle_deg": g, "protocol_step_deg": 0.1, "plan": "protocol",
                        "start_ns": t0 + i * 3_600_000_000_000, "rig_kind": "lab" if i % 3 else "sim"},
                "rig": {"kind": "lab" if i % 3 else "sim", "can": {"interface": "socketcan", "channel": "can0"},
                        "camera": {"backend": "opencv", "device": 0, "width_px": 640, "height_px": 480,
                                   "frame_every_steps": 2}},
                "hand": {"parameters": {"hand.L_mm": 81.0 + (i % 7) * 0.5, "hand.a_mm": 20.0}},
                "campaign": {"campaign": f"nightly-{i % 40}", "rig": "lab-2" if i % 3 else "sim"}}
        with RunWriter(d / f"run{i:05d}.mcap", metadata=meta, background=False) as w:
            t = t0 + i * 3_600_000_000_000
            w.log_event("run_start", "", t)
            for k in range(20):
                w.log("/hand/joint_state", {"theta_r_deg": 0.1 * k, "theta_l_deg": 0.1 * k}, t + k * 1000)
            if i % 10 == 0:
                w.log_event("suspended", "interlock open", t + 30_000)
                w.log_event("resumed", "", t + 40_000)
            w.log_event("run_end", "", t + 50_000)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=10_000)
    ap.add_argument("--catalog", help="catalogue URL (default: an SQLite file in the temporary folder)")
    a = ap.parse_args(argv)
    from lmee.catalog import Catalog, parse_filter, run_files

    with tempfile.TemporaryDirectory() as d:
        root = Path(d) / "archive"
        t = time.perf_counter()
        write_runs(root, a.n)
        made = time.perf_counter() - t
        url = a.catalog or f"sqlite:///{Path(d) / 'catalog.sqlite'}"
        print(f"{a.n} run files written in {made:.1f} s ({sum(p.stat().st_size for p in root.rglob('*.mcap')) / a.n / 1024:.1f}"
              f" KiB each); load {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores; catalogue {url.split('://')[0]}")
        t = time.perf_counter()
        cat = Catalog(url)
        got = cat.index(run_files([str(root)]))
        first = time.perf_counter() - t
        counts = {k: v for k, v in got.items() if k != "problems"}
        print(f"index          {first:7.1f} s  ({a.n / first:6.0f} files/s; goal <= 60 s for 10 000; chunk CRCs "
              f"checked)   {counts}")
        filters = [parse_filter(f) for f in ("rig=lab-2", "grasp_angle_deg>=4.8", "state=complete", "suspensions=0",
                                             "campaign~nightly-1*", "hand.L_mm<82")]
        best = 1e9
        for _ in range(5):
            t = time.perf_counter()
            rows = cat.query(filters)
            best = min(best, time.perf_counter() - t)
        print(f"filtered list  {best * 1e3:7.1f} ms ({len(rows)} of {a.n} runs; goal <= 100 ms)")
        t = time.perf_counter()
        again = Catalog(url).index(run_files([str(root)]))
        print(f"re-index       {time.perf_counter() - t:7.2f} s  (nothing changed; goal <= 5 s)   "
              f"{ {k: v for k, v in again.items() if k != 'problems'} }")


if __name__ == "__main__":
    main()
