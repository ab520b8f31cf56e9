"""compare: end points of experiment and simulation, the claim's verdict, path differences."""
import _source_tree  # noqa: F401  (first: lmee from this source tree)
import json

from lmee.analysis.endpoints import claim_verdict, endpoint_table, path_difference_table
from lmee.analysis.report import endpoints_document, endpoints_markdown
from lmee.tables import read_table, write_table
from lmee.workflow import script_setup

PROV = script_setup(snakemake)
p = snakemake.params
poses = {r: read_table(f) for r, f in zip(p.runs, snakemake.input.poses)}
sims = {float(a): read_table(f) for a, f in zip(p.sim_angles, snakemake.input.sims)}
angles = {r: float(a) for r, a in p.angles.items()}
ends = endpoint_table(poses, sims, angles)
verdict = claim_verdict(ends, **dict(p.claim))
write_table(path_difference_table(poses, sims, angles), snakemake.output.comparison, PROV,
            title="simulation - experiment per run and operation")
with open(snakemake.output.endpoints, "w") as f:
    json.dump(endpoints_document(ends, verdict, PROV), f, indent=1, allow_nan=True)
with open(snakemake.output.endpoints_md, "w") as f:
    f.write(endpoints_markdown(ends, verdict, PROV, p.claim["floor_mm"], p.claim["k_sigma"]))
