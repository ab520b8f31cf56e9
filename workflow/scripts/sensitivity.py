"""sensitivity: the end-point claim against each parameter, and the tornado plot."""
import sys  # noqa: E402
from pathlib import Path as _P  # noqa: E402

sys.path.insert(0, str(_P(snakemake.scriptdir).resolve().parents[1]))  # noqa: F821  lmee from the source tree
from lmee.campaign import provenance_line, script_logging, write_csv  # noqa: E402
from lmee.identify import sensitivity, sensitivity_slopes  # noqa: E402
from lmee.params import load_params  # noqa: E402
from lmee.plots import plot_tornado  # noqa: E402

script_logging(snakemake)  # noqa: F821
PROV = snakemake.config["_provenance"]  # noqa: F821
p = snakemake.params  # noqa: F821
base = load_params(snakemake.input.params)  # noqa: F821
table = sensitivity(base, list(p.sweep_keys), rel_range=p.rel_range, points=p.points, angles=tuple(p.angles),
                    step_deg=p.step, workers=snakemake.threads)  # noqa: F821
slopes = sensitivity_slopes(table, base)
write_csv(slopes, snakemake.output.table, PROV)  # noqa: F821
plot_tornado(slopes, snakemake.output.tornado, rel_range=p.rel_range, footer=provenance_line(PROV))  # noqa: F821
