"""appendix: eq. (2) against the virtual-spring integral (lmee.model.appendix)."""
import _source_tree  # noqa: F401  (first: lmee from this source tree)
from lmee.model.appendix import appendix_grid
from lmee.model.params import load_params
from lmee.plots import plot_appendix
from lmee.tables import write_table
from lmee.workflow import script_setup

PROV = script_setup(snakemake)
table = appendix_grid(load_params(snakemake.input.params))
write_table(table, snakemake.output.table, PROV, title="the Appendix check")
plot_appendix(table, snakemake.output.fig)
