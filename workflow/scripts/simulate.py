"""simulate: the LMEE simulation of the protocol for one grasp angle."""
import sys  # noqa: E402
from pathlib import Path as _P  # noqa: E402

sys.path.insert(0, str(_P(snakemake.scriptdir).resolve().parents[1]))  # noqa: F821  lmee from the source tree
from lmee.campaign import script_logging, write_csv
from lmee.params import load_params
from lmee.simulation import simulate

script_logging(snakemake)  # noqa: F821
PROV = snakemake.config["_provenance"]  # noqa: F821
p = snakemake.params  # noqa: F821
table = simulate(float(snakemake.wildcards.angle), load_params(snakemake.input.params),  # noqa: F821
                 step_deg=p.step, solver=p.solver)
write_csv(table, snakemake.output.sim, PROV)  # noqa: F821
