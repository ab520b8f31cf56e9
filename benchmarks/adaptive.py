"""Benchmark: runs needed to identify the hand, adaptive against repeating the paper's five angles.

Two sources of runs, both of a hidden hand (L = 84, d_fi = 11 mm; the twin's L 83.5 mm):

- **LMEE data**: LMEE's own paths of the hidden hand with only the camera's noise (0.1 mm,
  0.2 deg per frame). The model is exact; only noise limits the fit.
- **the twin**: the simulated rig's physics (hardware.sim.twin: virtual-spring fingertips,
  sticking patches, backlash; not LMEE), its true poses with the same camera noise. The model
  error is what it is on the simulated rig.

Both strategies start from the paper's five grasp angles (2.4..7.2 deg) and stop when every
target is met (lmee.analysis.adaptive.decide: the reported 95 % interval, model error
included, from three or more runs) or the budget is spent:

- **paper**: record the five angles again (one more repetition each) until the targets are met;
- **adaptive**: the queue's loop (decide → lmee.analysis.design.design_runs → one more run),
  the same functions the worker calls, without the bus and the camera.

The protocol is cut into coarse basic motions (``STEP_DEG``) so the benchmark runs in minutes;
the ratio is what it measures. Goal: the adaptive loop needs ≥ 2× fewer runs on LMEE data.
Usage: python benchmarks/adaptive.py [--quick]
"""

from __future__ import annotations

import math
import sys
import time

import numpy as np

from lmee.analysis import adaptive as A
from lmee.analysis.design import design_runs, parse_candidates
from lmee.analysis.identify import RunData, identify
from lmee.model.params import load_params, with_overrides
from lmee.model.simulation import protocol_path
from lmee.model.solvers import solve_path
from lmee.protocol import PAPER_GRASP_ANGLES_DEG

STEP_DEG = 0.5
FRAME_EVERY = 2
NOISE_MM, NOISE_DEG = 0.1, 0.2
KEYS = ["hand.L_mm", "hand.d_fi_mm"]
TARGETS = {"hand.L_mm": 0.02, "hand.d_fi_mm": 0.03}
START_ANGLES = (2.4, 4.8, 7.2)          # the adaptive campaign's first runs: the fewest a target is met on
CANDIDATES = "grasp_angle_deg=1.2:9.6:1.2 rotation_deg=20:25:5"
JOINT_LIMITS = (-25.0, 35.0)            # the simulated rig's hand.limits_deg


def lmee_source(hidden):
    def poses(g, rot):
        _, qr, ql = protocol_path(g, STEP_DEG, rot)
        res = solve_path(hidden, qr, ql, "exact")
        x0, y0, _ = res.start
        return qr, ql, np.c_[res.x - x0, res.y - y0, np.degrees(res.theta_obj)]
    return poses


def twin_source(hidden):
    from hardware.sim.twin import TwinPhysics

    def poses(g, rot):
        _, qr, ql = protocol_path(g, STEP_DEG, rot)
        tw = TwinPhysics(hidden)
        out = np.array([[s.x_mm, s.y_mm, s.theta_obj_deg] for s in
                        (tw.step(a, b) for a, b in zip(np.degrees(qr), np.degrees(ql)))])
        tw0 = TwinPhysics(hidden)
        s0 = tw0.step(0.0, 0.0)                   # the pose before the protocol's first motion
        return qr, ql, out - np.array([s0.x_mm, s0.y_mm, 0.0])
    return poses


def record(poses, entry, rng, name):
    from lmee.campaign import added_run
    g, rot = added_run(entry)
    qr, ql, p = poses(g, rot)
    idx = np.arange(FRAME_EVERY - 1, len(qr), FRAME_EVERY)
    meas = p[idx] + rng.normal(0, 1, (len(idx), 3)) * np.array([NOISE_MM, NOISE_MM, NOISE_DEG])
    return RunData(name, g, STEP_DEG, idx, meas, qr, ql)


def fit_doc(runs, base):
    return {"fit": identify(runs, KEYS, base, NOISE_MM, NOISE_DEG, bootstrap=0).as_dict()}


def campaign(strategy, poses, base, budget, seed):
    rng = np.random.default_rng(seed)
    spec = {"targets": TARGETS, "max_runs": budget, "batch": 1, "min_gain": 0.05, "history": []}
    start = PAPER_GRASP_ANGLES_DEG if strategy == "paper" else START_ANGLES
    runs = [record(poses, g, rng, f"g{g}_1") for g in start]
    while True:
        doc = fit_doc(runs, base)
        step = A.decide(doc, spec, len(runs))
        if step.decision != "design":
            return len(runs), step
        if strategy == "paper":
            rep = len(runs) // 5 + 1
            more = [g for g in PAPER_GRASP_ANGLES_DEG][: budget - len(runs)]
        else:
            try:
                d = design_runs(doc, base, parse_candidates(CANDIDATES), n=1, step_deg=STEP_DEG,
                                frame_every=FRAME_EVERY, joint_limits_deg=JOINT_LIMITS).as_dict()
            except ValueError as exc:
                return len(runs), A.Step("no-design", str(exc), len(runs), step.achieved, step.unmet)
            step = A.decide(doc, spec, len(runs), d)
            if step.decision != "next":
                return len(runs), step
            spec["history"].append(A.history_entry(step, doc["fit"]["estimate"]))
            rep, more = len(runs) + 1, step.proposed
        runs += [record(poses, g, rng, f"g{g}_{rep}") for g in more]


def main():
    quick = "--quick" in sys.argv
    base = load_params()
    seeds = [0] if quick else [0, 1, 2]
    budget = 40
    print(f"targets {TARGETS} (95 % half-widths), budget {budget} runs, noise {NOISE_MM} mm / {NOISE_DEG} deg, "
          f"steps {STEP_DEG} deg, a frame every {FRAME_EVERY}; candidates {CANDIDATES}, joints {JOINT_LIMITS} deg")
    for label, src, hidden in (
            ("LMEE data", lmee_source, with_overrides(base, {"hand.L_mm": 84.0, "hand.d_fi_mm": 11.0})),
            ("twin", twin_source, with_overrides(base, {"hand.L_mm": 83.5}))):
        poses = src(hidden)
        needed = {"paper": [], "adaptive": []}
        for seed in seeds:
            for strategy in ("paper", "adaptive"):
                t0 = time.perf_counter()
                n, step = campaign(strategy, poses, base, budget, seed)
                needed[strategy].append((n, step.decision))
                print(f"  {label}, seed {seed}, {strategy:8s}: {n:3d} runs, {step.decision}: {step.reason} "
                      f"[{time.perf_counter() - t0:.0f} s]", flush=True)
        met = {s: [n for n, d in v if d == "target"] for s, v in needed.items()}
        if len(met["paper"]) == len(met["adaptive"]) == len(seeds):
            ratio = np.mean(met["paper"]) / np.mean(met["adaptive"])
            print(f"{label}: runs to the targets, paper {np.mean(met['paper']):.1f} vs adaptive "
                  f"{np.mean(met['adaptive']):.1f}: {ratio:.2f}x fewer (goal >= 2x on LMEE data)")
        else:
            print(f"{label}: targets met by paper in {len(met['paper'])}/{len(seeds)}, adaptive in "
                  f"{len(met['adaptive'])}/{len(seeds)} campaigns within {budget} runs (see the reasons above)")


if __name__ == "__main__":
    main()
