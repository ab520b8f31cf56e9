"""appendix: eq. (2) against the virtual-spring integral (lmee.appendix)."""
import sys  # noqa: E402
from pathlib import Path as _P  # noqa: E402

sys.path.insert(0, str(_P(snakemake.scriptdir).resolve().parents[1]))  # noqa: F821  lmee from the source tree
import numpy as np

from lmee.appendix import appendix_table
from lmee.campaign import script_logging, write_csv
from lmee.params import load_params
from lmee.plots import plot_appendix

script_logging(snakemake)  # noqa: F821
PROV = snakemake.config["_provenance"]  # noqa: F821
params = load_params(snakemake.input.params)  # noqa: F821
a = params.hand.a_mm
table = appendix_table(params.hand.E_MPa, a, np.round(np.linspace(0.05, 0.6, 12) * a, 3), [0, 10, 20, 30, 40])
write_csv(table, snakemake.output.table, PROV)  # noqa: F821
plot_appendix(table, snakemake.output.fig)  # noqa: F821
