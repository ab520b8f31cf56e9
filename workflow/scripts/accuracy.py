"""accuracy: extraction against the simulated rig's truth, per run."""
import sys  # noqa: E402
from pathlib import Path as _P  # noqa: E402

sys.path.insert(0, str(_P(snakemake.scriptdir).resolve().parents[1]))  # noqa: F821  lmee from the source tree
import pandas as pd

from lmee.analysis import accuracy_against_truth
from lmee.campaign import read_csv, script_logging, write_csv

script_logging(snakemake)  # noqa: F821
PROV = snakemake.config["_provenance"]  # noqa: F821
rows = []
for run, pf, tf in zip(snakemake.params.runs, snakemake.input.poses, snakemake.input.truth):  # noqa: F821
    pose = read_csv(pf)
    with open(tf) as f:
        start = int(f.readline().split()[-1])
    truth = read_csv(tf)
    frame_t = start + (pose["t_s"].to_numpy() * 1e9).round().astype("int64")
    acc = accuracy_against_truth(pose, frame_t, truth["t_ns"].to_numpy(),
                                 truth[["x_mm", "y_mm", "theta_obj_deg"]].to_numpy())
    rows.append({"run": run, **acc})
write_csv(pd.DataFrame(rows), snakemake.output.table, PROV)  # noqa: F821
