"""Benchmark: one identification over five runs, and a 1000-point sensitivity sweep.

The runs are LMEE paths of a hand with known geometry (L = 84, d_fi = 11 mm) sampled like
the rig samples them, with noise. Prints the times and the solver time per basic motion.
Goals: identification < 30 s, sweep < 60 s on this 2-core machine.
"""

from __future__ import annotations

import time

import numpy as np

from lmee.analysis.identify import identify, run_data_from_poses, sensitivity
from lmee.model.params import load_params, with_overrides
from lmee.protocol import PAPER_GRASP_ANGLES_DEG, joint_path, paper_protocol
from lmee.model.simulation import simulate
from lmee.model.solvers import solve_path


def main():
    base = load_params()
    true = with_overrides(base, {"hand.L_mm": 84.0, "hand.d_fi_mm": 11.0})
    rng = np.random.default_rng(0)
    runs = []
    for g in PAPER_GRASP_ANGLES_DEG:
        t = simulate(g, true, 0.1)
        last = t.groupby(["op", "cycle"]).tail(1).index
        t = t[(np.arange(len(t)) % 2 == 0) | t.index.isin(last)].copy()
        for c, s in (("x_mm", 0.005), ("y_mm", 0.005), ("theta_obj_deg", 0.01)):
            t[c] += rng.normal(0, s, len(t))
        t["ok"] = True
        runs.append(run_data_from_poses(t, f"g{g}"))
    t0 = time.perf_counter()
    fit = identify(runs, ["hand.L_mm", "hand.d_fi_mm"], base, bootstrap=30)
    t_fit = time.perf_counter() - t0
    print(f"identification, 5 runs, L and d_fi, 30 bootstrap refits: {t_fit:.1f} s (goal < 30 s), "
          f"{fit.evaluations} model evaluations; L = {fit.estimate['hand.L_mm']:.3f} (true 84), "
          f"d_fi = {fit.estimate['hand.d_fi_mm']:.3f} (true 11)")
    keys = ["hand.L_mm", "hand.d_fi_mm", "hand.W_fi_mm", "hand.a_mm"]
    t0 = time.perf_counter()
    table = sensitivity(base, keys, rel_range=0.1, points=250, workers=2)
    t_sw = time.perf_counter() - t0
    print(f"sensitivity sweep, {len(table)} points x 5 grasp angles: {t_sw:.1f} s (goal < 60 s)")
    path = joint_path(paper_protocol(4.8), 0.1)
    qr, ql = np.radians(path.theta_r_deg), np.radians(path.theta_l_deg)
    solve_path(base, qr, ql)
    t0 = time.perf_counter()
    for _ in range(50):
        solve_path(base, qr, ql)
    per = (time.perf_counter() - t0) / (50 * len(qr))
    print(f"solver time per basic motion: {per * 1e6:.2f} us")


if __name__ == "__main__":
    main()
