"""truth: the simulated rig's /sim/truth as a table (only for the accuracy table)."""
import sys  # noqa: E402
from pathlib import Path as _P  # noqa: E402

sys.path.insert(0, str(_P(snakemake.scriptdir).resolve().parents[1]))  # noqa: F821  lmee from the source tree
import pandas as pd

from lmee.campaign import script_logging
from lmee.runfile import RunReader

script_logging(snakemake)  # noqa: F821
reader = RunReader(snakemake.input.run)  # noqa: F821
rows = [{"t_ns": m.log_time_ns, "x_mm": m.data["x_mm"], "y_mm": m.data["y_mm"],
         "theta_obj_deg": m.data["theta_obj_deg"]} for m in reader.messages(["/sim/truth"])]
start = reader.metadata.get("run", {}).get("start_ns")
with open(snakemake.output.truth, "w") as f:  # noqa: F821
    f.write(f"# start_ns {start}\n")
    pd.DataFrame(rows, columns=["t_ns", "x_mm", "y_mm", "theta_obj_deg"]).to_csv(f, index=False, float_format="%.9g")
