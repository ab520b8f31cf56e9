"""Benchmark: the live view's cost on acquisition, the bytes per second it sends at the
default settings (10 images/s), and `lmee review`'s speed.

The same protocol (4.8 deg, 0.5 deg basic motions, a frame every step) on the simulated rig
three times in one run: without the live view, with it and one client reading everything,
and again without (the cost is the ratio to the mean of the two plain runs; goal <= 5 %).
Then the review file of that run, every frame (goal >= 500 frames/s).
"""

from __future__ import annotations

import json
import os
import sys
import tempfile
import threading
import time
from pathlib import Path

_here = os.path.dirname(os.path.abspath(__file__))
sys.path[:] = [p for p in sys.path if os.path.abspath(p or os.curdir) != _here]


def _client(port, stop, counter):
    from websockets.sync.client import connect

    with connect(f"ws://127.0.0.1:{port}", subprotocols=["foxglove.sdk.v1"], max_size=None) as ws:
        chans = []
        deadline = time.monotonic() + 10
        while len(chans) < 9 and time.monotonic() < deadline:
            m = json.loads(ws.recv(timeout=5))
            if m.get("op") == "advertise":
                chans += m["channels"]
        ws.send(json.dumps({"op": "subscribe", "subscriptions": [{"id": i, "channelId": c["id"]}
                                                                   for i, c in enumerate(chans)]}))
        counter["ready"] = True
        while not stop.is_set():
            try:
                data = ws.recv(timeout=0.2)
            except TimeoutError:
                continue
            except Exception:
                return
            counter["bytes"] += len(data)


def main():
    os.environ.setdefault("LMEE_RIG_LOCK_DIR", tempfile.mkdtemp())
    from hardware.live import LiveView
    from hardware.rig import load_rig_config, run_protocol
    from lmee.model.params import load_params
    from lmee.view import review_run

    def cfg(i):
        return load_rig_config("sim", overrides={"can.channel": f"bench-view-{i}", "sim.speed": float(os.environ.get("LMEE_BENCH_SPEED", 50)),
                                                 "camera.frame_every_steps": 1})

    with tempfile.TemporaryDirectory() as d:
        d = Path(d)
        times = {}
        run_protocol(cfg(9), d / "warm.mcap", 4.8, step_deg=0.5)        # imports, numba, caches: not counted
        from lmee.model.simulation import simulate
        t0 = time.perf_counter()
        simulate(4.8, load_params(), 0.5)                                  # what the view does once at a start
        print(f"the view's one-off start in a fresh process (the LMEE prediction, numba's cache): "
              f"{time.perf_counter() - t0:.2f} s")
        t0 = time.perf_counter()
        run_protocol(cfg(0), d / "a.mcap", 4.8, step_deg=0.5)
        times["plain 1"] = time.perf_counter() - t0
        live = LiveView(load_params(), "127.0.0.1", 0)
        stop, counter = threading.Event(), {"bytes": 0, "ready": False}
        th = threading.Thread(target=_client, args=(live.port, stop, counter), daemon=True)
        th.start()
        while not counter["ready"]:
            time.sleep(0.05)
        t0 = time.perf_counter()
        run = run_protocol(cfg(1), d / "b.mcap", 4.8, step_deg=0.5, subscribers=[live])
        times["live view"] = time.perf_counter() - t0
        time.sleep(0.5)
        stop.set()
        live.close()
        t0 = time.perf_counter()
        run_protocol(cfg(2), d / "c.mcap", 4.8, step_deg=0.5)
        times["plain 2"] = time.perf_counter() - t0
        plain = (times["plain 1"] + times["plain 2"]) / 2
        from lmee.runfile import RunReader
        lost = sum(int(m.data.get("lost", 0)) for m in RunReader(run.path).messages(["/rig/event"])
                   if m.data.get("kind") == "subscriber_behind")          # the runner's record of a slow view
        print(f"acquisition, {run.steps} moves and {run.frames} frames: plain {times['plain 1']:.1f} / "
              f"{times['plain 2']:.1f} s, with the live view and a client {times['live view']:.1f} s: "
              f"{100 * (times['live view'] / plain - 1):+.1f} % (goal <= 5 %)")
        print(f"live view sent {counter['bytes'] / 1e6:.1f} MB in {times['live view']:.1f} s = "
              f"{counter['bytes'] / times['live view'] / 1e6:.2f} MB/s at 10 images/s "
              f"({live.publisher.images} images, {live.publisher.poses} poses; lost {lost} documents)")
        import lmee.view as view
        items = view._review_items
        view._review_items = lambda p, s=None: items(p, s, fork=False)
        try:
            thread = review_run(run.path, d / "b.thread.review.mcap")
        finally:
            view._review_items = items
        res = review_run(run.path, d / "b.review.mcap")
        same = (d / "b.thread.review.mcap").read_bytes() == (d / "b.review.mcap").read_bytes()
        print(f"lmee review: {res['frames']} frames (every one with its image) in {res['seconds']:.2f} s = "
              f"{res['frames'] / res['seconds']:.0f} frames/s (goal >= 500); reading and measuring in a "
              f"thread instead of a forked process: {thread['frames'] / thread['seconds']:.0f} frames/s "
              f"({thread['seconds'] / res['seconds']:.2f}x the time; the same file: {same})")
        res = review_run(run.path, d / "b.review5.mcap", every=5)
        print(f"lmee review --every 5: {res['frames']} frames ({res['images']} images) in {res['seconds']:.2f} s = "
              f"{res['frames'] / res['seconds']:.0f} frames/s")


if __name__ == "__main__":
    main()
