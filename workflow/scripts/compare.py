"""compare: end points of experiment and simulation, the claims' verdicts, path differences."""
import _source_tree  # noqa: F401  (first: lmee from this source tree)
import json

from lmee.analysis.claims import claims_document, judge_claims
from lmee.analysis.endpoints import claim_verdict, endpoint_table, path_difference_table
from lmee.analysis.report import claim_statement, endpoints_document, endpoints_markdown
from lmee.model.params import load_params
from lmee.tables import read_table, write_table
from lmee.workflow import script_setup

PROV = script_setup(snakemake)
p = snakemake.params
poses = {r: read_table(f) for r, f in zip(p.runs, snakemake.input.poses)}
sims = {float(a): read_table(f) for a, f in zip(p.sim_angles, snakemake.input.sims)}
angles = {r: float(a) for r, a in p.angles.items()}
ends = endpoint_table(poses, sims, angles)
c = dict(p.claim)
verdict = claim_verdict(ends, end_point_mm=c["end_point_mm"], floor_mm=c["floor_mm"], k_sigma=c["k_sigma"])
hand = load_params(snakemake.input.params).hand
judged = judge_claims(poses, sims, angles, ends, verdict, claim_statement(c["end_point_mm"]), hand.E_MPa, hand.a_mm,
                      floor_mm=c["floor_mm"], k_sigma=c["k_sigma"], resolution_mm=c["resolution_mm"],
                      s_shape_min_rel=c["s_shape_min_rel"])
write_table(path_difference_table(poses, sims, angles), snakemake.output.comparison, PROV,
            title="simulation - experiment per run and operation")
with open(snakemake.output.endpoints, "w") as f:
    json.dump(endpoints_document(ends, verdict, PROV), f, indent=1, allow_nan=True)
with open(snakemake.output.endpoints_md, "w") as f:
    f.write(endpoints_markdown(ends, verdict, PROV, p.claim["floor_mm"], p.claim["k_sigma"]))
with open(snakemake.output.claims, "w") as f:
    json.dump(claims_document(judged, PROV), f, indent=1, allow_nan=False)
