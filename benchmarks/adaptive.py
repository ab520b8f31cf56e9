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
- **adaptive**: from three runs (2.4, 4.8, 7.2 deg), the queue's loop (decide →
  lmee.analysis.design.design_runs → one more run), the same functions the worker calls,
  without the bus and the camera; over the grasp angles alone (the default candidates), and
  over grasp angles and Operation 2's rotation (20..30 deg by 2.5, within the simulated rig's
  joints, -25..35 deg: a run spans g - rotation .. g + rotation).

The protocol is cut into coarse basic motions (``STEP_DEG``) so the benchmark runs in minutes;
the ratio is what it measures, in runs and in basic motions recorded (a wider rotation is a
longer run). Goal: the adaptive loop needs ≥ 2× fewer runs on LMEE data.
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
CANDIDATES = {"adaptive, angles": "grasp_angle_deg=1.2:9.6:0.6",                  # the default's kind
              "adaptive, rotation": "grasp_angle_deg=1.2:9.6:0.6 rotation_deg=20:30:2.5"}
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


def motions(entry) -> int:
    from lmee.campaign import added_run
    g, rot = added_run(entry)
    return len(protocol_path(g, STEP_DEG, rot)[1])


def campaign(strategy, poses, base, budget, seed):
    """Runs until the targets (or the budget, or the adaptive loop's own stop); returns
    (runs, basic motions recorded, the last step)."""
    rng = np.random.default_rng(seed)
    spec = {"targets": TARGETS, "max_runs": budget, "batch": 1, "min_gain": 0.01, "history": []}
    start = PAPER_GRASP_ANGLES_DEG if strategy == "paper" else START_ANGLES
    plan = list(start)
    runs = [record(poses, g, rng, f"g{g}_1") for g in start]
    while True:
        doc = fit_doc(runs, base)
        step = A.decide(doc, spec, len(runs))
        if step.decision != "design":
            break
        if strategy == "paper":
            more = list(PAPER_GRASP_ANGLES_DEG)[: budget - len(runs)]
        else:
            try:
                d = design_runs(doc, base, parse_candidates(CANDIDATES[strategy]), n=1, step_deg=STEP_DEG,
                                frame_every=FRAME_EVERY, joint_limits_deg=JOINT_LIMITS).as_dict()
            except ValueError as exc:
                step = A.Step("no-design", str(exc), len(runs), step.achieved, step.unmet)
                break
            step = A.decide(doc, spec, len(runs), d)
            if step.decision != "next":
                break
            spec["history"].append(A.history_entry(step, doc["fit"]["estimate"]))
            more = step.proposed
        runs += [record(poses, g, rng, f"r{len(runs) + i}") for i, g in enumerate(more)]
        plan += more
    return len(runs), sum(map(motions, plan)), step


def main():
    quick = "--quick" in sys.argv
    base = load_params()
    budget = 40
    print(f"targets {TARGETS} (95 % half-widths), budget {budget} runs, noise {NOISE_MM} mm / {NOISE_DEG} deg, "
          f"steps {STEP_DEG} deg, a frame every {FRAME_EVERY}; adaptive candidates {CANDIDATES}, joints "
          f"{JOINT_LIMITS} deg; the adaptive campaigns start from {START_ANGLES} deg")
    sources = [("LMEE data", lmee_source, with_overrides(base, {"hand.L_mm": 84.0, "hand.d_fi_mm": 11.0}),
                [0] if quick else [0, 1, 2]),
               ("twin", twin_source, with_overrides(base, {"hand.L_mm": 83.5}), [0])]
    for label, src, hidden, seeds in sources:
        poses = src(hidden)
        got = {s: [] for s in ("paper", *CANDIDATES)}
        for seed in seeds:
            for strategy in got:
                t0 = time.perf_counter()
                n, m, step = campaign(strategy, poses, base, budget, seed)
                got[strategy].append((n, m, step.decision))
                print(f"  {label}, seed {seed}, {strategy:17s}: {n:3d} runs, {m:5d} basic motions, {step.decision}: "
                      f"{step.reason} [{time.perf_counter() - t0:.0f} s]", flush=True)
        for strategy in CANDIDATES:
            pair = [(p, a) for p, a in zip(got["paper"], got[strategy]) if p[2] == a[2] == "target"]
            if len(pair) == len(seeds):
                runs = np.mean([p[0] for p, _ in pair]) / np.mean([a[0] for _, a in pair])
                moves = np.mean([p[1] for p, _ in pair]) / np.mean([a[1] for _, a in pair])
                print(f"{label}: to the targets, paper {np.mean([p[0] for p, _ in pair]):.1f} runs vs {strategy} "
                      f"{np.mean([a[0] for _, a in pair]):.1f}: {runs:.2f}x fewer runs, {moves:.2f}x fewer basic "
                      "motions (goal >= 2x fewer runs on LMEE data)")
            else:
                print(f"{label}: {strategy}: the targets were not met by both strategies in every campaign within "
                      f"{budget} runs (the reasons above)")


if __name__ == "__main__":
    main()
