"""adaptive: an adaptive campaign's intervals against runs recorded (lmee.plots.plot_adaptive)."""
import json

import _source_tree  # noqa: F401  (first: lmee from this source tree)
from lmee.plots import plot_adaptive
from lmee.provenance import provenance_line
from lmee.workflow import script_setup

PROV = script_setup(snakemake)
p = snakemake.params
fit = json.loads(open(snakemake.input.fit).read())["fit"]
plot_adaptive(list(p.history), fit, int(p.runs), dict(p.targets), snakemake.output.plot, footer=provenance_line(PROV))
