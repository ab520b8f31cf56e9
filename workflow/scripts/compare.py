"""compare: end points of experiment and simulation, the ±28 mm verdict, path differences."""
import sys  # noqa: E402
from pathlib import Path as _P  # noqa: E402

sys.path.insert(0, str(_P(snakemake.scriptdir).resolve().parents[1]))  # noqa: F821  lmee from the source tree
import json

import pandas as pd

from lmee.analysis import claim_verdict, endpoint_table, path_differences
from lmee.campaign import load_poses_and_sims, provenance_line, script_logging, write_csv

script_logging(snakemake)  # noqa: F821
PROV = snakemake.config["_provenance"]  # noqa: F821
p = snakemake.params  # noqa: F821
poses, sims = load_poses_and_sims(p.runs, snakemake.input.poses, p.sim_angles, snakemake.input.sims)  # noqa: F821
angles = {r: float(a) for r, a in p.angles.items()}
ends = endpoint_table(poses, sims, angles)
verdict = claim_verdict(ends, **dict(p.claim))

diffs = []
for r, pose in poses.items():
    d = path_differences(pose, sims[angles[r]])
    d.insert(0, "grasp_angle_deg", angles[r])
    d.insert(0, "run", r)
    diffs.append(d)
write_csv(pd.concat(diffs, ignore_index=True), snakemake.output.comparison, PROV)  # noqa: F821

doc = {
    "provenance": dict(PROV),
    "data": provenance_line(PROV),
    "claim": {"statement": "the manipulation end points agree at about ±28 mm whatever the grasp force "
                           "(Inoue & Hirai, Fig. 9)", **verdict.as_dict()},
    "ends": json.loads(ends.to_json(orient="records")),
}
with open(snakemake.output.endpoints, "w") as f:  # noqa: F821
    json.dump(doc, f, indent=1, allow_nan=True)

lines = [f"# End points and the ±{verdict.end_point_mm:g} mm claim", "", f"_{provenance_line(PROV)}_", "",
         f"**Verdict: the claim {'holds' if verdict.holds else 'does not hold'}** — {verdict.reason}.", "",
         f"- mean |x| of the manipulation end points: {verdict.mean_abs_x_mm:.2f} mm (paper: {verdict.end_point_mm:g} mm)",
         f"- largest spread of one end point across grasp angles: {verdict.spread_mm:.2f} mm",
         f"- repeatability (pooled SD over the three cycles): {verdict.repeatability_mm:.3f} mm",
         f"- tolerance used: {verdict.tolerance_mm:.2f} mm = max({p.claim['floor_mm']:g} mm, "
         f"{p.claim['k_sigma']:g} × repeatability)",
         f"- {verdict.n_runs} runs, {verdict.n_angles} grasp angles", "",
         "| run | grasp deg | op | cycle | x exp | x sim | y exp | y sim | θ exp | θ sim |",
         "|---|---|---|---|---|---|---|---|---|---|"]
for row in ends.itertuples():
    lines.append(f"| {row.run} | {row.grasp_angle_deg:g} | {row.op} | {row.cycle} | {row.exp_x_mm:.2f} | "
                 f"{row.sim_x_mm:.2f} | {row.exp_y_mm:.2f} | {row.sim_y_mm:.2f} | {row.exp_theta_obj_deg:.2f} | "
                 f"{row.sim_theta_obj_deg:.2f} |")
with open(snakemake.output.endpoints_md, "w") as f:  # noqa: F821
    f.write("\n".join(lines) + "\n")
