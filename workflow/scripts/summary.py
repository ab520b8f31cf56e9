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
with open(snakemake.output.summary, "w") as f:  # noqa: F821
    f.write("\n".join(lines) + "\n")
