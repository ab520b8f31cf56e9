"""simulate: the LMEE simulation of the protocol for one grasp angle, with the configured
hand or (``params.fit``) the hand identified from the runs."""
import _source_tree  # noqa: F401  (first: lmee from this source tree)
import json

from lmee.model.params import load_params, with_overrides
from lmee.model.simulation import simulate
from lmee.tables import write_table
from lmee.workflow import script_setup

PROV = script_setup(snakemake)
p = snakemake.params
params = load_params(snakemake.input.params)
if snakemake.input.get("fit"):
    params = with_overrides(params, json.load(open(snakemake.input.fit))["fit"]["estimate"])
angle = float(snakemake.wildcards.angle)
table = simulate(angle, params, step_deg=p.step, solver=p.solver)
write_table(table, snakemake.output.sim, PROV, title="LMEE simulation of the protocol",
            simulation={"grasp_angle_deg": angle, "protocol_step_deg": p.step, "solver": p.solver,
                        "parameters": params.as_dict()})
