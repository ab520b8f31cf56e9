"""Benchmark: the exact and the Nelder–Mead solver on the same protocol, side by side.

Prints µs per basic motion for each solver, their ratio, their agreement, and the time
of all five grasp angles at 0.01 deg steps with the exact solver. Run: `make bench`
(or `.venv/bin/python benchmarks/solver.py [--grasp-angle DEG] [--step DEG]`).
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from lmee.model.params import load_params
from lmee.protocol import PAPER_GRASP_ANGLES_DEG, joint_path, paper_protocol
from lmee.model.solvers import solve_path


def best_of(fn, repeat):
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return min(times), out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--grasp-angle", type=float, default=4.8)
    ap.add_argument("--step", type=float, default=0.1)
    args = ap.parse_args()
    params = load_params()
    path = joint_path(paper_protocol(args.grasp_angle), args.step)
    qr, ql = np.radians(path.theta_r_deg), np.radians(path.theta_l_deg)
    n = len(path)

    solve_path(params, qr[:2], ql[:2], "exact")      # compile (or load the numba cache) first
    t_ex, ex = best_of(lambda: solve_path(params, qr, ql, "exact"), 50)
    t_nm, nm = best_of(lambda: solve_path(params, qr, ql, "nelder-mead"), 1)
    us_ex, us_nm = t_ex / n * 1e6, t_nm / n * 1e6
    print(f"protocol: grasp {args.grasp_angle:g} deg, step {args.step:g} deg, {n} basic motions")
    print(f"exact        {us_ex:10.3f} us/step")
    print(f"nelder-mead  {us_nm:10.1f} us/step")
    print(f"ratio        {us_nm / us_ex:10.0f} x  (goal >= 1000 x)")
    dpos = max(np.abs(ex.x - nm.x).max(), np.abs(ex.y - nm.y).max(),
               np.abs(ex.d_r - nm.d_r).max(), np.abs(ex.d_l - nm.d_l).max())
    dth = np.degrees(np.abs(ex.theta_obj - nm.theta_obj)).max()
    print(f"agreement    max {dpos:.2e} mm, {dth:.2e} deg  (goal < 1e-6)")

    # the public API against the compiled kernel alone, same protocol, side by side
    from lmee.model import _kernel as K
    from lmee.model.simulation import simulate
    from lmee.model.solvers import _geometry
    out, status = K.empty_outputs(n)
    kernel, geom = K.compiled_exact_path(), _geometry(params)
    qr_c, ql_c = np.ascontiguousarray(qr), np.ascontiguousarray(ql)
    simulate(args.grasp_angle, params, args.step)
    t_k, _ = best_of(lambda: kernel(qr_c, ql_c, *geom, out, status), 200)
    t_s, _ = best_of(lambda: simulate(args.grasp_angle, params, args.step), 200)
    print(f"lmee.simulate {t_s / n * 1e6:9.3f} us/step, kernel alone {t_k / n * 1e6:.3f} us/step: "
          f"{t_s / t_k:.2f} x  (goal <= 2 x; the protocol's path is built once per angle and step)")

    paths = [joint_path(paper_protocol(g), 0.01) for g in PAPER_GRASP_ANGLES_DEG]
    angles = [(np.radians(p.theta_r_deg), np.radians(p.theta_l_deg)) for p in paths]
    total = sum(len(p) for p in paths)
    t_all, _ = best_of(lambda: [solve_path(params, r, l, "exact") for r, l in angles], 5)
    print(f"five grasp angles at 0.01 deg: {total} basic motions in {t_all * 1e3:.1f} ms "
          f"({t_all / total * 1e6:.3f} us/step; goal < 1 s, <= 5 us/step)")


if __name__ == "__main__":
    main()
