"""summary: what produced the data, with which config, and the verdict."""
import sys  # noqa: E402
from pathlib import Path as _P  # noqa: E402

sys.path.insert(0, str(_P(snakemake.scriptdir).resolve().parents[1]))  # noqa: F821  lmee from the source tree
import json

from lmee.campaign import provenance_line, script_logging

script_logging(snakemake)  # noqa: F821
PROV = snakemake.config["_provenance"]  # noqa: F821
p = snakemake.params  # noqa: F821
doc = json.load(open(snakemake.input.endpoints))  # noqa: F821
c = doc["claim"]
cfg = dict(p.config)
lines = ["# LMEE campaign summary", "", provenance_line(PROV), ""]
if PROV.get("simulated"):
    lines += ["**The data come from the SIMULATED rig**: CANopen CiA 402 drives emulated on a python-can "
              "virtual bus, twin physics (not the LMEE solver it is compared with) and a rendered camera. "
              "Everything downstream of the bus and the camera is the code a lab runs.", ""]
lines += [f"- campaign: {cfg['campaign']}; rig: {PROV['rig']}; grasp angles: {cfg['grasp_angles_deg']}; "
          f"repetitions: {cfg['repetitions']}; step {cfg['protocol_step_deg']} deg; a frame every "
          f"{cfg['frame_every_steps']} steps",
          f"- config hash: {PROV['config_hash']}; lmee {PROV['lmee_version']}",
          f"- verdict on the ±{c['end_point_mm']:g} mm claim: **{'holds' if c['holds'] else 'does not hold'}** "
          f"— {c['reason']}"]
# does the claim survive the uncertainty of the hand's geometry?
import math  # noqa: E402

from lmee.campaign import read_csv  # noqa: E402
from lmee.identify import end_point_metrics  # noqa: E402
from lmee.params import load_params, with_overrides  # noqa: E402

fit = json.load(open(snakemake.input.fit))  # noqa: F821
slopes = read_csv(snakemake.input.sensitivity).set_index("key")  # noqa: F821
f = fit["fit"]
est = f["estimate"]
fitted = with_overrides(load_params(cfg["params"]), est)
angles = sorted({e["grasp_angle_deg"] for e in doc["ends"]})
m_fit, _ = end_point_metrics(fitted, angles, cfg["simulation"]["step_deg"] or cfg["protocol_step_deg"])
var = 0.0
undetermined = f.get("not_determined", {})
for k in est:
    # a parameter the runs do not determine counts with its whole search range
    lo, hi = f["bounds"][k] if k in undetermined else f["ci"][k]
    slope = float(slopes.loc[k, "d_mean_abs_x_per_unit"]) if k in slopes.index else 0.0
    var += (slope * 0.5 * (hi - lo)) ** 2
delta = math.sqrt(var)
tol = c["tolerance_mm"]
survives = abs(m_fit - c["end_point_mm"]) + delta <= tol
lines += ["", "## The hand identified from the runs", "",
          "The 95 % interval includes the model error: each run is also fitted alone, and where the runs "
          "disagree more than the camera noise allows, the interval is their spread (random effects). "
          "The Jacobian interval beside it is the camera noise alone.", "",
          "| parameter | configured | fitted | 95 % interval | Jacobian only | bootstrap over runs |",
          "|---|---|---|---|---|---|"]
for k, v in est.items():
    ci, cj, cb = f["ci"][k], f["ci_jacobian"][k], (f["ci_bootstrap"] or {}).get(k)
    shown = "**not determined**" if k in undetermined else f"{ci[0]:.3f} .. {ci[1]:.3f}"
    lines.append(f"| {k} | {fit['configured'][k]:g} ({fit['provenance_of_configured'][k]}) | {v:.3f} | {shown} | "
                 f"{cj[0]:.3f} .. {cj[1]:.3f} | " + (f"{cb[0]:.3f} .. {cb[1]:.3f}" if cb else "—") + " |")
lines += ["", "| run | RMS residual x, y (mm), θ (deg) | fitted alone |", "|---|---|---|"]
for run, r in f["residual_rms"].items():
    alone = ", ".join(f"{k.split('.')[-1]} {v:.3f}" for k, v in f["per_run"].get(run, {}).items())
    lines.append(f"| {run} | {r['x_mm']:.3f}, {r['y_mm']:.3f}, {r['theta_obj_deg']:.2f} | {alone} |")
lines.append("")
for flag in f["not_separable"]:
    lines.append(f"- {flag}")
for run, why in f["excluded"].items():
    lines.append(f"- excluded: {why}")
lines += ["", f"With the fitted hand the LMEE end point is {m_fit:.2f} ± {delta:.2f} mm (the parameters' 95 % "
          "intervals through the sensitivities; a parameter not determined with its whole search range); "
          f"the claim **{'survives' if survives else 'does not survive'}** "
          f"the parameter uncertainty at the tolerance of {tol:.2f} mm."]
with open(snakemake.output.summary, "w") as f:  # noqa: F821
    f.write("\n".join(lines) + "\n")
