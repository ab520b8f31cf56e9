"""Benchmark: completed two-finger set-point moves per second over the python-can virtual bus,
and over the slcan transport (the drives in their own process behind an emulated USB-CAN
adapter on a pty, python-can's slcan backend on the master side), side by side.

Our CiA 402 driver (hardware.can_hand) against the emulated drives, 0.1 deg moves as in the
protocol, at several emulator clock speeds. At speed 1 the motors' own profile (20 deg/s,
400 deg/s²) limits the rate; sped up, what is left is our stack: canopen, python-can, the
set-point handshake. Goal: >= 200 moves/s, so a ~3000-move protocol is motor-limited.
"""

from __future__ import annotations

import os
import sys

# This file is named as the issue asks (benchmarks/can.py); run as a script, its directory
# comes first on sys.path and would shadow python-can's `can` package.
_here = os.path.dirname(os.path.abspath(__file__))
sys.path[:] = [p for p in sys.path if os.path.abspath(p or os.curdir) != _here]

import time  # noqa: E402

from hardware.hand import HandConfig, open_hand  # noqa: E402
from hardware.sim import emulated_drives  # noqa: E402


def moves_per_second(speed: float, n: int = 300, step_deg: float = 0.1, transport: str = "virtual") -> float:
    with emulated_drives(f"bench-can-{speed:g}", [1, 2], transport=transport, speed=speed) as emu:
        opts = {"sleep_after_open": 0} if transport == "slcan" else {}
        with open_hand(HandConfig(interface=emu.interface, channel=emu.channel, options=opts)) as hand:
            hand.enable()
            t0 = time.perf_counter()
            for i in range(n):
                a = step_deg * (i % 50)
                hand.move_to(a, -a)
            return n / (time.perf_counter() - t0)


def main():
    print("two-finger 0.1 deg set-point moves over the virtual bus (set-point handshake + target reached)")
    rates = {}
    for speed in (1, 20, 1000):
        rates[speed] = moves_per_second(speed, n=100 if speed == 1 else 400)
        print(f"  emulator clock x{speed:<5g} {rates[speed]:8.0f} moves/s")
    print(f"  stack-limited rate / motor-limited rate: {rates[1000] / rates[1]:.1f} x  (goal: >= 200 moves/s sped up)")
    print("the same over slcan on a pty (drives in another process, 1 Mbit/s frame times)")
    for speed in (1, 20, 1000):
        r = moves_per_second(speed, n=100 if speed == 1 else 400, transport="slcan")
        print(f"  emulator clock x{speed:<5g} {r:8.0f} moves/s  ({r / rates[speed]:.2f} x the virtual bus)")


if __name__ == "__main__":
    main()
