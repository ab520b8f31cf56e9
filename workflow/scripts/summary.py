"""summary: what produced the data, with which config, the verdict, and whether it survives
the uncertainty of the hand identified from the runs."""
import _source_tree  # noqa: F401  (first: lmee from this source tree)
import json

import pandas as pd

from lmee.analysis.endpoints import end_point_numbers, op_ends
from lmee.analysis.identify import claim_survival
from lmee.analysis.report import summary_markdown
from lmee.tables import read_table, table_info
from lmee.workflow import script_setup

PROV = script_setup(snakemake)
endpoints = json.load(open(snakemake.input.endpoints))
claims = json.load(open(snakemake.input.claims))["claims"]
fit = json.load(open(snakemake.input.fit))
slopes = read_table(snakemake.input.sensitivity).set_index("key")["d_mean_abs_x_per_unit"].to_dict()
ends = [op_ends(read_table(f), ok_column=None).assign(grasp_angle_deg=float(a))
        for a, f in zip(snakemake.params.angles, snakemake.input.fitted)]
m_fit, _ = end_point_numbers(pd.concat(ends, ignore_index=True))
claim = endpoints["claim"]
survival = claim_survival(fit["fit"], slopes, m_fit, claim["end_point_mm"], claim["tolerance_mm"])
suspensions = {r: table_info(f).get("suspensions", []) for r, f in zip(snakemake.params.runs, snakemake.input.poses)}
with open(snakemake.output.summary, "w") as f:
    f.write(summary_markdown(endpoints, fit, survival, snakemake.params.config, PROV, suspensions, claims))
