"""Benchmark: a full protocol on the simulated rig, faster than real time.

One grasp angle (4.8 deg), 0.1 deg basic motions, a frame after every one. Prints the
wall time and the share spent in the CAN moves (our driver and the emulated drives), the
twin physics, the rendered camera and the recording. Goal: under 60 s on this machine.
"""

from __future__ import annotations

import os
import sys

# run as a script, benchmarks/ comes first on sys.path and its can.py would shadow python-can
_here = os.path.dirname(os.path.abspath(__file__))
sys.path[:] = [p for p in sys.path if os.path.abspath(p or os.curdir) != _here]

import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

from hardware.rig import load_rig_config, run_protocol  # noqa: E402


def main():
    cfg = load_rig_config("sim", overrides={"can.channel": "bench-rig"})
    with tempfile.TemporaryDirectory() as d:
        t0 = time.perf_counter()
        s = run_protocol(cfg, Path(d) / "bench.mcap", 4.8, step_deg=0.1)
        wall = time.perf_counter() - t0
        size = s.path.stat().st_size
    print(f"full protocol, 4.8 deg, 0.1 deg steps: {s.steps} moves, {s.frames} frames in {wall:.1f} s "
          f"(goal < 60 s); run file {size / 2**20:.0f} MiB")
    other = wall - sum(s.timers.values())
    for name, t in (*s.timers.items(), ("other", other)):
        print(f"  {name:8s} {t:6.1f} s  {100 * t / wall:5.1f} %")
    print(f"  real time of the same motion at the configured profile: ~{s.steps * 0.032:.0f} s "
          f"(speed-up x{s.steps * 0.032 / wall:.1f})")


if __name__ == "__main__":
    main()
