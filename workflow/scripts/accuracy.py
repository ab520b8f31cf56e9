"""accuracy: extraction against the simulated rig's truth, per run."""
import _source_tree  # noqa: F401  (first: lmee from this source tree)
import pandas as pd

from lmee.analysis.endpoints import accuracy_against_truth
from lmee.tables import read_table, table_info, write_table
from lmee.workflow import script_setup

PROV = script_setup(snakemake)
rows = []
for run, pf, tf in zip(snakemake.params.runs, snakemake.input.poses, snakemake.input.truth):
    pose, truth = read_table(pf), read_table(tf)
    frame_t = int(table_info(tf)["start_ns"]) + (pose["t_s"].to_numpy() * 1e9).round().astype("int64")
    acc = accuracy_against_truth(pose, frame_t, truth["t_ns"].to_numpy(),
                                 truth[["x_mm", "y_mm", "theta_obj_deg"]].to_numpy())
    rows.append({"run": run, **acc})
write_table(pd.DataFrame(rows), snakemake.output.table, PROV, title="extraction against the twin's truth")
