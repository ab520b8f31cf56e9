"""sensitivity: the end-point claim against each parameter, and the tornado plot."""
import _source_tree  # noqa: F401  (first: lmee from this source tree)
from lmee.analysis.identify import sensitivity, sensitivity_slopes
from lmee.model.params import load_params
from lmee.plots import plot_tornado
from lmee.provenance import provenance_line
from lmee.tables import write_table
from lmee.workflow import script_setup

PROV = script_setup(snakemake)
p = snakemake.params
base = load_params(snakemake.input.params)
table = sensitivity(base, list(p.sweep_keys), rel_range=p.rel_range, points=p.points, angles=tuple(p.angles),
                    step_deg=p.step, workers=snakemake.threads)
slopes = sensitivity_slopes(table, base)
write_table(slopes, snakemake.output.table, PROV, title="sensitivity of the end point to each parameter")
plot_tornado(slopes, snakemake.output.tornado, rel_range=p.rel_range, footer=provenance_line(PROV))
